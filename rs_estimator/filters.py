"""Kalman filter (2.4) and the risk-sensitive filter of Theorem 1 (2.14)-(2.15).

Both filters share one step. With R_k the a-priori covariance before y_k is seen,

    Σ_k       = (R_k^-1 + C'D^-1 C)^-1                      posterior covariance
    x̂_k       = x̂_k|k-1 + Σ_k C'D^-1 (y_k - C x̂_k|k-1)      (2.14)
    x̂_k|k-1   = A x̂_k-1 + G u_k-1
    R_k+1     = BB' + A (Σ_k^-1 - θQ)^-1 A'                  (2.15)

where Theorem 1's B and D are read as the covariances BB' and DD'. At θ = 0 this is the
Kalman filter (Remark 2 of Theorem 1): θ enters the Riccati propagation only, never the gain
of the filtered estimate. The one-step predictive risk-sensitive estimate x̂_k+1|k (Remark 3,
Banavar & Speyer) shares the same Riccati sequence but puts θ into its gain:

    x̂^p_k+1|k = A x̂^p_k|k-1 + G u_k + A (Σ_k^-1 - θQ)^-1 C'D^-1 (y_k - C x̂^p_k|k-1).

Conventions: ``x0`` and ``P0`` (KF) or ``R0`` (RS) are the prior mean and covariance of x_0
before y_0 is seen. Step 0 only updates; step k >= 1 predicts with u_k-1, then updates with y_k.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Optional

import numpy as np

from rs_estimator import kernels
from rs_estimator.kernels import (ExistenceError, existence_margin, max_theta_for,  # noqa: F401
                                  posterior, predictor_admissible, risk_sensitive_cov)
from rs_estimator.model import (LinearGaussianModel, ModelError, as_matrix, as_record,
                                check_symmetric, check_theta)

# Riccati transitions memoised per filter: a cycle of rows up to this long (a slow sensor at a
# divisor of up to ~60 with a fast one) runs from the memo in its steady state.
MEMO_SIZE = 64

# Older spellings of two kernels, kept for the modules and tests that import them from here.
_sym, _T = kernels.sym, kernels.T


def batch_filter(A, BBt, C, DDt, Y, theta=0.0, Q=None, x0=None, P0=None, G=None, U=None):
    """Filter many records at once with the same step functions as the filter objects.

    Y is (..., T, P); A, BBt, C, DDt (and θ, as (...,)) may carry leading batch dimensions
    that broadcast against Y's. The Riccati recursion (2.15) does not depend on the data, so
    it runs over the models' batch shape only: one shared Riccati for a thousand seeds.
    Returns x̂ (..., T, N). Raises :class:`ExistenceError` if any run violates Theorem 1.
    """
    A, BBt, C, DDt = (np.asarray(M, dtype=float) for M in (A, BBt, C, DDt))
    Y = np.asarray(Y, dtype=float)
    if not np.all(np.isfinite(Y)):
        # the policy of the step: a non-finite measurement is refused, never filtered
        raise ValueError('batch_filter: Y has non-finite entries')
    n = A.shape[-1]
    T = Y.shape[-2]
    Q_chol = np.eye(n) if Q is None else np.linalg.cholesky(np.asarray(Q, dtype=float))
    x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
    P = np.eye(n) if P0 is None else np.asarray(P0, dtype=float)
    if U is not None:
        U = np.asarray(U, dtype=float)
        G = np.asarray(G, dtype=float)
    batch = np.broadcast_shapes(Y.shape[:-2], A.shape[:-2], C.shape[:-2],
                                np.shape(theta), x.shape[:-1])
    out = np.empty(batch + (T, n))
    P_pred, x_pred, P_prop = P, x, P
    for k in range(T):
        if k > 0:
            Gu = None if U is None else (G @ U[..., k - 1, :, None])[..., 0]
            x_pred = kernels.predict_mean(x, A, Gu)
            P_pred = kernels.time_update(P_prop, A, BBt)
        K, Sigma, _ = posterior(P_pred, C, DDt)
        x = kernels.update_mean(x_pred, K, kernels.innovation(Y[..., k, :], C, x_pred))
        P_prop = risk_sensitive_cov(Sigma, theta, Q_chol, k)
        out[..., k, :] = x
    return out


@dataclass(frozen=True)
class FilterState:
    """Everything a filter carries between steps; lets the node switch KF <-> RS in place.

    ``x``/``P`` are the posterior x̂_k, covariance (KF: P_k; RS: Σ_k); ``P_prop`` is what the
    Riccati propagates (KF: P_k; RS: (Σ_k^-1 - θQ)^-1); ``z`` is A x̂^p_k|k-1 + A K^p ν, the
    predictor before G u_k is added. ``k`` = -1 before the first measurement.
    """

    k: int
    x: np.ndarray
    P: np.ndarray
    P_prop: np.ndarray
    z: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    innovation: Optional[np.ndarray] = None
    S: Optional[np.ndarray] = None
    prediction_ok: bool = True


@dataclass(frozen=True)
class FilterRun:
    """Output of a batch run: per step the posterior, the a-priori quantities and innovations."""

    x: np.ndarray            # (T, N) x̂_k
    P: np.ndarray            # (T, N, N) posterior covariance (KF: P_k; RS: Σ_k)
    x_pred: np.ndarray       # (T, N) x̂_k|k-1 = A x̂_k-1 + G u_k-1
    P_pred: np.ndarray       # (T, N, N) a-priori covariance (RS: R_k)
    innovation: np.ndarray   # (T, P) y_k - C x̂_k|k-1
    nis: np.ndarray          # (T,) normalised innovation squared ν'S^-1ν
    prediction: np.ndarray   # (T, N) one-step prediction x̂_k+1|k (input u_k applied)


class KalmanFilter:
    """Conditional-mean filter under an assumed model (2.4); θ = 0 of Theorem 1.

    ``step(y, u)`` incorporates y_k, where ``u`` is u_k-1, the input applied since the previous
    step; ``step(None, u)`` predicts only (no measurement this step). ``filter(Y, U)`` restarts
    from the prior and runs the same step over a (T, P) record, U[k] = u_k.
    """

    theta = 0.0

    def __init__(self, model: LinearGaussianModel, x0=None, P0=None):
        self._model = model
        n = model.n_states
        self._x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(n)
        if not np.all(np.isfinite(self._x0)):
            raise ModelError(f'x0 has non-finite entries: {self._x0.tolist()}')
        self._P0 = np.eye(n) if P0 is None else as_matrix(self._prior_name, P0, rows=n, cols=n)
        check_symmetric(self._prior_name, self._P0, definite=self._prior_definite)
        self.reset()

    _prior_name = 'P0'
    _prior_definite = False

    # -- state ---------------------------------------------------------------------------
    def reset(self, x0=None, P0=None):
        """Back to the prior (or a new one) as if no measurement had been seen."""
        if x0 is not None:
            self._x0 = np.asarray(x0, dtype=float).reshape(self._model.n_states)
        if P0 is not None:
            self._P0 = as_matrix(self._prior_name, P0, rows=self._x0.shape[0],
                                 cols=self._x0.shape[0])
        self._memo = self._last_in = None
        self._state = FilterState(k=-1, x=self._x0.copy(), P=self._P0.copy(),
                                  P_prop=self._P0.copy(), z=self._x0.copy(),
                                  x_pred=self._x0.copy(), P_pred=self._P0.copy())

    @property
    def model(self) -> LinearGaussianModel:
        return self._model

    def set_model(self, model: LinearGaussianModel):
        """Swap the assumed model and keep the estimate (adaptive filtering feeds Â, Ĉ here)."""
        if (model.n_states, model.n_outputs) != (self._model.n_states, self._model.n_outputs):
            raise ModelError(
                f'new model has N={model.n_states}, P={model.n_outputs}; the filter has '
                f'N={self._model.n_states}, P={self._model.n_outputs}')
        self._model = model
        self._memo = self._last_in = None

    @property
    def state(self) -> FilterState:
        return self._state

    @state.setter
    def state(self, state: FilterState):
        self._state = state

    @property
    def k(self) -> int:
        return self._state.k

    @property
    def x(self) -> np.ndarray:
        """x̂_k, the filtered estimate after the latest measurement."""
        return self._state.x

    @property
    def P(self) -> np.ndarray:
        """Posterior covariance (KF: P_k; RS: (R_k^-1 + C'D^-1C)^-1)."""
        return self._state.P

    @property
    def innovation(self) -> Optional[np.ndarray]:
        return self._state.innovation

    @property
    def nis(self) -> Optional[float]:
        """Normalised innovation squared ν'S^-1ν of the latest update (χ²_P if consistent)."""
        s = self._state
        if s.innovation is None:
            return None
        return kernels.nis(s.innovation, s.S)

    # -- the step --------------------------------------------------------------------------
    def _propagation_cov(self, Sigma: np.ndarray, k: int) -> np.ndarray:
        """The covariance (2.15) carries forward; the KF propagates Σ itself."""
        return Sigma

    def _predictor(self, x: np.ndarray, xp: np.ndarray, y, M, ok: bool, C=None) -> np.ndarray:
        """z_k, the next prediction before G u_k; for the KF simply A x̂_k."""
        return self._model.A @ x

    def step(self, y=None, u=None, rows=None) -> np.ndarray:
        """Incorporate y_k (None: predict only) after applying u_k-1; return x̂_k.

        ``rows`` (a tuple of output indices, None = all): y holds only those rows of y_k, and
        the update is (2.14) with C[rows] and DD'[rows][:, rows] -- the exact missing-data
        step of a sensor set that delivered only those rows (time-varying C_k, D_k).
        Atomic: if the step raises (bad y, :class:`ExistenceError`) the state is unchanged.
        """
        m = self._model
        s = self._state
        k = s.k + 1
        Gu = m.input_term(u)
        if k == 0:
            x_pred, xp = s.x_pred, s.z
        else:
            x_pred = m.A @ s.x
            xp = s.z
            if Gu is not None:
                x_pred = x_pred + Gu
                xp = xp + Gu
        if y is None:
            P_pred, Sigma, P_prop, extra = self._covariances(s, k, measured=False)
            x, nu, S = x_pred, None, None
            C = m.C
        else:
            rows = self._rows(rows)
            C = m.C if rows is None else m.C[list(rows)]
            y = np.asarray(y, dtype=float).reshape(-1)
            if y.shape[0] != C.shape[0]:
                raise ValueError(f'y has length {y.shape[0]}, the model has P={m.n_outputs}'
                                 + ('' if rows is None else f' and rows={rows}'))
            if not np.all(np.isfinite(y)):
                raise ValueError(f'y has non-finite entries: {y.tolist()}')
            P_pred, Sigma, P_prop, (K, S, M, prediction_ok) = self._covariances(
                s, k, measured=True if rows is None else rows)
            nu = kernels.innovation(y, C, x_pred)
            x = kernels.update_mean(x_pred, K, nu)
        if y is None:
            M, prediction_ok = extra[2], extra[3]
        z = self._predictor(x, xp, y, M, prediction_ok, C)
        self._state = FilterState(k=k, x=x, P=Sigma, P_prop=P_prop, z=z,
                                  x_pred=x_pred, P_pred=P_pred, innovation=nu, S=S,
                                  prediction_ok=prediction_ok)
        return x

    def _rows(self, rows):
        """``rows`` as a sorted tuple of distinct output indices, None for all of them."""
        if rows is None:
            return None
        rows = tuple(int(r) for r in rows)
        p = self._model.n_outputs
        if not rows or len(set(rows)) != len(rows) or min(rows) < 0 or max(rows) >= p:
            raise ValueError(f'rows={rows} must be distinct output indices in [0, {p})')
        return None if rows == tuple(range(p)) else rows

    def _covariances(self, s: FilterState, k: int, measured=True):
        """(P_pred, Σ, P̃, (K, S, M, prediction_ok)) of step k: the data-independent half.

        ``measured``: False (predict only), True (every row) or the tuple of rows updated.
        The Riccati recursion does not depend on y, so once (2.15) reaches its fixed point the
        transition repeats bit for bit, and with a periodic pattern of rows (a sensor every
        n-th step, lost samples predicted through) it reaches a cycle of transitions that
        repeat bit for bit. The last :data:`MEMO_SIZE` transitions are memoised (keyed on the
        rows and the incoming P̃ by value, cleared when the model, θ or Q change) and reused:
        the steady step, periodic or not, is cheap while its results stay identical to a
        recomputation (a hit returns what the same inputs gave).
        """
        m = self._model
        memo = self._memo
        key = None
        if k > 0:
            key = (measured, s.P_prop.tobytes())
            if memo is None:
                memo = self._memo = OrderedDict()
            hit = memo.get(key)
            if hit is not None:
                memo.move_to_end(key)
                self._last_in = (s.P_prop, hit[0])
                return hit
        P_pred = s.P_pred if k == 0 else kernels.time_update(s.P_prop, m.A, m.BBt)
        C, DDt = m.C, m.DDt
        if measured is not True and measured is not False:
            idx = list(measured)
            C, DDt = m.C[idx], m.DDt[np.ix_(idx, idx)]
        if measured is not False:
            K, Sigma, S = posterior(P_pred, C, DDt)
        else:
            K, Sigma, S = None, P_pred, None
        P_prop = self._propagation_cov(Sigma, k)
        M, prediction_ok = self._predictor_gain(P_prop, C, DDt)
        if np.array_equal(P_prop, s.P_prop):
            P_prop = s.P_prop        # the fixed point: the next step's key matches by identity
        for arr in (P_pred, Sigma, P_prop, K, S, M):
            if arr is not None:
                arr.setflags(write=False)    # shared by later steps: never edited in place
        result = (P_pred, Sigma, P_prop, (K, S, M, prediction_ok))
        if key is not None:
            memo[key] = result
            if len(memo) > MEMO_SIZE:
                memo.popitem(last=False)
            self._last_in = (s.P_prop, P_pred)
        return result

    def _predictor_gain(self, P_prop: np.ndarray, C=None, DDt=None):
        """(M, ok) of the predictor recursion; the KF's prediction is A x̂_k (no gain)."""
        return None, True

    def prediction(self, u=None) -> np.ndarray:
        """One-step prediction x̂_k+1|k given u_k (KF: A x̂_k + G u_k)."""
        Gu = self._model.input_term(u)
        return self._state.z if Gu is None else self._state.z + Gu

    @property
    def prediction_ok(self) -> bool:
        """False when the predictive estimate's cost is infinite at this step (RS only; it then
        restarts from A x̂_k): R_k+1^-1 - θQ is not positive definite."""
        return self._state.prediction_ok

    def prediction_cov(self) -> np.ndarray:
        """Covariance carried into the next step: A P̃_k A' + BB' (RS: R_k+1 of (2.15))."""
        m = self._model
        last = self._last_in
        if last is not None and last[0] is self._state.P_prop:
            return last[1]               # the same expression, already evaluated
        return kernels.time_update(self._state.P_prop, m.A, m.BBt)

    # -- batch -----------------------------------------------------------------------------
    def run(self, Y, U=None) -> FilterRun:
        """Restart from the prior and filter Y (T, P); U[k] = u_k or None. Every per-step
        quantity, and the filter ends at the record's last state, as :meth:`run_steps`.

        Vectorised (:func:`rs_estimator.fast.run_record`: the gain sequence once, then linear
        recursions), equal to :meth:`run_steps` within that module's tolerance (~1e-13
        relative, tested); an empty record or a model the vectorised form cannot take runs
        the step loop.
        """
        from rs_estimator.fast import run_record
        Y = as_record(Y, self._model.n_outputs)
        if Y.shape[0] == 0:
            return self.run_steps(Y, U)
        theta, Q = (self.theta, self.Q) if isinstance(self, RiskSensitiveFilter) else (0.0, None)
        self.reset()
        run, last = run_record(self._model, Y, theta, Q, self._x0, self._P0, U)
        self._state = last
        return run

    def run_steps(self, Y, U=None) -> FilterRun:
        """Restart from the prior and run :meth:`step` over Y (T, P): the reference loop."""
        Y = as_record(Y, self._model.n_outputs)
        T = Y.shape[0]
        n, p = self._model.n_states, self._model.n_outputs
        if U is not None:
            U = np.asarray(U, dtype=float).reshape(T, -1)
        self.reset()
        out = {name: np.empty(shape) for name, shape in (
            ('x', (T, n)), ('P', (T, n, n)), ('x_pred', (T, n)), ('P_pred', (T, n, n)),
            ('innovation', (T, p)), ('nis', (T,)), ('prediction', (T, n)))}
        for k in range(T):
            self.step(Y[k], None if U is None or k == 0 else U[k - 1])
            s = self._state
            out['x'][k], out['P'][k] = s.x, s.P
            out['x_pred'][k], out['P_pred'][k] = s.x_pred, s.P_pred
            out['innovation'][k] = s.innovation
            out['nis'][k] = self.nis
            out['prediction'][k] = self.prediction(None if U is None else U[k])
        return FilterRun(**out)

    def filter(self, Y, U=None) -> np.ndarray:
        """Filtered estimates x̂_0..x̂_T-1 (T, N) of a record Y (T, P), from the prior; ends at
        the record's last state (vectorised, as :meth:`run`, without the per-step extras)."""
        from rs_estimator.fast import filter_record
        Y = as_record(Y, self._model.n_outputs)
        if Y.shape[0] == 0:
            return self.run_steps(Y, U).x
        theta, Q = (self.theta, self.Q) if isinstance(self, RiskSensitiveFilter) else (0.0, None)
        self.reset()
        X, self._state = filter_record(self._model, Y, theta, Q, self._x0, self._P0, U)
        return X


class RiskSensitiveFilter(KalmanFilter):
    """The risk-sensitive filter of Theorem 1: the Kalman step plus the θQ term in (2.15).

    Minimises E[exp(θ Φ_0,k(ω)) | y_0..y_k] (2.9)-(2.12); needs R_k^-1 + C'D^-1C - θQ > 0 at
    every k, else :class:`ExistenceError`. ``R0`` is the prior covariance R_0 > 0.
    """

    _prior_name = 'R0'
    _prior_definite = True

    def __init__(self, model: LinearGaussianModel, theta: float = 0.0, Q=None, x0=None,
                 R0=None):
        self._theta, self._Q, self._Q_chol = self._validate_risk(model, theta, Q)
        super().__init__(model, x0=x0, P0=R0)

    @staticmethod
    def _validate_risk(model, theta, Q):
        theta = check_theta(theta)
        n = model.n_states
        Q = np.eye(n) if Q is None else as_matrix('Q', Q, rows=n, cols=n)
        check_symmetric('Q', Q, definite=True)
        return theta, Q, np.linalg.cholesky(Q)

    @property
    def theta(self) -> float:
        return self._theta

    @property
    def Q(self) -> np.ndarray:
        return self._Q

    @property
    def R(self) -> np.ndarray:
        """R_k of (2.15): the a-priori covariance of the latest step."""
        return self._state.P_pred

    def set_risk(self, theta: Optional[float] = None, Q=None):
        """Change θ and/or Q from the next step on; raise (and change nothing) if inadmissible.

        Admissible means the condition of Theorem 1 holds for the current Σ_k, so that the
        next propagation exists; the state is re-propagated with the new θ.
        """
        theta = self._theta if theta is None else theta
        Q = self._Q if Q is None else Q
        theta, Q, Q_chol = self._validate_risk(self._model, theta, Q)
        s = self._state
        if s.k >= 0:
            P_prop = risk_sensitive_cov(s.P, theta, Q_chol, s.k)
            self._state = FilterState(**{**s.__dict__, 'P_prop': P_prop})
        self._theta, self._Q, self._Q_chol = theta, Q, Q_chol
        self._memo = self._last_in = None

    def _propagation_cov(self, Sigma, k):
        return risk_sensitive_cov(Sigma, self._theta, self._Q_chol, k)

    def _predictor_gain(self, P_prop, C=None, DDt=None):
        if self._theta == 0.0:
            return None, True
        m = self._model
        if not predictor_admissible(P_prop, m.A, m.BBt, self._theta, self._Q_chol):
            return None, False
        # the rows this step measured (C[rows], DD'[rows][:, rows]), all of them by default
        return kernels.predictor_gain(P_prop, m.C if C is None else C,
                                      m.DDt if DDt is None else DDt), True

    def _predictor(self, x, xp, y, M, ok, C=None):
        # At θ = 0 the predictor is A x̂_k exactly (bit-equal to the KF's). Where R_k+1^-1 - θQ
        # is not >= 0 its cost is infinite and its recursion unstable (it diverged within ~100
        # steps), so it restarts from A x̂_k, flagged in prediction_ok.
        m = self._model
        if M is None:
            return m.A @ x
        if y is None:
            return m.A @ xp
        return m.A @ (xp + M @ (y - (m.C if C is None else C) @ xp))

    def _margins(self):
        # Σ_k is the same object on every steady-state step, so eigen-solves are done once.
        Sigma = self._state.P
        cached = self.__dict__.get('_margin_memo')
        if cached is None or cached[0] is not Sigma or cached[1] != self._theta \
                or cached[2] is not self._Q:
            cached = (Sigma, self._theta, self._Q,
                      existence_margin(Sigma, self._theta, self._Q),
                      max_theta_for(Sigma, self._Q_chol))
            self._margin_memo = cached
        return cached[3], cached[4]

    def existence_margin(self) -> float:
        """Smallest eigenvalue of R_k^-1 + C'D^-1C - θQ at the latest step (> 0 required)."""
        return self._margins()[0]

    def max_theta_now(self) -> float:
        """The largest θ the current Σ_k admits (the bound for this step only)."""
        return self._margins()[1]

    def prediction_margin(self) -> float:
        """Smallest eigenvalue of R_k+1^-1 - θQ: the predictive estimate's cost is finite only
        while it is > 0 (a stronger condition than Theorem 1's)."""
        R_next = self.prediction_cov()
        info = kernels.sym(np.linalg.inv(R_next) - self._theta * self._Q)
        return float(np.min(np.linalg.eigvalsh(info)))


def existence_bound(model: LinearGaussianModel, Q=None, R0=None, max_steps: int = 2000,
                    grid: int = 32, rtol: float = 1e-4) -> float:
    """The largest θ for which Theorem 1's condition holds at every step of (2.15) from R0.

    The step-0 bound 1/λ_max(L'Σ_0 L) brackets it from above. Admissibility is monotone in θ
    (R_k grows with θ), so a grid of θ values is tested at once (:func:`_admissible`, stacked
    over the grid): first a logarithmic grid down to 1e-12 of the step-0 bound, then linear
    grids until the bracket is within ``rtol``. The value returned is admissible.
    """
    n = model.n_states
    Q = np.eye(n) if Q is None else as_matrix('Q', Q, rows=n, cols=n)
    Q_chol = np.linalg.cholesky(Q)
    R0 = np.eye(n) if R0 is None else as_matrix('R0', R0, rows=n, cols=n)
    _, Sigma0, _ = posterior(R0, model.C, model.DDt)
    hi = max_theta_for(Sigma0, Q_chol)
    if not np.isfinite(hi):
        return hi
    lo = 0.0
    thetas = hi * np.logspace(-12, 0, grid + 1)
    for _ in range(12):
        ok = _admissible(model, thetas, Q_chol, R0, max_steps)
        if ok.all():
            return float(thetas[-1])
        first_bad = int(np.argmin(ok))
        lo, hi = (lo if first_bad == 0 else thetas[first_bad - 1]), thetas[first_bad]
        if lo > 0.0 and hi - lo <= rtol * lo:
            break
        thetas = np.linspace(lo, hi, grid + 1)[1:]
    return float(lo)


def is_admissible(model: LinearGaussianModel, theta: float, Q=None, R0=None,
                  max_steps: int = 2000) -> bool:
    """Whether θ keeps Theorem 1's condition along (2.15) from R0 (one trial; cheaper than
    :func:`existence_bound`, which callers need only for the reason of a rejection)."""
    n = model.n_states
    Q = np.eye(n) if Q is None else as_matrix('Q', Q, rows=n, cols=n)
    R0 = np.eye(n) if R0 is None else as_matrix('R0', R0, rows=n, cols=n)
    return bool(_admissible(model, [float(theta)], np.linalg.cholesky(Q), R0, max_steps)[0])


def _admissible(model, thetas, Q_chol, R0, max_steps):
    """For each θ of ``thetas``, whether (2.15) from R0 keeps Theorem 1's condition.

    Two checks, both stacked over θ: the steady state R_∞(θ) of (2.15) must exist and satisfy
    the condition (:func:`_steady_state_ok`) — a path from R0 <= R_∞ rises monotonically to
    R_∞, where the condition is hardest — and the path itself from R0 is iterated until it
    converges (or ``max_steps``) to catch a transient violation from a large prior.
    """
    thetas = np.asarray(thetas, dtype=float)
    alive = _steady_state_ok(model, thetas, Q_chol, R0)
    done = np.zeros(thetas.shape, dtype=bool)
    R = np.broadcast_to(R0, thetas.shape + R0.shape)
    eye = np.eye(Q_chol.shape[-1])
    for _ in range(max_steps):
        _, Sigma, _ = posterior(R, model.C, model.DDt)
        SL = Sigma @ Q_chol
        M = _sym(eye - thetas[:, None, None] * (_T(Q_chol) @ SL))
        fail = np.min(np.linalg.eigvalsh(M), axis=-1) <= 0.0
        alive &= ~fail
        th = np.where(alive, thetas, 0.0)     # failed trials continue harmlessly at θ = 0
        P_prop = risk_sensitive_cov(Sigma, th, Q_chol)
        R_next = kernels.time_update(P_prop, model.A, model.BBt)
        scale = np.maximum(1.0, np.max(np.abs(R), axis=(-2, -1)))
        done |= np.max(np.abs(R_next - R), axis=(-2, -1)) <= 1e-11 * scale
        if np.all(done | ~alive):
            break
        R = R_next
    return alive & np.all(np.isfinite(R), axis=(-2, -1))


def _solve_or_mark(W, B, ok):
    """W^-1 B over a stack; a trial whose W is singular is marked not ok (in place)."""
    try:
        return np.linalg.solve(W, B)
    except np.linalg.LinAlgError:
        out = np.zeros(np.broadcast_shapes(W.shape[:-2], B.shape[:-2]) + B.shape[-2:])
        Bb = np.broadcast_to(B, out.shape)
        for i in np.ndindex(out.shape[:-2]):
            try:
                out[i] = np.linalg.solve(W[i], Bb[i])
            except np.linalg.LinAlgError:
                ok[i] = False
        return out


def _steady_state_ok(model, thetas, Q_chol, R0=None, max_doublings: int = 64):
    """Whether the steady state of (2.15) exists and meets Theorem 1's condition, per θ.

    (2.15) is R' = BB' + A R (I + M R)^-1 A' with M = C'D^-1C - θQ, a discrete Riccati
    equation X = E'X(I + GX)^-1 E + H with E = A', G = M, H = BB'. The structure-preserving
    doubling algorithm (Chu, Fan & Lin 2005) gives the iterate from R = 0 after 2^j steps in j
    doublings, so slow modes (|λ(A)| near 1) converge in tens of steps, not 10^5. The iterates
    from 0 rise monotonically while admissible, so the condition is checked at each of them.
    The same matrices give the 2^j-step map from any R0, H_j + E_j'R0(I + G_j R0)^-1 E_j: with
    θ > 0 (2.15) has a second, unstable fixed point, and a prior above it diverges (slowly, if
    |λ(A)| is near 1), so the path from R0 is checked at every 2^j too.
    """
    thetas = np.asarray(thetas, dtype=float)
    n = model.n_states
    eye = np.eye(n)
    Q = Q_chol @ _T(Q_chol)
    CtDinvC = model.C.T @ np.linalg.solve(model.DDt, model.C)
    E = np.broadcast_to(model.A.T, thetas.shape + (n, n))
    G = _sym(CtDinvC - thetas[:, None, None] * Q)
    H = np.broadcast_to(model.BBt, thetas.shape + (n, n))
    ok = np.ones(thetas.shape, dtype=bool)
    converged = np.zeros(thetas.shape, dtype=bool)
    G0 = G

    def condition_holds(R):
        # R^-1 + M > 0 written as I + R^1/2 M R^1/2 > 0, which needs no inverse of R.
        vals, vecs = np.linalg.eigh(np.where(ok[..., None, None], R, eye))
        Rh = vecs * np.sqrt(np.clip(vals, 0.0, None))[..., None, :]
        cond = _sym(eye + _T(Rh) @ G0 @ Rh)
        good = np.all(np.isfinite(cond), axis=(-2, -1)) & (np.min(vals, axis=-1) >= 0.0)
        cond = np.where(good[..., None, None], cond, eye)
        return good & (np.min(np.linalg.eigvalsh(cond), axis=-1) > 0.0)

    with np.errstate(over='ignore', invalid='ignore'):   # a diverging trial is marked, not fatal
        for _ in range(max_doublings):
            ok &= condition_holds(H)
            if R0 is not None:
                W0 = np.where(ok[..., None, None], eye + G @ R0, eye)
                W0iE = _solve_or_mark(W0, E, ok)
                R_from_prior = _sym(H + _T(E) @ R0 @ W0iE)
                ok &= condition_holds(R_from_prior)
            if np.all(converged | ~ok):
                break
            W = np.where(ok[..., None, None], eye + G @ H, eye)
            WiE = _solve_or_mark(W, E, ok)
            E_next = E @ WiE
            G_next = _sym(G + E @ _solve_or_mark(W, G, ok) @ _T(E))
            H_next = _sym(H + _T(E) @ H @ WiE)
            scale = np.maximum(1.0, np.max(np.abs(H), axis=(-2, -1)))
            converged |= np.max(np.abs(H_next - H), axis=(-2, -1)) <= 1e-12 * scale
            ok &= np.all(np.isfinite(H_next), axis=(-2, -1))
            E, G, H = E_next, G_next, H_next
    return ok & converged
