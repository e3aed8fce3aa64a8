"""Monte Carlo throughput: the batched engine per run-step against a serial C loop (gcc -O2),
the sweep on 1 and 2 Dask workers, and the per-task overhead.

The engine (rs_estimator.montecarlo.run_sweep) filters every run of a chunk at once with one
shared Riccati per (assumed model, θ), W^m accumulated in the same pass; the C loop filters
the same records one run after the other (the full Kalman step with its Riccati each step,
and the steady-gain loop), both accumulating W^m (2.7). Simulation is timed apart, and the
sum simulation + filtering per run-step is set against issue 18's targets (25 ns for N = 1,
150 for N = 6); wall and thread-CPU times are both kept (the machine is shared: CPU time is
the work's own cost). The worker rows run the same Example 1 sweep in process, on a
LocalCluster of 1 and of 2 workers (results checked bit-identical), and time a no-op task.
``--repeat K`` measures simulation + filtering per run-step K times (issue 18 item 5) beside
a serial C loop that simulates and filters the same noise (``--sim-only``: nothing else).
``--json PATH`` for bench/run_all.py. Not a test: no timing asserts.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import time

# Single-threaded BLAS: the comparison is with serial C loops, and on a shared 2-core
# machine BLAS threads only wait for each other at these matrix sizes.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from bench_filters import bench_model, c64, c_library, timed  # noqa: E402
from rs_estimator.fast import gain_sequence  # noqa: E402
from rs_estimator.filters import existence_bound  # noqa: E402
from rs_estimator.model import LinearGaussianModel, ModelSet  # noqa: E402
from rs_estimator.montecarlo import (draw_noise, run_bytes, run_sweep,  # noqa: E402
                                     simulate_runs)


def example1():
    base = LinearGaussianModel(1.0, 1.0, 1.0, 1.0)
    true = ModelSet([base.replace(A=0.8), base.replace(A=0.9), base],
                    names=['A=0.8', 'A=0.9', 'A=1.0'])
    return LinearGaussianModel(0.9, 1.0, 1.0, 1.2), true, 0.5


def six_state():
    m = bench_model(6, 1)
    return m, ModelSet([m, m.replace(A=0.97 * m.A)]), 0.5 * existence_bound(m)


def c_per_run_step(model, true_model, T, runs):
    """ns per run-step of the serial C loops (full KF, steady gain) on the same records."""
    lib = c_library()
    X, Y = simulate_runs(true_model, T, range(runs))
    Xr, Yr = c64(X.transpose(1, 0, 2)), c64(Y.transpose(1, 0, 2))
    N, P = model.n_states, model.n_outputs
    work, wm = np.empty((T, N)), np.empty(runs)
    args = [c64(model.A), c64(model.BBt), c64(model.C), c64(model.DDt), np.zeros(N),
            c64(np.eye(N)), Yr, Xr, work, wm]
    full = timed(lambda: lib.mc_full(runs, T, N, P, *args), 3)[0]
    seq = gain_sequence(model, 0.0, None, None, max_steps=100000)
    fargs = [c64(seq.F[-1]), c64(seq.K[-1]), np.zeros(N), Yr, Xr, work, wm]
    fixed = timed(lambda: lib.mc_fixed(runs, T, N, P, *fargs), 3)[0]
    scalar = None
    if N == 1 and P == 1:
        sargs = [float(model.A[0, 0]), float(model.BBt[0, 0]), float(model.C[0, 0]),
                 float(model.DDt[0, 0]), 0.0, 1.0, Yr, Xr, work, wm]
        scalar = timed(lambda: lib.mc_scalar(runs, T, *sargs), 3)[0] / (runs * T) * 1e9
    return full / (runs * T) * 1e9, fixed / (runs * T) * 1e9, scalar


def c_sim_per_run_step(assumed, true_model, T, runs):
    """The scalar plant simulated and filtered by one serial C loop (mc_sim_scalar: the
    steady-gain KF, W^m accumulated) from the engine's own noise, ns per run-step, and the
    noise draws themselves (draw_noise, numpy), CPU ns per seed-step: the part no loop
    avoids (the seeding contract fixes the generator and its normal sampler)."""
    lib = c_library()
    d = ctypes.c_double
    lib.mc_sim_scalar.argtypes = [ctypes.c_int, ctypes.c_int] + [d] * 6 + [
        np.ctypeslib.ndpointer(dtype=np.float64, flags='C_CONTIGUOUS')] * 2
    seeds = list(range(runs))
    draws = []
    for _ in range(3):
        c0 = time.thread_time()
        _, noise = draw_noise(seeds, T, 2)
        draws.append(time.thread_time() - c0)
    E = c64(noise.transpose(1, 0, 2))                      # (runs, T, 2), run after run
    seq = gain_sequence(assumed, 0.0, None, None, max_steps=100000)
    wm = np.empty(runs)
    m = true_model
    args = [float(M[0, 0]) for M in (m.A, m.B, m.C, m.D)]
    args += [float(seq.F[-1, 0, 0]), float(seq.K[-1, 0, 0]), E, wm]
    loops = []
    for _ in range(3):                     # thread CPU time, as the engine's
        c0 = time.thread_time()
        lib.mc_sim_scalar(runs, T, *args)
        loops.append(time.thread_time() - c0)
    return min(loops) / (runs * T) * 1e9, min(draws) / (runs * T) * 1e9


def sweep_numbers(assumed, true, theta, runs, T, output_error=False, **kw):
    t0 = time.perf_counter()
    r = run_sweep(assumed, true, [theta], range(runs), T, keep_runs=False,
                  output_error=output_error, **kw)
    wall = time.perf_counter() - t0
    tm = r.timing
    f, s = tm['filter_run_steps'], tm['simulate_run_steps']
    return {'runs': runs, 'T': T, 'models': len(r.model_names), 'wall_s': wall,
            'filter_ns_per_run_step': tm['filter_s'] / f * 1e9,
            'simulate_ns_per_run_step': tm['simulate_s'] / s * 1e9,
            'filter_cpu_ns_per_run_step': tm['filter_cpu_s'] / f * 1e9,
            'simulate_cpu_ns_per_run_step': tm['simulate_cpu_s'] / s * 1e9,
            'chunk_runs': tm['chunk_runs'], 'chunks': tm['chunks'],
            'chunk_bytes': tm['chunk_bytes'],
            'W_rs': float(r.expected_cost()[0][0, 0]), 'W_kf': float(r.kf_expected_cost()[0][0])}


def _noop(x):
    return x


def workers_numbers(quick):
    """The Example 1 sweep in process and on 1 and 2 LocalCluster workers; a no-op task."""
    from rs_estimator.executor import DaskExecutor, InProcessExecutor
    a, t, th = example1()
    runs, T, chunk = (2048, 1000, 512) if quick else (8192, 1000, 1024)
    rows = []
    ref = None
    for label, make in (('in process', InProcessExecutor), ('1 worker', lambda: DaskExecutor(1)),
                        ('2 workers', lambda: DaskExecutor(2))):
        with make() as ex:
            run_sweep(a, t, [th], range(4 * chunk), T, keep_runs=False, chunk_runs=chunk,
                      executor=ex)             # warm the workers (imports, chunk buffers)
            t0 = time.perf_counter()
            r = run_sweep(a, t, [th], range(runs), T, keep_runs=False, chunk_runs=chunk,
                          executor=ex)
            wall = time.perf_counter() - t0
            same = ref is None or r.stats.equals(ref.stats)
            ref = ref or r
            n = 200
            t0 = time.perf_counter()
            for _ in ex.map_unordered(_noop, range(n)):
                pass
            task_us = (time.perf_counter() - t0) / n * 1e6
        steps = r.timing['simulate_run_steps']
        rows.append({'executor': label, 'runs': runs, 'models': len(t), 'T': T,
                     'chunk_runs': chunk, 'chunks': r.timing['chunks'], 'wall_s': wall,
                     'wall_ns_per_run_step': wall / steps * 1e9,
                     'cpu_ns_per_run_step': (r.timing['simulate_cpu_s'] +
                                             r.timing['filter_cpu_s']) / steps * 1e9,
                     'task_overhead_us': task_us, 'same_result': same})
        print(f'sweep {label}: {runs} runs x {len(t)} models x T={T}, {r.timing["chunks"]} '
              f'chunks: {wall:.2f} s wall ({rows[-1]["wall_ns_per_run_step"]:.1f} ns per '
              f'simulated run-step), no-op task {task_us:.0f} µs, same result: {same}',
              flush=True)
    return rows


def hundred_nodes(case6, overhead_us, cores_per_node=32, nodes=100):
    """What a large θ tuning job takes on 100 nodes, by the CPU costs measured here (N = 6):
    200 sampled models x 21 θ x 10^5 seeds x T = 1000, one model per chunk of 1024 seeds.
    With one model per chunk a seed's noise is drawn per model (here it is shared by 2), so
    the simulation cost is counted twice; the scheduler is taken to hand out one task per
    measured no-op task time."""
    job = {'N': 6, 'true_models': 200, 'thetas': 21, 'seeds': 100_000, 'T': 1000,
           'chunk_runs': 1024, 'models_per_chunk': 1}
    sim_steps = job['true_models'] * job['seeds'] * (job['T'] + 1)
    filt_steps = sim_steps * job['thetas']              # the KF (θ = 0) + 20 RS filters
    cpu_s = (2 * case6['simulate_cpu_ns_per_run_step'] * sim_steps +
             case6['filter_cpu_ns_per_run_step'] * filt_steps) * 1e-9
    chunks = -(-job['seeds'] // job['chunk_runs']) * job['true_models']
    workers = nodes * cores_per_node
    waves = -(-chunks // workers)
    wall_s = waves * cpu_s / chunks + chunks * overhead_us * 1e-6
    return {**job, 'nodes': nodes, 'cores_per_node': cores_per_node, 'chunks': chunks,
            'chunk_cpu_s': cpu_s / chunks, 'cpu_hours': cpu_s / 3600,
            'wall_minutes_100_nodes': wall_s / 60,
            'chunk_mb': run_bytes(case6_model(), job['T']) * job['chunk_runs'] / 2 ** 20}


def case6_model():
    return six_state()[0]


def sim_filter_runs(repeat, quick=False):
    """Issue 18 item 5, ``repeat`` times: simulation + filtering per run-step of the two
    cases (wall and thread CPU, the load average before and after), beside the serial C
    loop that simulates and filters the same N = 1 noise (plus numpy's draws, shared by
    the 3 true models as in the engine)."""
    rows = []
    a1, t1, th1 = example1()
    a6, t6, th6 = six_state()
    for i in range(repeat):
        load0 = os.getloadavg()[0]
        stamp = time.strftime('%H:%M:%S', time.gmtime())
        s1 = sweep_numbers(a1, t1, th1, 2000 if quick else 10000, 1000)
        s6 = sweep_numbers(a6, t6, th6, 500 if quick else 4000, 500)
        c_sim, draw = c_sim_per_run_step(a1, t1.models[0], 1001, 500 if quick else 2000)
        row = {'utc': stamp, 'load_before': load0, 'load_after': os.getloadavg()[0]}
        for tag, v in (('n1', s1), ('n6', s6)):
            row.update({f'{tag}_sim_ns': v['simulate_ns_per_run_step'],
                        f'{tag}_filter_ns': v['filter_ns_per_run_step'],
                        f'{tag}_sum_wall_ns': v['simulate_ns_per_run_step'] +
                        v['filter_ns_per_run_step'],
                        f'{tag}_sum_cpu_ns': v['simulate_cpu_ns_per_run_step'] +
                        v['filter_cpu_ns_per_run_step']})
        row.update({'c_sim_filter_ns': c_sim, 'draw_cpu_ns_per_seed_step': draw,
                    'c_plus_draws_ns': c_sim + draw / len(t1)})
        rows.append(row)
        print(f'run {i + 1}/{repeat} {stamp} UTC, load {row["load_before"]:.2f} / '
              f'{row["load_after"]:.2f}: N = 1 sim {row["n1_sim_ns"]:.1f} + filter '
              f'{row["n1_filter_ns"]:.1f} = {row["n1_sum_wall_ns"]:.1f} ns wall, '
              f'{row["n1_sum_cpu_ns"]:.1f} CPU (target 25); C sim + filter loop '
              f'{c_sim:.1f} ns + numpy draws {draw:.1f} ns per seed-step / {len(t1)} models '
              f'= {row["c_plus_draws_ns"]:.1f}; N = 6 {row["n6_sum_wall_ns"]:.1f} wall, '
              f'{row["n6_sum_cpu_ns"]:.1f} CPU (target 150)', flush=True)
    return rows


def run(quick=False, repeat=0, sim_only=False):
    out = {'cases': [], 'scaling': []}
    # warm-up: imports (scipy.signal for few-run chunks) and first-call costs are not timed
    a, t, th = example1()
    for runs in (4, 200):
        run_sweep(a, t, [th], range(runs), 100, keep_runs=False)
    if repeat:
        out['sim_filter_runs'] = sim_filter_runs(repeat, quick)
    if sim_only:
        return out
    for name, (assumed, true, theta), runs, T, c_runs in (
            ('N=1 (Example 1)', example1(), 2000 if quick else 10000, 1000,
             500 if quick else 2000),
            ('N=6, P=1', six_state(), 500 if quick else 4000, 500, 200 if quick else 1000)):
        s = sweep_numbers(assumed, true, theta, runs, T)
        s_oe = sweep_numbers(assumed, true, theta, runs, T, output_error=True)
        exact = sweep_numbers(assumed, true, theta, min(runs, 1000), T,
                              exact_simulation=True)
        fo = s_oe['filter_ns_per_run_step']
        c_full, c_fixed, c_scalar = c_per_run_step(assumed, true.models[0], T, c_runs)
        if c_scalar is not None:        # the best serial C loop is the floor
            c_full = min(c_full, c_scalar)
        row = {'case': name, 'N': assumed.n_states, 'theta': theta, **s,
               'with_output_error_ns_per_run_step': fo, 'c_full_ns_per_run_step': c_full,
               'c_fixed_ns_per_run_step': c_fixed,
               'ratio_vs_c_full': c_full / s['filter_ns_per_run_step'],
               'ratio_vs_c_fixed': c_fixed / s['filter_ns_per_run_step'],
               'sim_plus_filter_ns': s['simulate_ns_per_run_step'] +
               s['filter_ns_per_run_step'],
               'sim_plus_filter_cpu_ns': s['simulate_cpu_ns_per_run_step'] +
               s['filter_cpu_ns_per_run_step'],
               'exact_simulate_ns_per_run_step': exact['simulate_ns_per_run_step'],
               'target_ns': 25.0 if assumed.n_states == 1 else 150.0}
        out['cases'].append(row)
        print(f'{name}: {runs} runs x {len(true)} models x T={T}, KF + RS(θ={theta:.3g}): '
              f'filter+W^m {row["filter_ns_per_run_step"]:.2f} ns/run-step (with output '
              f'error {fo:.2f}), simulation {row["simulate_ns_per_run_step"]:.1f} ns/run-step; '
              f'C serial full KF {c_full:.1f} ns, C steady gain {c_fixed:.1f} ns '
              f'-> {row["ratio_vs_c_full"]:.1f}x the C full loop, '
              f'{row["ratio_vs_c_fixed"]:.2f}x the C steady loop; wall {s["wall_s"]:.1f} s; '
              f'simulation + filtering {row["sim_plus_filter_ns"]:.1f} ns/run-step '
              f'(CPU {row["sim_plus_filter_cpu_ns"]:.1f}; target {row["target_ns"]:.0f}); '
              f'serial-exact simulation {row["exact_simulate_ns_per_run_step"]:.1f} ns',
              flush=True)
    assumed, true, theta = example1()
    for runs in ((100, 1000) if quick else (100, 1000, 10000)):
        s = sweep_numbers(assumed, ModelSet([true.models[1]]), theta, runs, 1000)
        out['scaling'].append({'N': 1, **s})
        print(f'scaling N=1 runs={runs}: {s["filter_ns_per_run_step"]:.2f} ns/run-step')
    for N in (1, 2, 6):
        m = bench_model(N, 1)
        th = 0.5 * existence_bound(m)
        s = sweep_numbers(m, m, th, 500 if quick else 2000, 500)
        out['scaling'].append({'N': N, **s})
        print(f'scaling N={N} runs={s["runs"]}: {s["filter_ns_per_run_step"]:.2f} ns/run-step')
    out['workers'] = workers_numbers(quick)
    six = next(c for c in out['cases'] if c['N'] == 6)
    out['hundred_nodes'] = hundred_nodes(six, out['workers'][-1]['task_overhead_us'])
    h = out['hundred_nodes']
    print(f'100 nodes x {h["cores_per_node"]} cores, N = 6, {h["true_models"]} models x '
          f'{h["thetas"]} θ x {h["seeds"]} seeds x T = {h["T"]}: {h["cpu_hours"]:.0f} CPU h, '
          f'{h["chunks"]} chunks of {h["chunk_cpu_s"]:.1f} s and {h["chunk_mb"]:.0f} MB, '
          f'about {h["wall_minutes_100_nodes"]:.1f} min on 100 nodes')
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--json')
    ap.add_argument('--repeat', type=int, default=0, metavar='K',
                    help='issue 18 item 5: simulation + filtering per run-step, K runs')
    ap.add_argument('--sim-only', action='store_true',
                    help='only the --repeat runs (no C filter table, scaling, workers)')
    args = ap.parse_args()
    if args.repeat < 0:
        ap.error(f'--repeat must be >= 0, got {args.repeat}')
    res = run(args.quick, args.repeat, args.sim_only)
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(res, fh, indent=1)


if __name__ == '__main__':
    main()
