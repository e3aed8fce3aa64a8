"""Simulation of the plant (2.1), with a known input and a model schedule (damage).

Noise is drawn step by step in one fixed order, v_k then w_k+1, so the streaming
:class:`PlantSimulator` (the simulator node) and the batch :func:`simulate` produce the same
sequence for the same seed, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from rs_estimator.model import LinearGaussianModel, ModelError, covariance_factor


@dataclass(frozen=True)
class Schedule:
    """The true model as a function of the step: ``segments`` = ((k_start, model), ...).

    The model in force at step k produces y_k and the transition x_k -> x_k+1; a damaged
    airframe is a schedule whose A changes at the step of the damage.
    """

    segments: Tuple[Tuple[int, LinearGaussianModel], ...]

    def __post_init__(self):
        segs = tuple((int(k), m) for k, m in self.segments)
        if not segs or segs[0][0] != 0:
            raise ModelError('a Schedule must start with a model at step 0')
        starts = [k for k, _ in segs]
        if starts != sorted(set(starts)):
            raise ModelError(f'schedule steps must be strictly increasing, got {starts}')
        m0 = segs[0][1]
        for k, m in segs:
            dims = (m.n_states, m.n_outputs, m.B.shape[1], m.D.shape[1], m.n_inputs)
            dims0 = (m0.n_states, m0.n_outputs, m0.B.shape[1], m0.D.shape[1], m0.n_inputs)
            if dims != dims0:
                raise ModelError(f'schedule model at step {k} has dimensions (N, P, M, L, U)='
                                 f'{dims}, the step-0 model has {dims0}')
        object.__setattr__(self, 'segments', segs)

    @classmethod
    def constant(cls, model: LinearGaussianModel) -> 'Schedule':
        return cls(((0, model),))

    def model_at(self, k: int) -> LinearGaussianModel:
        current = self.segments[0][1]
        for start, model in self.segments:
            if k < start:
                break
            current = model
        return current


ModelOrSchedule = Union[LinearGaussianModel, Schedule]


def _as_schedule(plant: ModelOrSchedule) -> Schedule:
    return plant if isinstance(plant, Schedule) else Schedule.constant(plant)


@dataclass(frozen=True)
class Simulation:
    """A simulated record: x (T, N), y (T, P), u (T, U) or None, for k = 0..T-1."""

    x: np.ndarray
    y: np.ndarray
    u: Optional[np.ndarray] = None


class PlantSimulator:
    """Streams (x_k, y_k) of (2.1) one step at a time from a seed (the simulator node)."""

    def __init__(self, plant: ModelOrSchedule, seed: Optional[int] = None, x0=None,
                 prior: Optional[Tuple[Sequence[float], Sequence[Sequence[float]]]] = None):
        self.schedule = _as_schedule(plant)
        m0 = self.schedule.model_at(0)
        self._rng = np.random.default_rng(seed)
        n = m0.n_states
        if x0 is not None and prior is not None:
            raise ModelError('give x0 or prior, not both')
        if prior is not None:
            mean = np.asarray(prior[0], dtype=float).reshape(n)
            x = mean + covariance_factor('prior covariance', prior[1]) @ \
                self._rng.standard_normal(n)
        elif x0 is not None:
            x = np.asarray(x0, dtype=float).reshape(n)
        else:
            x = np.zeros(n)
        if not np.all(np.isfinite(x)):
            raise ModelError(f'x0 has non-finite entries: {x.tolist()}')
        self._x = x
        self.k = 0

    @property
    def model(self) -> LinearGaussianModel:
        """The true model at the current step."""
        return self.schedule.model_at(self.k)

    def step(self, u=None) -> Tuple[np.ndarray, np.ndarray]:
        """Return (x_k, y_k), then advance to x_k+1 = A x_k + G u_k + B w_k+1."""
        m = self.model
        x = self._x
        v = self._rng.standard_normal(m.D.shape[1])
        w = self._rng.standard_normal(m.B.shape[1])
        y = m.C @ x + m.D @ v
        x_next = m.A @ x + m.B @ w
        Gu = m.input_term(u)
        if Gu is not None:
            x_next = x_next + Gu
        self._x = x_next
        self.k += 1
        return x, y


def simulate(plant: ModelOrSchedule, T: int, seed: Optional[int] = None, x0=None,
             prior=None, U=None) -> Simulation:
    """Draw x_0..x_T-1 and y_0..y_T-1 of (2.1); U[k] = u_k (T, U) drives G u_k."""
    if int(T) != T or T < 1:
        raise ValueError(f'T must be a positive integer, got {T!r}')
    T = int(T)
    sim = PlantSimulator(plant, seed=seed, x0=x0, prior=prior)
    m0 = sim.schedule.model_at(0)
    if U is not None:
        U = np.asarray(U, dtype=float).reshape(T, -1)
    X = np.empty((T, m0.n_states))
    Y = np.empty((T, m0.n_outputs))
    for k in range(T):
        X[k], Y[k] = sim.step(None if U is None else U[k])
    return Simulation(x=X, y=Y, u=U)
