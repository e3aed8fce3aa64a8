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

import math
import threading
import time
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
_BOUNDS_LOCK = threading.Lock()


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

    The search along the path costs 0.2-2 s (slow modes converge slowly): too long to run in
    a node's callback while data flows (at 1 kHz the node lost 16 % of a soak run when its
    diagnostics ran it). So values are kept by their inputs in a small process-wide LRU table
    (in the Riccati's steady state the inputs stop changing), a parameter set computes the
    bound for the current state (:meth:`__call__`, synchronous, as the check needs it), and
    diagnostics use :meth:`latest`, which starts at most one computation at a time in a
    worker thread, at most every ``refresh_s`` seconds, and meanwhile reports the latest
    value with the step it is from.
    """

    def __init__(self, refresh_s: float = 10.0):
        self.refresh_s = float(refresh_s)
        self.value: Optional[float] = None    # the latest value computed or reused
        self.k: Optional[int] = None          # the step whose state gave ``value``
        self._seq = 0                         # orders the values: a late worker loses
        self._value_seq = 0
        self._worker: Optional[threading.Thread] = None
        self._started = -math.inf             # monotonic time of the last worker start

    def _set(self, value: float, k: int, seq: int):
        if seq >= self._value_seq:
            self.value, self.k, self._value_seq = value, k, seq

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    @staticmethod
    def _make_key(model, Q, R_prior, Sigma):
        # By value, not identity: a model rebuilt from the same parameters, or another
        # pipeline on the same configuration, finds the bound already computed.
        parts = [model.A, model.BBt, model.C, model.DDt, Q, R_prior] + \
            ([] if Sigma is None else [Sigma])
        return (model.n_states, model.n_outputs) + tuple(
            np.ascontiguousarray(m, dtype=float).tobytes() for m in parts)

    @staticmethod
    def _find(key) -> Optional[float]:
        with _BOUNDS_LOCK:
            value = _BOUNDS.get(key)
            if value is not None:
                _BOUNDS.move_to_end(key)
        return value

    @staticmethod
    def _compute(key, model, Q, R_prior, Sigma) -> float:
        bound = float(existence_bound(model, Q=Q, R0=R_prior))
        if Sigma is not None:
            bound = min(bound, float(max_theta_for(Sigma, np.linalg.cholesky(Q))))
        with _BOUNDS_LOCK:
            _BOUNDS[key] = bound
            while len(_BOUNDS) > _BOUNDS_SIZE:
                _BOUNDS.popitem(last=False)
        return bound

    def cached(self, model, Q, R_prior, Sigma=None) -> Optional[float]:
        """The bound if it was computed for exactly these inputs, else None."""
        return self._find(self._make_key(model, Q, R_prior, Sigma))

    def __call__(self, model: LinearGaussianModel, Q: np.ndarray, R_prior: np.ndarray,
                 Sigma: Optional[np.ndarray] = None, k: int = -1) -> float:
        """The bound for these inputs, computed now if it is not in the table."""
        key = self._make_key(model, Q, R_prior, Sigma)
        bound = self._find(key)
        if bound is None:
            bound = self._compute(key, model, Q, R_prior, Sigma)
        self._set(bound, k, self._next())
        return bound

    def latest(self, model: LinearGaussianModel, Q: np.ndarray, R_prior: np.ndarray,
               Sigma: Optional[np.ndarray] = None, k: int = -1):
        """(bound, k it is from) without waiting: the current state's from the table, else the
        latest value known (None before the first), and a worker computes the current one
        unless one runs or ran less than ``refresh_s`` ago."""
        key = self._make_key(model, Q, R_prior, Sigma)
        bound = self._find(key)
        if bound is not None:
            self._set(bound, k, self._next())
            return bound, k
        now = time.monotonic()
        if (self._worker is None or not self._worker.is_alive()) and \
                now - self._started >= self.refresh_s:
            args = (key, model, np.array(Q), np.array(R_prior),
                    None if Sigma is None else np.array(Sigma))
            seq = self._next()

            def work():
                self._set(self._compute(*args), k, seq)

            self._started = now
            self._worker = threading.Thread(target=work, name='theta-bound', daemon=True)
            self._worker.start()
        return self.value, self.k

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a running worker; True if none runs any more."""
        if self._worker is not None:
            self._worker.join(timeout)
        return self._worker is None or not self._worker.is_alive()
