"""The paper's recursion, each equation written once: every filter path calls these.

With R_k the a-priori covariance before y_k, and Theorem 1's B and D read as the covariances
BB' and DD' (the README's equation table points here)::

    x̂_k|k-1 = A x̂_k-1 + G u_k-1,   R_k = A P̃_k-1 A' + BB'          time update   (2.4)
    ν_k     = y_k - C x̂_k|k-1,       S_k = C R_k C' + DD'             innovation, NIS
    K_k     = R_k C' S_k^-1,          Σ_k = (I - K_k C) R_k (I - K_k C)' + K_k DD' K_k'
    x̂_k     = x̂_k|k-1 + K_k ν_k                                     posterior     (2.14)
    P̃_k     = (Σ_k^-1 - θQ)^-1    (exists iff Σ_k^-1 - θQ > 0)       propagation   (2.15)
    M_k     = P̃_k C'(DD')^-1                                         predictor gain (Remark 3)

At θ = 0, P̃_k = Σ_k and this is the Kalman filter; θ enters (2.15) only, never K_k.

Numerics, the contract every caller inherits: the gain comes from S (R is never inverted),
Σ is in Joseph form, (2.15) is the Woodbury form (Σ is never inverted), and every covariance
returned is symmetrised. All functions take matrices with optional leading batch
dimensions (one call filters many runs, models or θ values) and are pure: they allocate
their results and never write to their arguments.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from rs_estimator.errors import RsEstimatorError


class ExistenceError(RsEstimatorError, ValueError):
    """R_k^-1 + C'D^-1 C - θQ is not positive definite: the exponential cost is infinite."""

    def __init__(self, k: int, theta: float, min_eig: float, max_theta: Optional[float] = None):
        self.k = k
        self.theta = theta
        self.min_eig = min_eig
        self.max_theta = max_theta
        bound = '' if max_theta is None else \
            f'; the largest θ this step admits (one-step bound) is {max_theta:.6g}'
        super().__init__(
            f'risk-sensitive existence condition violated at step k={k}: '
            f'R_k^-1 + C\'D^-1C - θQ with θ={theta:.6g} has smallest eigenvalue '
            f'{min_eig:.6g} <= 0{bound}')


_EYES = {}


def _eye(n: int) -> np.ndarray:
    """A read-only identity of size n, made once (the step is call-bound at these sizes)."""
    eye = _EYES.get(n)
    if eye is None:
        eye = np.eye(n)
        eye.setflags(write=False)
        _EYES[n] = eye
    return eye


def T(M: np.ndarray) -> np.ndarray:
    """The transpose of the last two axes (a batch of matrices)."""
    return M.swapaxes(-1, -2)        # the method: np.swapaxes' dispatch costs more than it


def sym(M: np.ndarray) -> np.ndarray:
    """(M + M')/2. Round-off makes Riccati iterates drift from symmetry, and the drift
    compounds over long runs: every covariance a kernel returns goes through here."""
    return 0.5 * (M + T(M))


def time_update(P_prop: np.ndarray, A: np.ndarray, BBt: np.ndarray) -> np.ndarray:
    """R_k+1 = A P̃_k A' + BB', the a-priori covariance of the next step ((2.4), (2.15))."""
    return sym(A @ P_prop @ T(A) + BBt)


def predict_mean(x: np.ndarray, A: np.ndarray, Gu: Optional[np.ndarray] = None) -> np.ndarray:
    """x̂_k+1|k = A x̂_k + G u_k over stacks of vectors x (..., N); ``Gu`` (..., N) or None."""
    x_pred = (A @ x[..., None])[..., 0]
    return x_pred if Gu is None else x_pred + Gu


def innovation(y: np.ndarray, C: np.ndarray, x_pred: np.ndarray) -> np.ndarray:
    """ν_k = y_k - C x̂_k|k-1 over stacks of vectors."""
    return y - (C @ x_pred[..., None])[..., 0]


def nis(nu: np.ndarray, S: np.ndarray):
    """ν'S^-1ν, χ²_P for a consistent filter; a float for one ν, an array over stacks."""
    value = np.sum(nu * np.linalg.solve(S, nu[..., None])[..., 0], axis=-1)
    return float(value) if np.ndim(value) == 0 else value


def posterior(P_pred: np.ndarray, C: np.ndarray, DDt: np.ndarray):
    """Gain K, posterior covariance Σ (Joseph form) and innovation covariance S of (2.14).

    K = R C'(C R C' + DD')^-1 equals (R^-1 + C'D^-1C)^-1 C'D^-1 of (2.14) without inverting R;
    the Joseph form keeps Σ positive definite where (I - KC)R loses it to round-off.
    """
    PCt = P_pred @ T(C)
    S = sym(C @ PCt + DDt)
    if S.shape[-1] == 1:
        K = PCt / S[..., 0:1, 0:1]          # one output: the solve is a division
    else:
        K = T(np.linalg.solve(S, T(PCt)))
    IKC = _eye(P_pred.shape[-1]) - K @ C
    Sigma = sym(IKC @ P_pred @ T(IKC) + K @ DDt @ T(K))
    return K, Sigma, S


