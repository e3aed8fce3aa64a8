"""Run-time parameter changes: which keys may change, how each is validated, and whether θ
stays admissible (Theorem 1) from the filter's current state.

The keys and their validation come from the configuration's ParamSpec table
(:data:`rs_estimator.config.ESTIMATOR_PARAMS`, the entries marked ``dynamic``): the same type,
choice and range checks as at start, so a value is refused with the same text whether it
comes from a params file or a parameter set. What the table cannot say (the shape of Q and
the model matrices, definiteness, unchanged dimensions, Theorem 1) is checked here.
:func:`parse_changes` validates a change set without touching any filter; the pipeline then
checks θ against :class:`ThetaBound` on its state and applies everything, or nothing.

**One θ bound.** The bound a rejection quotes, the one diagnostics report (``max_theta``) and
the one the acceptance test uses is :class:`ThetaBound`: Theorem 1 along (2.15) from the
filter's current state. The one-step bound 1/λ_max(L'Σ_k L) of the current Σ_k alone (what
``max_theta_now`` returns) is larger, and is reported only as ``max_theta_step``.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Dict, Mapping, Optional

import numpy as np

from rs_estimator.config import ESTIMATOR_PARAMS, ConfigError, ParamSpec, _check_kind, \
    build_model
from rs_estimator.filters import existence_bound, max_theta_for
from rs_estimator.model import LinearGaussianModel, ModelError, check_symmetric

RUNTIME_SPECS: Dict[str, ParamSpec] = {s.name: s for s in ESTIMATOR_PARAMS if s.dynamic}
"""The parameters that can change at run time, by name."""


@dataclass(frozen=True)
class Changes:
    """A validated change set: the values after it (unchanged ones as they were)."""

    mode: str
    theta: float
    Q: np.ndarray
    model: LinearGaussianModel
    action: str

    def model_changed(self, model: LinearGaussianModel) -> bool:
        return self.model is not model


def _matrix_like(name: str, value, n: int, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.size != n * m:
        raise ConfigError(f'parameter {name} has {arr.size} entries, expected {n}x{m}={n * m} '
                          f'(row-major): {np.ravel(arr).tolist()}')
    return arr.reshape(n, m)


def parse_changes(changes: Mapping[str, object], *, mode: str, theta: float, Q: np.ndarray,
                  model: LinearGaussianModel, action: str) -> Changes:
    """Validate ``changes`` (ROS names -> values) against the current values; raise
    :class:`ConfigError` naming the first bad key and its value."""
    unknown = sorted(set(changes) - set(RUNTIME_SPECS))
    if unknown:
        raise ConfigError(f'parameter {unknown[0]} cannot change at run time')
    values = {k: _check_kind(RUNTIME_SPECS[k], v) for k, v in changes.items()}
    n = model.n_states
    mode = values.get('filter.mode', mode)
    action = values.get('consistency.action', action)
    theta = float(values.get('filter.theta', theta))
    if 'filter.Q' in values:
        flat = np.asarray(values['filter.Q'], dtype=float).reshape(-1)
        Q = np.eye(n) if flat.size == 0 else _matrix_like('filter.Q', flat, n, n)
        try:
            check_symmetric('filter.Q', Q, definite=True)
        except ModelError as exc:
            raise ConfigError(f'parameter {exc}') from exc
    model_keys = [k for k in values if k.startswith('model.')]
    if model_keys:
        current = {'model.n_states': n, 'model.A': model.A.ravel().tolist(),
                   'model.B': model.B.ravel().tolist(), 'model.C': model.C.ravel().tolist(),
                   'model.D': model.D.ravel().tolist(),
                   'model.G': [] if model.G is None else model.G.ravel().tolist()}
        new = build_model(current, overrides={k: values[k] for k in model_keys})
        dims = (model.n_states, model.n_outputs, model.n_inputs)
        new_dims = (new.n_states, new.n_outputs, new.n_inputs)
        if new_dims != dims:
            raise ConfigError(f'parameters {", ".join(model_keys)} change the dimensions '
                              f'(N, P, U) from {dims} to {new_dims}')
        model = new
    return Changes(mode=mode, theta=theta, Q=Q, model=model, action=action)


_BOUNDS: 'OrderedDict[tuple, float]' = OrderedDict()   # shared by all pipelines, LRU
_BOUNDS_SIZE = 64


class ThetaBound:
    """The largest admissible θ from a filter's current state: the run-time bound of Theorem 1.

    It is :func:`rs_estimator.filters.existence_bound` started from R_k, the a-priori
    covariance of the current step k (that function's R0 is the prior *before* the measurement
    update, so Σ_k is recomputed from it, and a new θ re-propagates (2.15) from Σ_k, which is
    what :meth:`RiskSensitiveFilter.set_risk` does); before the first measurement R_0 is the
    configured prior P0. Where the filter's actual Σ_k is not the update of R_k under the
    model checked (a model change, a predict-only step) the one-step bound of the actual Σ_k,
    1/λ_max(L'Σ_k L), caps it, so that θ below the bound can always be set. Every rejection
    quotes this bound, diagnostics report it as ``max_theta``, and θ is accepted iff θ < it.

    A bisection along the path costs 0.2-1.5 s here (slow modes converge slowly), so the last
    value is kept with its inputs (by value, in a small process-wide LRU table) and reused
    while they are unchanged (in the steady state of the Riccati, always).
    """

    def __init__(self):
        self.value: Optional[float] = None    # the latest value computed or reused
        self.k: Optional[int] = None          # the step whose state gave ``value``
        self.stamp: Optional[int] = None      # the caller's counter at that time

    @staticmethod
    def _make_key(model, Q, R_prior, Sigma):
        # By value, not identity: a model rebuilt from the same parameters, or another
        # pipeline on the same configuration, finds the bound already computed.
        parts = [model.A, model.BBt, model.C, model.DDt, Q, R_prior] + \
            ([] if Sigma is None else [Sigma])
        return (model.n_states, model.n_outputs) + tuple(
            np.ascontiguousarray(m, dtype=float).tobytes() for m in parts)

    def _find(self, key) -> Optional[float]:
        value = _BOUNDS.get(key)
        if value is not None:
            _BOUNDS.move_to_end(key)
        return value

    def cached(self, model, Q, R_prior, Sigma=None) -> Optional[float]:
        """The bound if it was computed for exactly these inputs, else None."""
        return self._find(self._make_key(model, Q, R_prior, Sigma))

    def __call__(self, model: LinearGaussianModel, Q: np.ndarray, R_prior: np.ndarray,
                 Sigma: Optional[np.ndarray] = None, k: int = -1,
                 stamp: Optional[int] = None) -> float:
        key = self._make_key(model, Q, R_prior, Sigma)
        bound = self._find(key)
        if bound is None:
            bound = float(existence_bound(model, Q=Q, R0=R_prior))
            if Sigma is not None:
                bound = min(bound, float(max_theta_for(Sigma, np.linalg.cholesky(Q))))
            _BOUNDS[key] = bound
            while len(_BOUNDS) > _BOUNDS_SIZE:
                _BOUNDS.popitem(last=False)
        self.value, self.k, self.stamp = bound, k, stamp
        return bound
