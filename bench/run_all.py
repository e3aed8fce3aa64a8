"""Run every bench and write bench/results.md (the table the README includes).

    .venv/bin/python bench/run_all.py [--quick]
        [--only filters,montecarlo,estimation,node,replay,mm,time]

Each bench runs in its own process with ``--json PATH`` (and ``--quick``). bench_filters.py
and bench_montecarlo.py are rendered here. Other benches (bench_node.py, bench_replay.py)
are run when present: if they accept ``--json`` their file is merged -- a ``"markdown"``
string is included as it is, a ``"rows"`` list of flat dicts becomes a table -- otherwise
their stdout is quoted. Benchmarks are not tests: nothing here asserts on a timing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BENCHES = (('filters', 'bench_filters.py'), ('montecarlo', 'bench_montecarlo.py'),
           ('estimation', 'bench_estimation.py'), ('node', 'bench_node.py'),
           ('replay', 'bench_replay.py'), ('mm', 'bench_mm.py'), ('time', 'bench_time.py'))


def run_bench(script: str, quick: bool, timeout: float):
    """(json or None, stdout, returncode) of one bench in a subprocess."""
    path = os.path.join(HERE, script)
    help_text = subprocess.run([sys.executable, path, '--help'], capture_output=True,
                               text=True, timeout=120, cwd=ROOT).stdout
    fd, out = tempfile.mkstemp(suffix='.json', prefix='rs_bench_')
    os.close(fd)
    cmd = [sys.executable, path]
    if '--json' in help_text:
        cmd += ['--json', out]
    if quick and '--quick' in help_text:
        cmd.append('--quick')
    print(f'$ {" ".join(os.path.relpath(c, ROOT) if c == path else c for c in cmd)}',
          flush=True)
    try:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, timeout=timeout, cwd=ROOT)
        stdout, rc = proc.stdout, proc.returncode
    except subprocess.TimeoutExpired as exc:
        stdout, rc = (exc.stdout or b'').decode(errors='replace') + '\n[timed out]', -1
    print(stdout, flush=True)
    data = None
    if os.path.getsize(out):
        with open(out) as fh:
            data = json.load(fh)
    os.unlink(out)
    return data, stdout, rc


def fmt(v, digits=3):
    if v is None:
        return '–'
    if isinstance(v, float):
        if v == 0:
            return '0'
        if abs(v) >= 100:
            return f'{v:.0f}'
        return f'{v:.{digits}g}'
    return str(v)


def table(headers, rows):
    lines = ['| ' + ' | '.join(headers) + ' |', '|' + '|'.join('---' for _ in headers) + '|']
    lines += ['| ' + ' | '.join(fmt(c) for c in r) + ' |' for r in rows]
    return '\n'.join(lines)


def met(value, target):
    return '**met**' if value is not None and value >= target else 'not met'


def filters_section(d):
    rows = d['filters']
    out = ['## Filter step and batch (one record)', '',
           'Per step, µs (min over repeats; the median is in the JSON). The fast step is '
           '`FastStepper.step` in the steady state (the node\'s regime); the scalar column is '
           '`FastStepper.step_scalar` (N = P = 1, floats in and out). Ratios are filterpy\'s '
           'predict+update time divided by ours, measured in the same process on the same '
           'data.', '']
    out.append(table(
        ['N', 'P', 'model', 'filterpy', 'pykalman', 'reference step', 'fast step',
         'RS fast step',
         'scalar', 'C full KF, ns', 'step ×', 'scalar ×', 'target'],
        [[r['N'], r['P'], r.get('seed', 0), r['filterpy_step_us'], r['pykalman_step_us'],
          r['ref_step_us'],
          r['fast_step_us'], r['rs_fast_step_us'], r['scalar_step_us'],
          r['c_scalar_step_ns'] if r.get('c_scalar_step_ns') else r['c_full_step_ns'],
          r['ratio_step'], r['ratio_scalar'],
          ('≥50× (scalar): ' + met(r['ratio_scalar'], 50)) if r['N'] == 1 and r['P'] == 1
          else '≥5×: ' + met(r['ratio_step'], 5)] for r in rows]))
    out += ['', f'Batch over one (T, P) record, T = {rows[0]["T_batch"]}, ms. "cold" '
            'includes computing the gain sequence (cache cleared); "warm" reuses it (the same '
            'model filtering another record). Steps to converge: the Riccati iterations '
            'before the gain is frozen; "model" is the seed of the random stable model '
            '(N = 6, P = 1: seed 0 has a nearly unobservable mode, seed 3 is typical).', '']
    out.append(table(
        ['N', 'P', 'model', 'steps to converge', 'filterpy loop', 'ours cold', 'ours warm',
         'RS cold', 'C full KF', 'C steady gain', '× filterpy (cold)', '× (warm)',
         '× pykalman (cold)', 'target'],
        [[r['N'], r['P'], r.get('seed', 0), r.get('riccati_steps'), r['filterpy_batch_ms'],
          r['batch_cold_ms'],
          r['batch_warm_ms'], r['rs_batch_cold_ms'], r['c_full_step_ns'] * r['T_batch'] * 1e-6,
          r['c_fixed_step_ns'] * r['T_batch'] * 1e-6, r['ratio_batch_cold'],
          r['ratio_batch_warm'], r['ratio_pykalman_batch_cold'],
          ('≥100×: ' + met(r['ratio_batch_cold'], 100)) if r['N'] == 1 else
          ('≥20×: ' + met(r['ratio_batch_cold'], 20)) if r['N'] == 6 else '–']
         for r in rows]))
    if all('ratio_kf_filter' in r for r in rows):
        out += ['', 'The filter objects\' own `KalmanFilter(model).filter(Y)` and '
                '`RiskSensitiveFilter(model, theta).filter(Y)` (θ = 0.5 × the bound), cold cache, '
                'ms over the same record: the call the README shows first.', '']
        out.append(table(
            ['N', 'P', 'model', 'filterpy loop', 'KalmanFilter.filter', '×', 'RS .filter', '×',
             'target'],
            [[r['N'], r['P'], r.get('seed', 0), r['filterpy_batch_ms'], r['kf_filter_ms'],
              r['ratio_kf_filter'], r['rs_filter_ms'], r['ratio_rs_filter'],
              ('KF ≥20×: ' + met(r['ratio_kf_filter'], 20)) if r['N'] == 1 else
              ('RS ≥5×: ' + met(r['ratio_rs_filter'], 5)) if r['N'] == 6 else '–']
             for r in rows]))
    diffs = max(max(r['max_abs_diff'].values()) for r in rows)
    out += ['', f'All implementations agree with the reference filter to {diffs:.1e} '
            '(max abs difference of x̂ over every case).', '']
    sc = d.get('batch_scaling', [])
    if sc:
        out += ['Batch cost against T (P = 1, cold):', '',
                table(['N', 'T', 'ms', 'ns/step'],
                      [[s['N'], s['T'], s['batch_ms'], s['ns_per_step']] for s in sc]), '']
    return '\n'.join(out)


def montecarlo_section(d):
    out = ['## Monte Carlo (many runs)', '',
           'ns per run-step of filtering. Engine: `montecarlo.run_sweep` (the KF and the RS '
           'filter on every run, one shared Riccati per filter, W^m (2.7) accumulated in the '
           'same pass; the next column adds the output error). C: the same records filtered '
           'one run after the other, the full Kalman step (specialised for the size) or the '
           'steady-gain loop, W^m accumulated. The simulation is timed apart.', '']
    out.append(table(
        ['case', 'runs × models × T', 'engine filter+W^m', '+ output error',
         'C serial full KF', 'C serial steady gain', '× C full', '× C steady', 'simulation',
         'target (faster than C full)'],
        [[c['case'], f'{c["runs"]} × {c["models"]} × {c["T"]}', c['filter_ns_per_run_step'],
          c['with_output_error_ns_per_run_step'], c['c_full_ns_per_run_step'],
          c['c_fixed_ns_per_run_step'], c['ratio_vs_c_full'], c['ratio_vs_c_fixed'],
          c['simulate_ns_per_run_step'], met(c['ratio_vs_c_full'], 1.0)]
         for c in d['cases']]))
    out += ['', 'Simulation + filtering per run-step (issue 18: at most 25 ns for N = 1 and '
            '150 for N = 6), wall and thread CPU time (the machine is shared), and the '
            'simulation bit-equal to `plant.simulate` (`exact_simulation`) for comparison:',
            '', table(['case', 'simulation', 'filter', 'sum (wall)', 'sum (CPU)', 'target',
                       'exact simulation'],
                      [[c['case'], c['simulate_ns_per_run_step'], c['filter_ns_per_run_step'],
                        c.get('sim_plus_filter_ns'), c.get('sim_plus_filter_cpu_ns'),
                        c.get('target_ns'), c.get('exact_simulate_ns_per_run_step')]
                       for c in d['cases']])]
    wk = d.get('workers', [])
    if wk:
        out += ['', 'The Example 1 sweep on an executor (`--workers N` is a LocalCluster of N '
                'worker processes; this machine has 2 cores shared with other jobs) and a '
                'no-op task through it:', '',
                table(['executor', 'runs × models × T', 'chunks', 'wall s',
                       'wall ns/run-step', 'CPU ns/run-step', 'no-op task µs', 'same result'],
                      [[w['executor'], f'{w["runs"]} × {w["models"]} × {w["T"]}', w['chunks'],
                        w['wall_s'], w['wall_ns_per_run_step'], w['cpu_ns_per_run_step'],
                        w['task_overhead_us'], w['same_result']] for w in wk])]
    h = d.get('hundred_nodes')
    if h:
        out += ['', f'By these CPU costs, N = 6 with {h["true_models"]} true models × '
                f'{h["thetas"]} θ × {h["seeds"]} seeds × T = {h["T"]} is '
                f'{h["cpu_hours"]:.1f} CPU hours: {h["chunks"]} chunks (1024 seeds × 1 model, '
                f'{h["chunk_cpu_s"]:.1f} s and at most {h["chunk_mb"]:.0f} MB each), about '
                f'{h["wall_minutes_100_nodes"]:.1f} min on {h["nodes"]} nodes × '
                f'{h["cores_per_node"]} cores (README: Monte Carlo on a cluster).']
    sc = d.get('scaling', [])
    if sc:
        out += ['', 'Engine cost against the number of runs and N (T as shown, one θ + the KF):',
                '', table(['N', 'runs', 'T', 'filter+W^m ns/run-step', 'simulation ns/run-step'],
                          [[s['N'], s['runs'], s['T'], s['filter_ns_per_run_step'],
                            s['simulate_ns_per_run_step']] for s in sc])]
    return '\n'.join(out) + '\n'


def generic_section(name, data, stdout, rc):
    title = f'## {name.capitalize()}'
    if data and isinstance(data.get('markdown'), str):
        return f'{title}\n\n{data["markdown"]}\n'
    if data and isinstance(data.get('rows'), list) and data['rows']:
        keys = list(dict.fromkeys(k for r in data['rows'] for k in r))
        return f'{title}\n\n' + table(keys, [[r.get(k) for k in keys] for r in data['rows']]) \
            + '\n'
    status = '' if rc == 0 else f' (exit status {rc})'
    return f'{title}{status}\n\n```\n{stdout.strip()}\n```\n'


SCALING_TEXT = '''## Scaling: what grows with what, and what runs where

- **One step** costs O(N² + NP) flops but, at N ≤ 6, numpy's per-call overhead dominates:
  the fast step is a single matrix-vector product, ~1-3 µs whatever N, P; the scalar path is
  float arithmetic (~0.1-0.2 µs). The node's message handling (rclpy) costs more than the
  filter.
- **A batch record** costs (steps to converge) × one Riccati step (~10-40 µs, data-independent,
  cached per model/θ) + T × the steady recursion (a few ns per step for N = 1 via a linear
  filter, tens of ns for N = 6 via the blocked scan). Slowly converging models (a nearly
  unobservable mode; the N = 6, P = 1 bench model needs ~560 steps) pay more of the first
  term; a cached gain (warm) removes it.
- **Monte Carlo** costs O(runs × T × N²) in the recursion and is memory-bound: one array
  operation per time step over all the runs of a chunk, so the per-run-step cost falls as the
  number of runs grows, to a chunk of `montecarlo.CHUNK_RUNS` = 1024 (bigger chunks pay more
  for fresh pages than they save in calls). Simulation is bounded by numpy's normal draws
  (one generator per seed, drawn once per chunk for every true model).
- **More than one machine.** The ROS graph spreads across machines over DDS as it is: the
  simulator, the estimator node(s) and the consumers are separate processes that find each
  other by discovery (same ROS_DOMAIN_ID, multicast or a discovery server), so one
  estimator per sensor stream can run on the machine next to its sensor. A Monte Carlo sweep
  splits by seed range into independent jobs (`montecarlo.split_seeds`; `rs-tune --seeds
  A:B --save-sweep part.npz` on each machine); their sufficient statistics (counts, exact
  sums and sums of squares per assumed model, θ and true model) merge exactly
  (`SweepResult.merge`, `rs-tune --merge part*.npz`): the merged result equals the
  single-machine sweep bit for bit (test/test_montecarlo.py). The same chunks run on a Dask
  cluster with `--workers N` or `--scheduler ADDRESS` (rs_estimator.executor; README,
  Monte Carlo on a cluster).
'''


def machine():
    cpu = platform.processor() or ''
    try:
        with open('/proc/cpuinfo') as fh:
            for line in fh:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    import numpy
    return (f'{os.cpu_count()} cores ({cpu}), Python {platform.python_version()}, '
            f'numpy {numpy.__version__}; shared with other jobs, so absolute numbers vary '
            'from run to run: compare ratios measured in the same run')


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='smaller sizes (for a smoke run)')
    ap.add_argument('--only', help='comma-separated subset: ' + ','.join(n for n, _ in BENCHES))
    ap.add_argument('--output', default=os.path.join(HERE, 'results.md'))
    ap.add_argument('--timeout', type=float, default=1800.0, help='per bench, seconds')
    ap.add_argument('--raw', help='also write every bench\'s JSON here')
    args = ap.parse_args()
    only = set(args.only.split(',')) if args.only else None
    sections = []
    raw = {}
    for name, script in BENCHES:
        if only and name not in only:
            continue
        if not os.path.exists(os.path.join(HERE, script)):
            sections.append(f'## {name.capitalize()}\n\n(bench/{script} is not present)\n')
            continue
        data, stdout, rc = run_bench(script, args.quick, args.timeout)
        raw[name] = data
        if name == 'filters' and data:
            sections.append(filters_section(data))
        elif name == 'montecarlo' and data:
            sections.append(montecarlo_section(data))
        else:
            sections.append(generic_section(name, data, stdout, rc))
    head = ['# Benchmarks', '',
            f'Generated by `bench/run_all.py{" --quick" if args.quick else ""}` on '
            f'{datetime.datetime.now().strftime("%Y-%m-%d %H:%M")}: {machine()}.', '']
    text = '\n'.join(head) + '\n' + '\n'.join(sections) + '\n' + SCALING_TEXT
    with open(args.output, 'w') as fh:
        fh.write(text)
    if args.raw:
        with open(args.raw, 'w') as fh:
            json.dump(raw, fh, indent=1)
    print(f'wrote {args.output}')


if __name__ == '__main__':
    main()
