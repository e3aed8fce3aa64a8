"""Batched Monte Carlo: W^m (2.7), W(φ) (2.5) and output error over seeds × models × θ.

A sweep filters every run of a chunk of seeds at once. The Riccati recursion (2.15) depends
only on the assumed model, θ, Q and the prior, so each (assumed model, θ) pair has one gain
sequence (:func:`rs_estimator.fast.gain_sequence`) shared by all seeds and true models, and
the state recursion (2.14) runs over all the runs, one array operation per time step.
The chunks (S / 8 seeds each, between :data:`MIN_CHUNK_RUNS` and :data:`CHUNK_RUNS`) run on
an executor (:mod:`rs_estimator.executor`: in process by default, or Dask workers); memory
per worker is one chunk, at most :func:`run_bytes` per run (20 KB per run for T = 1000,
N = 1: 20 MB for a chunk of 1024; 120 KB, 117 MB for N = 6 with 6 noise inputs), kept
between that worker's chunks.

Own loops where numpy's general ones cost most (bench_montecarlo, issue 18 item 5): the
scalar plant is simulated and filtered together a block of 64 steps at a time
(:class:`_ScalarPlant`, :class:`_ScalarCost`, with floats for the 1 x 1 products, whose
matmul call cost 5x a multiply), so its records never exist whole -- a chunk's x and y
were 16 MB to map afresh and stream through once per filter; for N > 1 the filters run in
the simulation's runs-last layout (:func:`_costs_runs_last`: (N, N) @ (N, runs) products,
1.7x faster than (runs, N) @ (N, N), and no transposing copies). What is left of N = 1 is
mostly numpy's normal draws (21 of 27 ns per seed-step), which the seeding contract fixes.

Simulation (:func:`simulate_runs`) draws each seed's noise with its own generator in the
order :func:`rs_estimator.plant.simulate` uses (the prior draw, then v_k and w_k+1 per
step), once per chunk for all the true models (common random numbers). The scalar plant's
records equal ``simulate(model, T + 1, seed)`` bit for bit; for N > 1 a step is one matrix
product over the runs, which agrees with the serial simulator's matrix-vector products to
rounding (``exact_simulation=True``: bit for bit, slower). Either way a run's numbers depend
only on its seed, never on the chunk it is in or the worker it ran on (same numpy build).

Split / merge: the statistics are sufficient and kept exactly -- per (assumed model, θ, true
model) the count, the sums and the sums of squares of W^m and of the output error, as
integers in units of 2^-1126 (every double is an integer multiple of that), and the count of
runs where the RS filter beat the KF. Chunks, and sweeps over disjoint seed ranges, merge by
adding them, so a sweep split into chunks or jobs gives exactly the result of the whole.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence, Tuple, Union

import numpy as np

from rs_estimator.executor import ChunkError, Executor, InProcessExecutor, chunk_ranges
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

# Runs per chunk by default: the per-step numpy calls are amortised over 1024 runs (2-3 ns a
# run-step) while the reused buffers stay small (57 MB for T = 1000, N = 1): bigger
# chunks pay more for fresh pages than they save in calls (bench_montecarlo).
CHUNK_RUNS = 1024
MIN_CHUNK_RUNS = 128
_COST_BLOCK = 64     # steps per block of the N = 1 cost loop (3 (block, runs) buffers, in L2)
_BLOCK = 64          # seeds drawn seed-major into a cache-sized block, then copied time-major
_WORKSPACE = threading.local()


def _buffer(name: str, shape, reuse: bool) -> np.ndarray:
    """An uninitialised array; with ``reuse``, this thread's buffer of that name, grown as
    needed and kept between chunks. Fresh pages are the largest cost of a chunk here: the
    first write to newly mapped memory costs ~30 ns per double on these machines against
    ~1.5 for a rewrite (bench_montecarlo), more than the simulation's arithmetic."""
    shape = tuple(int(n) for n in shape)
    if not reuse:
        return np.empty(shape)
    size = int(np.prod(shape))
    bufs = getattr(_WORKSPACE, 'bufs', None)
    if bufs is None:
        bufs = _WORKSPACE.bufs = {}
    buf = bufs.get(name)
    if buf is None or buf.size < size:
        buf = bufs[name] = np.empty(max(size, 1))
    return buf[:size].reshape(shape)


def release_workspace():
    """Free this thread's reused chunk buffers (run_sweep does it after an in-process sweep;
    a Dask worker keeps them, at most one chunk's worth, for its next chunk)."""
    _WORKSPACE.bufs = {}


# numpy's SeedSequence (bit_generator.pyx) and PCG64 seeding (pcg64.h), vectorised over seeds
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43b0d7e5, 0x931e8875, 0x8b51f9dd, 0x58f38ded
_MIX_L, _MIX_R, _M32 = 0xca01f9dd, 0x4973f715, 0xFFFFFFFF
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_M128 = (1 << 128) - 1


