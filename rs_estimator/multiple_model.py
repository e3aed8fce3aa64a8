"""A Bayesian multiple-model rival over the same set 𝒜 (Section 2.1.1): a bank of Kalman
filters, one per model of the ModelSet, weighted by the posterior model probabilities.

Each model i's Kalman filter (2.4) runs on the data; after y_k its innovation ν_i,k and
innovation covariance S_i,k give the likelihood N(ν_i,k; 0, S_i,k), and

    μ_i,k ∝ μ_i,k-1 N(ν_i,k; 0, S_i,k)                     (Bayes; μ_i,-1 = P_𝒜 prior)
    x̂_k = Σ_i μ_i,k x̂_i,k,   P_k = Σ_i μ_i,k (P_i,k + (x̂_i,k - x̂_k)(x̂_i,k - x̂_k)')

the MMSE estimate when the plant is one (unknown, fixed) model of 𝒜. With a switching matrix
Π (Π_ij = P(model j at k | model i at k-1), rows sum to 1) it is the IMM filter (Blom &
Bar-Shalom): before each step the filters restart from the mixed priors
x̂⁰_j = Σ_i μ_i|j x̂_i, P⁰_j = Σ_i μ_i|j (P_i + (x̂_i - x̂⁰_j)(...)'), μ_i|j = Π_ij μ_i / c_j,
c_j = Σ_i Π_ij μ_i, which is what a plant whose A can jump (the damage scenario) needs: the
static bank's probabilities of a model fall to 0 and never come back.

The filter equations are the kernels' (:mod:`rs_estimator.kernels`), not a copy:
:class:`MultipleModelFilter` holds one :class:`rs_estimator.filters.KalmanFilter` per model;
:func:`batch_mm_filter` runs the same kernels over runs × models at once (in the contract
test, test_contract.py). :func:`mm_sweep` scores it on the Monte Carlo engine's records
(:func:`rs_estimator.montecarlo.simulate_runs`, the records :func:`run_sweep` filters), so
W(φ) (2.5) of the bank sits beside the KF's and the RS filter's on the same noise.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from typing import NamedTuple, Optional, Sequence

import numpy as np

from rs_estimator import kernels
from rs_estimator.errors import RsEstimatorError
from rs_estimator.filters import FilterState, KalmanFilter
from rs_estimator.model import LinearGaussianModel, ModelError, ModelSet

_LOG2PI = math.log(2.0 * math.pi)


class MultipleModelError(RsEstimatorError, ValueError):
    """A bad bank: inconsistent models, a switching matrix that is not stochastic."""


def check_switching(switching, m: int) -> Optional[np.ndarray]:
    """Π as an (M, M) row-stochastic matrix, or None (the static bank)."""
    if switching is None:
        return None
    Pi = np.asarray(switching, dtype=float)
    if Pi.shape != (m, m):
        raise MultipleModelError(f'switching matrix has shape {Pi.shape}, expected {(m, m)}')
    if not np.all(np.isfinite(Pi)) or np.any(Pi < 0) or np.any(
            np.abs(Pi.sum(axis=1) - 1.0) > 1e-9):
        raise MultipleModelError(f'switching matrix must be non-negative with rows summing to '
                                 f'1, got {Pi.tolist()}')
    return Pi


def _log_likelihood(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """log N(ν; 0, S) over stacks: -(ν'S^-1ν + log det S + P log 2π) / 2."""
    _, logdet = np.linalg.slogdet(S)
    return -0.5 * (kernels.nis(nu, S) + logdet + nu.shape[-1] * _LOG2PI)


def _normalise(log_mu: np.ndarray) -> np.ndarray:
    top = np.max(log_mu, axis=-1, keepdims=True)
    w = np.exp(log_mu - top)
    return w / np.sum(w, axis=-1, keepdims=True)


def _combine(mu, x, P):
    """Σ μ_i x̂_i and Σ μ_i (P_i + d_i d_i') over the model axis (-2 of x, -3 of P)."""
    xc = np.einsum('...i,...in->...n', mu, x)
    d = x - xc[..., None, :]
    Pc = np.einsum('...i,...inm->...nm', mu, P + d[..., :, None] * d[..., None, :])
    return xc, kernels.sym(Pc)


def _mix(mu, Pi, x, P):
    """IMM mixing: (c, mixed x⁰ (.., M, N), P⁰ (.., M, N, N))."""
    c = mu @ Pi                                              # (..., M) predicted μ
    with np.errstate(invalid='ignore', divide='ignore'):
        w = mu[..., :, None] * Pi / c[..., None, :]          # μ_i|j (..., i, j)
    w = np.where(c[..., None, :] > 0.0, w, 0.0)
    x0 = np.einsum('...ij,...in->...jn', w, x)
    d = x[..., :, None, :] - x0[..., None, :, :]              # (..., i, j, N)
    P0 = np.einsum('...ij,...ijnm->...jnm', w,
                   P[..., :, None, :, :] + d[..., :, None] * d[..., None, :])
    return c, x0, kernels.sym(P0)


@dataclass(frozen=True)
class MMRun:
    """A batch run: combined estimate, its covariance and the model probabilities per step."""

    x: np.ndarray              # (T, N)
    P: np.ndarray              # (T, N, N)
    probabilities: np.ndarray  # (T, M)


class MMState(NamedTuple):
    """Everything the bank carries between steps (what a snapshot restores): the filters'
    states, μ_k, the combined x̂_k, P_k and the mixture innovation of the latest step."""

    k: int
    x: np.ndarray
    P: np.ndarray
    mu: np.ndarray
    states: tuple
    innovation: Optional[np.ndarray] = None
    S: Optional[np.ndarray] = None


class MultipleModelFilter:
    """The bank over ``models`` (a ModelSet: models and prior probabilities), optionally IMM
    with ``switching`` Π. ``x0``/``P0``: every filter's prior. ``step(y, u, rows)`` as the
    filters' (u = u_k-1; ``step(None, u)`` predicts only and leaves μ unchanged but for the
    mixing; ``rows``: y holds only those rows of y_k, each filter updates with C[rows] and the
    likelihood is that of those rows); atomic: a bad y raises ValueError and changes nothing.

    ``innovation``/``S``/``nis``: the moment-matched mixture of the filters' one-step output
    predictions under the weights before the update, ν̄ = Σ μ⁻_i ν_i, S̄ = Σ μ⁻_i (S_i +
    (ν_i - ν̄)(ν_i - ν̄)'), NIS = ν̄'S̄⁻¹ν̄ (for equal filters: the filter's own NIS).
    ``prediction(u)``/``prediction_cov()``: the same mixture of x̂_i,k+1|k (after IMM
    mixing with the predicted weights μΠ)."""

    theta = 0.0          # a bank of Kalman filters (the pipeline reads a filter's θ)

    def __init__(self, models: ModelSet, x0=None, P0=None, switching=None):
        if isinstance(models, LinearGaussianModel):
            models = ModelSet([models])
        if not isinstance(models, ModelSet):
            raise MultipleModelError(f'models must be a ModelSet, got {type(models).__name__}')
        self.models = models
        self.switching = check_switching(switching, len(models))
        self._filters = [KalmanFilter(m, x0=x0, P0=P0) for m in models.models]
        self._pred_cache = None
        self.reset()

    def reset(self):
        for f in self._filters:
            f.reset()
        self._restart_mixture()

    def _restart_mixture(self):
        """μ from the prior and the mixture of the filters' states as they are now."""
        self._mu = np.array(self.models.probabilities, dtype=float)
        self._x, self._P = _combine(self._mu, np.stack([f.x for f in self._filters]),
                                    np.stack([f.P for f in self._filters]))
        self._nu = self._S = None

    @property
    def filters(self):
        return tuple(self._filters)

    @property
    def probabilities(self) -> np.ndarray:
        """Posterior model probabilities μ_k (the prior before the first step)."""
        return self._mu.copy()

    @property
    def x(self) -> np.ndarray:
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        return self._P.copy()

    @property
    def k(self) -> int:
        return self._filters[0].k

    @property
    def innovation(self) -> Optional[np.ndarray]:
        return self._nu

    @property
    def nis(self) -> Optional[float]:
        if self._nu is None:
            return None
        return float(kernels.nis(self._nu, self._S))

    @property
    def state(self) -> MMState:
        return MMState(self.k, self._x, self._P, self._mu,
                       tuple(f.state for f in self._filters), self._nu, self._S)

    @state.setter
    def state(self, s: MMState):
        for f, fs in zip(self._filters, s.states):
            f.state = fs
        self._mu, self._x, self._P, self._nu, self._S = s.mu, s.x, s.P, s.innovation, s.S

    def checkpoint(self) -> MMState:
        """The state now, for :meth:`restore` (the pipeline's history: as a FastStepper's)."""
        return self.state

    def restore(self, checkpoint: MMState):
        self.state = checkpoint

    def readout(self, u=None) -> tuple:
        """(k, x̂_k, P_k, ν_k, prediction with ``u``, its covariance): as a FastStepper's."""
        return self.k, self.x, self.P, self.innovation, self.prediction(u), \
            self.prediction_cov()

    def set_models(self, models: Sequence[LinearGaussianModel]):
        """Swap the bank's models (same N, P) and keep every filter's estimate and μ."""
        models = tuple(models)
        if len(models) != len(self._filters):
            raise MultipleModelError(f'{len(models)} models for a bank of '
                                     f'{len(self._filters)}')
        for f, m in zip(self._filters, models):
            f.set_model(m)
        self._pred_cache = None
        self.models = ModelSet(models, probabilities=self.models.probabilities,
                               names=self.models.names)

    def start_from(self, s: FilterState):
        """Every filter from one estimate (x̂_k, Σ_k at step k, e.g. the KF's or the RS
        filter's when the bank is switched to), μ from the prior: one estimate carries no
        evidence between the models. Before the first step (k < 0): :meth:`reset`."""
        if s.k < 0:
            self.reset()
            return
        for f in self._filters:
            f.state = FilterState(k=s.k, x=s.x, P=s.P, P_prop=s.P, z=f.model.A @ s.x,
                                  x_pred=s.x_pred, P_pred=s.P_pred)
        self._restart_mixture()

    def combined_state(self) -> FilterState:
        """x̂_k, P_k (the mixture) as one filter's state: what a KF or RS filter switched to
        from the bank starts from."""
        fs = [f.state for f in self._filters]
        x_pred, P_pred = _combine(self._mu, np.stack([s.x_pred for s in fs]),
                                  np.stack([s.P_pred for s in fs]))
        return FilterState(k=self.k, x=self._x, P=self._P, P_prop=self._P,
                           z=self.prediction(), x_pred=x_pred, P_pred=P_pred)

    def _predicted(self):
        """(weights, x̂_i,k+1|k before G u_k, P_i,k+1|k): after IMM mixing with μΠ, else
        with μ_k; computed once per state (the pipeline asks for both moments each step)."""
        state = (self._mu, self._filters[0].state)
        cached = self._pred_cache
        if cached is not None and cached[0][0] is state[0] and cached[0][1] is state[1]:
            return cached[1]
        filters = self._filters
        if self.switching is None or self.k < 0:
            out = (self._mu, np.stack([f.prediction(None) for f in filters]),
                   np.stack([f.prediction_cov() for f in filters]))
        else:
            c, x0, P0 = _mix(self._mu, self.switching, np.stack([f.x for f in filters]),
                             np.stack([f.P for f in filters]))
            out = (c, np.stack([f.model.A @ xj for f, xj in zip(filters, x0)]),
                   np.stack([kernels.time_update(Pj, f.model.A, f.model.BBt)
                             for f, Pj in zip(filters, P0)]))
        self._pred_cache = (state, out)
        return out

    def prediction(self, u=None) -> np.ndarray:
        """x̂_k+1|k of the mixture given u_k: Σ_j c_j (A_j x̂⁰_j + G_j u_k)."""
        c, xp, _ = self._predicted()
        if u is not None:
            Gu = [f.model.input_term(u) for f in self._filters]
            if Gu[0] is not None:
                xp = xp + np.stack(Gu)
        return np.einsum('i,in->n', c, xp)

    def prediction_cov(self) -> np.ndarray:
        """The covariance of the mixture's one-step prediction (moment-matched)."""
        c, xp, Pp = self._predicted()
        return _combine(c, xp, Pp)[1]

    def step(self, y=None, u=None, rows=None) -> np.ndarray:
        filters = self._filters
        states = [f.state for f in filters]
        mu = self._mu
        try:
            if self.switching is not None and states[0].k >= 0:
                mu, x0, P0 = _mix(mu, self.switching, np.stack([s.x for s in states]),
                                  np.stack([s.P for s in states]))
                for f, s, xj, Pj in zip(filters, states, x0, P0):
                    f.state = replace(s, x=xj, P=Pj, P_prop=Pj, z=f.model.A @ xj)
            for f in filters:
                f.step(y, u, rows)
        except Exception:
            for f, s in zip(filters, states):          # atomic: every filter back
                f.state = s
            raise
        nu_bar = S_bar = None
        if y is not None:
            nus = np.stack([f.innovation for f in filters])
            Ss = np.stack([f.state.S for f in filters])
            ll = np.array([_log_likelihood(f.innovation, f.state.S) for f in filters])
            nu_bar, S_bar = _combine(mu, nus, Ss)          # the weights before the update
            with np.errstate(divide='ignore'):
                mu = _normalise(np.log(mu) + ll)
        self._mu = mu
        self._nu, self._S = nu_bar, S_bar
        self._x, self._P = _combine(mu, np.stack([f.x for f in filters]),
                                    np.stack([f.P for f in filters]))
        return self.x

    def __copy__(self):
        """An independent bank in the same state (a filter's step never edits its state in
        place, so the states are shared, not copied)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new._filters = [copy.copy(f) for f in self._filters]
        return new

    def filter(self, Y, U=None) -> MMRun:
        """Reset, then :meth:`step` over Y (T, P); U[k] = u_k."""
        Y = np.asarray(Y, dtype=float)
        if Y.ndim == 1:
            Y = Y.reshape(-1, 1)
        self.reset()
        T = Y.shape[0]
        n = self.models.models[0].n_states
        X, P = np.empty((T, n)), np.empty((T, n, n))
        MU = np.empty((T, len(self.models)))
        for k in range(T):
            X[k] = self.step(Y[k], None if U is None or k == 0 else U[k - 1])
            P[k], MU[k] = self._P, self._mu
        return MMRun(x=X, P=P, probabilities=MU)


class ModelBank(MultipleModelFilter):
    """The bank as the estimator pipeline's filter (``filter.mode: mm``): bank model i is the
    pipeline's model with the fields ``overrides[i]`` (``mm.models.<name>.*``) over it, so a
    run-time change of ``model.*`` reaches every field a bank model does not set itself.
    ``reference`` is the bank itself (the pipeline's prediction copies it)."""

    def __init__(self, base: LinearGaussianModel, overrides: Sequence[dict], prior,
                 names: Sequence[str], x0=None, P0=None, switching=None):
        self._base = base
        self._overrides = tuple(dict(o) for o in overrides)
        models = [base.replace(**o) if o else base for o in self._overrides]
        super().__init__(ModelSet(models, probabilities=prior, names=tuple(names)), x0=x0,
                         P0=P0, switching=switching)

    @property
    def model(self) -> LinearGaussianModel:
        """The pipeline's model the bank is built over."""
        return self._base

    @property
    def reference(self) -> 'ModelBank':
        return self

    def set_model(self, base: LinearGaussianModel):
        if base is self._base:
            return
        self.set_models([base.replace(**o) if o else base for o in self._overrides])
        self._base = base

    def mean_model(self):
        """(Σ μ_i A_i, Σ μ_i C_i): the posterior mean of A and C over the bank."""
        stacks = self.__dict__.get('_stacks')
        if stacks is None or stacks[0] is not self.models:
            ms = self.models.models
            stacks = self._stacks = (self.models, np.stack([m.A for m in ms]),
                                     np.stack([m.C for m in ms]))
        return (np.einsum('i,inm->nm', self._mu, stacks[1]),
                np.einsum('i,inm->nm', self._mu, stacks[2]))


def _stack(models: Sequence[LinearGaussianModel]):
    G = [m.G for m in models]
    if any(g is None for g in G) and not all(g is None for g in G):
        raise ModelError('either every model of the bank has G or none has')
    return (np.stack([m.A for m in models]), np.stack([m.BBt for m in models]),
            np.stack([m.C for m in models]), np.stack([m.DDt for m in models]),
            None if G[0] is None else np.stack(G))


def batch_mm_filter(models: ModelSet, Y, U=None, x0=None, P0=None, switching=None):
    """:class:`MultipleModelFilter` over records Y (R, T, P) at once (the kernels over runs ×
    models): returns (x̂ (R, T, N), P (R, T, N, N), μ (R, T, M)). U (R, T, n_u) or (T, n_u)."""
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 3:
        raise ValueError(f'Y must be (R, T, P), got shape {Y.shape}')
    if not np.all(np.isfinite(Y)):
        raise ValueError('batch_mm_filter: Y has non-finite entries')
    if isinstance(models, LinearGaussianModel):
        models = ModelSet([models])
    Pi = check_switching(switching, len(models))
    A, BBt, C, DDt, G = _stack(models.models)
    R, T, _ = Y.shape
    M, n = A.shape[0], A.shape[-1]
    x = np.broadcast_to(np.zeros(n) if x0 is None else np.asarray(x0, float).reshape(n),
                        (R, M, n)).copy()
    P = np.broadcast_to(np.eye(n) if P0 is None else np.asarray(P0, float).reshape(n, n),
                        (R, M, n, n)).copy()
    mu = np.broadcast_to(np.asarray(models.probabilities, float), (R, M)).copy()
    if U is not None:
        U = np.asarray(U, dtype=float)
        U = np.broadcast_to(U, (R,) + U.shape[-2:])
    X = np.empty((R, T, n))
    PX = np.empty((R, T, n, n))
    MU = np.empty((R, T, M))
    for k in range(T):
        if k > 0:
            if Pi is not None:
                mu, x, P = _mix(mu, Pi, x, P)
            Gu = None if U is None else (G @ U[:, None, k - 1, :, None])[..., 0]
            x_pred = kernels.predict_mean(x, A, Gu)
            P_pred = kernels.time_update(P, A, BBt)
        else:
            x_pred, P_pred = x, P
        K, Sigma, S = kernels.posterior(P_pred, C, DDt)
        nu = kernels.innovation(Y[:, None, k, :], C, x_pred)
        x = kernels.update_mean(x_pred, K, nu)
        P = Sigma
        with np.errstate(divide='ignore'):
            mu = _normalise(np.log(mu) + _log_likelihood(nu, S))
        X[:, k], PX[:, k] = _combine(mu, x, P)
        MU[:, k] = mu
    return X, PX, MU


@dataclass(frozen=True)
class MMSweep:
    """W^m (2.7) of the bank per (true model, seed), W(φ) (2.5) with the set's priors, and the
    mean final probability of each bank model per true model."""

    wm: np.ndarray                 # (M_true, S)
    probabilities: np.ndarray      # P_𝒜 of the true set
    final_mu: np.ndarray           # (M_true, M_bank) mean μ_T over seeds
    anees: np.ndarray              # (M_true,) NEES with the bank's own P, over k and seeds

    def expected_cost(self):
        """W(φ) and its standard error over seeds (per seed Σ_α P_α W^m_α)."""
        w = self.probabilities @ self.wm
        return float(w.mean()), float(w.std(ddof=1) / math.sqrt(w.size)) if w.size > 1 \
            else 0.0


@dataclass(frozen=True)
class _MMSpec:
    bank: ModelSet
    plants: tuple
    schedule: bool
    T: int
    x0: Optional[np.ndarray]
    prior: Optional[tuple]
    filter_x0: Optional[np.ndarray]
    filter_P0: Optional[np.ndarray]
    switching: Optional[np.ndarray]


def _mm_chunk(spec: _MMSpec, item):
    """One true model × one range of seeds: (W^m per run, Σ μ_T, Σ mean NEES)."""
    from rs_estimator.montecarlo import simulate_runs
    from rs_estimator.plant import simulate
    a, part = item
    plant, T = spec.plants[a], spec.T
    if spec.schedule:
        sims = [simulate(plant, T + 1, seed=s, x0=spec.x0) for s in part]
        Xt, Y = np.stack([s.x for s in sims]), np.stack([s.y for s in sims])
    else:
        Xs, Ys = simulate_runs(plant, T + 1, part, x0=spec.x0, prior=spec.prior)
        Xt, Y = np.swapaxes(Xs, 0, 1), np.swapaxes(Ys, 0, 1)
    X, P, MU = batch_mm_filter(spec.bank, Y, x0=spec.filter_x0, P0=spec.filter_P0,
                               switching=spec.switching)
    e = Xt[:, 1:] - X[:, 1:]
    wm = np.mean(np.sum(e * e, axis=-1), axis=-1)
    nees = np.einsum('rkn,rkn->rk', e, np.linalg.solve(P[:, 1:], e[..., None])[..., 0])
    return wm, MU[:, -1].sum(axis=0), float(nees.mean(axis=1).sum())


def mm_sweep(bank: ModelSet, true_models, seeds: Sequence[int], T: int, x0=None,
             prior=None, filter_x0=None, filter_P0=None, switching=None,
             chunk_runs: int = 512, schedule=None, executor=None,
             progress=None) -> MMSweep:
    """The bank on the Monte Carlo engine's records: seeds × true models of ``true_models``
    (a ModelSet, or a list of plant Schedules with ``schedule=True``), T + 1 samples each, W^m
    over k = 1..T. For one model, run_sweep's records bit for bit when N = 1 (the same
    :func:`simulate_runs`), so the numbers pair with run_sweep's seed by seed. Chunks of
    ``chunk_runs`` seeds × one true model run on ``executor`` (default in process,
    :mod:`rs_estimator.executor`); every operation is per run, so the result does not
    depend on the chunks or where they ran. ``progress(done, total)`` is called per completed
    chunk; chunks that raise are :class:`rs_estimator.executor.ChunkError` naming their seeds
    and true model, raised once every chunk was tried."""
    from rs_estimator.executor import ChunkError, InProcessExecutor
    seeds = list(seeds)
    truths = true_models if schedule else (
        true_models if isinstance(true_models, ModelSet) else ModelSet([true_models]))
    plants = tuple(truths) if schedule else tuple(truths.models)
    probs = (np.full(len(plants), 1.0 / len(plants)) if schedule
             else np.asarray(truths.probabilities, float))
    spec = _MMSpec(bank=bank, plants=plants, schedule=bool(schedule), T=int(T), x0=x0,
                   prior=prior, filter_x0=filter_x0, filter_P0=filter_P0,
                   switching=check_switching(switching, len(bank)))
    items = [(a, seeds[lo:lo + chunk_runs]) for a in range(len(plants))
             for lo in range(0, len(seeds), chunk_runs)]
    executor = InProcessExecutor() if executor is None else executor
    wm = np.empty((len(plants), len(seeds)))
    mu_T = np.zeros((len(plants), len(bank)))
    anees = np.zeros(len(plants))
    parts, failures = {}, []
    for done, (i, res, exc) in enumerate(executor.map_unordered(_mm_chunk, items,
                                                                shared=spec), 1):
        if exc is not None:
            a, part = items[i]
            failures.append((i, f'seeds {part[0]}..{part[-1]} of true model {a}', exc))
        else:
            parts[i] = res
        if progress is not None:
            progress(done, len(items))
    if failures:                            # every chunk was tried; all failures named
        failures.sort(key=lambda f: f[0])
        raise ChunkError([f[1:] for f in failures], len(items), what='mm_sweep chunks')
    at = {}
    for i, (a, part) in enumerate(items):       # in item order: sums independent of timing
        w, mu, ne = parts[i]
        lo = at.get(a, 0)
        wm[a, lo:lo + len(part)] = w
        at[a] = lo + len(part)
        mu_T[a] += mu
        anees[a] += ne
    return MMSweep(wm=wm, probabilities=probs, final_mu=mu_T / len(seeds),
                   anees=anees / len(seeds))


__all__ = ['MMRun', 'MMSweep', 'MultipleModelError', 'MultipleModelFilter', 'batch_mm_filter',
           'check_switching', 'mm_sweep']
