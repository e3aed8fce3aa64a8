"""``rs-experiment joint``: joint online estimation of A and C with the estimates fed back,
under each of the three statistics of (3.4), KF- and RS-driven.

True model A = 0.9, B = 0.1, C = 1, D = 0.1 (DD' = 0.01) or D = √0.05; the filters start
from Â₀ = 0.6, Ĉ₀ = 0.8 (estimate both, warm-up 10, λ = 1, feedback every step); RS θ = 35
(under the A-independent bound Ĉ₀²/DD' = 64 at DD' = 0.01; θ = 6 at DD' = 0.05, bound 12.8).
Reports the final Â and Ĉ over seeds (median and the 5-95 % range). What it measures decides
the configuration rule: joint estimation with plug-in statistics and feedback is rejected
(:mod:`rs_estimator.config`), because the plug-in Ĉ's bias (+DD'K/E[x̂²], see the README)
is fed back into the filter that produces the next x̂.

The seeds run in chunks (``--chunk-seeds``) in process or on Dask (``--workers N``,
``--scheduler ADDRESS``): each seed's finals from its own record, joined in seed order, the
percentiles after that (the same output on any executor); a failed chunk names its seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass

import numpy as np

from rs_estimator import executor as executors
from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter, make_filter
from rs_estimator.filters import ExistenceError
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

STATS = ('plugin', 'covariance', 'exact')
NOISES = ((0.01, 35.0), (0.05, 6.0))          # (DD', θ of the RS driver)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--seeds', type=int, default=10, help='seeds per case (default 10)')
    parser.add_argument('--steps', type=int, default=2000, help='steps per run (default 2000)')
    parser.add_argument('--json', action='store_true', help='print the results as JSON')
    parser.add_argument('--chunk-seeds', type=int, metavar='N',
                        help='seeds per chunk (default: seeds / 8); the result does not '
                             'depend on it')
    executors.add_arguments(parser)


def _final_estimates(ddt, theta, statistics, seeds):
    """(Â, Ĉ, failed) per seed of ``seeds``, KF- and RS-driven: each seed's record filtered
    serially by AdaptiveFilter, so a seed's numbers depend on that seed alone."""
    true = LinearGaussianModel(0.9, 0.1, 1.0, math.sqrt(ddt))
    start = true.replace(A=0.6, C=0.8)
    out = {}
    for driver, th in (('kf', 0.0), ('rs', theta)):
        A = np.full(len(seeds), np.nan)
        C = np.full(len(seeds), np.nan)
        failed = np.zeros(len(seeds), dtype=bool)
        for i, (seed, Y) in enumerate(seeds):
            af = AdaptiveFilter(make_filter(start, th),
                                AdaptiveEstimator(start, estimate='both',
                                                  statistics=statistics, warmup=10),
                                feedback=True)
            try:
                for y in Y:
                    af.step(y)
            except ExistenceError:
                failed[i] = True
                continue
            A[i] = af.estimator.A_hat.item()
            C[i] = af.estimator.C_hat.item()
        out[driver] = (A, C, failed)
    return out


def _records(ddt, seeds, steps):
    true = LinearGaussianModel(0.9, 0.1, 1.0, math.sqrt(ddt))
    return [(seed, simulate(true, steps, seed=seed).y) for seed in seeds]


def _case_summary(A, C, failed) -> dict:
    A, C = A[~failed], C[~failed]                 # the seeds that ran through, in seed order
    return {'A_median': _q(A, 50), 'A_5': _q(A, 5), 'A_95': _q(A, 95),
            'C_median': _q(C, 50), 'C_5': _q(C, 5), 'C_95': _q(C, 95),
            'failed': int(failed.sum()), 'seeds': len(failed)}


def run_case(ddt: float, theta: float, statistics: str, seeds: int, steps: int):
    """One case over seeds 0..seeds-1: the summary per driver."""
    res = _final_estimates(ddt, theta, statistics, _records(ddt, range(seeds), steps))
    return {driver: _case_summary(*v) for driver, v in res.items()}


def _q(v, q):
    return float(np.percentile(v, q)) if len(v) else float('nan')


@dataclass(frozen=True)
class _Spec:
    steps: int