def pcg64_states(seeds: Sequence[int]):
    """(state, inc) of ``np.random.default_rng(seed)``'s PCG64 for every seed >= 0.

    ``default_rng(seed)`` costs ~7 µs a seed, as much as drawing 600 normals: the
    SeedSequence hash of the seed's 32-bit words runs here over all the seeds at once (its
    multipliers do not depend on the data, only on the number of words), then PCG64's
    ``srandom`` in Python ints. test_montecarlo checks the draws against default_rng.
    """
    seeds = [int(s) for s in seeds]
    if any(s < 0 for s in seeds):
        raise ValueError(f'seeds must be >= 0, got {min(seeds)}')
    nwords = [max(1, -(-s.bit_length() // 32)) for s in seeds]
    out = [None] * len(seeds)
    for n in sorted(set(nwords)):
        idx = [i for i, w in enumerate(nwords) if w == n]
        if n == 1:
            E = np.array([seeds[i] for i in idx], dtype=np.uint64).reshape(-1, 1)
        else:
            E = np.array([[(seeds[i] >> (32 * q)) & _M32 for q in range(n)] for i in idx],
                         dtype=np.uint64)
        hc = [_INIT_A]

        def hashmix(v):
            v = v ^ np.uint64(hc[0])
            hc[0] = (hc[0] * _MULT_A) & _M32
            v = (v * np.uint64(hc[0])) & np.uint64(_M32)
            return v ^ (v >> np.uint64(16))

        def mix(x, y):
            r = (np.uint64(_MIX_L) * x - np.uint64(_MIX_R) * y) & np.uint64(_M32)
            return r ^ (r >> np.uint64(16))
        zero = np.zeros(len(idx), dtype=np.uint64)
        pool = [hashmix(E[:, i] if i < n else zero) for i in range(4)]
        for i_src in range(4):
            for i_dst in range(4):
                if i_src != i_dst:
                    pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
        for i_src in range(4, n):
            for i_dst in range(4):
                pool[i_dst] = mix(pool[i_dst], hashmix(E[:, i_src]))
        hb = _INIT_B
        w32 = []
        for i in range(8):                          # generate_state(4, np.uint64)
            v = pool[i % 4] ^ np.uint64(hb)
            hb = (hb * _MULT_B) & _M32
            v = (v * np.uint64(hb)) & np.uint64(_M32)
            w32.append((v ^ (v >> np.uint64(16))).tolist())
        # the 128-bit seed and stream: words 0-1 are the high 64 bits, 2-3 the low
        w = [np.array(x, dtype=object) for x in w32]
        initstate = ((w[0] | (w[1] << 32)) << 64) | w[2] | (w[3] << 32)
        inc = ((((w[4] | (w[5] << 32)) << 64) | w[6] | (w[7] << 32)) << 1 | 1) & _M128
        state = ((inc + initstate) * _PCG_MULT + inc) & _M128    # srandom: step, add, step
        for j, i in enumerate(idx):
            out[i] = (state[j], inc[j])
    return out


def _generators(seeds: Sequence[int]):
    """One Generator per seed, drawing as ``np.random.default_rng(seed)``; the same object
    re-seeded each time (use it before taking the next)."""
    bg = np.random.PCG64(0)
    g = np.random.Generator(bg)
    for state, inc in pcg64_states(seeds):
        bg.state = {'bit_generator': 'PCG64', 'state': {'state': state, 'inc': inc},
                    'has_uint32': 0, 'uinteger': 0}
        yield g


def draw_noise(seeds: Sequence[int], T: int, n_noise: int, N: int = 0, prior=None,
               reuse: bool = False, runs_last: bool = False
               ) -> Tuple[Optional[np.ndarray], np.ndarray]:
    """Each seed's draws of :class:`rs_estimator.plant.PlantSimulator`: X0 (S, N) from the
    prior (None without one) and T rows of ``n_noise`` = L + M normals, time-major (T, S, L+M)
    (``runs_last``: (T, L+M, S), the layout of the N > 1 simulation).

    The draws are those of ``np.random.default_rng(seed)`` in the simulator's order (the
    prior sample, then v_k, w_k+1 per step), whatever the other seeds of the call. A block
    of seeds is drawn seed-major (each generator fills a contiguous row) and copied to the
    time-major array while it is in cache: the copy costs a few ns per draw where the
    strided copy of the whole chunk cost as much as the draws (bench_montecarlo).
    ``reuse``: the arrays are this thread's workspace, valid until the next such call.
    """
    seeds = [int(s) for s in seeds]
    S = len(seeds)
    noise = _buffer('noise', (T, n_noise, S) if runs_last else (T, S, n_noise), reuse)
    X0 = None
    if prior is not None:
        mean = np.asarray(prior[0], dtype=float).reshape(N)
        Fp = covariance_factor('prior covariance', prior[1])
        X0 = np.empty((S, N))
    blk = _buffer('block', (min(S, _BLOCK), T, n_noise), reuse)
    if not runs_last and T and S:
        # a step's n_noise doubles as one opaque item: the transposing copy then moves
        # 8 n_noise bytes per item, where float items gave numpy an inner loop of length
        # n_noise (5x slower for L + M = 2, bench_montecarlo); the bytes are the same
        item = np.dtype(f'V{8 * n_noise}')
        noise_items = noise.view(item)[..., 0]                 # (T, S)
        blk_items = blk.view(item)[..., 0]                     # (block, T)
    gens = _generators(seeds)
    for lo in range(0, S, _BLOCK):
        hi = min(S, lo + _BLOCK)
        for j in range(hi - lo):
            rng = next(gens)
            if prior is not None:
                X0[lo + j] = mean + Fp @ rng.standard_normal(N)
            rng.standard_normal(out=blk[j])
        if runs_last:
            noise[:, :, lo:hi] = blk[:hi - lo].transpose(1, 2, 0)
        else:
            noise_items[:, lo:hi] = blk_items[:hi - lo].T
    return X0, noise


def simulate_runs(model: LinearGaussianModel, T: int, seeds: Sequence[int], x0=None,
                  prior=None, U=None, exact: bool = False, noise=None, reuse: bool = False
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """x_0..x_T-1 and y_0..y_T-1 of (2.1) for every seed, time-major: (T, S, N), (T, S, P).

    The noise of each seed comes from ``np.random.default_rng(seed)`` drawn as
    :class:`rs_estimator.plant.PlantSimulator` draws it (:func:`draw_noise`; ``noise`` =
    its (X0, noise) to reuse draws across true models of one noise shape). U (T, U), shared
    by all runs, drives G u_k.

    Run s equals ``simulate(model, T, seeds[s], x0, prior, U)``: bit for bit when every
    matrix is 1 x 1 (N = 1, the scalar plant), and with ``exact=True`` for any N (one BLAS
    matrix-vector product per run and step, as the serial simulator does: slow). Otherwise a
    step is one matrix product over all the runs, which BLAS rounds differently from a
    matrix-vector product (FMA order) -- the records then agree with the serial simulator to
    rounding, ~1e-16 relative per step -- but the same for every run whatever the chunk: a
    product over >= 2 runs rounds each run alike (a one-run product goes through the
    matrix-vector kernel, so one run is simulated as two and the copy dropped).
    ``noise`` for N > 1 is in the runs-last layout (``draw_noise(..., runs_last=True)``).
    ``reuse``: X and Y are this thread's workspace (see :func:`draw_noise`).
    """
    seeds = list(seeds)
    S, N = len(seeds), model.n_states
    L, M = model.D.shape[1], model.B.shape[1]
    if x0 is not None and prior is not None:
        raise ModelError('give x0 or prior, not both')
    scalar = all(m.shape == (1, 1) for m in (model.A, model.B, model.C, model.D))
    runs_last = N > 1 and not exact
    if S == 1 and not (exact or scalar):
        X, Y = simulate_runs(model, T, seeds * 2, x0, prior, U, noise=None if noise is None
                             else (None if noise[0] is None else np.repeat(noise[0], 2, 0),
                                   np.repeat(noise[1], 2, 2 if runs_last else 1)))
        return X[:, :1], Y[:, :1]
    if noise is None:
        noise = draw_noise(seeds, T, L + M, N, prior, reuse=reuse, runs_last=runs_last)
    X0, eps = noise
    want = (T, L + M, S) if runs_last else (T, S, L + M)
    if eps.shape != want:
        raise ModelError(f'noise has shape {eps.shape}, need {want}')
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float).reshape(N)
    Gu = None
    if U is not None and model.G is not None:
        Gu = np.asarray(U, dtype=float).reshape(T, -1) @ model.G.T       # (T, N)
    if runs_last:
        return _simulate_runs_last(model, eps, X0, x0, Gu, reuse)
    V, W = eps[:, :, :L], eps[:, :, L:]
    X = _buffer('X', (T, S, N), reuse)
    if X0 is not None:
        X[0] = X0
    elif x0 is not None:
        X[0] = x0
    else:
        X[0] = 0.0
    mul = _matvec_exact if exact else _matvec
    # B w_k+1 for every step at once: the serial A x_k + B w_k+1 adds the two products,
    # so precomputing one of them rounds the same.
    BW = mul(model.B, W[:T - 1], None if _is_one(model.B) else
             _buffer('BW', (T - 1, S, N), reuse))
    if N == 1 and not exact:
        a = float(model.A[0, 0])
        x = X[:, :, 0]
        bw = BW[:, :, 0]
        for k in range(T - 1):
            if a != 1.0:                           # 1.0 * x is x: skip the multiply
                np.multiply(x[k], a, out=x[k + 1])
                x[k + 1] += bw[k]
            else:
                np.add(x[k], bw[k], out=x[k + 1])
            if Gu is not None:
                x[k + 1] += Gu[k, 0]
    else:
        for k in range(T - 1):
            x = mul(model.A, X[k])
            x += BW[k]
            if Gu is not None:
                x += Gu[k]
            X[k + 1] = x
    Y = _buffer('Y', (T, S, model.n_outputs), reuse)
    DV = mul(model.D, V, None if _is_one(model.D) else
             _buffer('DV', (T, S, model.n_outputs), reuse))
    if _is_one(model.C) and not exact:
        np.add(X, DV, out=Y)                   # C x + D v in one pass when C x is x
    else:
        mul(model.C, X, Y)
        Y += DV
    return X, Y


def _simulate_runs_last(model, eps, X0, x0, Gu, reuse, time_major=True):
    """The N > 1 recursion with the runs along the last axis: a step is A (N, N) times the
    (N, S) states, one BLAS product whose long dimension is the runs (4x faster here than
    (S, N) @ (N, N), bench_montecarlo), then B w the same way; X and Y are copied to the
    time-major (T, S, .) layout at the end (``time_major=False``: XT (T, N, S) and
    YT (T, P, S) as they are, for :func:`_costs_runs_last`)."""
    T, _, S = eps.shape
    N, L, P = model.n_states, model.D.shape[1], model.n_outputs
    VT, WT = eps[:, :L], eps[:, L:]
    XT = _buffer('XT', (T, N, S), reuse)
    if X0 is not None:
        XT[0] = X0.T
    elif x0 is not None:
        XT[0] = x0[:, None]
    else:
        XT[0] = 0.0
    tmp = _buffer('BWk', (N, S), reuse)
    A, B = model.A, model.B
    for k in range(T - 1):
        np.matmul(A, XT[k], out=XT[k + 1])
        np.matmul(B, WT[k], out=tmp)          # A x_k + B w_k+1, the serial order
        XT[k + 1] += tmp
        if Gu is not None:
            XT[k + 1] += Gu[k][:, None]
    YT = _buffer('YT', (T, P, S), reuse)
    DV = _buffer('DVT', (T, P, S), reuse)
    if P == 1:
        _row_product(model.C[0], XT, YT[:, 0], DV[:, 0])
        _row_product(model.D[0], VT, DV[:, 0])
    else:
        np.matmul(model.C, XT, out=YT)
        np.matmul(model.D, VT, out=DV)
    YT += DV
    if not time_major:
        return XT, YT
    X = _buffer('X', (T, S, N), reuse)
    X[...] = XT.transpose(0, 2, 1)
    Y = _buffer('Y', (T, S, P), reuse)
    Y[...] = YT.transpose(0, 2, 1)
    return X, Y


def _row_product(c: np.ndarray, Z: np.ndarray, out: np.ndarray,
                 tmp: Optional[np.ndarray] = None) -> np.ndarray:
    """c' z for every run, Z (..., n, S) -> out (..., S): c_0 z_0 + c_1 z_1 + ... in this
    order, each term one rounding. A (1, n) @ (n, S) product would go through BLAS's
    matrix-vector kernel, whose rounding of a run depends on its place in the chunk (so on
    the chunk size); this does not. ``tmp``: scratch of out's shape (allocated if None)."""
    np.multiply(Z[..., 0, :], c[0], out=out)
    if c.shape[0] > 1:
        tmp = np.empty_like(out) if tmp is None else tmp
        for j in range(1, c.shape[0]):
            np.multiply(Z[..., j, :], c[j], out=tmp)
            out += tmp
    return out


def _is_scalar(model: LinearGaussianModel) -> bool:
    return all(m.shape == (1, 1) for m in (model.A, model.B, model.C, model.D))


def _is_one(M: np.ndarray) -> bool:
    return M.shape == (1, 1) and M[0, 0] == 1.0


def _matvec(M: np.ndarray, v: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """M v over the leading axes of v into ``out``: one product over all the rows. Without
    ``out``, v itself when M is the 1 x 1 identity (1.0 * v is v, bit for bit)."""
    shape = v.shape[:-1] + (M.shape[0],)
    if out is None:
        if M.shape == (1, 1) and M[0, 0] == 1.0:
            return v
        out = np.empty(shape)
    if M.shape == (1, 1):
        m = float(M[0, 0])
        if m == 1.0:
            out[...] = v
        else:
            np.multiply(v, m, out=out)
        return out
    if v.size == 0:
        return out
    # one product per time step (a strided view of the noise is fine: BLAS takes its
    # leading stride; a reshape would copy it into fresh pages)
    np.matmul(v, M.T, out=out)
    return out


def _matvec_exact(M: np.ndarray, v: np.ndarray, out: Optional[np.ndarray] = None
                  ) -> np.ndarray:
    """M v over the leading axes of v, rounding as ``M @ v`` does for one vector: stacked
    matrix-vector products (S, N, N) @ (S, N, 1), one BLAS call per vector."""
    r = v * float(M[0, 0]) if M.shape == (1, 1) else (M[None] @ v[..., None])[..., 0]
    if out is None:
        return r
    out[...] = r
    return out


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
    nees1: Optional[np.ndarray] = None      # Σ over runs of the run's mean NEES (nees=True)
    nees2: Optional[np.ndarray] = None
    nees_in: Optional[np.ndarray] = None    # runs whose mean NEES is inside its χ² bounds
    kf_nees1: Optional[np.ndarray] = None
    kf_nees2: Optional[np.ndarray] = None
    kf_nees_in: Optional[np.ndarray] = None

    FIELDS = ('n', 'wm1', 'wm2', 'oe1', 'oe2', 'better', 'kf_n', 'kf_wm1', 'kf_wm2',
              'nees1', 'nees2', 'nees_in', 'kf_nees1', 'kf_nees2', 'kf_nees_in')

    def __post_init__(self):
        # Sweeps saved before NEES was measured load with these at 0.
        for f in self.FIELDS[9:]:
            if getattr(self, f) is None:
                shape = (self.n if not f.startswith('kf_') else self.kf_n).shape
                a = np.empty(shape, dtype=object)
                a.fill(0)
                object.__setattr__(self, f, a)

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


def _ratio(count, n):
    return np.vectorize(lambda b, c: b / c if c else math.nan, otypes=[float])(count, n)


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
    nees_states: int = 0          # N when the sweep measured NEES (nees=True), else 0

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

    def anees(self) -> np.ndarray:
        """ANEES per (A, Θ, M): the NEES e_k' Σ_k^-1 e_k (Σ_k the filter's own posterior
        covariance: KF P_k, RS Σ_k) averaged over k = 1..T and the runs (``nees=True``)."""
        return _mean(self.stats.nees1, self.stats.n)

    def kf_anees(self) -> np.ndarray:
        return _mean(self.stats.kf_nees1, self.stats.kf_n)

    def anees_bounds(self, level: float = 0.95) -> Tuple[np.ndarray, np.ndarray]:
        """Two-sided χ² bounds of the ANEES of a consistent filter over n runs × T steps:
        χ²_{nTN}((1 ± level)/2) / (nT) per (A, Θ, M) (the steps of a run are correlated, so
        this treats them as independent: a first-order check, as in Bar-Shalom's)."""
        from rs_estimator.consistency import chi2_bounds
        N = self.nees_states
        lo = np.full(self.stats.n.shape, np.nan)
        hi = np.full(self.stats.n.shape, np.nan)
        cache = {}
        for idx, n in np.ndenumerate(self.stats.n):
            if n:
                if n not in cache:
                    cache[n] = chi2_bounds(n * self.T * N, level, n * self.T)
                lo[idx], hi[idx] = cache[n]
        return lo, hi

    def nees_in_fraction(self) -> np.ndarray:
        """Fraction of runs whose own mean NEES lies in χ²_{TN}((1 ± 0.95)/2) / T."""
        return _ratio(self.stats.nees_in, self.stats.n)

    def kf_nees_in_fraction(self) -> np.ndarray:
        return _ratio(self.stats.kf_nees_in, self.stats.kf_n)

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
                  for k in set(self.timing) | set(other.timing)
                  if isinstance(self.timing.get(k, 0), (int, float)) and
                  isinstance(other.timing.get(k, 0), (int, float))}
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
                if f not in meta['stats']:
                    continue                    # saved before the field existed: zeros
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


class SweepIncomplete(ChunkError):
    """Chunks of a sweep raised; ``partial`` is the SweepResult of the finished seeds (None
    if no chunk finished), ``failures`` the ((first seed, last seed), exception) pairs."""


@dataclass(frozen=True)
class _SweepSpec:
    """What every chunk needs, sent once to each worker: the models, the θ grid, one gain
    sequence per (assumed model, θ), the plant and filter priors, the seeds."""

    assumed: Tuple[LinearGaussianModel, ...]
    true: Tuple[LinearGaussianModel, ...]
    thetas: np.ndarray
    admissible: np.ndarray
    seqs: dict
    seeds: np.ndarray
    T: int
    x0: Optional[np.ndarray]
    prior: Optional[tuple]
    fx0: np.ndarray
    keep_runs: bool
    output_error: bool
    exact: bool
    nees_U: Optional[dict] = None           # per (a, θ): inv(chol(Σ_k))' (n, N, N)
    nees_run_bounds: Tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class _Chunk:
    stats: SweepStats
    wm: Optional[np.ndarray]
    oe: Optional[np.ndarray]
    wm_kf: Optional[np.ndarray]
    timing: dict


def _run_chunk(spec: _SweepSpec, bounds: Tuple[int, ...]) -> _Chunk:
    """Seeds[lo:hi] of the true models [m_lo, m_hi) (default all) through every assumed
    model and θ (one chunk); the other models' entries stay 0 / NaN.

    A run's numbers depend only on its seed: the noise comes from its own generator and
    every product is elementwise or per run over >= 2 runs (a lone run is computed as two
    copies, since a one-row product takes BLAS's matrix-vector path, which rounds
    differently), and the sums are exact. So chunks can be cut and run anywhere.
    """
    lo, hi = bounds[:2]
    m_lo, m_hi = bounds[2:] if len(bounds) == 4 else (0, len(spec.true))
    seeds = spec.seeds[lo:hi].tolist()
    R = hi - lo
    A_, TH, M_ = len(spec.assumed), len(spec.thetas), len(spec.true)
    T = spec.T
    m0 = spec.true[0]
    if R == 1 and (m0.n_states > 1 or m0.n_outputs > 1):
        seeds = seeds * 2
    stats = SweepStats.zeros(A_, TH, M_)
    wm = np.full((A_, TH, M_, R), np.nan) if spec.keep_runs else None
    oe = np.full((A_, TH, M_, R), np.nan) if spec.keep_runs else None
    wm_kf = np.full((A_, M_, R), np.nan) if spec.keep_runs else None
    t_sim = t_filt = c_sim = c_filt = 0.0
    run_steps = 0
    noises = {}
    for m in range(m_lo, m_hi):
        true_model = spec.true[m]
        t0, c0 = time.perf_counter(), time.thread_time()
        L, Mw = true_model.D.shape[1], true_model.B.shape[1]
        if (L, Mw) not in noises:       # common random numbers: one draw per seed and shape
            noises = {(L, Mw): draw_noise(seeds, T + 1, L + Mw, true_model.n_states,
                                          spec.prior, reuse=True,
                                          runs_last=true_model.n_states > 1 and
                                          not spec.exact)}
        U = spec.nees_U
        keys = [(a, t) for a in range(A_) for t in [None] + list(range(TH))
                if t is None or (spec.admissible[a, t] and spec.thetas[t] != 0.0)]
        if not spec.exact and _is_scalar(true_model):
            # simulated and filtered a block of steps at a time: the simulation's time is
            # all but what the filters' blocks took (fw, fc)
            costs, (fw, fc) = _fused_scalar(spec, true_model, noises[L, Mw], keys)
            sim_w = time.perf_counter() - t0 - fw
            sim_c = time.thread_time() - c0 - fc
        else:
            one = true_model.n_states == 1 and true_model.n_outputs == 1
            if not spec.exact and not one:
                X0, eps = noises[L, Mw]
                x0 = None if spec.x0 is None else spec.x0.reshape(true_model.n_states)
                Xr, Yr = _simulate_runs_last(true_model, eps, X0, x0, None, True,
                                             time_major=False)
            else:
                Xr, Yr = simulate_runs(true_model, T + 1, seeds, x0=spec.x0, prior=spec.prior,
                                       exact=spec.exact, noise=noises[L, Mw], reuse=True)
                if not one:     # copied to the filters' layout once, for all of them
                    Xr, Yr = _runs_last(Xr), _runs_last(Yr)
            sim_w, sim_c = time.perf_counter() - t0, time.thread_time() - c0
            cost_of = _costs if one else _costs_runs_last
            costs = {(a, t): cost_of(spec.assumed[a], Yr, spec.seqs[a, t], spec.fx0, Xr,
                                     spec.output_error, None if U is None else U[a, t])
                     for a, t in keys}
        for a, model in enumerate(spec.assumed):
            kf_cost, kf_out, kf_nees = costs[a, None]
            kf_cost = kf_cost[:R]
            stats.kf_n[a, m] += R
            stats.kf_wm1[a, m] += exact_sum(kf_cost)
            stats.kf_wm2[a, m] += exact_sum(kf_cost * kf_cost)
            if kf_nees is not None:
                kf_nees = kf_nees[:R]
                stats.kf_nees1[a, m] += exact_sum(kf_nees)
                stats.kf_nees2[a, m] += exact_sum(kf_nees * kf_nees)
                stats.kf_nees_in[a, m] += _inside(kf_nees, spec.nees_run_bounds)
            if wm_kf is not None:
                wm_kf[a, m] = kf_cost
            run_steps += R * (T + 1)
            for t in range(TH):
                if not spec.admissible[a, t]:
                    continue
                if spec.thetas[t] == 0.0:
                    cost, out, nees = kf_cost, kf_out, kf_nees
                else:
                    cost, out, nees = costs[a, t]
                    run_steps += R * (T + 1)
                if nees is not None:
                    nees = nees[:R]
                    stats.nees1[a, t, m] += exact_sum(nees)
                    stats.nees2[a, t, m] += exact_sum(nees * nees)
                    stats.nees_in[a, t, m] += _inside(nees, spec.nees_run_bounds)
                cost = cost[:R]
                out = None if out is None else out[:R]
                stats.n[a, t, m] += R
                stats.wm1[a, t, m] += exact_sum(cost)
                stats.wm2[a, t, m] += exact_sum(cost * cost)
                if out is not None:
                    stats.oe1[a, t, m] += exact_sum(out)
                    stats.oe2[a, t, m] += exact_sum(out * out)
                stats.better[a, t, m] += int(np.count_nonzero(cost < kf_cost))
                if wm is not None:
                    wm[a, t, m] = cost
                    if out is not None:
                        oe[a, t, m] = out
        t_sim += sim_w
        t_filt += time.perf_counter() - t0 - sim_w
        c_sim += sim_c
        c_filt += time.thread_time() - c0 - sim_c
    # wall and CPU seconds: on a shared machine the CPU time is the cost of the work itself
    return _Chunk(stats, wm, oe, wm_kf, {'simulate_s': t_sim, 'filter_s': t_filt,
                                         'simulate_cpu_s': c_sim, 'filter_cpu_s': c_filt,
                                         'filter_run_steps': run_steps,
                                         'simulate_run_steps': (m_hi - m_lo) * R * (T + 1)})


def _fused_scalar(spec: _SweepSpec, true_model, noise, keys):
    """The costs (:func:`_costs`) of every filter ``keys`` = (assumed, θ index or None for
    the KF) on the scalar plant's records, simulated and filtered together a block of
    :data:`_COST_BLOCK` steps at a time (:class:`_ScalarPlant`, :class:`_ScalarCost`): one
    pass over the records while they are in cache, and no (T, runs) array of them at all
    (a chunk's x and y were 16 MB of memory to map afresh and stream through per filter).
    The numbers are those of simulate_runs + _costs, bit for bit. Returns the costs and
    the (wall, CPU) seconds of the filters' blocks."""
    T1, R = spec.T + 1, noise[1].shape[1]
    plant = _ScalarPlant(true_model, noise, spec.x0)
    U = spec.nees_U
    sums = {(a, t): _ScalarCost(spec.assumed[a], spec.seqs[a, t], T1, spec.fx0, R,
                                spec.output_error, None if U is None else U[a, t][:, 0, 0])
            for a, t in keys}
    B = min(_COST_BLOCK, T1)
    Xb, Yb = _buffer('plant_x', (B, R), True), _buffer('plant_y', (B, R), True)
    fw = fc = 0.0
    for k0 in range(0, T1, B):
        nb = min(B, T1 - k0)
        X, Y = Xb[:nb], Yb[:nb]
        plant.block(k0, X, Y)
        w, c = time.perf_counter(), time.thread_time()
        for s in sums.values():
            s.add(k0, Y, X)
        fw += time.perf_counter() - w
        fc += time.thread_time() - c
    w, c = time.perf_counter(), time.thread_time()
    costs = {key: s.result(T1 - 1) for key, s in sums.items()}
    return costs, (fw + time.perf_counter() - w, fc + time.thread_time() - c)


def _inside(values: np.ndarray, bounds) -> int:
    return int(np.count_nonzero((values >= bounds[0]) & (values <= bounds[1])))


def _nees_factor(seq) -> np.ndarray:
    """U_k = inv(chol(Σ_k))' per step, so that e_k' Σ_k^-1 e_k = |e_k U_k|² (row e_k)."""
    L = np.linalg.cholesky(seq.Sigma)
    return np.ascontiguousarray(np.swapaxes(np.linalg.inv(L), -1, -2))


def run_bytes(model: LinearGaussianModel, T: int, exact: bool = False) -> int:
    """An upper bound of the bytes one run of a chunk holds while it is simulated and
    filtered (T + 1 samples): its noise (L + M per step) and a cost per filter, plus
    for the scalar plant (not ``exact``) a few blocks of :data:`_COST_BLOCK` steps (its
    records are never stored whole); for N > 1 x, y and D v in the runs-last layout the
    filter reads; otherwise (``exact``, or N = 1 with P > 1) x, y, C x and D v time-major,
    and unless N = P = 1 x and y copied to the runs-last layout the filter reads.
    A worker holds one chunk: ``chunk_runs * run_bytes`` plus a block of 64 seeds' noise
    and the gain sequences."""
    L, M = model.D.shape[1], model.B.shape[1]
    N, P = model.n_states, model.n_outputs
    if not exact and _is_scalar(model):
        return 8 * (T + 1) * (L + M) + 8 * 8 * _COST_BLOCK + 64
    if not exact and N > 1:
        return 8 * (T + 1) * (L + M + N + 2 * P) + 64
    if N == 1 and P == 1:
        return 8 * (T + 1) * (L + M + 2 * N + 3 * P) + 64
    return 8 * (T + 1) * (L + M + 2 * N + 4 * P) + 64


def run_sweep(assumed: Union[LinearGaussianModel, Sequence[LinearGaussianModel]],
              true_models: Union[ModelSet, LinearGaussianModel], thetas=(0.0,),
              seeds: Sequence[int] = range(100), T: int = 1000, prior=None, x0=None,
              Q=None, filter_x0=None, filter_P0=None, assumed_names=None,
              keep_runs: bool = True, output_error: bool = True,
              max_bytes: int = 256 << 20, chunk_runs: Optional[int] = None,
              models_per_chunk: Optional[int] = None,
              executor: Optional[Executor] = None, exact_simulation: bool = False,
              progress: Optional[Callable[[int, int], None]] = None,
              nees: bool = False) -> SweepResult:
    """W^m (2.7), W(φ) (2.5) and the output error of the filters over a Monte Carlo sweep.

    Each seed and true model α of ``true_models`` gives a record of T + 1 samples
    (k = 0..T, :func:`simulate_runs` with ``x0`` or ``prior``); every assumed model filters it
    with every θ (θ = 0: the Kalman filter; Q the RS weight, ``filter_x0``/``filter_P0`` the
    filter's prior, default 0 and I) and the costs average over k = 1..T, as
    :func:`rs_estimator.metrics.expected_cost` does serially. The KF is always run too, for
    ``kf_expected_cost`` and ``rs_better_fraction``. ``output_error=False`` skips the output
    error (its statistics stay 0, per-run values NaN).

    The seeds are cut into chunks of ``chunk_runs`` (default: S / 8 between
    :data:`MIN_CHUNK_RUNS` and :data:`CHUNK_RUNS`, fewer if they do not fit ``max_bytes`` at
    :func:`run_bytes` each) and the chunks run on
    ``executor`` (default in process, :mod:`rs_estimator.executor`). The result does not
    depend on where the chunks ran, nor on the chunk size, bit for bit (a one-output c x
    is summed term by term, :func:`_row_product`, since BLAS's matrix-vector kernel rounds
    a run by its place in the chunk).
    ``models_per_chunk`` also cuts the true models into groups (default: every chunk runs
    all of them, drawing each seed's noise once), so that a large ModelSet gives enough
    chunks for many workers without making the chunks small in runs.
    ``progress(done, total)`` is called per completed chunk. A chunk that raises fails the
    sweep with :class:`SweepIncomplete`, which carries the result of the chunks that
    finished (save it, run the failed seeds, merge).
    ``exact_simulation``: records bit-equal to :func:`rs_estimator.plant.simulate` for N > 1
    too (see :func:`simulate_runs`; a 3-4x slower simulation for N = 6).
    ``nees``: also the consistency of each filter's reported covariance under the model
    error: the NEES e_k' Σ_k^-1 e_k per run averaged over k = 1..T (KF: its P_k; RS: its
    Σ_k), summed exactly like the costs: :meth:`SweepResult.anees` with its two-sided χ²
    bounds (:meth:`SweepResult.anees_bounds`) and the fraction of runs inside their own
    bounds (:meth:`SweepResult.nees_in_fraction`). One more product per step.
    """
    t_wall = time.perf_counter()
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
    if chunk_runs is not None and int(chunk_runs) < 1:
        raise ValueError(f'chunk_runs must be >= 1, got {chunk_runs}')
    A_, TH, S = len(assumed_list), len(thetas), len(seeds)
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

    nees_U, run_bounds = None, (0.0, 0.0)
    if nees:
        from rs_estimator.consistency import chi2_bounds
        nees_U = {k: (_nees_factor(q) if q.Sigma.shape[0] else None) for k, q in seqs.items()}
        run_bounds = chi2_bounds(T * N, 0.95, T)
    executor = InProcessExecutor() if executor is None else executor
    if not isinstance(executor, InProcessExecutor):
        # what a worker needs of a gain sequence (2.14): F and K; the covariances stay here
        none = np.zeros((0, 0, 0))
        seqs = {k: replace(q, Sigma=none, P_pred=none, P_prop=none, S=none)
                for k, q in seqs.items()}
    per_run = max(run_bytes(m, T, bool(exact_simulation)) for m in mset.models)
    if chunk_runs is None:
        # never from the executor: the same chunks in process and on any cluster; at least
        # 8 chunks once there are 8 x 128 seeds, so that a few workers all get some
        chunk_runs = max(1, min(S, CHUNK_RUNS, max(MIN_CHUNK_RUNS, -(-S // 8)),
                                max_bytes // per_run))
    chunk_runs = int(min(max(S, 1), chunk_runs))
    if models_per_chunk is not None and int(models_per_chunk) < 1:
        raise ValueError(f'models_per_chunk must be >= 1, got {models_per_chunk}')
    groups = chunk_ranges(len(mset), models_per_chunk or len(mset))
    seed_ranges = chunk_ranges(S, chunk_runs)
    ranges = [(lo, hi, m_lo, m_hi) for lo, hi in seed_ranges for m_lo, m_hi in groups]
    spec = _SweepSpec(assumed=tuple(assumed_list), true=tuple(mset.models), thetas=thetas,
                      admissible=admissible, seqs=seqs, seeds=seeds, T=T,
                      x0=None if x0 is None else np.asarray(x0, dtype=float),
                      prior=prior, fx0=fx0, keep_runs=keep_runs, output_error=output_error,
                      exact=bool(exact_simulation), nees_U=nees_U,
                      nees_run_bounds=run_bounds)
    parts, failures = {}, []
    for done, (i, chunk, exc) in enumerate(executor.map_unordered(_run_chunk, ranges,
                                                                  shared=spec), 1):
        if exc is None:
            parts[i] = chunk
        else:
            lo, hi, m_lo, m_hi = ranges[i]
            what = '' if len(groups) == 1 else f' (true models {m_lo}..{m_hi - 1})'
            failures.append(((int(seeds[lo]), int(seeds[hi - 1])), what, exc))
        if progress is not None:
            progress(done, len(ranges))
    if isinstance(executor, InProcessExecutor):
        release_workspace()
    result = None
    # a seed range counts only when all its model groups finished (else a rerun of the
    # range, merged, would count the finished groups twice)
    done_ranges = [j for j in range(len(seed_ranges))
                   if all(j * len(groups) + g in parts for g in range(len(groups)))]
    if done_ranges or not failures:
        result = _assemble(spec, names, mset, seed_ranges, groups, done_ranges, parts,
                           chunk_runs, per_run, executor, time.perf_counter() - t_wall)
    if failures:
        failures.sort(key=lambda f: f[0])
        raise SweepIncomplete([(f'seeds {a}..{b}{what}', exc) for (a, b), what, exc
                               in failures], len(ranges), partial=result)
    return result


def _assemble(spec, names, mset, seed_ranges, groups, done, parts, chunk_runs, per_run,
              executor, wall):
    """The SweepResult of the finished seed ranges, seeds in the order given (exact sums)."""
    A_, TH, M_ = len(spec.assumed), len(spec.thetas), len(spec.true)
    G = len(groups)
    stats = SweepStats.zeros(A_, TH, M_)
    timing = {'simulate_s': 0.0, 'filter_s': 0.0, 'simulate_cpu_s': 0.0, 'filter_cpu_s': 0.0,
              'filter_run_steps': 0, 'simulate_run_steps': 0}
    for j in done:
        for g in range(G):
            part = parts[j * G + g]
            stats = stats + part.stats
            for k in timing:
                timing[k] += part.timing[k]
    idx = np.concatenate([np.arange(*seed_ranges[j]) for j in done]) if done else \
        np.zeros(0, dtype=np.int64)
    runs = {'wm': None, 'oe': None, 'wm_kf': None}
    if spec.keep_runs:
        for name in runs:
            shape = (A_, M_) if name == 'wm_kf' else (A_, TH, M_)
            out = np.full(shape + (len(idx),), np.nan)
            at = 0
            for j in done:
                n = seed_ranges[j][1] - seed_ranges[j][0]
                for g, (m_lo, m_hi) in enumerate(groups):
                    src = getattr(parts[j * G + g], name)
                    out[..., m_lo:m_hi, at:at + n] = src[..., m_lo:m_hi, :]
                at += n
            runs[name] = out
    timing.update({'chunk_runs': chunk_runs, 'chunks': len(seed_ranges) * G,
                   'chunk_bytes': chunk_runs * per_run, 'executor': executor.name,
                   'workers': executor.workers, 'wall_s': wall})
    return SweepResult(assumed_names=names, model_names=tuple(mset.names),
                       probabilities=np.asarray(mset.probabilities, dtype=float),
                       thetas=spec.thetas, seeds=spec.seeds[idx], T=spec.T, stats=stats,
                       admissible=spec.admissible, timing=timing,
                       nees_states=spec.true[0].n_states if spec.nees_U is not None else 0,
                       **runs)


def _costs(model, Y, seq, x0, Xt, output_error=True, U=None):
    """Per-run W^m (2.7) and output error 1/T Σ |y_k - C x̂_k|² (or None), over k = 1..T,
    on time-major records Y (T+1, R, P) and Xt, the true x_0..x_T (T+1, R, N).

    The recursion (2.14) and the sums run together, step by step, so x̂ is never stored: the
    work per step stays in cache and only y_k and x_k stream from memory. N = P = 1 runs
    :class:`_ScalarCost`; otherwise the records are copied once to the runs-last layout of
    :func:`_costs_runs_last`, the one loop for N > 1 or P > 1 (a sweep's chunk calls it
    directly, with its records copied once for all its filters)."""
    T1, R, P = Y.shape
    if model.n_states == 1 and P == 1:
        sums = _ScalarCost(model, seq, T1, x0, R, output_error,
                           None if U is None else U[:, 0, 0])
        for k0 in range(0, T1, _COST_BLOCK):
            sums.add(k0, Y[k0:k0 + _COST_BLOCK, :, 0], Xt[k0:k0 + _COST_BLOCK, :, 0])
        return sums.result(T1 - 1)
    return _costs_runs_last(model, _runs_last(Y), seq, x0, _runs_last(Xt), output_error, U)


def _runs_last(records: np.ndarray) -> np.ndarray:
    """(T, R, n) time-major records as (T, n, R), contiguous."""
    return np.ascontiguousarray(records.transpose(0, 2, 1))


def _costs_runs_last(model, YT, seq, x0, XT, output_error=True, U=None):
    """:func:`_costs` on records with the runs along the last axis, YT (T+1, P, R) and
    XT (T+1, N, R), as :func:`_simulate_runs_last` leaves them: x̂ is (N, R), so each step's
    products F_k x̂, K_k y_k, C x̂ (and U_k' e for the NEES) are (N, N) times (N, R), the
    runs the long dimension (20 against 34 ns per run-step for N = 6 in the time-major
    layout, bench_montecarlo, which is why the time-major loop is gone), and the simulation
    skips its copies to the time-major layout. Every product is per run (column), so a run's
    cost does not depend on the others of the chunk (a lone run is padded to two: a
    one-column product takes BLAS's matrix-vector path)."""
    T1, P, R = YT.shape
    N = model.n_states
    if seq.error is not None and T1 > seq.n:
        raise seq.error
    n_tv = min(T1, seq.n - 1 if seq.steady else seq.n)
    F, K, C = seq.F, seq.K, model.C
    Ut = None if U is None else np.ascontiguousarray(U.transpose(0, 2, 1))
    x = np.array(np.broadcast_to(np.asarray(x0, dtype=float).reshape(N, 1), (N, R)))
    nxt, tmp = np.empty((N, R)), np.empty((N, R))
    acc = np.zeros((N, R))
    acc_o = np.zeros((P, R)) if output_error else None
    eo = np.empty((P, R))
    ztmp = np.empty(R)
    acc_n = np.zeros((N, R)) if U is not None else None
    zn = np.empty((N, R))
    for k in range(T1):
        i = k if k < n_tv else seq.n - 1
        np.matmul(F[i], x, out=nxt)
        if P == 1:
            np.multiply(K[i], YT[k], out=tmp)          # (N, 1) x (1, R): one rounding each
        else:
            np.matmul(K[i], YT[k], out=tmp)
        nxt += tmp
        x, nxt = nxt, x
        if k == 0:
            continue
        np.subtract(XT[k], x, out=tmp)
        if Ut is not None:          # NEES: |U_k' e_k|² = e_k' Σ_k^-1 e_k
            np.matmul(Ut[i], tmp, out=zn)
            zn *= zn
            acc_n += zn
        tmp *= tmp
        acc += tmp
        if output_error:
            if P == 1:
                _row_product(C[0], x, eo[0], ztmp)
            else:
                np.matmul(C, x, out=eo)
            np.subtract(YT[k], eo, out=eo)
            eo *= eo
            acc_o += eo
    return _finish_costs(acc.sum(axis=0), None if acc_o is None else acc_o.sum(axis=0),
                         None if acc_n is None else acc_n.sum(axis=0), T1 - 1)


class _ScalarCost:
    """The sums of :func:`_costs` for N = P = 1, fed a block of steps at a time (``add``).

    The same arithmetic in the same order as the general loop (x̂_k = f_k x̂_k-1 + K_k y_k,
    then the squared errors added over k = 1..T in order), with fewer numpy calls per step:
    a 1 x 1 product is a multiply by a float (one rounding either way, and 5x cheaper than
    matmul's call), K_k y_k and the errors are computed for a block of steps at once, and
    the sums of a block are one ``add.reduce`` over its rows (see :func:`_add_rows`: in
    order). Two numpy calls per step remain; the (block, R) buffers stay in cache and are
    this thread's workspace, shared by every instance (only x̂ is carried between blocks).
    """

    def __init__(self, model, seq, T1, x0, R, output_error, u):
        if seq.error is not None and T1 > seq.n:
            raise seq.error
        self.n_tv = min(T1, seq.n - 1 if seq.steady else seq.n)
        self.last = seq.n - 1
        self.f, self.k = seq.F[:, 0, 0], seq.K[:, 0, 0]
        self.c = float(model.C[0, 0])
        self.u = u
        self.x = np.array(np.broadcast_to(np.asarray(x0, dtype=float), (R, 1))[:, 0])
        self.acc = np.zeros(R)
        self.acc_o = np.zeros(R) if output_error else None
        self.acc_n = np.zeros(R) if u is not None else None

    def add(self, k0: int, y: np.ndarray, xt: np.ndarray):
        """Steps k0 .. k0 + len(y) - 1: y and the true x of those steps, (nb, R) each."""
        nb, R = y.shape
        i = np.arange(k0, k0 + nb)
        i[i >= self.n_tv] = self.last
        ky = _buffer('cost_ky', (nb, R), True)
        xh = _buffer('cost_xh', (nb, R), True)
        steady = i[0] == self.last              # one gain for the whole block
        # a float factor multiplies 3x faster than a broadcast column (bench_montecarlo)
        np.multiply(y, float(self.k[self.last]) if steady else self.k[i][:, None], out=ky)
        x, mul = self.x, np.multiply
        for o, kyj, f in zip(list(xh), list(ky), self.f[i].tolist()):
            mul(x, f, out=o)
            o += kyj
            x = o
        self.x[...] = x                         # the next user of the buffer overwrites it
        s = 1 if k0 == 0 else 0                 # the costs start at k = 1
        if nb == s:
            return
        d = _buffer('cost_d', (nb - s, R), True)
        np.subtract(xt[s:], xh[s:], out=d)
        if self.u is not None:                  # NEES: (e_k u_k)² = e_k Σ_k^-1 e_k
            z = ky[:nb - s]                     # K y is spent: reuse its rows
            np.multiply(d, float(self.u[self.last]) if steady else self.u[i[s:]][:, None],
                        out=z)
            np.square(z, out=z)                 # z * z, one rounding, a faster loop
            _add_rows(z, self.acc_n)
        np.square(d, out=d)
        _add_rows(d, self.acc)
        if self.acc_o is not None:
            np.multiply(xh[s:], self.c, out=d)
            np.subtract(y[s:], d, out=d)
            np.square(d, out=d)
            _add_rows(d, self.acc_o)

    def result(self, T: int):
        return _finish_costs(self.acc, self.acc_o, self.acc_n, T)


def _add_rows(d: np.ndarray, into: np.ndarray):
    """into + d_0 + d_1 + ... in this order, per run (column). add.reduce over the rows adds
    them one after the other (its inner loop runs along the runs), 3x cheaper than a row
    loop here; with one run the reduction axis would be its inner loop, summed pairwise,
    so one run is added row by row. (add.accumulate is sequential too but strides down
    the columns: 20x slower.)"""
    if d.shape[1] == 1:
        for row in d:
            into += row
        return
    d[0] += into
    np.add.reduce(d, axis=0, out=into)


class _ScalarPlant:
    """x_k and y_k of (2.1) for a scalar plant, a block of steps at a time (``block``),
    from :func:`draw_noise`'s (X0, (T, S, 2)) pair: :func:`simulate_runs`' arithmetic
    (x_k+1 = a x_k + b w_k+1, y_k = c x_k + d v_k, each product one rounding), so the
    records of ``simulate``, bit for bit, without holding more than a block of them."""

    def __init__(self, model, noise, x0=None):
        X0, eps = noise
        self.T, S, _ = eps.shape
        self.a, self.b, self.c, self.d = (float(M[0, 0]) for M in
                                          (model.A, model.B, model.C, model.D))
        self.V, self.W = eps[:, :, 0], eps[:, :, 1]
        if X0 is not None:
            self.x = np.array(X0[:, 0])
        elif x0 is not None:
            self.x = np.full(S, float(np.asarray(x0, dtype=float).reshape(1)[0]))
        else:
            self.x = np.zeros(S)

    def block(self, k0: int, X: np.ndarray, Y: np.ndarray):
        """Fill X and Y (nb, S) with x_k, y_k for k = k0 .. k0 + nb - 1."""
        nb = X.shape[0]
        k1 = k0 + nb
        a = self.a
        bw = self.W[k0:k1] if self.b == 1.0 else np.multiply(
            self.W[k0:k1], self.b, out=_buffer('plant_bw', (nb, X.shape[1]), True))
        X[0] = self.x
        rows, bws = list(X), list(bw)
        mul, add = np.multiply, np.add
        for prev, nxt, w in zip(rows, rows[1:], bws):
            if a != 1.0:                        # 1.0 * x is x: skip the multiply
                mul(prev, a, out=nxt)
                nxt += w
            else:
                add(prev, w, out=nxt)
        if k1 < self.T:                         # x_k1 = a x_k1-1 + b w_k1, the next block's
            if a != 1.0:
                mul(rows[-1], a, out=self.x)
                self.x += bws[-1]
            else:
                add(rows[-1], bws[-1], out=self.x)
        V = self.V[k0:k1]
        dv = V if self.d == 1.0 else np.multiply(V, self.d, out=_buffer(
            'plant_dv', X.shape, True))
        if self.c == 1.0:
            np.add(X, dv, out=Y)               # C x + D v in one pass when C x is x
        else:
            np.multiply(X, self.c, out=Y)
            Y += dv


def _finish_costs(acc, acc_o, acc_n, T):
    """(W^m, output error or None, NEES or None) per run from the sums over k = 1..T."""
    cost = acc / T
    if not np.all(np.isfinite(cost)):
        # a non-finite sample reaches every later x̂, so the sums show it at no extra cost:
        # the step's policy (a NaN is refused, never filtered) holds here too
        bad = np.flatnonzero(~np.isfinite(cost))
        raise ValueError(f'Monte Carlo: non-finite entries in the records or the states of '
                         f'runs {bad[:5].tolist()} (an unstable or overflowing true model?)')
    nees = None if acc_n is None else acc_n / T
    if acc_o is None:
        return cost, None, nees
    return cost, acc_o / T, nees


__all__ = ['CHUNK_RUNS', 'MIN_CHUNK_RUNS', 'ExistenceError', 'SweepIncomplete', 'SweepResult',
           'SweepStats', 'draw_noise', 'exact_sum', 'merge_all', 'pcg64_states',
           'release_workspace', 'run_bytes', 'run_sweep', 'simulate_runs', 'split_seeds']
