"""``rs-experiment joint``: joint online estimation of A and C with the estimates fed back,
under each of the three statistics of (3.4), KF- and RS-driven.

True model A = 0.9, B = 0.1, C = 1, D = 0.1 (DD' = 0.01) or D = √0.05; the filters start
from Â₀ = 0.6, Ĉ₀ = 0.8 (estimate both, warm-up 10, λ = 1, feedback every step); RS θ = 35
(under the A-independent bound Ĉ₀²/DD' = 64 at DD' = 0.01; θ = 6 at DD' = 0.05, bound 12.8).
Reports the final Â and Ĉ over seeds (median and the 5-95 % range). What it measures decides
the configuration rule: joint estimation with plug-in statistics and feedback is rejected
(:mod:`rs_estimator.config`), because the plug-in Ĉ's bias (+DD'K/E[x̂²], see the README)
is fed back into the filter that produces the next x̂.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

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


def run_case(ddt: float, theta: float, statistics: str, seeds: int, steps: int):
    true = LinearGaussianModel(0.9, 0.1, 1.0, math.sqrt(ddt))
    start = true.replace(A=0.6, C=0.8)
    out = {}
    for driver, th in (('kf', 0.0), ('rs', theta)):
        A, C, failed = [], [], 0
        for seed in range(seeds):
            Y = simulate(true, steps, seed=seed).y
            af = AdaptiveFilter(make_filter(start, th),
                                AdaptiveEstimator(start, estimate='both',
                                                  statistics=statistics, warmup=10),
                                feedback=True)
            try:
                for y in Y:
                    af.step(y)
            except ExistenceError:
                failed += 1
                continue
            A.append(af.estimator.A_hat.item())
            C.append(af.estimator.C_hat.item())
        out[driver] = {'A_median': _q(A, 50), 'A_5': _q(A, 5), 'A_95': _q(A, 95),
                       'C_median': _q(C, 50), 'C_5': _q(C, 5), 'C_95': _q(C, 95),
                       'failed': failed, 'seeds': seeds}
    return out


def _q(v, q):
    return float(np.percentile(v, q)) if v else float('nan')


def compute(seeds: int, steps: int) -> dict:
    rows = []
    for ddt, theta in NOISES:
        for stats in STATS:
            res = run_case(ddt, theta, stats, seeds, steps)
            for driver, r in res.items():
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
    result = compute(args.seeds, args.steps)
    if args.json:
        json.dump(result, out, indent=1)
        out.write('\n')
    else:
        s = result['setting']
        out.write(f"Joint A and C, fed back: true A = 0.9, C = 1, B = 0.1; Â0 = {s['A0']}, "
                  f"Ĉ0 = {s['C0']}; {s['seeds']} seeds x {s['steps']} steps\n")
        out.write(table(result) + '\n')
    return 0
