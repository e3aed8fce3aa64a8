"""Batched Monte Carlo: W^m (2.7), W(φ) (2.5) and output error over seeds × models × θ.

A sweep filters every run of a chunk of seeds at once. The Riccati recursion (2.15) depends
only on the assumed model, θ, Q and the prior, so each (assumed model, θ) pair has one gain
sequence (:func:`rs_estimator.fast.gain_sequence`) shared by all seeds and true models, and
the state recursion (2.14) runs on (runs, N) arrays, one array operation per time step.
Memory is bounded by chunking over seeds (``max_bytes``).

Simulation (:func:`simulate_runs`) draws each seed's noise with its own generator in the
order :func:`rs_estimator.plant.simulate` uses (the prior draw, then v_k and w_k+1 per
step), so the records equal ``simulate(model, T + 1, seed)``; they are bit for bit the same
wherever the matrix-vector products round the same way batched as one at a time (always for
N = 1; on this machine also for the N = 6 models tried, tested in test_montecarlo).

Split / merge: the statistics are sufficient and kept exactly -- per (assumed model, θ, true
model) the count, the sums and the sums of squares of W^m and of the output error, as
integers in units of 2^-1126 (every double is an integer multiple of that), and the count of
runs where the RS filter beat the KF. Sweeps over disjoint seed ranges merge by adding
them, so a sweep split into jobs by seed range gives exactly the result of the whole sweep.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence, Tuple, Union

import numpy as np

from rs_estimator.fast import gain_sequence
from rs_estimator.filters import ExistenceError
from rs_estimator.model import LinearGaussianModel, ModelError, ModelSet, covariance_factor

_SHIFT = 1126                      # 2^-1126 divides every finite double (frexp exponent >= -1073)


def exact_sum(values) -> int:
    """The exact sum of finite doubles as an integer count of 2^-1126 (associative)."""
    v = np.asarray(values, dtype=float).ravel()
    if v.size == 0:
        return 0
    if not np.all(np.isfinite(v)):
        raise ValueError('exact_sum needs finite values')
    mant, expo = np.frexp(v)
    mi = (mant * 2.0 ** 53).astype(np.int64)          # exact: |mi| < 2^53
    total = 0
    for e in np.unique(expo):
        sel = mi[expo == e]
        # chunks of 512 keep the int64 partial sums below 2^62
        s = sum(int(c.sum()) for c in np.array_split(sel, -(-sel.size // 512)))
        total += s << int(e - 53 + _SHIFT)
    return total


def _to_float(num: int, den: int = 1) -> float:
    return num / (den << _SHIFT) if den else math.nan


# -- simulation ---------------------------------------------------------------------------------

def simulate_runs(model: LinearGaussianModel, T: int, seeds: Sequence[int], x0=None,
                  prior=None, U=None) -> Tuple[np.ndarray, np.ndarray]:
    """x_0..x_T-1 and y_0..y_T-1 of (2.1) for every seed, time-major: (T, S, N), (T, S, P).

    The noise of each seed comes from ``np.random.default_rng(seed)`` drawn as
    :class:`rs_estimator.plant.PlantSimulator` draws it (the prior sample first, then
    v_k, w_k+1 for k = 0, 1, ...), so run s equals ``simulate(model, T, seeds[s], x0, prior,
    U)``. U (T, U), shared by all runs, drives G u_k.
    """
    seeds = list(seeds)
    S, N = len(seeds), model.n_states
    L, M = model.D.shape[1], model.B.shape[1]
    if x0 is not None and prior is not None:
        raise ModelError('give x0 or prior, not both')
    noise = np.empty((S, T, L + M))
    X0 = np.zeros((S, N))
    if prior is not None:
        mean = np.asarray(prior[0], dtype=float).reshape(N)
        Fp = covariance_factor('prior covariance', prior[1])
    for i, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        if prior is not None:
            X0[i] = mean + Fp @ rng.standard_normal(N)
        noise[i] = rng.standard_normal((T, L + M))
    if x0 is not None:
        X0[:] = np.asarray(x0, dtype=float).reshape(N)
    noise = noise.transpose(1, 0, 2)                   # (T, S, L + M)
    V, W = noise[:, :, :L], noise[:, :, L:]
    X = np.empty((T, S, N))
    Gu = None
    if U is not None and model.G is not None:
        Gu = np.asarray(U, dtype=float).reshape(T, -1) @ model.G.T       # (T, N)
    # Stacked matrix-vector products (S, N, N) @ (S, N, 1) round like PlantSimulator's A @ x
    # one run at a time; a (S, N) @ (N, N) matrix product need not (BLAS sums differently).
    A, B, C, D = (_matvec(M) for M in (model.A, model.B, model.C, model.D))
    X[0] = X0
    for k in range(T - 1):
        x = A(X[k])
        x += B(W[k])
        if Gu is not None:
            x += Gu[k]
        X[k + 1] = x
    Y = C(X)
    Y += D(V)
    return X, Y


def _matvec(M):
    """v -> M v over the leading axes of v, rounding as ``M @ v`` does for one vector."""
    if M.shape == (1, 1):
        m = float(M[0, 0])
        return lambda v: v * m
    Ms = M[None]
    return lambda v: (Ms @ v[..., None])[..., 0]


# -- statistics ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepStats:
    """Exact sufficient statistics; arrays of Python ints (object dtype), shape (A, Θ, M).

    ``n``: runs; ``wm1``/``wm2``: Σ W^m and Σ (W^m)²; ``oe1``/``oe2``: the same for the output
    error; ``better``: runs with W^m(θ) < W^m(KF). ``kf_*``: the KF (θ = 0), shape (A, M).
    """

    n: np.ndarray
    wm1: np.ndarray
    wm2: np.ndarray
    oe1: np.ndarray
    oe2: np.ndarray
    better: np.ndarray
    kf_n: np.ndarray
    kf_wm1: np.ndarray
    kf_wm2: np.ndarray

    FIELDS = ('n', 'wm1', 'wm2', 'oe1', 'oe2', 'better', 'kf_n', 'kf_wm1', 'kf_wm2')

    @classmethod
    def zeros(cls, A: int, n_theta: int, M: int) -> 'SweepStats':
        def z(shape):
            a = np.empty(shape, dtype=object)
            a.fill(0)
            return a
        big = (A, n_theta, M)
        return cls(z(big), z(big), z(big), z(big), z(big), z(big), z((A, M)), z((A, M)),
                   z((A, M)))

    def __add__(self, other: 'SweepStats') -> 'SweepStats':
        return SweepStats(*(getattr(self, f) + getattr(other, f) for f in self.FIELDS))

    def equals(self, other: 'SweepStats') -> bool:
        return all(np.array_equal(getattr(self, f), getattr(other, f)) for f in self.FIELDS)


def _mean(s1, n):
    return np.vectorize(lambda a, b: _to_float(a, b) if b else math.nan, otypes=[float])(s1, n)


def _std(s1, s2, n):
    def one(a, b, c):
        if c < 2:
            return math.nan if c == 0 else 0.0
        num = ((b * c) << _SHIFT) - a * a              # exact: n Σv² - (Σv)², scaled
        return math.sqrt(max(0.0, num / ((c * (c - 1)) << (2 * _SHIFT))))
    return np.vectorize(one, otypes=[float])(s1, s2, n)


# -- the sweep ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepResult:
    """Everything a sweep measured. Axes: A assumed models, Θ thetas, M true models, S seeds.

    ``wm``/``oe`` (A, Θ, M, S) and ``wm_kf`` (A, M, S) hold the per-run W^m (2.7) and output
    error when the sweep kept them (``keep_runs``); the summaries come from ``stats`` only.
    θ values the assumed model does not admit (Theorem 1) have ``admissible`` False and NaN.
    """

    assumed_names: Tuple[str, ...]
    model_names: Tuple[str, ...]
    probabilities: np.ndarray
    thetas: np.ndarray
    seeds: np.ndarray
    T: int
    stats: SweepStats
    admissible: np.ndarray
    wm: Optional[np.ndarray] = None
    oe: Optional[np.ndarray] = None
    wm_kf: Optional[np.ndarray] = None
    timing: dict = field(default_factory=dict, compare=False)

    # -- summaries --------------------------------------------------------------------------
    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def mean_wm(self) -> np.ndarray:
        """Mean W^m (2.7) per (A, Θ, M): W̄(φ) per true model."""
        return _mean(self.stats.wm1, self.stats.n)

    def std_wm(self) -> np.ndarray:
        return _std(self.stats.wm1, self.stats.wm2, self.stats.n)

    def mean_output_error(self) -> np.ndarray:
        return _mean(self.stats.oe1, self.stats.n)

    def std_output_error(self) -> np.ndarray:
        return _std(self.stats.oe1, self.stats.oe2, self.stats.n)

    def kf_mean_wm(self) -> np.ndarray:
        return _mean(self.stats.kf_wm1, self.stats.kf_n)

    def kf_std_wm(self) -> np.ndarray:
        return _std(self.stats.kf_wm1, self.stats.kf_wm2, self.stats.kf_n)

    def rs_better_fraction(self) -> np.ndarray:
        """Fraction of runs (A, Θ, M) where the filter at θ had a lower W^m than the KF."""
        n = self.stats.n
        return np.vectorize(lambda b, c: b / c if c else math.nan, otypes=[float])(
            self.stats.better, n)

    def expected_cost(self) -> Tuple[np.ndarray, np.ndarray]:
        """W(φ) (2.5) = Σ_α P_𝒜(α) W̄ per (A, Θ), and its standard error
        sqrt(Σ_α (P_𝒜(α) σ_α)² / S), as ``metrics.expected_cost`` computes it."""
        return self._expected(self.mean_wm(), self.std_wm(), self.stats.n)

    def kf_expected_cost(self) -> Tuple[np.ndarray, np.ndarray]:
        """W(KF) and its standard error per assumed model (A,)."""
        return self._expected(self.kf_mean_wm(), self.kf_std_wm(), self.stats.kf_n)

    def _expected(self, means, stds, n):
        p = self.probabilities
        W = means @ p
        counts = np.asarray(n, dtype=float)
        per = np.max(counts, axis=-1)
        se = np.sqrt(((stds * p) ** 2).sum(axis=-1) / np.maximum(per, 1))
        return W, se

    def confidence_interval(self, level: float = 0.95) -> Tuple[np.ndarray, np.ndarray]:
        """Normal-approximation interval for W(φ) (A, Θ): (low, high)."""
        from statistics import NormalDist
        z = NormalDist().inv_cdf(0.5 + level / 2)
        W, se = self.expected_cost()
        return W - z * se, W + z * se

    # -- split / merge ---------------------------------------------------------------------
    def merge(self, other: 'SweepResult') -> 'SweepResult':
        """The sweep over both seed sets (disjoint): statistics add exactly; per-run arrays
        are concatenated in seed order when both sweeps kept them."""
        same = (self.assumed_names == other.assumed_names and
                self.model_names == other.model_names and self.T == other.T and
                np.array_equal(self.thetas, other.thetas) and
                np.array_equal(self.probabilities, other.probabilities) and
                np.array_equal(self.admissible, other.admissible))
        if not same:
            raise ValueError('cannot merge sweeps with different models, θ grids, T or '
                             'probabilities')
        if np.intersect1d(self.seeds, other.seeds).size:
            raise ValueError('cannot merge sweeps that share seeds: '
                             f'{np.intersect1d(self.seeds, other.seeds)[:5].tolist()}...')
        seeds = np.concatenate([self.seeds, other.seeds])
        order = np.argsort(seeds, kind='stable')
        runs = {}
        for name in ('wm', 'oe', 'wm_kf'):
            a, b = getattr(self, name), getattr(other, name)
            runs[name] = None if a is None or b is None else \
                np.concatenate([a, b], axis=-1)[..., order]
        timing = {k: self.timing.get(k, 0) + other.timing.get(k, 0)
                  for k in set(self.timing) | set(other.timing)}
        return replace(self, seeds=seeds[order], stats=self.stats + other.stats,
                       timing=timing, **runs)

    def save(self, path: str):
        """Write to an .npz (statistics as exact decimal integers) for merging elsewhere."""
        meta = {'assumed_names': list(self.assumed_names), 'model_names': list(self.model_names),
                'T': self.T, 'timing': self.timing,
                'stats': {f: [str(v) for v in getattr(self.stats, f).ravel()]
                          for f in SweepStats.FIELDS},
                'shapes': {f: list(getattr(self.stats, f).shape) for f in SweepStats.FIELDS}}
        arrays = {'probabilities': self.probabilities, 'thetas': self.thetas,
                  'seeds': self.seeds, 'admissible': self.admissible,
                  'meta': np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
        for name in ('wm', 'oe', 'wm_kf'):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        with open(path, 'wb') as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str) -> 'SweepResult':
        with np.load(path) as z:
            meta = json.loads(bytes(z['meta']).decode())
            stats = {}
            for f in SweepStats.FIELDS:
                a = np.empty(len(meta['stats'][f]), dtype=object)
                a[:] = [int(v) for v in meta['stats'][f]]
                stats[f] = a.reshape(meta['shapes'][f])
            runs = {name: (z[name] if name in z.files else None)
                    for name in ('wm', 'oe', 'wm_kf')}
            return cls(assumed_names=tuple(meta['assumed_names']),
                       model_names=tuple(meta['model_names']),
                       probabilities=z['probabilities'], thetas=z['thetas'], seeds=z['seeds'],
                       T=int(meta['T']), stats=SweepStats(**stats), admissible=z['admissible'],
                       timing=meta['timing'], **runs)


def split_seeds(seeds: Sequence[int], jobs: int):
    """Contiguous seed ranges for ``jobs`` independent sweeps (merge them with ``merge``)."""
    seeds = np.asarray(list(seeds))
    return [part.tolist() for part in np.array_split(seeds, jobs)]


def merge_all(results: Sequence[SweepResult]) -> SweepResult:
    out = results[0]
    for r in results[1:]:
        out = out.merge(r)
    return out


def _as_model_set(true_models) -> ModelSet:
    if isinstance(true_models, ModelSet):
        return true_models
    if isinstance(true_models, LinearGaussianModel):
        return ModelSet([true_models], names=['true'])
    return ModelSet(list(true_models))


def run_sweep(assumed: Union[LinearGaussianModel, Sequence[LinearGaussianModel]],
              true_models: Union[ModelSet, LinearGaussianModel], thetas=(0.0,),
              seeds: Sequence[int] = range(100), T: int = 1000, prior=None, x0=None,
              Q=None, filter_x0=None, filter_P0=None, assumed_names=None,
              keep_runs: bool = True, output_error: bool = True,
              max_bytes: int = 256 << 20,
              progress: Optional[Callable[[int, int], None]] = None) -> SweepResult:
    """W^m (2.7), W(φ) (2.5) and the output error of the filters over a Monte Carlo sweep.

    Each seed and true model α of ``true_models`` gives a record of T + 1 samples
    (k = 0..T, :func:`simulate_runs` with ``x0`` or ``prior``); every assumed model filters it
    with every θ (θ = 0: the Kalman filter; Q the RS weight, ``filter_x0``/``filter_P0`` the
    filter's prior, default 0 and I) and the costs average over k = 1..T, as
    :func:`rs_estimator.metrics.expected_cost` does serially. The KF is always run too, for
    ``kf_expected_cost`` and ``rs_better_fraction``. ``output_error=False`` skips the output
    error (its statistics stay 0, per-run values NaN). ``progress(done, total)`` is called
    per chunk.
    """
    assumed_list = [assumed] if isinstance(assumed, LinearGaussianModel) else list(assumed)
    names = tuple(assumed_names) if assumed_names is not None else tuple(
        f'assumed{i}' for i in range(len(assumed_list)))
    mset = _as_model_set(true_models)
    thetas = np.asarray(thetas, dtype=float).reshape(-1)
    seeds = np.asarray(list(seeds), dtype=np.int64)
    T = int(T)
    if T < 1:
        raise ValueError(f'T must be >= 1, got {T}')
    N, P = mset.models[0].n_states, mset.models[0].n_outputs
    for a in assumed_list:
        if (a.n_states, a.n_outputs) != (N, P):
            raise ModelError(f'assumed model has N={a.n_states}, P={a.n_outputs}; the true '
                             f'models have N={N}, P={P}')
    A_, TH, M_, S = len(assumed_list), len(thetas), len(mset), len(seeds)
    fx0 = np.zeros(N) if filter_x0 is None else np.asarray(filter_x0, dtype=float).reshape(N)

    # One gain sequence per (assumed, θ): shared by every seed and true model.
    seqs = {}
    admissible = np.ones((A_, TH), dtype=bool)
    for a, model in enumerate(assumed_list):
        seqs[a, None] = gain_sequence(model, 0.0, None, filter_P0, max_steps=T + 1)
        for t, theta in enumerate(thetas):
            seq = gain_sequence(model, theta, Q, filter_P0, max_steps=T + 1)
            if seq.error is not None and seq.n < T + 1:
                admissible[a, t] = False
            seqs[a, t] = seq

    stats = SweepStats.zeros(A_, TH, M_)
    wm = np.full((A_, TH, M_, S), np.nan) if keep_runs else None
    oe = np.full((A_, TH, M_, S), np.nan) if keep_runs else None
    wm_kf = np.full((A_, M_, S), np.nan) if keep_runs else None

    per_run = 8 * (T + 1) * (2 * N + 2 * P + 2)
    chunk = int(max(1, min(S, max_bytes // per_run)))
    t_sim = t_filt = 0.0
    run_steps = 0
    total = M_ * -(-S // chunk)
    done = 0
    for m, (_, true_model, _) in enumerate(mset):
        for lo in range(0, S, chunk):
            sl = slice(lo, min(S, lo + chunk))
            t0 = time.perf_counter()
            X, Y = simulate_runs(true_model, T + 1, seeds[sl], x0=x0, prior=prior)
            t1 = time.perf_counter()
            R = X.shape[1]
            for a, model in enumerate(assumed_list):
                kf_cost, kf_out = _costs(model, Y, seqs[a, None], fx0, X, output_error)
                stats.kf_n[a, m] += R
                stats.kf_wm1[a, m] += exact_sum(kf_cost)
                stats.kf_wm2[a, m] += exact_sum(kf_cost * kf_cost)
                if wm_kf is not None:
                    wm_kf[a, m, sl] = kf_cost
                run_steps += R * (T + 1)
                for t in range(TH):
                    if not admissible[a, t]:
                        continue
                    if thetas[t] == 0.0:
                        cost, out = kf_cost, kf_out
                    else:
                        cost, out = _costs(model, Y, seqs[a, t], fx0, X, output_error)
                        run_steps += R * (T + 1)
                    stats.n[a, t, m] += R
                    stats.wm1[a, t, m] += exact_sum(cost)
                    stats.wm2[a, t, m] += exact_sum(cost * cost)
                    if out is not None:
                        stats.oe1[a, t, m] += exact_sum(out)
                        stats.oe2[a, t, m] += exact_sum(out * out)
                    stats.better[a, t, m] += int(np.count_nonzero(cost < kf_cost))
                    if wm is not None:
                        wm[a, t, m, sl] = cost
                        if out is not None:
                            oe[a, t, m, sl] = out
            t_sim += t1 - t0
            t_filt += time.perf_counter() - t1
            done += 1
            if progress is not None:
                progress(done, total)
    timing = {'simulate_s': t_sim, 'filter_s': t_filt, 'filter_run_steps': run_steps,
              'simulate_run_steps': M_ * S * (T + 1), 'chunk_runs': chunk}
    return SweepResult(assumed_names=names, model_names=tuple(mset.names),
                       probabilities=np.asarray(mset.probabilities, dtype=float),
                       thetas=thetas, seeds=seeds, T=T, stats=stats, admissible=admissible,
                       wm=wm, oe=oe, wm_kf=wm_kf, timing=timing)


def _costs(model, Y, seq, x0, Xt, output_error=True):
    """Per-run W^m (2.7) and output error 1/T Σ |y_k - C x̂_k|² (or None), over k = 1..T.

    The recursion (2.14) and the sums run together, step by step over (runs, N) buffers, so
    x̂ is never stored: the work per step stays in cache and only y_k and x_k stream from
    memory. Every operation is elementwise over the runs or a product per run, so a run's
    cost does not depend on how many runs share the chunk. Xt: true x_0..x_T (T+1, R, N).
    """
    T1, R, P = Y.shape
    N = model.n_states
    if seq.error is not None and T1 > seq.n:
        raise seq.error
    n_tv = min(T1, seq.n - 1 if seq.steady else seq.n)
    Ft = np.ascontiguousarray(seq.F.transpose(0, 2, 1))
    Kt = np.ascontiguousarray(seq.K.transpose(0, 2, 1))               # (n, P, N)
    Ct = np.ascontiguousarray(model.C.T)
    scalar_y = P == 1
    x = np.array(np.broadcast_to(np.asarray(x0, dtype=float), (R, N)))
    nxt = np.empty((R, N))
    tmp = np.empty((R, N))
    acc = np.zeros((R, N))
    acc_o = np.zeros((R, P)) if output_error else None
    eo = np.empty((R, P))
    for k in range(T1):
        i = k if k < n_tv else seq.n - 1
        np.matmul(x, Ft[i], out=nxt)
        if scalar_y:
            np.multiply(Y[k], Kt[i], out=tmp)
        else:
            np.matmul(Y[k], Kt[i], out=tmp)
        nxt += tmp
        x, nxt = nxt, x
        if k == 0:
            continue
        np.subtract(Xt[k], x, out=tmp)
        tmp *= tmp
        acc += tmp
        if output_error:
            np.matmul(x, Ct, out=eo)
            np.subtract(Y[k], eo, out=eo)
            eo *= eo
            acc_o += eo
    T = T1 - 1
    cost = (acc[:, 0] if N == 1 else acc.sum(axis=1)) / T
    if not output_error:
        return cost, None
    return cost, (acc_o[:, 0] if P == 1 else acc_o.sum(axis=1)) / T


__all__ = ['ExistenceError', 'SweepResult', 'SweepStats', 'exact_sum', 'merge_all',
           'run_sweep', 'simulate_runs', 'split_seeds']
