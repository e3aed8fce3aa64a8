"""Parameter estimation from filtered states: ELS (3.2), the adaptive estimator (3.3)-(3.6),
and the multi-pass (missing-data) estimator of Example 2.

All estimators regress on state *estimates* from a filter run with an assumed model: the
Kalman filter gives the adaptive estimator of (3.3)-(3.5), the risk-sensitive filter gives
the risk-sensitive adaptive estimator (3.6). The estimators only see the estimates, so the
driver is whatever filter feeds them.

Statistics (one step, ``x_prev`` = x̂_k-1, ``x`` = x̂_k, ``y`` = y_k)::

    A:  Ĵ_k = λ Ĵ_k-1 + E[x_k x_k-1'],  Ô^A_k = λ Ô^A_k-1 + E[x_k-1 x_k-1'], Â_k = Ĵ_k Ô^A_k^-1
    C:  T̂_k = λ T̂_k-1 + y_k E[x_k]',   Ô^C_k = λ Ô^C_k-1 + E[x_k x_k'],     Ĉ_k = T̂_k Ô^C_k^-1

(3.5) writes one O for both regressions; here the A regression uses the states x_0..x_k-1 it
regresses on and the C regression uses x_0..x_k, so that with the true states both are
exactly least squares. The two Gram matrices differ by one term and have the same limit.

The expectations E[.] come in two forms, side by side:

``statistics='plugin'`` (the paper, Remark 3 of Example 2)
    E[x_k x_k-1'] ≈ x̂_k x̂_k-1',  E[x x'] ≈ x̂ x̂'. For the Kalman filter with the true model
    Â is consistent (x̂_k - A x̂_k-1 = K ν_k is orthogonal to x̂_k-1), but Ĉ is biased:
    E[y_k x̂_k'] = C E[x̂ x̂'] + DD'K', because x̂_k has already seen v_k.
``statistics='covariance'``
    The one-step conditional moments given y_0..k, exact for the Kalman filter:
    E[x_k x_k'|y_0..k] = x̂_k x̂_k' + P_k, and for the cross term of J the one-step smoother
    x̂_k-1|k = x̂_k-1 + L_k (x̂_k - x̂_k|k-1), L_k = P̃_k-1 A' R_k^-1, with
    E[x_k x_k-1'|y_0..k] = x̂_k x̂_k-1|k' + P_k L_k'  (P_k L_k' = (I - K_k C) A P_k-1, the
    lag-one filtered cross covariance). Each term then has the expectation of the true-state
    term, so with the true model both Â and Ĉ are consistent. For the risk-sensitive filter
    (no conditional-mean meaning, Remark 1 of Section 2.2) the same formulas are applied with
    its Σ_k and propagated covariance P̃ = (Σ^-1 - θQ)^-1: a heuristic, not a theorem.

``statistics='exact'`` (what (3.4) asks for; the finite-dimensional filters of [12],
Elliott & Krishnamurthy)
    Ĵ_k, Ô_k, T̂_k are the conditional expectations of the *whole* sums given y_0..k,
    revised as data arrive (the plug-in and one-step forms never revise a past term). Given
    y_0..k and x_k, the past is a backward Gauss-Markov chain (the RTS kernel
    x_k-1 | x_k ~ N(x̂_k-1 + L_k (x_k - x̂_k|k-1), (I - L_k A) P̃_k-1)), so E[H_k | x_k, y_0..k]
    of each scalar entry H of the four sums is a quadratic form z̄' M z̄ in z̄ = [1; x_k],
    M (N+1)×(N+1). A step substitutes the kernel, M <- λ (Φ' M Φ + tr(M_xx Σ̃) e_0 e_0')
    with Φ = [[1, 0], [x̂_k-1 - L x̂_k|k-1, L]], then adds the new term as a quadratic form;
    the statistic is E[z̄' M z̄ | y_0..k] = [1; x̂_k]' M [1; x̂_k] + tr(M_xx P_k). There are
    3N² + PN entries: memory (3N² + PN)(N+1)² floats, O(N⁴); flops per step about
    4 (3N² + PN)(N+1)³, O(N⁵) (two batched (N+1)-matrix products per entry). Equal to the
    sums a full RTS smoother with the lag-one cross covariance gives, re-run from scratch at
    every k (test_estimation.py, 1e-10). A step without measurement (rule 1 below) still
    carries M across it (the chain needs the link), adding nothing. For the risk-sensitive
    filter, which has no conditional-mean meaning, its own quantities stand in: x̂_k, the
    propagated P̃_k-1 = (Σ_k-1^-1 - θQ)^-1 in the backward kernel (the covariance its R_k is
    built from) and Σ_k for the last state: the exact statistics of a Gaussian pseudo-model
    whose prior at each step is inflated by θ.

Feedback (adaptive filtering, :class:`AdaptiveFilter`): the estimates can be substituted into
the filter's model after each step. That lets the filter follow the plant (damage) but closes
a loop the paper does not analyse: a biased Ĉ or an early noisy Â feeds into x̂ and from there
into the next estimate, which can bias or destabilise both. The feedback is therefore off by
default and waits for the warm-up.

**The adaptation loop** (filter step, estimator update, feedback) is :class:`AdaptationLoop`,
one object used by :class:`AdaptiveFilter` and by the node's pipeline
(:class:`rs_estimator.pipeline.Pipeline`, also what ``rs-bag replay`` drives);
:func:`batch_adaptive_filter` is its vectorised form over seeds: it calls the same decision
function (:func:`feedback_margins`) in batched form, and its equality with
:class:`AdaptiveFilter` run seed by seed is tested (test_estimation.py). Two rules:

1. *A step without a measurement update* (``step(None)``, or a measurement refused by the
   node's NIS gate, which the node then runs as ``step(None)``) does not update the
   estimator, and the next pair (x̂_k-1, x̂_k) is not formed across it: the step after it
   updates only the C statistics (y_k, x̂_k) and the A regression resumes with the pair after
   that, between two consecutive measurement-updated estimates. (A predict-only x̂ is A x̂ of
   the filter's own model: regressing on it would pull Â toward the model being estimated.)
   *A partial step* (the node's pipeline: only some sensors' rows of y_k) is measurement
   updated: the A regression takes its pair, the C regression does not (``y=None`` to
   :meth:`AdaptiveEstimator.update`; T̂, Ô^C stay sums over complete steps). With a slow
   sensor beside a fast one every step is partial or complete, so Â keeps learning; it never
   moved when partial steps were skipped (README: Steps).
2. *An adapted model under which θ would be inadmissible* is refused: the feedback is skipped
   (the filter keeps its model, θ stays the user's), with the reason, whenever the substituted
   model would violate Theorem 1 at the next step, or would lose the A-independent bound
   θQ <= C'D^-1C that the initial model had (:func:`feedback_existence_problem`). The node
   counts it ``feedback_rejected`` and reports WARN while the latest feedback was refused.
   Should Theorem 1 still fail at a later step under a fed-back model (R_k grew since the
   check), that step is redone under the *initial* model (the one the user vouched for; the
   step is atomic), and the reason says so. The last resort, a failure under the initial model
   itself: :class:`AdaptiveFilter` and :func:`batch_adaptive_filter` raise
   :class:`ExistenceError` (the caller's model and θ are inadmissible on this path); the node,
   which must not stop on data, lowers θ to 0.9 of that step's bound and reports it
   (``theta_clamped``, WARN while it runs below the user's θ), and returns to the user's θ at
   the first measurement-updated step whose Σ_k admits it (``theta_restored``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np

from rs_estimator import kernels
from rs_estimator.filters import (
    ExistenceError, FilterState, KalmanFilter, RiskSensitiveFilter, _sym, _T, batch_filter,
    posterior, risk_sensitive_cov)
from rs_estimator.model import LinearGaussianModel, ModelError, as_record, as_records

STATISTICS = ('plugin', 'covariance', 'exact')
PARAMETERS = ('A', 'C', 'both')


# -- small validated helpers ----------------------------------------------------------------

def _vector(name: str, value, n: int, where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f'{where}: {name} has length {arr.shape[0]}, expected {n}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{where}: {name} has non-finite entries {arr.tolist()}; '
                         f'NaN/inf data would make every later estimate NaN')
    return arr


def _square(name: str, value, n: int, where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n == 1:
        arr = arr.reshape(1, 1)
    if arr.shape != (n, n):
        raise ValueError(f'{where}: {name} has shape {arr.shape}, expected {(n, n)}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{where}: {name} has non-finite entries {arr.tolist()}')
    return arr


def _check_forgetting(forgetting) -> float:
    lam = float(forgetting)
    if not (0.0 < lam <= 1.0):
        raise ValueError(f'forgetting must be in (0, 1], got {forgetting!r}')
    return lam


_F8 = np.dtype(float)
_INF = float('inf')


def _plain(a, shape) -> bool:
    """True if ``a`` is already what _vector/_square return for it (no conversion)."""
    return a.__class__ is np.ndarray and a.dtype is _F8 and a.shape == shape


def _finite(a: np.ndarray) -> bool:
    # One Python-float sum instead of isfinite + all: NaN and inf propagate through it; a sum
    # that overflows only sends us to the exact test.
    return math.isfinite(sum(a.ravel('K').tolist())) or bool(np.isfinite(a).all())


_ILL = ('Ô is singular or ill-conditioned (cond {:.3g} > max_condition {:.3g}); '
        'estimate not updated')


def _solve_right(M: np.ndarray, Og: np.ndarray, max_condition: float):
    """M Og^-1 with a conditioning guard; returns (estimate or None, reason)."""
    if Og.shape[0] == 1:
        return _solve_right_one(M.ravel().tolist(), Og.item(), max_condition)
    if not _finite(Og):
        return None, 'Ô has non-finite entries'
    # Ô is a sum of outer products (plus covariances): symmetric, so its 2-norm condition
    # number is λ_max/λ_min, from eigvalsh at a fraction of the SVD's cost (every step).
    lam = np.linalg.eigvalsh(Og)
    lo, hi = lam.item(0), lam.item(-1)
    cond = hi / lo if lo > 0.0 else _INF
    if not math.isfinite(cond) or cond > max_condition:
        return None, _ILL.format(cond, max_condition)
    est = np.linalg.solve(Og.T, M.T).T
    if not _finite(est):
        return None, 'estimate would be non-finite; not updated'
    return est, ''


def _solve_right_one(m: list, o: float, max_condition: float):
    """:func:`_solve_right` for N = 1 in Python floats: m the column M (k, 1), o = Ô."""
    if not math.isfinite(o):
        return None, 'Ô has non-finite entries'
    cond = o / o if o > 0.0 else _INF   # eigvalsh of [[o]] is [o]
    if not math.isfinite(cond) or cond > max_condition:
        return None, _ILL.format(cond, max_condition)
    # What LAPACK's 1x1 solve computes with OpenBLAS: a division for one right-hand side, a
    # multiplication by the reciprocal for several (otherwise the two differ by an ulp).
    # Python floats overflow to inf silently, like LAPACK under np.linalg.
    if len(m) == 1:
        v = m[0] / o
        if not math.isfinite(v):
            return None, 'estimate would be non-finite; not updated'
        return np.array([[v]]), ''
    r = 1.0 / o
    vals = [v * r for v in m]
    if not all(map(math.isfinite, vals)):
        return None, 'estimate would be non-finite; not updated'
    return np.array(vals).reshape(-1, 1), ''


def _missing(name):
    raise ValueError(f"AdaptiveEstimator.update: statistics='exact' needs {name}")


def uniform_theta_bound(model: LinearGaussianModel, Q=None) -> float:
    """The largest θ with C'D^-1C - θQ >= 0: existence (Theorem 1) then holds at every step
    for *any* A and R_k > 0, since R_k^-1 > 0. This is the bound that survives feedback of Â.

    It is 0 when C'D^-1C is singular (fewer outputs than states); then only the
    step-dependent bound (:func:`rs_estimator.filters.existence_bound`) is available.
    """
    n = model.n_states
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float).reshape(n, n)
    L = np.linalg.cholesky(Q)
    info = model.C.T @ np.linalg.solve(model.DDt, model.C)
    Linv = np.linalg.inv(L)
    lam = np.linalg.eigvalsh(_sym(Linv @ info @ Linv.T))
    return float(max(0.0, lam[0]))


# -- extended least squares (3.2) -------------------------------------------------------------

class ExtendedLeastSquares:
    """Recursive least squares for C with filtered states in place of x_k: ELS (3.2).

    (3.2) in the paper's normalisation is Ĉ_k+1 = Ĉ_k + (1/k)(y_k - Ĉ_k x̂_k) x̂_k' P_k with
    P_k^-1 = (k-1)/k P_k-1^-1 + (1/k) x̂_k x̂_k' (the paper drops the regressor x̂_k from the
    gain in the scalar case). Here the unnormalised, equivalent form is used, with an
    exponential forgetting factor λ: P_k = (λ P_k-1^-1 + x̂ x̂')^-1 by Sherman-Morrison, O(N²)
    per step. Until Σ x̂ x̂' is invertible the sums are kept and Ĉ stays at ``C0``; at the first
    invertible step P and Ĉ are initialised exactly, so with λ = 1 Ĉ_k equals the least-squares
    fit of y_0..k on x̂_0..k (no prior regularisation).
    """

    def __init__(self, n_states: int, n_outputs: int = 1, C0=None, forgetting: float = 1.0,
                 max_condition: float = 1e10):
        self.n_states = int(n_states)
        self.n_outputs = int(n_outputs)
        self.forgetting = _check_forgetting(forgetting)
        self.max_condition = float(max_condition)
        C0 = np.zeros((n_outputs, n_states)) if C0 is None else np.asarray(C0, dtype=float)
        self._C0 = C0.reshape(self.n_outputs, self.n_states).copy()
        self.reset()

    def reset(self):
        self._C = self._C0.copy()
        self._O = np.zeros((self.n_states, self.n_states))
        self._T = np.zeros((self.n_outputs, self.n_states))
        self._P = None
        self._k = 0
        self.last_reason = 'no data yet'

    @property
    def C_hat(self) -> np.ndarray:
        return self._C.copy()

    @property
    def k(self) -> int:
        return self._k

    @property
    def ready(self) -> bool:
        return self._P is not None

    def update(self, x, y) -> np.ndarray:
        """Incorporate one (x̂_k, y_k) pair; return Ĉ_k. Raises ValueError on NaN/shape."""
        where = 'ExtendedLeastSquares.update'
        x = _vector('x', x, self.n_states, where)
        y = _vector('y', y, self.n_outputs, where)
        lam = self.forgetting
        self._k += 1
        if self._P is None:
            self._O = lam * self._O + np.outer(x, x)
            self._T = lam * self._T + np.outer(y, x)
            C, reason = _solve_right(self._T, self._O, self.max_condition)
            if C is None:
                self.last_reason = reason
                return self.C_hat
            self._P = np.linalg.inv(self._O)
            self._C = C
        else:
            P = self._P / lam
            Px = P @ x
            g = Px / (1.0 + x @ Px)
            self._C = self._C + np.outer(y - self._C @ x, g)
            self._P = _sym(P - np.outer(g, Px))
        self.last_reason = ''
        return self.C_hat


# -- the online adaptive estimator (3.3)-(3.6) ----------------------------------------------

class AdaptiveEstimator:
    """Online Â_k = Ĵ_k Ô_k^-1, Ĉ_k = T̂_k Ô_k^-1 (3.3)-(3.5); risk-sensitive (3.6) when fed by
    the risk-sensitive filter. B and D are known (taken from ``model``).

    Parameters
    ----------
    model : the assumed model; gives N, P, B, D, and the default initial guesses Â_0 = A,
        Ĉ_0 = C (override with ``A0``/``C0``).
    estimate : 'A', 'C' or 'both'.
    statistics : 'plugin' (x̂x̂', the paper), 'covariance' (one-step conditional moments) or
        'exact' (the conditional expectations of the whole sums, (3.4) with [12]); see the
        module docstring for what each does and its bias.
    forgetting : λ in (0, 1]; the statistics are discounted by λ per step, an effective
        memory of about 1/(1 - λ) steps, so the estimate can track a changing plant.
    warmup : no estimate is formed before this many (x̂_k-1, x̂_k) pairs (for C: states).
    max_condition : Ô with a larger condition number is treated as singular: the estimate is
        not updated and :attr:`last_reason` says why.

    Memory is O(N²): the four accumulators, never the history ('exact': O(N⁴), one
    (N+1)×(N+1) quadratic form per entry of the four).
    """

    def __init__(self, model: LinearGaussianModel, estimate: str = 'A',
                 statistics: str = 'plugin', forgetting: float = 1.0, warmup: int = 10,
                 max_condition: float = 1e8, A0=None, C0=None):
        if estimate not in PARAMETERS:
            raise ValueError(f'estimate must be one of {PARAMETERS}, got {estimate!r}')
        if statistics not in STATISTICS:
            raise ValueError(f'statistics must be one of {STATISTICS}, got {statistics!r}')
        if int(warmup) != warmup or warmup < 1:
            raise ValueError(f'warmup must be a positive integer, got {warmup!r}')
        if not (float(max_condition) > 1.0):
            raise ValueError(f'max_condition must be > 1, got {max_condition!r}')
        self.model = model
        self.estimate = estimate
        self.statistics = statistics
        self.forgetting = _check_forgetting(forgetting)
        self.warmup = int(warmup)
        self.max_condition = float(max_condition)
        n, p = model.n_states, model.n_outputs
        self._A0 = model.A.copy() if A0 is None else _square('A0', A0, n, 'AdaptiveEstimator')
        C0 = model.C if C0 is None else np.asarray(C0, dtype=float).reshape(p, n)
        if not np.all(np.isfinite(C0)):
            raise ValueError(f'AdaptiveEstimator: C0 has non-finite entries {C0.tolist()}')
        self._C0 = np.array(C0, dtype=float)
        self.reset()

    @property
    def estimates_A(self) -> bool:
        return self.estimate in ('A', 'both')

    @property
    def estimates_C(self) -> bool:
        return self.estimate in ('C', 'both')

    def reset(self):
        """Forget all data: estimates back to Â_0, Ĉ_0."""
        n, p = self.model.n_states, self.model.n_outputs
        self._A = self._A0.copy()
        self._C = self._C0.copy()
        # Ĵ, Ô^A, T̂, Ô^C are row blocks of one owned buffer, updated in place, so that one
        # multiply applies λ to all of them; _W holds the new outer products, _U their left
        # factors [x̂_k; x̂_k-1 | y_k; x̂_k].
        self._S = np.zeros((3 * n + p, n))
        self._W = np.zeros((3 * n + p, n))
        self._U = np.zeros(3 * n + p)
        self._bind_views()
        self._pairs = 0
        self._states = 0
        self._k = 0
        self._A_ready = not self.estimates_A
        self._C_ready = not self.estimates_C
        self.last_reason = 'no data yet'
        if self.statistics == 'exact':
            self._reset_exact()

    def _reset_exact(self):
        # One quadratic form [1; x_k]' M [1; x_k] per scalar entry of Ĵ, Ô^A, T̂, Ô^C, in the
        # row-major order of the buffer _S, so that the evaluated forms fill _S directly.
        n, p = self.model.n_states, self.model.n_outputs
        self._M = np.zeros((3 * n * n + p * n, n + 1, n + 1))
        self._linked = False        # M has a variable (some x_k), i.e. a step was taken
        a, b = np.divmod(np.arange(n * n), n)
        self._ij = (a, b)                               # entry (a, b) of an N×N block
        self._oc = 2 * n * n + p * n                    # first row of Ô^C
        i, c = np.divmod(np.arange(p * n), n)
        self._tc = (i, c)                               # entry (i, c) of T̂

    _VIEWS = ('_J', '_OA', '_T', '_OC', '_SA', '_SC', '_WJ', '_WO', '_WA', '_WC', '_Ux',
              '_Uxp', '_Uy', '_Ux2', '_UA', '_UC', '_Sflat')

    def _bind_views(self):
        n, p = self.model.n_states, self.model.n_outputs
        S, W, U = self._S, self._W, self._U
        a, c = 2 * n, 2 * n + p
        self._J, self._OA, self._T, self._OC = S[:n], S[n:a], S[a:c], S[c:]
        self._SA, self._SC = S[:a], S[a:]
        self._WJ, self._WO, self._WA, self._WC = W[:n], W[n:a], W[:a], W[a:]
        self._Ux, self._Uxp, self._Uy, self._Ux2 = U[:n], U[n:a], U[a:c], U[c:]
        self._UA, self._UC = U[:a, None], U[a:, None]
        self._Sflat = S.reshape(-1)

    def __getstate__(self):
        # Views would be copied apart from the buffer they alias; rebuild them instead.
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._bind_views()

    def checkpoint(self) -> tuple:
        """What an update changes, for :meth:`restore` (the pipeline's history keeps one per
        step, so it costs one buffer copy): the statistics buffer (and the 'exact' forms)
        copied; Â, Ĉ by reference, since an update replaces them and never writes into them;
        the counts and flags. The scratch rows _W, _U are written before they are read."""
        exact = (self._M.copy(), self._linked) if self.statistics == 'exact' else None
        return (self._S.copy(), self._A, self._C, self._pairs, self._states, self._k,
                self._A_ready, self._C_ready, self.last_reason, exact)

    def restore(self, checkpoint: tuple):
        """Back to the state :meth:`checkpoint` returned (which stays valid: restored from
        again, it gives the same state)."""
        (S, self._A, self._C, self._pairs, self._states, self._k, self._A_ready,
         self._C_ready, self.last_reason, exact) = checkpoint
        self._S[...] = S                # in place: the views into _S stay bound
        if exact is not None:
            self._M, self._linked = exact[0].copy(), exact[1]

    # read-only views
    @property
    def A_hat(self) -> np.ndarray:
        return self._A.copy()

    @property
    def C_hat(self) -> np.ndarray:
        return self._C.copy()

    @property
    def k(self) -> int:
        """Number of :meth:`update` calls (measurements) since the last reset."""
        return self._k

    @property
    def pairs(self) -> int:
        """(x̂_k-1, x̂_k) pairs in the A regression since the last reset."""
        return self._pairs

    @property
    def ready(self) -> bool:
        """True once every estimated parameter has been formed from data at least once."""
        return self._A_ready and self._C_ready

    @property
    def statistics_arrays(self) -> dict:
        """Copies of Ĵ, Ô^A, T̂, Ô^C (for inspection and tests)."""
        return {'J': self._J.copy(), 'O_A': self._OA.copy(), 'T': self._T.copy(),
                'O_C': self._OC.copy()}

    def update(self, x_prev, x, y, P_prev=None, P=None, *, x_pred=None, smoother_gain=None,
               A_filter=None, P_pred=None, pair=None) -> np.ndarray:
        """Incorporate one filter step and return Â_k (Ĉ_k is :attr:`C_hat`).

        Arguments, all for the step that has just incorporated y_k:

        x_prev : x̂_k-1, the filtered estimate before this step (N,), or None at the first
            measurement (k = 0) or after a gap: then only the C statistics are updated.
        x : x̂_k, the filtered estimate after y_k (N,).
        y : y_k (P,); None for a partial step (rule 1): the A pair only, no C terms.
        P_prev, P : the filter's posterior covariances of x̂_k-1 and x̂_k (KF: P; RS: Σ).
            Needed only with ``statistics='covariance'`` (P for C, both for A).
        x_pred, smoother_gain : x̂_k|k-1 and L_k = P̃_k-1 A' R_k^-1 for the exact cross term of
            Ĵ in 'covariance' mode (:func:`filter_step_terms` computes them from a filter). If
            omitted they are computed from ``A_filter`` (default: ``model.A``), ``P_prev``
            and the known BB': x̂_k|k-1 = A x̂_k-1, R_k = A P_k-1 A' + BB', which is exact for
            a Kalman filter without input that runs with that A.

        With ``statistics='exact'``: ``P_prev`` is the covariance the filter propagated from
        x̂_k-1 (KF: P_k-1; RS: P̃_k-1 = (Σ_k-1^-1 - θQ)^-1), ``P`` the posterior covariance of
        x̂_k, ``x_pred`` x̂_k|k-1 (default A x̂_k-1), ``P_pred`` R_k (default A P_prev A' + BB'),
        ``A_filter`` the A the step predicted with. ``x_prev`` links x_k to the previous
        state and is required after the first step; ``pair=False`` links without adding the
        A terms (rule 1: the step after a gap), and :meth:`propagate` carries the statistics
        across a step without measurement.

        Never returns NaN: non-finite or mis-shaped input raises ValueError (nothing is
        accumulated); a singular or ill-conditioned Ô, or the warm-up, leaves the estimate
        unchanged with the reason in :attr:`last_reason` ('' after a successful update).
        """
        if self.statistics == 'exact':
            return self._update_exact(x_prev, x, y, P_prev, P, x_pred, A_filter, P_pred,
                                      pair)
        m = self.model
        n, p = m.n_states, m.n_outputs
        estimate = self.estimate
        # y None: a partial step (rule 1), the pair only
        eA, eC = estimate in ('A', 'both'), estimate in ('C', 'both') and y is not None
        cov = self.statistics == 'covariance'
        need_pair = x_prev is not None and eA
        # Fast path: float64 arrays of the right shapes are what the validation would return
        # unchanged, and one sum (NaN/inf propagate) shows that they are finite. Anything else
        # — including a sum that overflowed — goes through the full validation, which raises
        # with the name of the offending argument or returns the converted arrays.
        vn, mn = (n,), (n, n)
        given = [(x, vn)] if y is None else [(x, vn), (y, (p,))]
        if x_prev is not None:
            given.append((x_prev, vn))
        if cov:
            given.append((P, mn))
            if need_pair:
                given += [(P_prev, mn), (x_pred, vn), (smoother_gain, mn)]
        ok = all(_plain(a, shape) for a, shape in given) and math.isfinite(
            sum(sum(a.ravel('K').tolist()) for a, _ in given))
        if ok:
            xp = x_prev
        else:
            xp, x, y, P_prev, P, x_pred, smoother_gain = self._validated(
                x_prev, x, y, P_prev, P, x_pred, smoother_gain, A_filter)
        lam = self.forgetting
        decay = lam != 1.0
        # Accumulate (everything validated above, so an update is all-or-nothing). In place,
        # in the original order of operations: (λ M + new outer product) + covariance term.
        self._k += 1
        if n == 1:
            return self._update_one(xp, x, y, P_prev, P, x_pred, smoother_gain, eA, eC,
                                    need_pair, cov, lam, decay)
        if decay:
            if need_pair and eC:
                self._S *= lam
            elif need_pair:
                self._SA *= lam
            elif eC:
                self._SC *= lam
        if eC:
            self._Uy[...] = y
            self._Ux2[...] = x
            np.multiply(self._UC, x, out=self._WC)
            self._SC += self._WC
            if cov:
                self._OC += P
            self._states += 1
        if need_pair:
            if cov:
                x_smooth = xp + smoother_gain @ (x - x_pred)
                np.multiply(x[:, None], x_smooth, out=self._WJ)
                np.multiply(xp[:, None], xp, out=self._WO)
                self._SA += self._WA
                self._J += P @ smoother_gain.T
                self._OA += P_prev
            else:
                self._Ux[...] = x
                self._Uxp[...] = xp
                np.multiply(self._UA, xp, out=self._WA)
                self._SA += self._WA
            self._pairs += 1
        mc = self.max_condition
        return self._estimates(need_pair, eA, eC,
                               lambda: _solve_right(self._J, self._OA, mc),
                               lambda: _solve_right(self._T, self._OC, mc))

    # -- statistics='exact' (module docstring) ----------------------------------------------
    def _exact_inputs(self, x_prev, x, y, P_prev, P, x_pred, A_filter, P_pred):
        where = 'AdaptiveEstimator.update'
        m = self.model
        n, p = m.n_states, m.n_outputs
        x = _vector('x', x, n, where)
        y = None if y is None else _vector('y', y, p, where)
        P = _square('P', P if P is not None else _missing('P'), n, where)
        if x_prev is None:
            return None, x, y, None, P, None, None, None
        xp = _vector('x_prev', x_prev, n, where)
        Pp = _square('P_prev', P_prev if P_prev is not None else _missing('P_prev'), n, where)
        A = m.A if A_filter is None else _square('A_filter', A_filter, n, where)
        x_pred = A @ xp if x_pred is None else _vector('x_pred', x_pred, n, where)
        if P_pred is None:
            R = kernels.time_update(Pp, A, m.BBt)
        else:
            R = _square('P_pred', P_pred, n, where)
        return xp, x, y, Pp, P, x_pred, A, R

    def _substitute(self, x_from, P_from, x_to, P_to, A, decay: bool):
        """Carry every form from x_from's step to x_to's through the backward kernel
        x_from | x_to ~ N(x_from + L (x_to - x̂_to), P_from - L P_to L'), L = P_from A' P_to^-1
        (P_to: the a-priori covariance of x_to, x̂_to its mean). Returns Φ and Σ̃."""
        n = self.model.n_states
        L = np.linalg.solve(P_to, A @ P_from).T
        St = _sym(P_from - L @ P_to @ L.T)
        Phi = np.eye(n + 1)
        Phi[1:, 0] = x_from - L @ x_to
        Phi[1:, 1:] = L
        M = self._M
        const = np.tensordot(M[:, 1:, 1:], St, axes=([1, 2], [0, 1]))
        M = np.matmul(Phi.T, M) @ Phi
        M[:, 0, 0] += const
        if decay:
            M *= self.forgetting
        self._M = M
        return Phi, St

    def propagate(self, x_prev, P_prev, x, P, A_filter=None) -> None:
        """'exact' statistics across steps without measurement (rule 1): from x̂_j (P_prev:
        the covariance propagated from it) to the predicted x̂_k = E[x_k | y_0..j] with
        covariance P; ``A_filter`` is the transition from j to k (A^(k-j) for k - j steps
        of one A). Nothing is added and nothing forgotten: the statistics' sums keep their
        index sets; only their variable moves to x_k."""
        if self.statistics != 'exact':
            raise ValueError(f"propagate is for statistics='exact', not {self.statistics!r}")
        if not self._linked:
            return
        where = 'AdaptiveEstimator.propagate'
        n = self.model.n_states
        xp = _vector('x_prev', x_prev, n, where)
        Pp = _square('P_prev', P_prev, n, where)
        x = _vector('x', x, n, where)
        P = _square('P', P, n, where)
        A = self.model.A if A_filter is None else _square('A_filter', A_filter, n, where)
        self._substitute(xp, Pp, x, P, A, decay=False)

    def _update_exact(self, x_prev, x, y, P_prev, P, x_pred, A_filter, P_pred, pair):
        if x_prev is None and self._linked:
            raise ValueError("AdaptiveEstimator.update: statistics='exact' needs x_prev after "
                             'the first step (pair=False links without a pair)')
        xp, x, y, Pp, P, x_pred, A, R = self._exact_inputs(x_prev, x, y, P_prev, P, x_pred,
                                                           A_filter, P_pred)
        # y None: a partial step (rule 1), the A terms only
        eA, eC = self.estimates_A, self.estimates_C and y is not None
        n = self.model.n_states
        need_pair = xp is not None and eA and (pair is None or bool(pair))
        self._k += 1
        a, b = self._ij
        if xp is not None:
            Phi, St = self._substitute(xp, Pp, x_pred, R, A, decay=False)
            M = self._M
            if self.forgetting != 1.0:
                # λ on the sums that get a term this step, as in the other statistics
                lo = 0 if need_pair else 2 * n * n
                hi = M.shape[0] if eC else 2 * n * n
                M[lo:hi] *= self.forgetting
            if need_pair:
                # J[a, b] += x_k[a] E[x_k-1[b] | x_k]: row a+1 of the form gets Φ's row b+1.
                M[np.arange(n * n), a + 1, :] += Phi[b + 1, :]
                # Ô^A[a, b] += E[x_k-1[a] x_k-1[b] | x_k] = (Φ z̄)_a+1 (Φ z̄)_b+1 + Σ̃[a, b]
                oa = n * n + np.arange(n * n)
                M[oa] += Phi[a + 1, :, None] * Phi[b + 1, None, :]
                M[oa, 0, 0] += St[a, b]
                self._pairs += 1
        M = self._M
        if eC:
            i, c = self._tc
            M[2 * n * n + np.arange(i.size), 0, c + 1] += y[i]
            M[self._oc + np.arange(n * n), a + 1, b + 1] += 1.0
            self._states += 1
        self._linked = True
        z = np.concatenate(([1.0], x))
        self._Sflat[...] = (np.einsum('sij,i,j->s', M, z, z)
                            + np.tensordot(M[:, 1:, 1:], P, axes=([1, 2], [0, 1])))
        mc = self.max_condition
        return self._estimates(need_pair, eA, eC,
                               lambda: _solve_right(self._J, self._OA, mc),
                               lambda: _solve_right(self._T, self._OC, mc))

    def _estimates(self, need_pair, eA, eC, solve_A, solve_C) -> np.ndarray:
        """Â and/or Ĉ from the statistics once warmed up (3.3)-(3.5); the reasons why not."""
        reasons = []
        if eA:
            if self._pairs < self.warmup:
                reasons.append(f'warm-up: {self._pairs} of {self.warmup} state pairs')
            elif need_pair:
                A, reason = solve_A()
                if A is None:
                    reasons.append('A: ' + reason)
                else:
                    self._A, self._A_ready = A, True
        if eC:
            if self._states < self.warmup:
                reasons.append(f'warm-up: {self._states} of {self.warmup} states')
            else:
                C, reason = solve_C()
                if C is None:
                    reasons.append('C: ' + reason)
                else:
                    self._C, self._C_ready = C, True
        self.last_reason = '; '.join(dict.fromkeys(reasons))
        return self.A_hat

    def _update_one(self, xp, x, y, P_prev, P, x_pred, L, eA, eC, need_pair, cov, lam, decay):
        """The rest of :meth:`update` for N = 1 in Python floats: the same IEEE operations, in
        the same order, as numpy's on 1-element arrays, without their per-call overhead."""
        s = self._Sflat.tolist()        # Ĵ, Ô^A, T̂ (P entries), Ô^C
        xv = x.item()
        if eC:
            Ts = s[2:-1]
            oc = s[-1]
            if decay:
                Ts = [lam * t for t in Ts]
                oc = lam * oc
            Ts = [t + v * xv for t, v in zip(Ts, y.tolist())]
            oc = oc + xv * xv
            if cov:
                oc = oc + P.item()
            s[2:] = Ts + [oc]
            self._states += 1
        if need_pair:
            j, oa = s[0], s[1]
            if decay:
                j, oa = lam * j, lam * oa
            pv = xp.item()
            if cov:
                lv = L.item()
                xs = pv + lv * (xv - x_pred.item())
                j = j + xv * xs + P.item() * lv
                oa = oa + pv * pv + P_prev.item()
            else:
                j = j + xv * pv
                oa = oa + pv * pv
            s[0], s[1] = j, oa
            self._pairs += 1
        self._Sflat[...] = s
        mc = self.max_condition
        return self._estimates(need_pair, eA, eC, lambda: _solve_right_one(s[:1], s[1], mc),
                               lambda: _solve_right_one(s[2:-1], s[-1], mc))

    def _validated(self, x_prev, x, y, P_prev, P, x_pred, smoother_gain, A_filter):
        """The full validation of :meth:`update`'s arguments: converted arrays, or
        ValueError naming the argument."""
        where = 'AdaptiveEstimator.update'
        m = self.model
        n, p = m.n_states, m.n_outputs
        cov = self.statistics == 'covariance'
        x = _vector('x', x, n, where)
        y = None if y is None else _vector('y', y, p, where)
        xp = None if x_prev is None else _vector('x_prev', x_prev, n, where)
        need_pair = xp is not None and self.estimates_A
        if cov:
            if P is None or (need_pair and P_prev is None):
                raise ValueError(f"{where}: statistics='covariance' needs P (and P_prev "
                                 f'when x_prev is given)')
            P = _square('P', P, n, where)
            if need_pair:
                P_prev = _square('P_prev', P_prev, n, where)
                if smoother_gain is None or x_pred is None:
                    Af = m.A if A_filter is None else _square('A_filter', A_filter, n, where)
                    if x_pred is None:
                        x_pred = Af @ xp
                    if smoother_gain is None:
                        R = kernels.time_update(P_prev, Af, m.BBt)
                        smoother_gain = np.linalg.solve(R, Af @ P_prev).T
                x_pred = _vector('x_pred', x_pred, n, where)
                smoother_gain = _square('smoother_gain', smoother_gain, n, where)
        return xp, x, y, P_prev, P, x_pred, smoother_gain

    def model_with_estimates(self, model: Optional[LinearGaussianModel] = None
                             ) -> LinearGaussianModel:
        """``model`` (default: the assumed model) with Â and/or Ĉ substituted, validated.

        Only the estimated parameters are replaced; B, D (and G) stay. Raises ModelError if an
        estimate is not usable as a model matrix.
        """
        model = self.model if model is None else model
        changes = {}
        if self.estimates_A:
            changes['A'] = self._A
        if self.estimates_C:
            changes['C'] = self._C
        return model.replace(**changes)


def filter_step_terms(prev: FilterState, state: FilterState, A: np.ndarray):
    """x̂_k|k-1 and the one-step smoother gain L_k = P̃_k-1 A' R_k^-1 of a filter step that
    went from ``prev`` to ``state`` with transition matrix ``A`` (for 'covariance' stats)."""
    L = np.linalg.solve(state.P_pred, A @ prev.P_prop).T
    return state.x_pred, L


def feedback_margins(theta, Q_chol, P_prop, A, C, BBt, DDt):
    """The two quantities rule 2 of the module docstring decides on, for the model (A, C)
    substituted into a risk-sensitive filter whose propagated covariance is ``P_prop``.

    Returns (smallest eigenvalue of R_k+1^-1 + C'D^-1C - θQ with R_k+1 = A P̃_k A' + BB'
    (Theorem 1 at the next step needs it > 0), the A-independent bound of C: the largest θ
    with C'D^-1C - θQ >= 0, clipped at 0). Every argument may carry leading batch
    dimensions: :func:`batch_adaptive_filter` calls it over seeds, :class:`AdaptationLoop`
    on one filter.
    """
    R_next = kernels.time_update(P_prop, A, BBt)
    CDC = _T(C) @ np.linalg.solve(DDt, C)
    Q = Q_chol @ _T(Q_chol)
    info = np.linalg.inv(R_next) + CDC - np.asarray(theta, dtype=float)[..., None, None] * Q
    margin = np.linalg.eigvalsh(_sym(info))[..., 0]
    Linv = np.linalg.inv(Q_chol)
    uniform = np.maximum(np.linalg.eigvalsh(_sym(Linv @ CDC @ _T(Linv)))[..., 0], 0.0)
    return margin, uniform


def existence_after_feedback(theta: float, Q, P_prop, model: LinearGaussianModel) -> float:
    """Smallest eigenvalue of R_k+1^-1 + C'D^-1C - θQ if ``model`` replaced the filter's
    model now (P_prop: the filter's propagated covariance): Theorem 1 needs it > 0."""
    Q_chol = np.linalg.cholesky(np.asarray(Q, dtype=float))
    margin, _ = feedback_margins(theta, Q_chol, P_prop, model.A, model.C, model.BBt,
                                 model.DDt)
    return float(margin)


def feedback_existence_problem(theta: float, Q, P_prop, new: LinearGaussianModel,
                               initial: LinearGaussianModel) -> str:
    """Why substituting ``new`` into a risk-sensitive filter is refused ('' if it is not):
    rule 2 of the module docstring.

    Two conditions: Theorem 1 must hold at the next step with the new model; and if the
    initial model satisfied the A-independent bound θQ <= C'D^-1C (:func:`uniform_theta_bound`,
    existence at every step whatever Â does), the new model must keep satisfying it — this
    matters when Ĉ is fed back, since a smaller Ĉ lowers the bound.
    """
    Q_chol = np.linalg.cholesky(np.asarray(Q, dtype=float))
    margin, uniform = feedback_margins(theta, Q_chol, P_prop, new.A, new.C, new.BBt, new.DDt)
    if not margin > 0.0:
        return (f'the estimated model would violate the existence condition at the next step '
                f'(margin {float(margin):.3g})')
    if theta > uniform and theta <= uniform_theta_bound(initial, Q):
        return (f'the estimated model loses the A-independent existence bound: θ={theta:.6g} '
                f'> {float(uniform):.6g}')
    return ''


def _A_or_model(A_used, model):
    return model.A if A_used is None else A_used


class AdaptationLoop:
    """Filter step, estimator update, feedback: the one loop of adaptive filtering, with the
    two rules of the module docstring. :class:`AdaptiveFilter` is this loop around one filter;
    the node's pipeline drives it around its filters (it steps them itself, for its gate).

    ``model0`` is the initial model, the one a failure of Theorem 1 under a fed-back model
    reverts to (:meth:`reverts`).
    """

    def __init__(self, estimator: AdaptiveEstimator, feedback: bool = False,
                 model0: Optional[LinearGaussianModel] = None):
        self.estimator = estimator
        self.feedback = bool(feedback)
        self.model0 = estimator.model if model0 is None else model0
        self.last_reason = ''
        self._gap = False
        self._last: Optional[FilterState] = None   # 'exact': the state the statistics sit on

    def checkpoint(self) -> tuple:
        """What a step changes (:meth:`AdaptiveEstimator.checkpoint`; the filter state it
        holds is immutable), for :meth:`restore`: the pipeline's history keeps one per step.
        ``feedback`` and ``model0`` change only by a parameter set, which ends the history."""
        return self.last_reason, self._gap, self._last, self.estimator.checkpoint()

    def restore(self, checkpoint: tuple):
        """Back to the state :meth:`checkpoint` returned (which stays valid)."""
        self.last_reason, self._gap, self._last, est = checkpoint
        self.estimator.restore(est)

    def reset(self, model0: Optional[LinearGaussianModel] = None):
        """Estimator back to Â_0, Ĉ_0; a new run starts (no pair with the last one)."""
        self.estimator.reset()
        if model0 is not None:
            self.model0 = model0
        self.last_reason = ''
        self._gap = False
        self._last = None

    def reverts(self, model: LinearGaussianModel) -> bool:
        """Rule 2: whether a step that failed Theorem 1 under ``model`` is redone under the
        initial model (it is, unless ``model`` is the initial model: the last resort)."""
        return model is not self.model0

    def skip(self, reason: str = 'no measurement: estimator not updated',
             prev: Optional[FilterState] = None, state: Optional[FilterState] = None,
             A_used: Optional[np.ndarray] = None):
        """Rule 1: a step without a measurement update; the next step forms no pair.

        'exact' statistics are carried across the step now if its states are given (``prev``
        before it, ``state`` after it, ``A_used`` its A); otherwise at the next update, over
        all the skipped steps at once (exact for the KF; for the RS filter over two or more
        consecutive skipped steps an approximation, as its θ-inflation at the skipped steps
        is not seen)."""
        self._gap = True
        self.last_reason = reason
        est, last = self.estimator, self._last
        if (est.statistics == 'exact' and state is not None and prev is not None
                and last is not None and prev.k == last.k):
            est.propagate(last.x, last.P_prop, state.x, state.P,
                          _A_or_model(A_used, est.model))
            self._last = state

    def update(self, prev: FilterState, state: FilterState, y, A_used: np.ndarray):
        """The estimator update of a measurement-updated step from ``prev`` to ``state``
        (y_k incorporated; None for a partial step: the A pair only, rule 1), predicted with
        ``A_used``. Raises ValueError on bad data (nothing accumulated)."""
        est = self.estimator
        pair = prev.k >= 0 and not self._gap
        self._gap = False
        if est.statistics == 'exact':
            self._update_exact(prev, state, y, A_used, pair)
            return
        kwargs = {}
        if pair and est.statistics == 'covariance':
            # The exact cross term of Ĵ needs this step's x̂_k|k-1 (with its input) and
            # smoother gain under the A the filter used, which feedback may have changed.
            kwargs['x_pred'], kwargs['smoother_gain'] = filter_step_terms(prev, state, A_used)
        est.update(prev.x if pair else None, state.x, y, P_prev=prev.P if pair else None,
                   P=state.P, **kwargs)
        self.last_reason = est.last_reason

    def _update_exact(self, prev: FilterState, state: FilterState, y, A_used, pair: bool):
        est, last = self.estimator, self._last
        if last is not None and prev.k > last.k:
            # Steps without measurement since the statistics' state (rule 1): carry them
            # across, x_prev = A^d x_last + inputs with covariance prev.P, cross P̃ A^d'.
            est.propagate(last.x, last.P_prop, prev.x, prev.P,
                          np.linalg.matrix_power(A_used, prev.k - last.k))
        linked = last is not None and prev.k >= 0
        est.update(prev.x if linked else None, state.x, y, P_prev=prev.P_prop, P=state.P,
                   x_pred=state.x_pred, P_pred=state.P_pred, A_filter=A_used, pair=pair)
        self._last = state
        self.last_reason = est.last_reason

    def proposal(self, model: LinearGaussianModel, theta: float = 0.0, Q=None,
                 P_prop: Optional[np.ndarray] = None):
        """The model to feed back after this step, or None with the reason why not (rule 2:
        for a risk-sensitive filter, pass its θ, Q and propagated covariance ``P_prop``)."""
        est = self.estimator
        if not self.feedback or not est.ready:
            return None, ''
        try:
            new = est.model_with_estimates(model)
        except ModelError as exc:
            return None, f'feedback skipped: {exc}'
        if P_prop is not None:
            why = feedback_existence_problem(theta, Q, P_prop, new, self.model0)
            if why:
                return None, f'feedback skipped: {why}'
        return new, ''


@dataclass(frozen=True)
class AdaptiveRun:
    """A batch run of :class:`AdaptiveFilter`: per step the filtered state and estimates."""

    x: np.ndarray          # (T, N) x̂_k
    A_hat: np.ndarray      # (T, N, N) Â_k after step k
    C_hat: np.ndarray      # (T, P, N)
    ready: np.ndarray      # (T,) bool
    fed_back: np.ndarray   # (T,) bool: the estimates went into the filter after step k
    reasons: List[str]     # last_reason per step ('' when the update succeeded)


class AdaptiveFilter:
    """A filter (KF or RS) driving an :class:`AdaptiveEstimator`, optionally fed back.

    ``step(y, u)`` runs the filter step (y_k after u_k-1), hands (x̂_k-1, x̂_k, y_k) and the
    covariances to the estimator, and, with ``feedback=True`` and a ready estimator,
    substitutes Â_k/Ĉ_k into the filter's model for the next step (adaptive filtering). The
    loop and its two rules (a step without measurement, an adapted model under which θ is
    inadmissible) are :class:`AdaptationLoop`'s, see the module docstring.
    """

    def __init__(self, filt: KalmanFilter, estimator: AdaptiveEstimator,
                 feedback: bool = False):
        self.filter = filt
        self.loop = AdaptationLoop(estimator, feedback, model0=filt.model)
        self.fed_back = False

    @property
    def estimator(self) -> AdaptiveEstimator:
        return self.loop.estimator

    @property
    def feedback(self) -> bool:
        return self.loop.feedback

    @property
    def last_reason(self) -> str:
        return self.loop.last_reason

    def reset(self):
        """Filter back to its prior and initial model, estimator back to Â_0, Ĉ_0."""
        self.filter.set_model(self.loop.model0)
        self.filter.reset()
        self.loop.reset()
        self.fed_back = False

    def step(self, y, u=None) -> np.ndarray:
        f, loop = self.filter, self.loop
        prev = f.state
        try:
            x = f.step(y, u)
            reverted = ''
        except ExistenceError as exc:
            if not loop.reverts(f.model):
                raise
            # Rule 2: the step is atomic, so it is redone under the initial model.
            f.set_model(loop.model0)
            x = f.step(y, u)
            reverted = f'existence lost with the fed-back model ({exc}); reverted to the ' \
                'initial model; '
        A_used = f.model.A          # the A this step predicted with
        self.fed_back = False
        if y is None:
            loop.skip(prev=prev, state=f.state, A_used=A_used)     # rule 1
            loop.last_reason = reverted + loop.last_reason
            return x
        loop.update(prev, f.state, y, A_used)
        rs = isinstance(f, RiskSensitiveFilter)
        new, why = loop.proposal(f.model, f.theta if rs else 0.0, f.Q if rs else None,
                                 f.state.P_prop if rs else None)
        loop.last_reason = reverted + (why or loop.last_reason)
        if new is not None:
            f.set_model(new)
            self.fed_back = True
        return x

    def run(self, Y, U=None) -> AdaptiveRun:
        """Reset, then :meth:`step` over Y (T, P); U[k] = u_k (applied before y_k+1)."""
        Y = as_record(Y, self.filter.model.n_outputs)
        T = Y.shape[0]
        n, p = self.filter.model.n_states, self.filter.model.n_outputs
        self.reset()
        X = np.empty((T, n))
        A = np.empty((T, n, n))
        C = np.empty((T, p, n))
        ready = np.empty(T, dtype=bool)
        fed = np.empty(T, dtype=bool)
        reasons = []
        for k in range(T):
            X[k] = self.step(Y[k], None if U is None or k == 0 else U[k - 1])
            A[k], C[k] = self.estimator.A_hat, self.estimator.C_hat
            ready[k], fed[k] = self.estimator.ready, self.fed_back
            reasons.append(self.last_reason)
        return AdaptiveRun(x=X, A_hat=A, C_hat=C, ready=ready, fed_back=fed, reasons=reasons)


def make_filter(model: LinearGaussianModel, theta: float = 0.0, Q=None, x0=None, P0=None):
    """A KalmanFilter for θ = 0, else a RiskSensitiveFilter (P0 is then R_0)."""
    if theta == 0.0:
        return KalmanFilter(model, x0=x0, P0=P0)
    return RiskSensitiveFilter(model, theta=theta, Q=Q, x0=x0, R0=P0)


# -- batched online run (Monte Carlo) ---------------------------------------------------------

@dataclass(frozen=True)
class BatchAdaptiveRun:
    """:func:`batch_adaptive_filter` output over S records."""

    x: np.ndarray          # (S, T, N)
    A_hat: np.ndarray      # (S, T, N, N)
    C_hat: np.ndarray      # (S, T, P, N)
    ready: np.ndarray      # (S, T) bool
    fed_back: np.ndarray   # (S, T) bool


def batch_adaptive_filter(model: LinearGaussianModel, Y, theta: float = 0.0, Q=None, x0=None,
                          P0=None, estimate: str = 'A', statistics: str = 'plugin',
                          forgetting: float = 1.0, warmup: int = 10,
                          max_condition: float = 1e8, A0=None, C0=None,
                          feedback: bool = False) -> BatchAdaptiveRun:
    """:class:`AdaptiveFilter` over many records Y (S, T, P) at once, same semantics.

    Every record has its own filter, estimator and (with feedback) its own model; the step
    functions are the filters' (``posterior``, ``risk_sensitive_cov``) and the feedback
    decision is :func:`feedback_margins`, batched, with both rules of the module docstring:
    a refused model is not fed back, and a seed whose step fails Theorem 1 under a fed-back
    model redoes it under the initial model (an :class:`ExistenceError` under the initial
    model is raised). Equal to running ``AdaptiveFilter(make_filter(model.replace(A=A0,
    C=C0), ...), AdaptiveEstimator(...))`` record by record, to round-off (tested). No input
    (G u) and no missing measurements, so rule 1 does not arise here.
    """
    Y = as_records(Y, 'batch_adaptive_filter')
    theta = float(theta)
    est0 = AdaptiveEstimator(model, estimate=estimate, statistics=statistics,
                             forgetting=forgetting, warmup=warmup,
                             max_condition=max_condition, A0=A0, C0=C0)
    S, T, p = Y.shape
    n = model.n_states
    lam = est0.forgetting
    cov = statistics == 'covariance'
    eA, eC = est0.estimates_A, est0.estimates_C
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float).reshape(n, n)
    Q_chol = np.linalg.cholesky(Q)
    BBt, DDt = model.BBt, model.DDt
    A_est = np.broadcast_to(est0.A_hat, (S, n, n)).copy()
    C_est = np.broadcast_to(est0.C_hat, (S, p, n)).copy()
    # The filter starts with the initial guesses, like AdaptiveFilter(make_filter(m0)).
    A_f, C_f = A_est.copy(), C_est.copy()
    A_est0, C_est0 = A_est.copy(), C_est.copy()
    fed = np.zeros(S, dtype=bool)      # the seed's filter runs a fed-back model
    eye = np.eye(n)
    rs = theta != 0.0                 # make_filter's choice: a RiskSensitiveFilter
    J = np.zeros((S, n, n))
    OA = np.zeros((S, n, n))
    Tm = np.zeros((S, p, n))
    OC = np.zeros((S, n, n))
    A_ok = np.full(S, not eA)
    C_ok = np.full(S, not eC)
    x = np.broadcast_to(np.zeros(n) if x0 is None else np.asarray(x0, float), (S, n)).copy()
    P_prior = np.eye(n) if P0 is None else np.asarray(P0, dtype=float).reshape(n, n)
    P_prop = np.broadcast_to(P_prior, (S, n, n)).copy()
    P_post = P_prop.copy()
    out = BatchAdaptiveRun(x=np.empty((S, T, n)), A_hat=np.empty((S, T, n, n)),
                           C_hat=np.empty((S, T, p, n)), ready=np.empty((S, T), bool),
                           fed_back=np.zeros((S, T), bool))
    uniform0 = theta <= uniform_theta_bound(est0.model_with_estimates(), Q)
    for k in range(T):
        x_prev, P_prev, P_prop_prev = x, P_post, P_prop
        x_pred, P_pred, Sigma, x = _batch_measure(k, x_prev, P_prop_prev, A_f, C_f, BBt, DDt,
                                                  Y[:, k, :])
        if theta != 0.0:
            lost = np.linalg.eigvalsh(_sym(eye - theta * (_T(Q_chol) @ Sigma @ Q_chol)))[:, 0] \
                <= 0.0
            if np.any(lost & fed):
                # Rule 2: those seeds redo the step under the initial model.
                back = lost & fed
                A_f = np.where(back[:, None, None], A_est0, A_f)
                C_f = np.where(back[:, None, None], C_est0, C_f)
                fed = fed & ~back
                redo = _batch_measure(k, x_prev, P_prop_prev, A_f, C_f, BBt, DDt, Y[:, k, :])
                x_pred, P_pred, Sigma, x = (np.where(back.reshape((S,) + (1,) * (r.ndim - 1)),
                                                     r, o) for r, o in
                                            zip(redo, (x_pred, P_pred, Sigma, x)))
        P_prop = risk_sensitive_cov(Sigma, theta, Q_chol, k)
        P_post = Sigma
        y = Y[:, k, :]
        if eC:
            Tm = lam * Tm + y[:, :, None] * x[:, None, :]
            OC = lam * OC + x[:, :, None] * x[:, None, :] + (Sigma if cov else 0.0)
        if eA and k > 0:
            if cov:
                L = _T(np.linalg.solve(P_pred, A_f @ P_prop_prev))
                xs = x_prev + (L @ (x - x_pred)[..., None])[..., 0]
                J = lam * J + x[:, :, None] * xs[:, None, :] + Sigma @ _T(L)
                OA = lam * OA + x_prev[:, :, None] * x_prev[:, None, :] + P_prev
            else:
                J = lam * J + x[:, :, None] * x_prev[:, None, :]
                OA = lam * OA + x_prev[:, :, None] * x_prev[:, None, :]
        if eA and k >= warmup:          # pairs = k after step k
            A_new, good = _batch_solve_right(J, OA, max_condition)
            A_est = np.where(good[:, None, None], A_new, A_est)
            A_ok = A_ok | good
        if eC and k + 1 >= warmup:      # states = k + 1
            C_new, good = _batch_solve_right(Tm, OC, max_condition)
            C_est = np.where(good[:, None, None], C_new, C_est)
            C_ok = C_ok | good
        ready = A_ok & C_ok
        if feedback and np.any(ready):
            A_try = A_est if eA else A_f
            C_try = C_est if eC else C_f
            ok = ready.copy()
            if rs:
                # feedback_existence_problem's two conditions, batched (rule 2).
                margin, uniform = feedback_margins(theta, Q_chol, P_prop, A_try, C_try, BBt,
                                                   DDt)
                ok &= margin > 0.0
                if uniform0:
                    ok &= theta <= uniform
            A_f = np.where(ok[:, None, None], A_try, A_f)
            C_f = np.where(ok[:, None, None], C_try, C_f)
            fed = fed | ok
            out.fed_back[:, k] = ok
        out.x[:, k], out.A_hat[:, k], out.C_hat[:, k], out.ready[:, k] = x, A_est, C_est, ready
    return out


def _batch_measure(k, x, P_prop, A_f, C_f, BBt, DDt, y):
    """One batched time and measurement update: (x̂_k|k-1, R_k, Σ_k, x̂_k) per seed."""
    if k == 0:
        x_pred, P_pred = x, P_prop
    else:
        x_pred = kernels.predict_mean(x, A_f)
        P_pred = kernels.time_update(P_prop, A_f, BBt)
    K, Sigma, _ = posterior(P_pred, C_f, DDt)
    nu = kernels.innovation(y, C_f, x_pred)
    return x_pred, P_pred, Sigma, kernels.update_mean(x_pred, K, nu)


def _batch_solve_right(M, Og, max_condition):
    cond = np.linalg.cond(Og)
    good = np.isfinite(cond) & (cond <= max_condition)
    O_safe = np.where(good[:, None, None], Og, np.eye(Og.shape[-1]))
    est = _T(np.linalg.solve(_T(O_safe), _T(M)))
    good &= np.all(np.isfinite(est), axis=(-2, -1))
    return est, good


# -- multi-pass (missing-data) estimator, Example 2 ----------------------------------------

def least_squares_A(X: np.ndarray) -> np.ndarray:
    """Â = (Σ_k=1..T x̂_k x̂_k-1')(Σ_k=1..T x̂_k-1 x̂_k-1')^-1 over records X (..., T, N)."""
    X = np.asarray(X, dtype=float)
    J = _T(X[..., 1:, :]) @ X[..., :-1, :]
    Og = _T(X[..., :-1, :]) @ X[..., :-1, :]
    return _T(np.linalg.solve(_T(Og), _T(J))), Og


def _output_error(Y, X, C):
    E = Y[..., 1:, :] - X[..., 1:, :] @ _T(C)
    return np.mean(np.sum(E * E, axis=-1), axis=-1)


def _prediction_error(Y, X, A, C):
    Xp = X[..., :-1, :] @ _T(A)
    E = Y[..., 1:, :] - Xp @ _T(C)
    return np.mean(np.sum(E * E, axis=-1), axis=-1)


@dataclass(frozen=True)
class MultiPassResult:
    """Multi-pass estimation of A on one record.

    ``A_hat[l]`` is Â^l (``A_hat[0]`` = Â^0); ``output_error[l]`` is the filtered output error
    1/T Σ_k=1..T |y_k - C̄ x̂_k|² of the filter run with Â^l (the paper's measure of model
    performance), ``prediction_error[l]`` the one-step error |y_k - C̄ Â^l x̂_k-1|² of that
    run. ``converged`` means |Â^l - Â^l-1|_max <= tol before the pass limit.
    """

    A_hat: np.ndarray
    output_error: np.ndarray
    prediction_error: np.ndarray
    x_hat: np.ndarray
    passes: int
    converged: bool
    reason: str

    @property
    def A_final(self) -> np.ndarray:
        return self.A_hat[-1]


def multi_pass(model: LinearGaussianModel, Y, A0=None, passes: int = 10,
               tol: Optional[float] = None, theta: float = 0.0, Q=None, x0=None,
               P0=None) -> MultiPassResult:
    """Example 2: pass l filters the whole record with Â^l-1 (KF for θ = 0, else RS) and sets
    Â^l to the least-squares fit of x̂_k on x̂_k-1, k = 1..T; stops after ``passes`` passes or
    when the largest change of Â is <= ``tol``. The assumed B, C̄, D come from ``model``.

    Raises :class:`ExistenceError` (with the pass in the message) if θ is inadmissible for a
    pass's model. A singular Σ x̂_k-1 x̂_k-1' stops the passes with ``reason`` set.
    """
    Y = as_record(Y, model.n_outputs, where='multi_pass: Y', finite=True)
    passes = _check_passes(passes)
    n = model.n_states
    A = model.A if A0 is None else _square('A0', A0, n, 'multi_pass')
    As, oes, pes = [A], [], []
    converged, reason = False, ''
    X = None
    for pass_no in range(passes + 1):
        m = model.replace(A=A)
        try:
            X = make_filter(m, theta, Q, x0, P0).filter(Y)
        except ExistenceError as exc:
            exc.args = (f'multi_pass, pass {pass_no} with Â = {A.tolist()}: {exc}',)
            raise
        oes.append(float(_output_error(Y, X, m.C)))
        pes.append(float(_prediction_error(Y, X, A, m.C)))
        if pass_no == passes or converged:
            break
        A_new, Og = least_squares_A(X)
        if np.linalg.cond(Og) > 1e12 or not np.all(np.isfinite(A_new)):
            reason = f'pass {pass_no + 1}: Σ x̂ x̂\' is singular; stopped'
            break
        converged = tol is not None and np.max(np.abs(A_new - A)) <= tol
        A = A_new
        As.append(A)
    return MultiPassResult(A_hat=np.array(As), output_error=np.array(oes),
                           prediction_error=np.array(pes), x_hat=X, passes=len(As) - 1,
                           converged=bool(converged), reason=reason)


def _check_passes(passes) -> int:
    if int(passes) != passes or passes < 1:
        raise ValueError(f'passes must be a positive integer, got {passes!r}')
    return int(passes)


@dataclass(frozen=True)
class BatchMultiPassResult:
    """:func:`batch_multi_pass` over S records: arrays with a leading seed dimension.

    ``A_hat`` (S, passes+1, N, N): a seed that converged keeps its Â in later columns;
    ``passes`` (S,) is the number of passes each seed made, as :func:`multi_pass` counts.
    """

    A_hat: np.ndarray
    output_error: np.ndarray
    prediction_error: np.ndarray
    passes: np.ndarray
    converged: np.ndarray

    @property
    def A_final(self) -> np.ndarray:
        return self.A_hat[:, -1]

    @property
    def output_error_final(self) -> np.ndarray:
        return self.output_error[:, -1]


def _scalar_batch_filter(A, BBt, C, DDt, Y, theta, Q, x0, P0):
    """The N = P = 1 case of :func:`rs_estimator.filters.batch_filter` elementwise on (S,)
    arrays (the kernels' Joseph update and Woodbury form of (2.15), written for scalars,
    without the small-matrix overhead of batched linalg); equal to it to round-off, which
    the contract test (test/test_contract.py) holds it to. A (S,), Y (S, T) -> x̂ (S, T).

    Kept because it pays: ``rs-experiment example2 --seeds 200`` takes 6.1 s with it and
    15.9 s through batch_filter (measured 2026-12-15, same machine, same results)."""
    S, T = Y.shape
    if not np.all(np.isfinite(Y)):
        raise ValueError('batch filter: Y has non-finite entries')     # as the step refuses
    bb, c, dd = (float(np.asarray(M).reshape(())) for M in (BBt, C, DDt))
    q = 1.0 if Q is None else float(np.asarray(Q).reshape(()))
    th = float(theta)
    x = np.zeros(S) + (0.0 if x0 is None else float(np.asarray(x0).reshape(())))
    P_prop = np.full(S, 1.0 if P0 is None else float(np.asarray(P0).reshape(())))
    out = np.empty((S, T))
    for k in range(T):
        if k > 0:
            x_pred = A * x
            P_pred = A * P_prop * A + bb
        else:
            x_pred, P_pred = x, P_prop
        S_k = c * P_pred * c + dd
        K = P_pred * c / S_k
        ikc = 1.0 - K * c
        Sigma = ikc * P_pred * ikc + K * dd * K
        x = x_pred + K * (Y[:, k] - c * x_pred)
        out[:, k] = x
        if th != 0.0:
            m = 1.0 - th * q * Sigma
            if np.any(m <= 0.0):
                i = int(np.argmin(m))
                raise ExistenceError(k, th, float(1.0 / Sigma[i] - th * q),
                                     float(1.0 / (q * Sigma[i])))
            P_prop = Sigma + th * (Sigma * q * Sigma) / m
        else:
            P_prop = Sigma
    return out


def _filter_records(A, model, Y, theta, Q, x0, P0):
    if model.n_states == 1 and model.n_outputs == 1 and np.ndim(theta) == 0:
        return _scalar_batch_filter(A[:, 0, 0], model.BBt, model.C, model.DDt, Y[..., 0],
                                    theta, Q, x0, P0)[..., None]
    return batch_filter(A, model.BBt, model.C, model.DDt, Y, theta=theta, Q=Q, x0=x0, P0=P0)


def pass_statistics(A, model: LinearGaussianModel, Y, theta=0.0, Q=None, x0=None, P0=None,
                    statistics: str = 'covariance'):
    """One pass of the multi-pass estimator with (3.4)-style statistics over records
    Y (S, T, P), per-seed A (S, N, N): the filtered x̂ (S, T, N) and Ĵ, Ô (S, N, N) over the
    pairs k = 1..T-1.

    'covariance': the one-step moments of the module docstring, summed (each term fixed when
    its step is filtered). 'exact': the conditional expectations given the whole record,
    from an RTS smoother with the lag-one cross covariance -- what ``statistics='exact'``
    of :class:`AdaptiveEstimator` holds at the record's end, and the E-step of EM for A.
    For the RS filter its x̂, P̃ = (Σ^-1 - θQ)^-1 (kernel) and Σ (last state) stand in, as
    there. Built on the kernels' equations (batched over seeds)."""
    from rs_estimator import kernels
    Y = np.asarray(Y, dtype=float)
    S, T, _ = Y.shape
    n = model.n_states
    A = np.broadcast_to(np.asarray(A, dtype=float), (S, n, n))
    C, BBt, DDt = model.C, model.BBt, model.DDt
    Q_chol = np.eye(n) if Q is None else np.linalg.cholesky(
        np.asarray(Q, float).reshape(n, n))
    x = np.broadcast_to(np.zeros(n) if x0 is None else np.asarray(x0, float).reshape(n),
                        (S, n)).copy()
    P_prop = np.broadcast_to(np.eye(n) if P0 is None else np.asarray(P0, float).reshape(n, n),
                             (S, n, n)).copy()
    X = np.empty((S, T, n))
    Xp = np.empty((S, T, n))
    R = np.empty((S, T, n, n))
    Sig = np.empty((S, T, n, n))
    Pp = np.empty((S, T, n, n))
    for k in range(T):
        if k > 0:
            x_pred = kernels.predict_mean(x, A)
            P_pred = kernels.time_update(P_prop, A, BBt)
        else:
            x_pred, P_pred = x, P_prop
        K, Sigma, _ = kernels.posterior(P_pred, C, DDt)
        x = kernels.update_mean(x_pred, K, kernels.innovation(Y[:, k], C, x_pred))
        P_prop = kernels.risk_sensitive_cov(Sigma, theta, Q_chol, k)
        X[:, k], Xp[:, k], R[:, k], Sig[:, k], Pp[:, k] = x, x_pred, P_pred, Sigma, P_prop
    # L_k = P̃_k-1 A' R_k^-1 (k = 1..T-1), the smoother gain of both forms
    L = _T(np.linalg.solve(R[:, 1:], A[:, None] @ Pp[:, :-1]))
    if statistics == 'covariance':
        xs = X[:, :-1] + (L @ (X[:, 1:] - Xp[:, 1:])[..., None])[..., 0]
        J = _T(X[:, 1:]) @ xs + np.sum(Sig[:, 1:] @ _T(L), axis=1)
        Og = _T(X[:, :-1]) @ X[:, :-1] + np.sum(Sig[:, :-1], axis=1)
        return X, J, Og
    if statistics != 'exact':
        raise ValueError(f"pass_statistics: statistics must be 'covariance' or 'exact', got "
                         f'{statistics!r}')
    xs, Ps = X[:, -1], Sig[:, -1]
    J = np.zeros((S, n, n))
    Og = np.zeros((S, n, n))
    for j in range(T - 2, -1, -1):
        Lj = L[:, j]
        xj = X[:, j] + (Lj @ (xs - Xp[:, j + 1])[..., None])[..., 0]
        Pj = kernels.sym(Pp[:, j] + Lj @ (Ps - R[:, j + 1]) @ _T(Lj))
        J += xs[:, :, None] * xj[:, None, :] + Ps @ _T(Lj)
        Og += xj[:, :, None] * xj[:, None, :] + Pj
        xs, Ps = xj, Pj
    return X, J, Og


def batch_multi_pass(model: LinearGaussianModel, Y, A0=None, passes: int = 10,
                     tol: Optional[float] = None, theta=0.0, Q=None, x0=None,
                     P0=None, statistics: str = 'plugin') -> BatchMultiPassResult:
    """:func:`multi_pass` over many records Y (S, T, P) at once (per-seed Â as a batch of
    models in :func:`rs_estimator.filters.batch_filter`; for N = P = 1 its elementwise
    scalar form). Equal to the serial version to round-off.

    ``statistics``: 'plugin' refits A to the filtered x̂ (the paper); 'covariance' and
    'exact' refit it to the statistics of :func:`pass_statistics` ('exact' is EM for A)."""
    if statistics not in STATISTICS:
        raise ValueError(f'statistics must be one of {STATISTICS}, got {statistics!r}')
    Y = as_records(Y, 'batch_multi_pass')
    passes = _check_passes(passes)
    S = Y.shape[0]
    n = model.n_states
    A = np.broadcast_to(model.A if A0 is None else np.asarray(A0, dtype=float).reshape(
        (-1, n, n) if np.ndim(A0) == 3 else (n, n)), (S, n, n)).copy()
    C = model.C
    P0 = None if P0 is None else np.asarray(P0, dtype=float).reshape(n, n)
    Q = None if Q is None else np.asarray(Q, dtype=float).reshape(n, n)
    x0 = None if x0 is None else np.asarray(x0, dtype=float).reshape(n)
    As = np.empty((S, passes + 1, n, n))
    oe = np.empty((S, passes + 1))
    pe = np.empty((S, passes + 1))
    done = np.zeros(S, dtype=bool)
    count = np.zeros(S, dtype=int)
    As[:, 0] = A
    for pass_no in range(passes + 1):
        if statistics == 'plugin' or pass_no == passes:
            X = _filter_records(A, model, Y, theta, Q, x0, P0)
        else:
            X, J, Og = pass_statistics(A, model, Y, theta, Q, x0, P0, statistics)
        oe[:, pass_no] = _output_error(Y, X, C)
        pe[:, pass_no] = _prediction_error(Y, X, A, C)
        if pass_no == passes:
            break
        if statistics == 'plugin':
            A_new, Og = least_squares_A(X)
        else:
            A_new = _T(np.linalg.solve(_T(Og), _T(J)))
        bad = (np.linalg.cond(Og) > 1e12) | ~np.all(np.isfinite(A_new), axis=(-2, -1))
        if np.any(bad & ~done):
            raise ValueError(f'batch_multi_pass: Σ x̂ x̂\' singular for seeds '
                             f'{np.flatnonzero(bad & ~done).tolist()} at pass {pass_no + 1}')
        moving = ~done
        step = np.max(np.abs(A_new - A), axis=(-2, -1))
        A = np.where(moving[:, None, None], A_new, A)
        count += moving
        if tol is not None:
            done = done | (moving & (step <= tol))
        As[:, pass_no + 1] = A
        if tol is not None and np.all(done):
            As[:, pass_no + 2:] = A[:, None]
            X = _filter_records(A, model, Y, theta, Q, x0, P0)
            oe[:, pass_no + 1:] = _output_error(Y, X, C)[:, None]
            pe[:, pass_no + 1:] = _prediction_error(Y, X, A, C)[:, None]
            break
    return BatchMultiPassResult(A_hat=As, output_error=oe, prediction_error=pe,
                                passes=count, converged=done)


def steps_to_converge(A_hat: np.ndarray, A_true, tol: float) -> np.ndarray:
    """First step k with max|Â_k - A| < tol over (..., T, N, N); -1 where it never happens."""
    err = np.max(np.abs(np.asarray(A_hat) - np.asarray(A_true)), axis=(-2, -1))
    hit = err < tol
    first = np.argmax(hit, axis=-1)
    return np.where(np.any(hit, axis=-1), first, -1)


__all__: Sequence[str] = (
    'AdaptiveEstimator', 'AdaptiveFilter', 'AdaptiveRun', 'BatchAdaptiveRun',
    'BatchMultiPassResult', 'ExtendedLeastSquares', 'MultiPassResult', 'PARAMETERS',
    'STATISTICS', 'batch_adaptive_filter', 'batch_multi_pass', 'existence_after_feedback',
    'filter_step_terms', 'least_squares_A', 'AdaptationLoop', 'feedback_margins',
    'feedback_existence_problem', 'make_filter', 'multi_pass', 'pass_statistics',
    'steps_to_converge', 'uniform_theta_bound')
