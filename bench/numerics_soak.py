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
from test_filters_robustness import (ill_conditioned_measurement_model, is_spd,  # noqa: E402
                                     nearly_unobservable_model)

from rs_estimator import existence_bound  # noqa: E402
from rs_estimator.filters import _sym, posterior, risk_sensitive_cov  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=1_000_000)
    args = parser.parse_args()
    ma, mb = ill_conditioned_measurement_model(), nearly_unobservable_model()
    bounds = [existence_bound(m, R0=np.eye(3)) for m in (ma, mb)]
    names = ['KF ill-cond. measurement', 'KF nearly unobservable',
             f'RS θ=0.98·{bounds[0]:.4g} ill-cond.', f'RS θ=0.98·{bounds[1]:.4g} unobs.']
    models = [ma, mb, ma, mb]
    theta = np.array([0.0, 0.0, 0.98 * bounds[0], 0.98 * bounds[1]])
    A = np.stack([m.A for m in models])
    At = np.swapaxes(A, -1, -2)
    BBt = np.stack([m.BBt for m in models])
    C = np.stack([m.C for m in models])
    DDt = np.stack([m.DDt for m in models])
    R = np.broadcast_to(np.eye(3), (4, 3, 3))
    min_eig = np.full(4, np.inf)
    worst_cond = np.zeros(4)
    t0 = time.perf_counter()
    for k in range(args.steps):
        _, Sigma, _ = posterior(R, C, DDt)
        P_prop = risk_sensitive_cov(Sigma, theta, np.eye(3), k)
        R = _sym(A @ P_prop @ At + BBt)
        if k % 10_000 == 0 or k == args.steps - 1:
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