def update_mean(x_pred: np.ndarray, K: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """x̂_k = x̂_k|k-1 + K_k ν_k (2.14) over stacks of vectors."""
    return x_pred + (K @ nu[..., None])[..., 0]


def risk_sensitive_cov(Sigma: np.ndarray, theta, Q_chol: np.ndarray, k: int = 0):
    """(Σ^-1 - θQ)^-1, the covariance that (2.15) propagates; raises :class:`ExistenceError`.

    Woodbury with Q = LL': (Σ^-1 - θLL')^-1 = Σ + θ ΣL (I - θ L'ΣL)^-1 L'Σ, and
    I - θL'ΣL > 0 exactly when Σ^-1 - θQ > 0 (a congruence), so Σ is never inverted here.
    θ may be an array over the batch dimensions. At θ = 0 it returns Σ itself.
    """
    th = np.asarray(theta, dtype=float)
    if not th.any():
        return Sigma
    th = th[..., None, None]
    SL = Sigma @ Q_chol
    M = sym(_eye(Q_chol.shape[-1]) - th * (T(Q_chol) @ SL))
    try:
        Lm = np.linalg.cholesky(M)
        ok = bool((Lm.diagonal(axis1=-2, axis2=-1) > 0.0).all())
    except np.linalg.LinAlgError:
        ok = False
    if not ok:
        Q = Q_chol @ T(Q_chol)
        try:
            margins = np.atleast_1d(existence_margin(Sigma, theta, Q))
            bounds = np.broadcast_to(max_theta_for(Sigma, Q_chol), margins.shape)
        except (np.linalg.LinAlgError, ValueError):
            # Σ itself degenerate (a long prediction overflowed it): the condition fails
            # without a finite margin; the error still names the step
            margins = np.full(np.shape(th)[:-2] or (1,), -np.inf)
            bounds = np.zeros(margins.shape)
        i = int(np.argmin(margins))
        thetas = np.broadcast_to(np.asarray(theta, dtype=float), margins.shape)
        raise ExistenceError(k, float(thetas.flat[i]), float(margins.flat[i]),
                             float(bounds.flat[i]))
    X = np.linalg.solve(Lm, T(SL))          # Lm^-1 L'Σ
    return sym(Sigma + th * (T(X) @ X))


def predictor_gain(P_prop: np.ndarray, C: np.ndarray, DDt: np.ndarray) -> np.ndarray:
    """Banavar & Speyer's gain M = (Σ^-1 - θQ)^-1 C'(DD')^-1 of the one-step predictive
    estimate (Remark 3): θ is in this gain, unlike the filtered estimate's (2.14)."""
    return T(np.linalg.solve(DDt, C @ P_prop))          # DD' and P̃ are symmetric


def predictor_admissible(P_prop, A, BBt, theta: float, Q_chol):
    """Whether R_k+1^-1 - θQ >= 0, with R_k+1 = A P̃_k A' + BB': the predictive estimate
    x̂_k+1|k has a finite cost only inside this set (a stronger condition than Theorem 1's),
    and its recursion diverges outside it. The boundary itself (e.g. Simon's θ = 0.5 example,
    a dead-beat predictor) is kept, to round-off. A bool, or a bool array over a stack."""
    R_next = time_update(P_prop, A, BBt)
    M = sym(_eye(Q_chol.shape[-1]) - theta * (T(Q_chol) @ R_next @ Q_chol))
    ok = np.linalg.eigvalsh(M).min(axis=-1) >= -1e-9
    return bool(ok) if ok.ndim == 0 else ok


def existence_margin(Sigma: np.ndarray, theta, Q: np.ndarray):
    """Smallest eigenvalue of Σ^-1 - θQ (Theorem 1 needs it > 0); an array over batches."""
    th = np.asarray(theta, dtype=float)[..., None, None]
    info = np.linalg.inv(Sigma)        # a diagnostic, not carried: the filter never uses it
    lam = np.min(np.linalg.eigvalsh(sym(info - th * Q)), axis=-1)
    return float(lam) if lam.ndim == 0 else lam


def max_theta_for(Sigma: np.ndarray, Q_chol: np.ndarray):
    """The one-step bound: the largest θ with Σ^-1 - θQ >= 0 for this Σ, 1 / λ_max(L'ΣL).
    (The bound along the whole path of (2.15) is :func:`rs_estimator.filters.existence_bound`.)
    """
    lam = np.max(np.linalg.eigvalsh(sym(T(Q_chol) @ Sigma @ Q_chol)), axis=-1)
    with np.errstate(divide='ignore'):
        bound = np.where(lam > 0.0, 1.0 / np.where(lam > 0.0, lam, 1.0), np.inf)
    return float(bound) if bound.ndim == 0 else bound


__all__ = [
    'ExistenceError', 'T', 'existence_margin', 'innovation',
    'max_theta_for', 'nis', 'posterior', 'predict_mean', 'predictor_admissible',
    'predictor_gain', 'risk_sensitive_cov', 'sym', 'time_update', 'update_mean',
]
