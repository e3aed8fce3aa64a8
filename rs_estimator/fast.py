"""Fast paths for the filters of (2.4) and Theorem 1 (2.14)-(2.15), same results as the step.

The Riccati recursion (2.15) does not depend on the data. From a given prior it produces one
gain sequence K_k = R_k C'(C R_k C' + DD')^-1, and the state recursion (2.14) is linear in
the data::

    x̂_k = F_k x̂_k-1 + K_k y_k + H_k u_k-1,   F_k = (I - K_k C) A,  H_k = (I - K_k C) G

(step 0 only updates: F_0 = I - K_0 C). Once the Riccati iterate stops changing (relative
change <= ``rtol``, default 1e-14) the gain is frozen at its steady-state value, and the
filter is a fixed linear system. Two fast paths follow:

* :class:`FastStepper` -- one step at a time (the node). It wraps a KalmanFilter or
  RiskSensitiveFilter, runs the reference step while the Riccati is still moving, then
  switches to the fixed-gain update (plain float arithmetic for N = P = 1). Anything that
  changes the Riccati (a predict-only step, a new model, θ or Q, a new state) hands the step
  back to the reference filter until it converges again. ``state`` gives the same
  :class:`~rs_estimator.filters.FilterState` the reference would hold.
* :func:`filter_records` -- a whole (T, P) record, or many of them. The gain sequence is
  computed once (and cached) and the steady part runs as a linear recursion: a blocked
  scan for one record, a time loop vectorised over records for many.

Adopting it in a node or pipeline: wrap the filter once and call the stepper instead::

    stepper = FastStepper(RiskSensitiveFilter(model, theta=theta, Q=Q, x0=x0, R0=P0))
    x = stepper.step(y, u)            # as filt.step; N = P = 1: stepper.step_scalar(float(y))
    stepper.state, stepper.P, stepper.innovation, stepper.nis, stepper.prediction(u)
    stepper.set_model(m); stepper.set_risk(theta, Q); stepper.state = other.state

Tolerance: before the gain is frozen the results equal the reference step (the stepper runs
the reference step itself; the batch path re-associates the same products, ~1e-16 relative,
and for a Kalman filter with one output iterates the same Joseph form multiplied out,
~1e-13 relative on the covariances).
After it, the only difference is the frozen gain, off by about ``rtol`` relative, so the
estimates agree with the reference to about 1e-13 relative to the data scale (tests: 1e-12).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from rs_estimator import kernels
from rs_estimator.filters import FilterState, KalmanFilter, RiskSensitiveFilter
from rs_estimator.kernels import (ExistenceError, posterior, predictor_admissible,
                                  risk_sensitive_cov)
from rs_estimator.model import LinearGaussianModel, ModelError, as_matrix, as_record

DEFAULT_RTOL = 1e-14


def _converged(new: np.ndarray, old: np.ndarray, rtol: float) -> bool:
    scale = float(np.max(np.abs(new)))
    return float(np.max(np.abs(new - old))) <= rtol * scale


# -- the gain sequence ------------------------------------------------------------------------

@dataclass(frozen=True)
class GainSequence:
    """The data-independent part of the filter from one prior: (2.15) iterated to convergence.

    Arrays are indexed by the step k = 0..n-1 (n = ``K.shape[0]``); for k >= n - 1 the last
    entry holds (``steady`` True: converged at k = n - 1; False: the recursion was stopped at
    ``max_steps`` and the caller must not run past it). ``error`` is the
    :class:`ExistenceError` the reference raises at step ``n`` (None if admissible).
    """

    K: np.ndarray          # (n, N, P) gain K_k
    F: np.ndarray          # (n, N, N) (I - K_k C) A  (k = 0: I - K_0 C)
    Sigma: np.ndarray      # (n, N, N) posterior covariance Σ_k
    P_pred: np.ndarray     # (n, N, N) a-priori covariance R_k (KF: P_k|k-1)
    P_prop: np.ndarray     # (n, N, N) what (2.15) propagates, (Σ_k^-1 - θQ)^-1
    S: np.ndarray          # (n, P, P) innovation covariance
    steady: bool
    error: Optional[ExistenceError] = None

    @property
    def n(self) -> int:
        return self.K.shape[0]

    def covers(self, T: int) -> bool:
        return self.steady or T <= self.n


def _riccati(model, theta, Q_chol, P0, rtol, max_steps):
    """(2.15) from P0 with the step's own kernels (time update, posterior, Woodbury
    propagation), until R_k stops changing (relative ``rtol``), ``max_steps``, or Theorem 1
    fails at some step (the reference's ExistenceError is kept in ``error``)."""
    A, C, DDt, BBt = model.A, model.C, model.DDt, model.BBt
    n, p = model.n_states, model.n_outputs
    Ks, Sig, Pp, Pr, Ss = [], [], [], [], []
    P_pred = np.array(P0, dtype=float)
    error = None
    steady = False
    for k in range(max_steps):
        K, Sigma, S = posterior(P_pred, C, DDt)
        try:
            P_prop = risk_sensitive_cov(Sigma, theta, Q_chol, k)
        except ExistenceError as exc:
            error = exc
            break
        Ks.append(K)
        Sig.append(Sigma)
        Pp.append(P_pred)
        Pr.append(P_prop)
        Ss.append(S)
        if k >= 1 and _converged(P_pred, Pp[-2], rtol):
            steady = True
            break
        P_pred = kernels.time_update(P_prop, A, BBt)

    def stack(v, shape):
        return np.array(v) if v else np.empty((0,) + shape)
    K = stack(Ks, (n, p))
    F = np.eye(n) - K @ C
    if F.shape[0] > 1:
        F[1:] = F[1:] @ A                                 # (I - K_k C) A; step 0 only updates
    return GainSequence(K=K, F=F, Sigma=stack(Sig, (n, n)), P_pred=stack(Pp, (n, n)),
                        P_prop=stack(Pr, (n, n)), S=stack(Ss, (p, p)), steady=steady,
                        error=error)


def _kf_scalar_output_riccati(model, P0, rtol, max_steps):
    """(2.15) at θ = 0 with one output, as one congruence per step.

    Update and propagation fold into R_k+1 = F R_k F' + d (AK)(AK)' + BB' with
    F = A (I - K c), d = DD': the Joseph form of posterior() multiplied out by A, so it
    keeps R positive semi-definite under round-off as the filter does, in about half the
    numpy calls (the recursion is call-bound at these sizes). Only R_k is iterated; gains and
    posteriors come from the stack afterwards, vectorised over k, and convergence is tested
    a block of steps at a time, so the sequence ends where the step-by-step test would.
    """
    A, BBt = model.A, model.BBt
    c = model.C[0].copy()
    d = float(model.DDt[0, 0])
    n = model.n_states
    block = 16
    Rs = [np.array(P0, dtype=float)]
    R = Rs[0]
    steady = False
    end = min(max_steps, 1)
    checked = 1                      # R_1.. R_checked-1 have been tested against their previous
    while not steady and end < max_steps:
        end = min(max_steps, end + block)
        for k in range(len(Rs), end):
            g = R @ c
            AK = A @ g
            AK *= 1.0 / (d + c @ g)
            col = AK[:, None]
            F = A - col * c
            R = F @ R @ F.T
            R += (d * col) * AK
            R += BBt
            if not k & 7:
                # the congruence is symmetric only to rounding; keep the asymmetry at that
                R += R.T
                R *= 0.5
            Rs.append(R)
        block_R = kernels.sym(np.array(Rs[checked - 1:end]))    # tested as it is stored
        diff = np.abs(block_R[1:] - block_R[:-1]).max(axis=(1, 2))
        scale = np.abs(block_R[1:]).max(axis=(1, 2))
        hit = np.flatnonzero(diff <= rtol * scale)
        if hit.size:
            del Rs[checked + int(hit[0]) + 1:]
            steady = True
        checked = len(Rs)
    Pst = kernels.sym(np.array(Rs).reshape(-1, n, n))
    PCt = Pst @ c                                                    # (m, N)
    S = PCt @ c + d
    K = PCt / S[:, None]
    IKC = np.eye(n) - K[:, :, None] * c
    Sigma = IKC @ Pst @ IKC.transpose(0, 2, 1)
    Sigma += (d * K[:, :, None]) * K[:, None, :]
    Sigma = kernels.sym(Sigma)
    F = IKC.copy()
    F[1:] = IKC[1:] @ A                                  # (I - K_k C) A; step 0 only updates
    return GainSequence(K=K[:, :, None], F=F, Sigma=Sigma, P_pred=Pst, P_prop=Sigma,
                        S=S.reshape(-1, 1, 1), steady=steady)


_CACHE: 'OrderedDict[bytes, GainSequence]' = OrderedDict()
_CACHE_SIZE = 256


def gain_sequence(model: LinearGaussianModel, theta: float = 0.0, Q=None, P0=None,
                  rtol: float = DEFAULT_RTOL, max_steps: int = 100_000,
                  cache: bool = True) -> GainSequence:
    """The gain sequence of (2.14)-(2.15) from the prior covariance P0 (RS: R0), cached.

    Iterates (2.15) until the a-priori covariance changes by at most ``rtol`` relative
    between two steps (then the gain is steady), or ``max_steps``, or the existence condition
    of Theorem 1 fails (recorded in ``error``, raised by the users at that step).
    """
    n = model.n_states
    theta = float(theta)
    Q = np.eye(n) if Q is None else as_matrix('Q', Q, rows=n, cols=n)
    P0 = np.eye(n) if P0 is None else as_matrix('P0', P0, rows=n, cols=n)
    key = b''.join(np.ascontiguousarray(M, dtype=float).tobytes() for M in (
        model.A, model.BBt, model.C, model.DDt, Q, P0)) + np.array(
        [theta, rtol, max_steps, n, model.n_outputs], dtype=float).tobytes()
    if cache and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    if theta == 0.0 and model.n_outputs == 1 and n > 1:
        seq = _kf_scalar_output_riccati(model, P0, rtol, max_steps)
    else:
        seq = _riccati(model, theta, np.linalg.cholesky(Q), P0, rtol, max_steps)
    if cache:
        _CACHE[key] = seq
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return seq


def clear_cache():
    _CACHE.clear()


# -- linear recursions --------------------------------------------------------------------------

def _serial_recursion(Ft: np.ndarray, V: np.ndarray, x: np.ndarray,
                      out: np.ndarray) -> np.ndarray:
    """x_k = x_k-1 F_k' + V_k, one in-place product per step; Ft is F' (N, N) for every step
    or (T, N, N), one per step."""
    varying = Ft.ndim == 3
    for k in range(V.shape[0]):
        o = out[k]
        np.matmul(x, Ft[k] if varying else Ft, out=o)
        o += V[k]
        x = o
    return out


def _blocks(T: int):
    """(block length L, number of blocks) of a blocked scan over T steps: L ~ √T."""
    L = int(math.ceil(math.sqrt(T)))
    return L, int(math.ceil(T / L))


def linear_recursion(F: np.ndarray, V: np.ndarray, x_prev: np.ndarray,
                     out: Optional[np.ndarray] = None) -> np.ndarray:
    """x_k = F x_k-1 + V_k for k = 0..T-1 from x_-1 = ``x_prev``; V time-major (T, R, N).

    Many records (R N² large): one time loop whose every step is one array operation over
    the records. Few records: a blocked scan -- the zero-state response of all √T blocks at
    once, then the block-boundary states serially, then F^j times each boundary state -- so
    the number of numpy calls grows like √T, not T.
    """
    T, R, N = V.shape
    if out is None:
        out = np.empty_like(V)
    if T == 0:
        return out
    if R >= 128 or T < 64:
        # In place, one or two array operations per step over the records.
        x = x_prev
        if N == 1:
            f = float(F[0, 0])
            for k in range(T):
                o = out[k]
                np.multiply(x, f, out=o)
                o += V[k]
                x = o
        else:
            _serial_recursion(np.ascontiguousarray(F.T), V, x, out)
        return out
    L, nb = _blocks(T)
    Vp = np.zeros((nb * L, R, N))
    Vp[:T] = V
    # (L, nb·R, N): step j of every block is one contiguous 2-D slab, one product per step
    Vb = np.ascontiguousarray(Vp.reshape(nb, L, R * N).transpose(1, 0, 2)).reshape(
        L, nb * R, N)
    Ft = np.ascontiguousarray(F.T)
    Z = np.empty_like(Vb)
    Z[0] = Vb[0]
    for j in range(1, L):
        np.matmul(Z[j - 1], Ft, out=Z[j])
        Z[j] += Vb[j]
    Zb = Z.reshape(L, nb, R, N)
    Fpow = np.zeros((L, N, N))                                       # F^(j+1)
    Fpow[0] = F
    for j in range(1, L):
        np.matmul(F, Fpow[j - 1], out=Fpow[j])
        if not np.abs(Fpow[j]).max() > 1e-200:
            # the rest would be subnormal (100x slower arithmetic) and is far below rounding
            Fpow[j] = 0.0
            break
    FLt = np.ascontiguousarray(Fpow[L - 1].T)
    starts = np.empty((nb, R, N))
    s = x_prev
    for b in range(nb):
        starts[b] = s
        s = s @ FLt + Zb[L - 1, b]
    # X[b, j, r, n] = Z[j, b, r, n] + Σ_m F^(j+1)[n, m] starts[b, r, m]
    # einsum's own loop: a BLAS call of this shape is slower (threads) at these sizes
    corr = np.einsum('brm,jnm->bjrn', starts, Fpow)                  # (nb, L, R, N)
    corr += Zb.transpose(1, 0, 2, 3)
    out[:] = corr.reshape(nb * L, R, N)[:T]
    return out


def varying_recursion(F: np.ndarray, V: np.ndarray, x_prev: np.ndarray,
                      out: Optional[np.ndarray] = None) -> np.ndarray:
    """x_k = F_k x_k-1 + V_k for k = 0..T-1 from x_-1 = ``x_prev``, with F (T, N, N) and V
    time-major (T, R, N): the transient steps of a gain sequence.

    Few records and many steps: blocked like :func:`linear_recursion`. Within each of ~√T
    blocks the zero-start response and the product of the block's F_k are built for all
    blocks at once, step by step; then the block starts are chained serially, so the number
    of numpy calls grows like √T. Otherwise one product per step.
    """
    T, R, N = V.shape
    if out is None:
        out = np.empty_like(V)
    if T < 64 or R >= 128:
        return _serial_recursion(np.ascontiguousarray(F.transpose(0, 2, 1)), V, x_prev, out)
    L, nb = _blocks(T)
    Fp = np.empty((nb * L, N, N))
    Fp[:T] = F
    Fp[T:] = np.eye(N)                       # padding steps carry the state unchanged
    Vp = np.zeros((nb * L, R, N))
    Vp[:T] = V
    FbT = Fp.reshape(nb, L, N, N).transpose(1, 0, 3, 2).copy()      # (L, nb, N, N): F_k'
    Vb = Vp.reshape(nb, L, R, N).transpose(1, 0, 2, 3)              # (L, nb, R, N)
    Z = np.empty((L, nb, R, N))              # response of each block from a zero start
    PhiT = np.empty((L, nb, N, N))           # (F_j ... F_0 of the block)'
    Z[0] = Vb[0]
    PhiT[0] = FbT[0]
    for j in range(1, L):
        np.matmul(Z[j - 1], FbT[j], out=Z[j])
        Z[j] += Vb[j]
        np.matmul(PhiT[j - 1], FbT[j], out=PhiT[j])
    starts = np.empty((nb, R, N))
    s = x_prev
    for b in range(nb):
        starts[b] = s
        s = s @ PhiT[L - 1, b] + Z[L - 1, b]
    # X[b, j] = starts[b] (F_j ... F_0)' + Z[j, b]
    X = np.einsum('brm,jbmn->bjrn', starts, PhiT)
    X += Z.transpose(1, 0, 2, 3)
    out[:] = X.reshape(nb * L, R, N)[:T]
    return out


def filter_time_major(model: LinearGaussianModel, Y: np.ndarray, seq: GainSequence,
                      x0: np.ndarray, U: Optional[np.ndarray] = None) -> np.ndarray:
    """Filtered estimates (T, R, N) of time-major records Y (T, R, P), from the prior mean x0
    (R, N), with the gain sequence ``seq``; U (T, R, U) holds u_k (U[k] drives step k+1)."""
    T, R, _ = Y.shape
    N = model.n_states
    if seq.error is not None and T > seq.n:
        raise seq.error
    if not seq.covers(T):
        raise ValueError(f'the gain sequence stops at {seq.n} steps (max_steps) without '
                         f'converging; T={T} needs more')
    use_u = U is not None and model.G is not None
    C = model.C
    eye = np.eye(N)
    n_tv = min(T, seq.n - 1 if seq.steady else seq.n)   # steps with their own gain
    X = np.empty((T, R, N))
    x = np.broadcast_to(np.asarray(x0, dtype=float), (R, N))
    if n_tv:
        # the data terms of every transient step in one call, then one product per step
        Kt = seq.K[:n_tv]
        Vt = Y[:n_tv] * Kt[:, None, :, 0] if Y.shape[-1] == 1 else np.matmul(
            Y[:n_tv], Kt.transpose(0, 2, 1))
        if use_u and n_tv > 1:
            Ht = (eye - Kt[1:] @ C) @ model.G                            # (n_tv-1, N, U)
            Vt[1:] += np.matmul(U[:n_tv - 1], Ht.transpose(0, 2, 1))
        varying_recursion(seq.F[:n_tv], Vt, np.ascontiguousarray(x, dtype=float),
                          out=X[:n_tv])
        x = X[n_tv - 1]
    if n_tv < T:
        K, F = seq.K[-1], seq.F[-1]
        Ys = Y[n_tv:]
        # one 2-D product (a stacked one over T would cost a call per step)
        V = Ys * K[0, 0] if K.shape == (1, 1) else (
            Ys.reshape(-1, Ys.shape[-1]) @ K.T).reshape(Ys.shape[:-1] + (N,))
        if use_u:
            H = (eye - K @ C) @ model.G
            Us = U[n_tv - 1:T - 1]
            V += (Us.reshape(-1, Us.shape[-1]) @ H.T).reshape(V.shape)
        linear_recursion(F, V, np.ascontiguousarray(x, dtype=float), out=X[n_tv:])
    return X


def filter_records(model: LinearGaussianModel, Y, theta: float = 0.0, Q=None, x0=None,
                   P0=None, U=None, rtol: float = DEFAULT_RTOL) -> np.ndarray:
    """Filtered estimates of (2.14) for a record Y (T, P) or records (R, T, P).

    Same result as ``RiskSensitiveFilter(model, theta, Q, x0, P0).filter(Y, U)`` (θ = 0: the
    KalmanFilter with P0) within the tolerance in the module docstring. U is (T, U) or
    (R, T, U) with U[k] = u_k. Returns (T, N) or (R, T, N). Raises :class:`ExistenceError`
    where the reference would.
    """
    Y = np.asarray(Y, dtype=float)
    single = Y.ndim <= 2
    if Y.ndim == 1:
        Y = Y.reshape(-1, 1)
    if single:
        Y = Y[None]
    R, T, P = Y.shape
    N = model.n_states
    if P != model.n_outputs:
        raise ValueError(f'Y has {P} outputs per sample, the model has P={model.n_outputs}')
    if not np.all(np.isfinite(Y)):
        raise ValueError('Y has non-finite entries')
    x0 = np.zeros(N) if x0 is None else np.asarray(x0, dtype=float)
    Ut = None
    if U is not None and model.G is not None:
        U = np.asarray(U, dtype=float)
        if U.ndim == 2 or (U.ndim == 1 and single):
            U = np.broadcast_to(U.reshape(T, -1), (R, T, model.n_inputs))
        Ut = U.transpose(1, 0, 2)
    seq = gain_sequence(model, theta, Q, P0, rtol=rtol, max_steps=max(T, 2))
    X = filter_time_major(model, Y.transpose(1, 0, 2), seq, x0.reshape(-1, N), Ut)
    X = X.transpose(1, 0, 2)
    return X[0] if single else X


def _predictor_records(model, X, Y, Gu_prev, seq: GainSequence, theta: float, Q_chol,
                       x0: np.ndarray) -> np.ndarray:
    """z_k of the reference step over a record (the prediction before G u_k is added).

    KF (θ = 0): z_k = A x̂_k. RS: the Banavar-Speyer recursion of Remark 3,
    z_k = A (I - M_k C)(z_k-1 + G u_k-1) + A M_k y_k, M_k = :func:`kernels.predictor_gain`,
    a linear recursion like (2.14)'s; where R_k+1^-1 - θQ >= 0 fails the reference restarts
    it from A x̂_k (``RiskSensitiveFilter._predictor``), and so does this.
    """
    A, C = model.A, model.C
    T, N = X.shape
    if theta == 0.0 or T == 0:
        return X @ A.T
    ok = predictor_admissible(seq.P_prop, A, model.BBt, theta, Q_chol)       # (n,) over the steps
    Mg = kernels.predictor_gain(seq.P_prop, C, model.DDt)             # (n, N, P)
    F = A @ (np.eye(N) - Mg @ C)
    Ky = A @ Mg
    idx = np.minimum(np.arange(T), seq.n - 1)
    V = np.einsum('kij,kj->ki', Ky[idx], Y)
    V[1:] += np.einsum('kij,kj->ki', F[idx[1:]], Gu_prev[1:])
    n_tv = min(T, seq.n - 1 if seq.steady else seq.n)
    Z = np.empty((T, N))
    if ok.all():
        varying_recursion(F[:n_tv], V[:n_tv, None, :], x0[None, :], out=Z[:n_tv, None, :])
        if n_tv < T:
            start = (Z[n_tv - 1] if n_tv else x0)[None, :]
            linear_recursion(F[-1], V[n_tv:, None, :], start, out=Z[n_tv:, None, :])
        return Z
    z = x0
    for k in range(T):
        i = idx[k]
        if k >= n_tv and not ok[i]:
            Z[k:] = X[k:] @ A.T          # the steady state restarts at every step
            break
        z = A @ X[k] if not ok[i] else F[i] @ (z if k == 0 else z + Gu_prev[k]) + Ky[i] @ Y[k]
        Z[k] = z
    return Z


def _record(model, Y, theta, Q, x0, P0, U, rtol):
    """What both record paths share: the validated record, the gain sequence, G u_k and x̂."""
    Y = as_record(Y, model.n_outputs, finite=True)
    T = Y.shape[0]
    N = model.n_states
    Q = np.eye(N) if Q is None else as_matrix('Q', Q, rows=N, cols=N)
    x0 = np.zeros(N) if x0 is None else np.asarray(x0, dtype=float).reshape(N)
    seq = gain_sequence(model, theta, Q, P0, rtol=rtol, max_steps=max(T, 2))
    Gu = np.zeros((T, N))
    Ut = None
    if U is not None and model.G is not None:
        U = np.asarray(U, dtype=float).reshape(T, -1)
        if U.shape[1] != model.n_inputs:
            raise ModelError(f'u has length {U.shape[1]}, G expects {model.n_inputs}')
        Gu = U @ model.G.T
        Ut = U[:, None, :]
    X = filter_time_major(model, Y[:, None, :], seq, x0[None, :], Ut)[:, 0, :]
    Gu_prev = np.concatenate([np.zeros((1, N)), Gu[:-1]])[:T]
    return Y, T, np.linalg.cholesky(Q), x0, seq, Gu, Gu_prev, X


def _last_state(model, theta, Q_chol, seq, X, z, x_pred, nu) -> FilterState:
    """The FilterState the reference step holds after the record's last step."""
    i = min(X.shape[0], seq.n) - 1
    ok = theta == 0.0 or predictor_admissible(seq.P_prop[i], model.A, model.BBt, theta, Q_chol)
    return FilterState(k=X.shape[0] - 1, x=X[-1].copy(), P=seq.Sigma[i].copy(),
                       P_prop=seq.P_prop[i].copy(), z=np.array(z, dtype=float),
                       x_pred=np.array(x_pred, dtype=float), P_pred=seq.P_pred[i].copy(),
                       innovation=np.array(nu, dtype=float), S=seq.S[i].copy(),
                       prediction_ok=bool(ok))


def run_record(model: LinearGaussianModel, Y, theta: float = 0.0, Q=None, x0=None, P0=None,
               U=None, rtol: float = DEFAULT_RTOL):
    """Every per-step quantity of ``KalmanFilter.run`` / ``RiskSensitiveFilter.run`` for one
    record Y (T, P), vectorised: the gain sequence once, then (2.14) and the predictor as
    linear recursions, innovations and NIS as array expressions of the same kernels.

    U (T, U) holds u_k (step k applies u_k-1, the prediction of step k uses u_k). Returns
    (FilterRun, the FilterState the reference holds after the last step; None for T = 0),
    equal to the step loop within the module's tolerance. Raises where the reference would
    (ValueError for a non-finite or misshapen Y, :class:`ExistenceError` at the step
    Theorem 1 fails).
    """
    from rs_estimator.filters import FilterRun
    Y, T, Q_chol, x0, seq, Gu, Gu_prev, X = _record(model, Y, theta, Q, x0, P0, U, rtol)
    idx = np.minimum(np.arange(T), seq.n - 1)
    x_pred = np.concatenate([x0[None, :], kernels.predict_mean(X[:-1], model.A, Gu[:-1])])[:T]
    nu = kernels.innovation(Y, model.C, x_pred)
    S = seq.S[idx]
    Z = _predictor_records(model, X, Y, Gu_prev, seq, float(theta), Q_chol, x0)
    run = FilterRun(x=X, P=seq.Sigma[idx], x_pred=x_pred, P_pred=seq.P_pred[idx],
                    innovation=nu, nis=np.atleast_1d(kernels.nis(nu, S)) if T else
                    np.empty(0), prediction=Z + Gu)
    last = _last_state(model, theta, Q_chol, seq, X, Z[-1], x_pred[-1], nu[-1]) if T else None
    return run, last


def filter_record(model: LinearGaussianModel, Y, theta: float = 0.0, Q=None, x0=None,
                  P0=None, U=None, rtol: float = DEFAULT_RTOL):
    """x̂ (T, N) of one record and the reference's last FilterState, as :func:`run_record`
    computes them, without the per-step covariances, innovations and NIS (``filter``)."""
    Y, T, Q_chol, x0, seq, Gu, Gu_prev, X = _record(model, Y, theta, Q, x0, P0, U, rtol)
    if not T:
        return X, None
    x_pred = x0 if T == 1 else kernels.predict_mean(X[-2], model.A, Gu[-2])
    nu = kernels.innovation(Y[-1], model.C, x_pred)
    z = model.A @ X[-1] if theta == 0.0 else _predictor_records(
        model, X, Y, Gu_prev, seq, float(theta), Q_chol, x0)[-1]
    return X, _last_state(model, theta, Q_chol, seq, X, z, x_pred, nu)


# -- one step at a time -------------------------------------------------------------------------

class FastStepper:
    """A drop-in for ``filt.step`` that is fast once the Riccati (2.15) has converged.

    ``FastStepper(filt)`` takes over the filter object ``filt`` (KalmanFilter or
    RiskSensitiveFilter) as its reference: while the Riccati moves, ``step`` *is*
    ``filt.step``; when two successive a-priori covariances agree to ``rtol`` it freezes the
    gain and updates x̂ (and, for the RS filter, the Banavar-Speyer predictor z) with the
    fixed linear map. A predict-only step, ``set_model``, ``set_risk``, ``reset`` or setting
    ``state`` go back through the reference. ``state`` (and ``x``, ``P``, ``innovation``,
    ``nis``, ``prediction`` ...) have the reference filter's meaning.
    """

    def __init__(self, filt: KalmanFilter, rtol: float = DEFAULT_RTOL):
        if not isinstance(filt, KalmanFilter):
            raise TypeError(f'FastStepper needs a KalmanFilter or RiskSensitiveFilter, '
                            f'got {type(filt).__name__}')
        self._ref = filt
        self._rtol = float(rtol)
        self._is_rs = isinstance(filt, RiskSensitiveFilter)
        self._rs = False        # tracking the Banavar-Speyer predictor (θ > 0)
        self._leave_fast()

    # -- mode switching ----------------------------------------------------------------
    def _leave_fast(self):
        self._fast = False
        self._cached = self._cp = None
        self._scalar = False
        self.__dict__.pop('step_scalar', None)
        self._updates = 0       # measurement updates in a row under the current setup

    def _enter_fast(self, s: FilterState):
        m = self._ref.model
        N, P = m.n_states, m.n_outputs
        K, Sigma, S = posterior(s.P_pred, m.C, m.DDt)
        eye = np.eye(N)
        IKC = eye - K @ m.C
        F = IKC @ m.A
        H = None if m.G is None else IKC @ m.G
        self._ss = (Sigma, s.P_prop, s.P_pred, S)
        # At θ = 0 the reference's predictor is A x̂_k itself (bit-equal to the KF's).
        self._rs = self._is_rs and self._ref.theta != 0.0
        # Where the predictor's condition fails the reference restarts it from A x̂_k each
        # step, which is the θ = 0 path here.
        self._pred_ok = not self._rs or predictor_admissible(
            s.P_prop, m.A, m.BBt, self._ref.theta, np.linalg.cholesky(self._ref.Q))
        self._rs = self._rs and self._pred_ok
        Fz = Kz = Hz = None
        if self._rs:
            # Banavar-Speyer predictor (Remark 3): z_k = A(z_k-1 + Gu + M(y - C(z_k-1 + Gu))).
            Mg = kernels.predictor_gain(s.P_prop, m.C, m.DDt)
            Fz, Kz = m.A @ (eye - Mg @ m.C), m.A @ Mg
            Hz = None if m.G is None else Fz @ m.G
        self._entry = s          # materialised as-is until the first fast step
        self._cached = self._cp = None
        # What the reference derives from the fixed covariances, evaluated once as it does.
        self._S_inv = np.linalg.inv(S)
        self._s_scalar = float(S[0, 0]) if P == 1 else None
        self._P_next = self._ref.prediction_cov()     # the reference holds s right now
        self._margin_values = None
        self._k0 = self._k = s.k
        self._n_in = m.n_inputs
        self._scalar = N == 1 and P == 1 and self._n_in <= 1
        self._N, self._P = N, P
        if self._scalar:
            coef = (float(F[0, 0]), float(K[0, 0]), 0.0 if H is None else float(H[0, 0]))
            if self._rs:
                coef += (float(Fz[0, 0]), float(Kz[0, 0]), 0.0 if Hz is None else float(Hz[0, 0]))
            self._kernel, self._kernel_state = _scalar_kernel(
                coef, float(s.x[0]), float(s.z[0]), self._n_in > 0)
            self.step_scalar = self._kernel
        else:
            self._build_vector_map(m, F, K, H, Fz, Kz, Hz, s)
        # what a steady step's results are read with (_Steady.state)
        self._setup = (m, self._ss, self._pred_ok, self._rs, self._n_in, N,
                       None if self._scalar else self._offsets)
        self._fast = True

    def _build_vector_map(self, m, F, K, H, Fz, Kz, Hz, s: FilterState):
        """One matrix maps the stacked input [x̂_k-1; z_k-1; y_k; u_k-1] to everything a step
        reports, so that a step is one product and reading its results is slicing::

            [x̂_k; z_k; x̂_k|k-1; ν_k] = M [x̂_k-1; z_k-1; y_k; u_k-1]

        z_k is the reference's predictor before G u_k: A x̂_k for the KF (written as
        (A F) x̂_k-1 + (A K) y_k + (A H) u_k-1) or the Banavar-Speyer recursion.
        """
        N, P, n_in = self._N, self._P, self._n_in
        A, C, G = m.A, m.C, m.G
        if not self._rs:
            Fz, Kz, Hz = None, A @ K, None if H is None else A @ H
        o_xp, o_nu = 2 * N, 3 * N
        o_y = o_nu + P
        o_u = o_y + P
        width = o_u + n_in
        M = np.zeros((o_y, width))
        M[:N, :N], M[:N, o_y:o_u] = F, K
        if self._rs:
            M[N:o_xp, N:o_xp] = Fz
        else:
            M[N:o_xp, :N] = A @ F
        M[N:o_xp, o_y:o_u] = Kz
        M[o_xp:o_nu, :N] = A
        M[o_nu:o_y, :N] = -(C @ A)
        M[o_nu:o_y, o_y:o_u] = np.eye(P)
        if n_in:
            M[:N, o_u:] = H
            M[N:o_xp, o_u:] = Hz
            M[o_xp:o_nu, o_u:] = G
            M[o_nu:o_y, o_u:] = -(C @ G)
        self._M = M
        self._offsets = (o_xp, o_nu, o_y, o_u)
        self._ones = np.ones(P + n_in)      # one product sums y and u: finite or not
        # Two buffers: ``_out`` holds step k's results (and receives y_k+1, u_k), the step
        # writes step k+1's into ``_free``; a failed step leaves ``_out``'s results intact.
        self._out = np.zeros(width)
        self._out[:N] = s.x
        self._out[N:o_xp] = s.z
        self._free = np.zeros(width)
        self._yshape = (P,)

    def checkpoint(self):
        """The state now, for :meth:`restore`, kept as cheaply as it can be (the pipeline's
        history keeps one per step): the reference's FilterState, or while steady the step's
        own results (the kernel's floats, a copy of the product), from which a FilterState
        is built only when one is asked for."""
        if not self._fast:
            return self._ref.state
        if self._scalar:
            values = self._kernel_state()
            if values[5] == 0:
                return self._entry
            k = self._k0 + values[5]
            cached = self._cached
            if cached is not None and cached.k == k:
                return cached
            return _Steady(self._setup, k, values)
        if self._entry is not None:
            return self._entry
        if self._cached is not None:
            return self._cached
        cp = self._cp
        if cp is None:
            # one private copy per step, read-only: the step's estimate (readout) reads its
            # results from it too, and nobody can write into what the history keeps
            b = self._out[:self._offsets[2]].copy()
            b.flags.writeable = False
            cp = self._cp = _Steady(self._setup, self._k, b)
        return cp

    def readout(self, u=None) -> tuple:
        """What an estimate reads after a step, at once: (k, x̂_k, its covariance, ν_k, the
        prediction x̂_k+1|k with input ``u``, its covariance), as the accessors give them.
        While steady (vector map) the arrays are read-only views of the step's checkpoint,
        one copy of the product for all of them."""
        if self._fast and not self._scalar and self._entry is None and self._cached is None:
            cp = self.checkpoint()
            b, N = cp.values, self._N
            _, o_nu, o_y, _ = self._offsets
            z = b[N:2 * N]
            Gu = self._ref.model.input_term(u)
            return (cp.k, b[:N], self._ss[0], b[o_nu:o_y], z if Gu is None else z + Gu,
                    self._P_next)
        return self.k, self.x, self.P, self.innovation, self.prediction(u), \
            self.prediction_cov()

    def restore(self, checkpoint):
        """Back to the state :meth:`checkpoint` returned (through the reference, as setting
        ``state`` does)."""
        self.state = checkpoint.state() if checkpoint.__class__ is _Steady else checkpoint

    def _materialise(self) -> FilterState:
        """The FilterState the reference filter would hold now (built once per step)."""
        state = self.checkpoint()
        if state.__class__ is _Steady:
            state = self._cached = state.state()
        return state

    def _product(self, lo: int, hi: int) -> Optional[np.ndarray]:
        """A view of this step's outputs [lo:hi] in the product, or None where only the
        materialised state has them (not steady, the scalar kernel, no fast step since entry,
        or already materialised). Reading one result this way costs a slice, not a
        FilterState; the next steps overwrite the view, so what is handed out is a copy."""
        if not self._fast or self._scalar or self._entry is not None or \
                self._cached is not None:
            return None
        return self._out[lo:hi]

    def _sync(self) -> KalmanFilter:
        if self._fast:
            self._ref.state = self._materialise()
        return self._ref

    # -- the step ---------------------------------------------------------------------
    def step(self, y=None, u=None, rows=None) -> np.ndarray:
        """Incorporate y_k after u_k-1 (as ``KalmanFilter.step``); return x̂_k (N,).

        A partial step (``rows`` not None: only those rows of y_k) or a predict-only step
        (y None) changes the Riccati, so it is the reference's step, and the fixed gain is
        entered again only after two full updates in a row with equal R_k."""
        if self._fast and y is not None and rows is None:
            if self._scalar:
                return np.array((self._kernel(y, u),))
            return self._step_vector(y, u)
        ref = self._sync()
        updates = self._updates
        self._leave_fast()
        before = ref.state.P_pred
        x = ref.step(y, u, rows)
        if y is None or ref._rows(rows) is not None:
            return x
        self._updates = updates + 1
        s = ref.state
        # Two updates in a row under one setup with equal R_k: (2.15) is at its fixed point.
        if self._updates >= 2 and _converged(s.P_pred, before, self._rtol):
            self._enter_fast(s)
        return x

    def step_scalar(self, y, u=None) -> float:
        """The N = P = 1 step as float arithmetic, x̂_k = f x̂_k-1 + k y_k + h u_k-1; returns
        a float. (In the steady state this method is replaced by the kernel itself.)"""
        if self._fast and self._scalar:
            return self._kernel(y, u)
        return float(self.step(y, u)[0])

    def _step_vector(self, y, u):
        if y.__class__ is not np.ndarray or y.shape != self._yshape:
            y = np.asarray(y, dtype=float).reshape(-1)
            if y.shape[0] != self._P:
                raise ValueError(f'y has length {y.shape[0]}, the model has P={self._P}')
        _, _, o_y, o_u = self._offsets
        out = self._out
        out[o_y:o_u] = y
        if self._n_in:
            if u is None:
                out[o_u:] = 0.0
            else:
                ub = np.asarray(u, dtype=float).reshape(-1)
                if ub.shape[0] != self._n_in:
                    raise ModelError(f'u has length {ub.shape[0]}, G expects {self._n_in}')
                out[o_u:] = ub
        if not math.isfinite(self._ones @ out[o_y:]):
            raise ValueError(f'y or u has non-finite entries: y={np.asarray(y).tolist()}, '
                             f'u={None if u is None else np.asarray(u).tolist()}')
        free = self._free
        np.matmul(self._M, out, out=free[:o_y])
        self._free = out
        self._out = free
        self._k += 1
        self._entry = self._cached = self._cp = None
        return free[:self._N].copy()

    # -- the reference filter's interface ------------------------------------------------
    @property
    def reference(self) -> KalmanFilter:
        """The wrapped filter, synchronised to the current state."""
        return self._sync()

    @property
    def steady(self) -> bool:
        """True while the fixed-gain update is in use."""
        return self._fast

    # In the steady state these read the step's results (built once per step) and what was
    # derived from the fixed covariances on entry, without handing the step back.
    @property
    def k(self) -> int:
        if not self._fast:
            return self._ref.k
        return self._k0 + self._kernel_state()[5] if self._scalar else self._k

    @property
    def x(self) -> np.ndarray:
        if not self._fast:
            return self._ref.x
        if self._scalar:
            return np.array((self._kernel_state()[0],))     # the kernel's float, no state
        x = self._product(0, self._N)
        return self._materialise().x if x is None else x.copy()

    @property
    def state(self) -> FilterState:
        return self._materialise()

    @property
    def model(self) -> LinearGaussianModel:
        return self._ref.model

    @property
    def theta(self) -> float:
        return self._ref.theta

    @property
    def Q(self) -> np.ndarray:
        return self._ref.Q

    @property
    def P(self) -> np.ndarray:
        return self._ss[0] if self._fast else self._ref.P

    def _scalar_innovation(self) -> float:
        """ν_k of the scalar kernel's last step, from its floats: y_k - c (a x̂_k-1 + g u)."""
        m = self._ref.model
        _, _, xprev, y, u, _ = self._kernel_state()
        x_pred = float(m.A[0, 0]) * xprev
        if u is not None and self._n_in:
            x_pred += float(m.G[0, 0]) * u
        return y - float(m.C[0, 0]) * x_pred

    @property
    def innovation(self) -> Optional[np.ndarray]:
        if not self._fast:
            return self._ref.innovation
        if self._scalar:
            if self._kernel_state()[5] == 0:
                return self._entry.innovation
            return np.array((self._scalar_innovation(),))
        nu = self._product(*self._offsets[1:3])
        return self._materialise().innovation if nu is None else nu.copy()

    @property
    def prediction_ok(self) -> bool:
        return self._pred_ok if self._fast else self._ref.prediction_ok

    @property
    def nis(self) -> Optional[float]:
        """ν'S^-1ν with S^-1 of the fixed S (P = 1: ν(ν/s), as the reference's solve)."""
        if not self._fast:
            return self._ref.nis
        if self._scalar:
            if self._kernel_state()[5] == 0:
                return self._ref.nis        # the entry state is the reference's own
            nu = self._scalar_innovation()
            return float(nu * (nu / self._s_scalar))
        nu = self._product(*self._offsets[1:3])      # read here, not kept: no copy
        if nu is None:
            nu = self._materialise().innovation
        if self._s_scalar is not None:
            return float(nu[0] * (nu[0] / self._s_scalar))
        return float(nu @ (self._S_inv @ nu))

    def prediction(self, u=None) -> np.ndarray:
        if not self._fast:
            return self._ref.prediction(u)
        Gu = self._ref.model.input_term(u)
        if self._scalar and self._kernel_state()[5]:
            x, z_rs = self._kernel_state()[:2]
            # z_k: the Banavar-Speyer float of the kernel, or A x̂_k for the KF path
            z = np.array((z_rs if self._rs else float(self._ref.model.A[0, 0]) * x,))
            return z if Gu is None else z + Gu
        z = self._product(self._N, 2 * self._N)
        if z is None:
            z = self._materialise().z
        elif Gu is None:
            return z.copy()
        return z if Gu is None else z + Gu

    def prediction_cov(self) -> np.ndarray:
        return self._P_next if self._fast else self._ref.prediction_cov()

    @property
    def R(self) -> np.ndarray:
        """The a-priori covariance of the latest step (RS: R_k of (2.15); KF: P_k|k-1)."""
        return self._ss[2] if self._fast else self._ref.state.P_pred

    @property
    def is_risk_sensitive(self) -> bool:
        """Whether the wrapped filter is a RiskSensitiveFilter (it has θ, Q and margins)."""
        return self._is_rs

    def prediction_margin(self) -> float:
        """RS only: as ``RiskSensitiveFilter.prediction_margin`` (the reference computes it
        from its state, which has the fixed covariances when steady)."""
        return self._risk_reference().prediction_margin()

    def _risk_reference(self) -> RiskSensitiveFilter:
        if not self._is_rs:
            raise AttributeError('a Kalman filter has no existence margins (θ = 0)')
        return self._ref

    def _fixed_margins(self):
        # Whatever state the reference holds while steady (the entry one, or one synced
        # since) has the fixed Σ, so its margins are the steady ones: asked once.
        if self._margin_values is None:
            ref = self._ref
            self._margin_values = (ref.existence_margin(), ref.max_theta_now())
        return self._margin_values

    def margins(self) -> Tuple[float, float]:
        """RS only: (:meth:`existence_margin`, :meth:`max_theta_now`), in one call."""
        ref = self._risk_reference()
        return self._fixed_margins() if self._fast else \
            (ref.existence_margin(), ref.max_theta_now())

    def existence_margin(self) -> float:
        """RS only: as ``RiskSensitiveFilter.existence_margin`` (Σ is fixed when steady)."""
        return self.margins()[0]

    def max_theta_now(self) -> float:
        """RS only: the one-step bound of ``RiskSensitiveFilter.max_theta_now``."""
        return self.margins()[1]

    @state.setter
    def state(self, state: FilterState):
        self._ref.state = state
        self._leave_fast()

    def reset(self, x0=None, P0=None):
        self._ref.reset(x0, P0)
        self._leave_fast()

    def set_model(self, model: LinearGaussianModel):
        self._sync().set_model(model)
        self._leave_fast()

    def set_risk(self, theta=None, Q=None):
        self._sync().set_risk(theta, Q)
        self._leave_fast()

    def run(self, Y, U=None):
        """The reference ``run`` (vectorised, a FilterRun with every per-step quantity);
        ends, like it, at the record's last state."""
        self._leave_fast()
        return self._ref.run(Y, U)

    def filter(self, Y, U=None) -> np.ndarray:
        """x̂ (T, N) of a record, as the reference's ``filter``."""
        self._leave_fast()
        return self._ref.filter(Y, U)


class _Steady:
    """A steady step's state as the step left it: ``values`` (the scalar kernel's floats
    x̂_k, z_k, x̂_k-1, y_k, u_k-1, n, or a copy of the vector map's product up to ν_k) at step
    ``k``, with the ``setup`` of the steady phase (model, fixed covariances, predictor flags,
    offsets) to read them with."""

    __slots__ = ('setup', 'k', 'values')

    def __init__(self, setup: tuple, k: int, values):
        self.setup, self.k, self.values = setup, k, values

    def state(self) -> FilterState:
        """The FilterState the reference filter would hold at this step."""
        m, (Sigma, P_prop, P_pred, S), pred_ok, rs, n_in, N, offsets = self.setup
        if offsets is None:
            x, z, xprev, y, u, _ = self.values
            x = np.array([x])
            z = np.array([z]) if rs else m.A @ x
            x_pred = m.A @ np.array([xprev])
            if u is not None and n_in:
                x_pred = x_pred + m.G[:, 0] * u
            nu = np.array([y]) - m.C @ x_pred
        else:
            o_xp, o_nu, o_y, _ = offsets
            b = self.values         # private: the views below are never written
            x, z, x_pred, nu = b[:N], b[N:2 * N], b[o_xp:o_nu], b[o_nu:o_y]
        return FilterState(k=self.k, x=x, P=Sigma, P_prop=P_prop, z=z, x_pred=x_pred,
                           P_pred=P_pred, innovation=nu, S=S, prediction_ok=pred_ok)


def _u_scalar(u) -> float:
    u = np.asarray(u, dtype=float).reshape(-1)
    if u.shape[0] != 1:
        raise ModelError(f'u has length {u.shape[0]}, G expects 1')
    return float(u[0])


def _y_scalar(y) -> float:
    y = np.asarray(y, dtype=float).reshape(-1)
    if y.shape[0] != 1:
        raise ValueError(f'y has length {y.shape[0]}, the model has P=1')
    return float(y[0])


def _scalar_kernel(coef, x0: float, z0: float, has_input: bool):
    """The steady N = P = 1 step as a closure over floats (no attribute look-ups), and a
    function returning its state (x̂_k, z_k, x̂_k-1, y_k, u_k-1, steps taken)."""
    x, z, xprev, ylast, ulast, n = x0, z0, x0, 0.0, None, 0
    ndarray, one = np.ndarray, (1,)
    if len(coef) == 3:
        f, kk, h = coef

        def step(y, u=None):
            nonlocal x, xprev, ylast, ulast, n
            if y.__class__ is not float:
                y = float(y[0]) if y.__class__ is ndarray and y.shape == one else _y_scalar(y)
            xn = f * x + kk * y
            if u is not None and has_input:
                if u.__class__ is not float:
                    u = _u_scalar(u)
                xn += h * u
            if xn - xn != 0.0:
                raise ValueError(f'y has non-finite entries: {[y]}')
            xprev, x, ylast, ulast = x, xn, y, u
            n += 1
            return xn
    else:
        f, kk, h, fz, kz, hz = coef

        def step(y, u=None):
            nonlocal x, z, xprev, ylast, ulast, n
            if y.__class__ is not float:
                y = float(y[0]) if y.__class__ is ndarray and y.shape == one else _y_scalar(y)
            xn = f * x + kk * y
            zn = fz * z + kz * y
            if u is not None and has_input:
                if u.__class__ is not float:
                    u = _u_scalar(u)
                xn += h * u
                zn += hz * u
            if xn - xn != 0.0:
                raise ValueError(f'y has non-finite entries: {[y]}')
            xprev, x, z, ylast, ulast = x, xn, zn, y, u
            n += 1
            return xn

    def state():
        return x, z, xprev, ylast, ulast, n

    return step, state
