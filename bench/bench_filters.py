"""Filter step and batch throughput: ours against filterpy, pykalman and a C loop (gcc -O2).

Same process, same model, same data. Prints absolute numbers (min and median over repeats)
and ratios; ``--json PATH`` writes the rows for bench/run_all.py. Not a test: no asserts on
timings. Run: ``.venv/bin/python bench/bench_filters.py [--quick]``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

# Single-threaded BLAS: the comparison is with serial C loops, and on a shared 2-core
# machine BLAS threads only wait for each other at these matrix sizes.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from rs_estimator.fast import FastStepper, clear_cache, filter_records, gain_sequence  # noqa
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter, existence_bound  # noqa
from rs_estimator.model import LinearGaussianModel  # noqa: E402
from rs_estimator.plant import simulate  # noqa: E402

_LIB = None


def c_library():
    """Compile bench/c_reference.c with the system gcc -O2 (once) and load it."""
    global _LIB
    if _LIB is None:
        out = os.path.join(tempfile.gettempdir(), f'rs_bench_ref_{os.getpid()}.so')
        subprocess.run(['gcc', '-O2', '-shared', '-fPIC', '-o', out,
                        os.path.join(HERE, 'c_reference.c'), '-lm'], check=True)
        lib = ctypes.CDLL(out)
        dp = np.ctypeslib.ndpointer(dtype=np.float64, flags='C_CONTIGUOUS')
        i = ctypes.c_int
        lib.kf_full.argtypes = [i, i, i] + [dp] * 8
        lib.kf_full.restype = i
        lib.kf_fixed.argtypes = [i, i, i] + [dp] * 5
        lib.mc_full.argtypes = [i, i, i, i] + [dp] * 10
        lib.mc_full.restype = i
        lib.mc_fixed.argtypes = [i, i, i, i] + [dp] * 7
        d = ctypes.c_double
        lib.kf_scalar.argtypes = [i] + [d] * 6 + [dp] * 2
        lib.mc_scalar.argtypes = [i, i] + [d] * 6 + [dp] * 4
        _LIB = lib
    return _LIB


def c64(a):
    return np.ascontiguousarray(a, dtype=np.float64)


def timed(fn, repeats):
    """(min, median) seconds of ``fn()`` over ``repeats`` runs."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def interleaved(jobs, repeats):
    """{name: (min, median) seconds}, running every job once per round for ``repeats``
    rounds, so that a change of machine load affects all of them alike."""
    times = {name: [] for name in jobs}
    for _ in range(repeats):
        for name, fn in jobs.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (min(v), statistics.median(v)) for name, v in times.items()}


def bench_model(N, P, seed=0):
    rng = np.random.default_rng(seed + 10 * N + P)
    A = rng.standard_normal((N, N))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return LinearGaussianModel(A, 0.5 * rng.standard_normal((N, N)) + 0.5 * np.eye(N),
                               rng.standard_normal((P, N)), 0.7 * np.eye(P))


def filterpy_loop(model, Y):
    from filterpy.kalman import KalmanFilter as FKF
    N, P = model.n_states, model.n_outputs
    f = FKF(dim_x=N, dim_z=P)
    f.F, f.H, f.Q, f.R = (np.array(M) for M in (model.A, model.C, model.BBt, model.DDt))
    f.x, f.P = np.zeros(N), np.eye(N)
    out = np.empty((len(Y), N))
    f.update(Y[0])
    out[0] = f.x
    for k in range(1, len(Y)):
        f.predict()
        f.update(Y[k])
        out[k] = f.x
    return out


def pykalman_filter(model, Y):
    from pykalman import KalmanFilter as PKF
    N = model.n_states
    kf = PKF(transition_matrices=np.array(model.A), observation_matrices=np.array(model.C),
             transition_covariance=np.array(model.BBt),
             observation_covariance=np.array(model.DDt),
             initial_state_mean=np.zeros(N), initial_state_covariance=np.eye(N))
    return kf.filter(Y)[0]


