"""Soak the carried covariances for 10^6 steps on ill-conditioned models (issue 7, item 1).

Runs the Riccati part of the KF and RS step (the part that can lose definiteness; the state
update cannot affect it) stacked over four cases, and prints the smallest eigenvalue and the
worst condition number of Σ seen, checking SPD every 10^4 steps. Not a test: it takes minutes.
Usage: python bench/numerics_soak.py [--steps N]
"""

import argparse
import sys
import time

import numpy as np

sys.path.insert(0, 'test')
from test_filters_robustness import is_spd, soak, soak_cases  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=1_000_000)
    args = parser.parse_args()
    names = soak_cases()[0]
    min_eig = np.full(len(names), np.inf)
    worst_cond = np.zeros(len(names))
    t0 = time.perf_counter()
    for k, Sigma, R, P_prop in soak(args.steps, 10_000):
        for label, M in (('Σ', Sigma), ('R', R), ('P̃', P_prop)):
            if not is_spd(M):
                print(f'FAIL: {label} not SPD at step {k}')
                return 1
        eig = np.linalg.eigvalsh(Sigma)
        min_eig = np.minimum(min_eig, eig[:, 0])
        worst_cond = np.maximum(worst_cond, eig[:, -1] / eig[:, 0])
        print(f'\r{k + 1}/{args.steps}', end='', file=sys.stderr)
    print(file=sys.stderr)
    print(f'{args.steps} steps in {time.perf_counter() - t0:.1f} s; all SPD')
    print('| case | smallest eigenvalue of Σ | worst cond(Σ) |')
    print('|---|---|---|')
    for name, e, c in zip(names, min_eig, worst_cond):
        print(f'| {name} | {e:.3e} | {c:.3e} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