def per_seed(spec: _Spec, bounds) -> dict:
    """Final Â, Ĉ and the existence failure of every case and driver for seeds lo..hi-1."""
    lo, hi = bounds
    out = {}
    for ddt, theta in NOISES:
        records = _records(ddt, range(lo, hi), spec.steps)
        for stats in STATS:
            for driver, (A, C, failed) in _final_estimates(ddt, theta, stats,
                                                           records).items():
                key = f'{ddt}.{stats}.{driver}'
                out[key + '.A'], out[key + '.C'], out[key + '.failed'] = A, C, failed
    return out


def compute(seeds: int, steps: int, executor=None, chunk_seeds=None) -> dict:
    """Every case over seeds 0..seeds-1, the seeds in chunks on ``executor`` (default in
    process; chunks of ``chunk_seeds``, default
    :func:`rs_estimator.executor.default_chunk_seeds` with at least 1 seed: a seed is
    seconds of serial filtering): per-seed finals joined in seed order, the percentiles
    taken after the join, so the result is the same on any executor and chunking."""
    executor = executors.InProcessExecutor() if executor is None else executor
    chunk = (executors.default_chunk_seeds(seeds, minimum=1) if chunk_seeds is None
             else int(chunk_seeds))
    d = executors.map_seed_chunks(executor, per_seed, _Spec(steps=int(steps)), seeds, chunk)
    rows = []
    for ddt, theta in NOISES:
        for stats in STATS:
            for driver in ('kf', 'rs'):
                key = f'{ddt}.{stats}.{driver}'
                r = _case_summary(d[key + '.A'], d[key + '.C'], d[key + '.failed'])
                rows.append(dict(r, DDt=ddt, theta=theta if driver == 'rs' else 0.0,
                                 statistics=stats, driver=driver))
    return {'setting': {'A': 0.9, 'B': 0.1, 'C': 1.0, 'A0': 0.6, 'C0': 0.8, 'warmup': 10,
                        'feedback': True, 'seeds': seeds, 'steps': steps}, 'rows': rows}


def table(result: dict) -> str:
    lines = ['| DD\' | statistics | driver (θ) | Â median (5-95 %) | Ĉ median (5-95 %) | '
             'existence failures |', '|---|---|---|---|---|---|']
    for r in result['rows']:
        lines.append(f"| {r['DDt']} | {r['statistics']} | {r['driver']} ({r['theta']:g}) | "
                     f"{r['A_median']:.3f} ({r['A_5']:.3f}-{r['A_95']:.3f}) | "
                     f"{r['C_median']:.3f} ({r['C_5']:.3f}-{r['C_95']:.3f}) | "
                     f"{r['failed']} of {r['seeds']} |")
    return '\n'.join(lines)


def run(args: argparse.Namespace, out=None) -> int:
    out = sys.stdout if out is None else out
    if args.seeds < 1 or args.steps < 20:
        print(f'rs-experiment joint: --seeds must be >= 1 and --steps >= 20, got '
              f'{args.seeds}, {args.steps}', file=sys.stderr)
        return 2
    chunk = getattr(args, 'chunk_seeds', None)
    if chunk is not None and chunk < 1:
        print(f'rs-experiment joint: --chunk-seeds must be >= 1, got {chunk}', file=sys.stderr)
        return 2
    try:
        with executors.make_executor(getattr(args, 'workers', None),
                                     getattr(args, 'scheduler', None)) as ex:
            result = compute(args.seeds, args.steps, executor=ex, chunk_seeds=chunk)
    except executors.ChunkError as exc:          # named by its seeds; nothing is printed
        print(f'rs-experiment joint: {exc}', file=sys.stderr)
        return 1
    except executors.ExecutorError as exc:
        print(f'rs-experiment joint: {exc}', file=sys.stderr)
        return 2
    if args.json:
        json.dump(result, out, indent=1)
        out.write('\n')
    else:
        s = result['setting']
        out.write(f"Joint A and C, fed back: true A = 0.9, C = 1, B = 0.1; Â0 = {s['A0']}, "
                  f"Ĉ0 = {s['C0']}; {s['seeds']} seeds x {s['steps']} steps\n")
        out.write(table(result) + '\n')
    return 0