def run(quick=False):
    rows = []
    reps = 3 if quick else 7
    T_batch = 2000 if quick else 10000
    T_step = 1000 if quick else 3000
    T_pyk = 500 if quick else 2000
    lib = c_library()
    m1 = bench_model(1, 1)                  # warm-up: imports and first calls are not timed
    filter_records(m1, simulate(m1, 200, seed=0).y)
    # (N, P, model seed): seed 0 of N = 6, P = 1 has a nearly unobservable mode (the Riccati
    # takes ~560 steps to converge); seed 3 is typical (~50 steps; seeds 1-5: 145, 20, 50, 51,
    # 37). Both are reported.
    for N, P, seed in ((1, 1, 0), (1, 3, 0), (2, 1, 0), (2, 3, 0), (6, 1, 0), (6, 1, 3),
                       (6, 3, 0)):
        model = bench_model(N, P, seed)
        Y = c64(simulate(model, T_batch, seed=1).y)
        ref_x = KalmanFilter(model).filter(Y)
        theta = 0.5 * existence_bound(model)
        ys = list(Y[:T_step])
        fs = FastStepper(KalmanFilter(model))
        rsf = FastStepper(RiskSensitiveFilter(model, theta=theta))
        for y in ys:                       # reach the steady state (the node's regime)
            fs.step(y)
            rsf.step(y)
        ref = KalmanFilter(model)
        yf = [float(v) for v in Y[:T_step, 0]]
        Xc, Xf = np.empty((T_batch, N)), np.empty((T_batch, N))
        args = [c64(model.A), c64(model.BBt), c64(model.C), c64(model.DDt), np.zeros(N),
                c64(np.eye(N)), Y, Xc]
        seq = gain_sequence(model, 0.0, None, None, max_steps=T_batch)
        fargs = [c64(seq.F[-1]), c64(seq.K[-1]), np.zeros(N), Y, Xf]
        sargs = [float(model.A[0, 0]), float(model.BBt[0, 0]), float(model.C[0, 0]),
                 float(model.DDt[0, 0]), 0.0, 1.0, Y, Xc]

        def steps(f, data):
            def loop():
                for y in data:
                    f(y)
            return loop

        def cold(th=0.0):
            clear_cache()
            return filter_records(model, Y, th)

        # Every job once per round, rounds repeated: load drifts hit all of them alike.
        jobs = {
            'filterpy': lambda: filterpy_loop(model, Y[:T_step]),
            'pykalman': lambda: pykalman_filter(model, Y[:T_pyk]),
            'ref_step': steps(ref.step, ys),
            'fast_step': steps(fs.step, ys),
            'rs_fast_step': steps(rsf.step, ys),
            'batch_cold': cold,
            'batch_warm': lambda: filter_records(model, Y),
            'rs_batch_cold': lambda: cold(theta),
            # the first call the README shows: the filter object's own filter(), cold cache
            'kf_filter': lambda: (clear_cache(), KalmanFilter(model).filter(Y)),
            'rs_filter': lambda: (clear_cache(),
                                  RiskSensitiveFilter(model, theta=theta).filter(Y)),
            'c_full': lambda: lib.kf_full(T_batch, N, P, *args),
            'c_fixed': lambda: lib.kf_fixed(T_batch, N, P, *fargs),
        }
        if N == 1 and P == 1:
            jobs['scalar'] = steps(fs.step_scalar, yf)
            jobs['c_scalar'] = lambda: lib.kf_scalar(T_batch, *sargs)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            tm = interleaved(jobs, reps)
        fp_x = filterpy_loop(model, Y[:T_step])
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            pk_x = pykalman_filter(model, Y[:T_pyk])
        fast_x = filter_records(model, Y)
        lib.kf_full(T_batch, N, P, *args)
        fp_step = tm['filterpy'][0] / T_step
        pk_step = tm['pykalman'][0] / T_pyk
        st, rst, rss = tm['fast_step'], tm['ref_step'], tm['rs_fast_step']
        sc = tm.get('scalar')
        bc, bw, brs = tm['batch_cold'], tm['batch_warm'], tm['rs_batch_cold']
        kff, rsff = tm['kf_filter'], tm['rs_filter']
        cf, cx, cs = tm['c_full'], tm['c_fixed'], tm.get('c_scalar')
        # consistency of every implementation with the reference (printed, not asserted)
        diffs = {'filterpy': float(np.max(np.abs(fp_x - ref_x[:T_step]))),
                 'pykalman': float(np.max(np.abs(pk_x - ref_x[:T_pyk]))),
                 'fast_batch': float(np.max(np.abs(fast_x - ref_x))),
                 'c_full': float(np.max(np.abs(Xc - ref_x)))}
        fp_batch = fp_step * T_batch
        row = {
            'N': N, 'P': P, 'seed': seed, 'T_batch': T_batch, 'riccati_steps': seq.n,
            'filterpy_step_us': fp_step * 1e6, 'pykalman_step_us': pk_step * 1e6,
            'ref_step_us': rst[0] / T_step * 1e6,
            'fast_step_us': st[0] / T_step * 1e6, 'fast_step_med_us': st[1] / T_step * 1e6,
            'rs_fast_step_us': rss[0] / T_step * 1e6,
            'scalar_step_us': None if sc is None else sc[0] / T_step * 1e6,
            'c_full_step_ns': cf[0] / T_batch * 1e9, 'c_fixed_step_ns': cx[0] / T_batch * 1e9,
            'c_scalar_step_ns': None if cs is None else cs[0] / T_batch * 1e9,
            'batch_cold_ms': bc[0] * 1e3, 'batch_cold_med_ms': bc[1] * 1e3,
            'batch_warm_ms': bw[0] * 1e3, 'rs_batch_cold_ms': brs[0] * 1e3,
            'filterpy_batch_ms': fp_batch * 1e3,
            'ratio_step': fp_step / (st[0] / T_step),
            'ratio_scalar': None if sc is None else fp_step / (sc[0] / T_step),
            'ratio_batch_cold': fp_batch / bc[0], 'ratio_batch_warm': fp_batch / bw[0],
            'ratio_rs_batch_cold': fp_batch / brs[0],
            'kf_filter_ms': kff[0] * 1e3, 'rs_filter_ms': rsff[0] * 1e3,
            'ratio_kf_filter': fp_batch / kff[0], 'ratio_rs_filter': fp_batch / rsff[0],
            'ratio_pykalman_batch_cold': pk_step * T_batch / bc[0],
            'max_abs_diff': diffs,
        }
        rows.append(row)
        print(f'N={N} P={P} seed={seed}: filterpy {row["filterpy_step_us"]:.2f} us/step, pykalman '
              f'{row["pykalman_step_us"]:.2f}, reference step {row["ref_step_us"]:.2f}, fast '
              f'step {row["fast_step_us"]:.3f} ({row["ratio_step"]:.1f}x)'
              + ('' if sc is None else f', scalar {row["scalar_step_us"]:.3f} '
                 f'({row["ratio_scalar"]:.0f}x)')
              + f'; batch T={T_batch}: cold {row["batch_cold_ms"]:.2f} ms '
              f'({row["ratio_batch_cold"]:.0f}x filterpy), warm {row["batch_warm_ms"]:.2f} ms; '
              f'KalmanFilter.filter {row["kf_filter_ms"]:.2f} ms ({row["ratio_kf_filter"]:.0f}x), '
              f'RiskSensitiveFilter.filter {row["rs_filter_ms"]:.2f} ms '
              f'({row["ratio_rs_filter"]:.0f}x); '
              f'C full {row["c_full_step_ns"]:.1f} ns/step, C fixed '
              f'{row["c_fixed_step_ns"]:.1f} ns/step; diffs {diffs}', flush=True)
    # scaling of the batch path with T (N = 1 and 6, P = 1)
    scaling = []
    for N in (1, 6):
        model = bench_model(N, 1)
        for T in ((1000, 10000) if quick else (1000, 10000, 100000)):
            Y = simulate(model, T, seed=2).y
            t = timed(lambda: (clear_cache(), filter_records(model, Y)), 3)[0]
            scaling.append({'N': N, 'P': 1, 'T': T, 'batch_ms': t * 1e3,
                            'ns_per_step': t / T * 1e9})
            print(f'scaling N={N} T={T}: {t * 1e3:.2f} ms ({t / T * 1e9:.0f} ns/step)')
    return {'filters': rows, 'batch_scaling': scaling}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--json')
    args = ap.parse_args()
    res = run(args.quick)
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(res, fh, indent=1)


if __name__ == '__main__':
    main()
