"""Per-step cost of ``AdaptiveEstimator.update`` and ``filter_step_terms`` (3.3)-(3.6): the
current code against a private copy of the original implementation (the baseline, "before").

Data: a simulated plant filtered by the Kalman filter (and, for the equality check, by the
risk-sensitive filter); each step feeds (x̂_k-1, x̂_k, y_k, P_k-1, P_k) — and in 'covariance'
mode x̂_k|k-1 and L_k from ``filter_step_terms`` — exactly as ``pipeline.Pipeline._adapt``
does. Both implementations run interleaved in the same process on the same data; the table
gives µs per step (min and median over repeats, the Python loop around the call included on
both sides) and the before/after ratio of the minima. The estimates of both are compared after
every step (max relative difference printed). Not a test: nothing asserts on a timing.
Run: ``.venv/bin/python bench/bench_estimation.py [--quick] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

# Single-threaded BLAS: at these sizes BLAS threads only wait for each other.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from rs_estimator.estimation import AdaptiveEstimator, filter_step_terms  # noqa: E402
from rs_estimator.filters import (  # noqa: E402
    KalmanFilter, RiskSensitiveFilter, _sym, existence_bound)
from rs_estimator.plant import simulate  # noqa: E402

from bench_filters import bench_model, interleaved  # noqa: E402  (the same plants, timing)


# -- the baseline: the original update algorithm, verbatim (do not optimise) ----------------

def _b_vector(name, value, n, where):
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f'{where}: {name} has length {arr.shape[0]}, expected {n}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{where}: {name} has non-finite entries {arr.tolist()}; '
                         f'NaN/inf data would make every later estimate NaN')
    return arr


def _b_square(name, value, n, where):
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n == 1:
        arr = arr.reshape(1, 1)
    if arr.shape != (n, n):
        raise ValueError(f'{where}: {name} has shape {arr.shape}, expected {(n, n)}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{where}: {name} has non-finite entries {arr.tolist()}')
    return arr


def _b_solve_right(M, Og, max_condition):
    if not np.all(np.isfinite(Og)):
        return None, 'Ô has non-finite entries'
    lam = np.linalg.eigvalsh(Og)
    cond = float(lam[-1] / lam[0]) if lam[0] > 0.0 else np.inf
    if not np.isfinite(cond) or cond > max_condition:
        return None, (f'Ô is singular or ill-conditioned (cond {cond:.3g} > max_condition '
                      f'{max_condition:.3g}); estimate not updated')
    est = np.linalg.solve(Og.T, M.T).T
    if not np.all(np.isfinite(est)):
        return None, 'estimate would be non-finite; not updated'
    return est, ''


def baseline_filter_step_terms(prev, state, A):
    L = np.linalg.solve(state.P_pred, A @ prev.P_prop).T
    return state.x_pred, L


class BaselineEstimator:
    """The original AdaptiveEstimator (constructor, reset, update), for the "before" column."""

    def __init__(self, model, estimate='A', statistics='plugin', forgetting=1.0, warmup=10,
                 max_condition=1e8):
        self.model = model
        self.estimate = estimate
        self.statistics = statistics
        self.forgetting = float(forgetting)
        self.warmup = int(warmup)
        self.max_condition = float(max_condition)
        self._A0 = model.A.copy()
        self._C0 = np.array(model.C, dtype=float)
        self.reset()

    @property
    def estimates_A(self):
        return self.estimate in ('A', 'both')

    @property
    def estimates_C(self):
        return self.estimate in ('C', 'both')

    def reset(self):
        n, p = self.model.n_states, self.model.n_outputs
        self._A = self._A0.copy()
        self._C = self._C0.copy()
        self._J = np.zeros((n, n))
        self._OA = np.zeros((n, n))
        self._T = np.zeros((p, n))
        self._OC = np.zeros((n, n))
        self._pairs = 0
        self._states = 0
        self._k = 0
        self._A_ready = not self.estimates_A
        self._C_ready = not self.estimates_C
        self.last_reason = 'no data yet'

    @property
    def A_hat(self):
        return self._A.copy()

    @property
    def C_hat(self):
        return self._C.copy()

    def update(self, x_prev, x, y, P_prev=None, P=None, *, x_pred=None, smoother_gain=None,
               A_filter=None):
        where = 'AdaptiveEstimator.update'
        m = self.model
        n, p = m.n_states, m.n_outputs
        cov = self.statistics == 'covariance'
        x = _b_vector('x', x, n, where)
        y = _b_vector('y', y, p, where)
        xp = None if x_prev is None else _b_vector('x_prev', x_prev, n, where)
        need_pair = xp is not None and self.estimates_A
        if cov:
            if P is None or (need_pair and P_prev is None):
                raise ValueError(f"{where}: statistics='covariance' needs P (and P_prev "
                                 f'when x_prev is given)')
            P = _b_square('P', P, n, where)
            if need_pair:
                P_prev = _b_square('P_prev', P_prev, n, where)
                if smoother_gain is None or x_pred is None:
                    Af = m.A if A_filter is None else _b_square('A_filter', A_filter, n, where)
                    if x_pred is None:
                        x_pred = Af @ xp
                    if smoother_gain is None:
                        R = _sym(Af @ P_prev @ Af.T + m.BBt)
                        smoother_gain = np.linalg.solve(R, Af @ P_prev).T
                x_pred = _b_vector('x_pred', x_pred, n, where)
                smoother_gain = _b_square('smoother_gain', smoother_gain, n, where)
        lam = self.forgetting
        self._k += 1
        if self.estimates_C:
            self._T = lam * self._T + np.outer(y, x)
            self._OC = lam * self._OC + np.outer(x, x) + (P if cov else 0.0)
            self._states += 1
        if need_pair:
            if cov:
                x_smooth = xp + smoother_gain @ (x - x_pred)
                self._J = lam * self._J + np.outer(x, x_smooth) + P @ smoother_gain.T
                self._OA = lam * self._OA + np.outer(xp, xp) + P_prev
            else:
                self._J = lam * self._J + np.outer(x, xp)
                self._OA = lam * self._OA + np.outer(xp, xp)
            self._pairs += 1
        reasons = []
        if self.estimates_A:
            if self._pairs < self.warmup:
                reasons.append(f'warm-up: {self._pairs} of {self.warmup} state pairs')
            elif need_pair:
                A, reason = _b_solve_right(self._J, self._OA, self.max_condition)
                if A is None:
                    reasons.append('A: ' + reason)
                else:
                    self._A, self._A_ready = A, True
        if self.estimates_C:
            if self._states < self.warmup:
                reasons.append(f'warm-up: {self._states} of {self.warmup} states')
            else:
                C, reason = _b_solve_right(self._T, self._OC, self.max_condition)
                if C is None:
                    reasons.append('C: ' + reason)
                else:
                    self._C, self._C_ready = C, True
        self.last_reason = '; '.join(dict.fromkeys(reasons))
        return self.A_hat


# -- data --------------------------------------------------------------------------------------

def filter_steps(model, T, risk_sensitive=False, seed=1):
    """Per step the arguments ``Pipeline._adapt`` hands to ``update``: (x_prev, x, y, P_prev,
    P, x_pred, L) with x_prev = P_prev = x_pred = L = None at k = 0; plus the raw
    (prev, state) FilterStates for timing ``filter_step_terms``."""
    Y = simulate(model, T, seed=seed).y
    if risk_sensitive:
        f = RiskSensitiveFilter(model, theta=0.5 * existence_bound(model))
    else:
        f = KalmanFilter(model)
    steps, states = [], []
    for k in range(T):
        prev = f.state
        f.step(Y[k])
        s = f.state
        if prev.k >= 0:
            x_pred, L = baseline_filter_step_terms(prev, s, model.A)
            steps.append((prev.x, s.x, Y[k], prev.P, s.P, x_pred, L))
            states.append((prev, s))
        else:
            steps.append((None, s.x, Y[k], None, s.P, None, None))
    return steps, states


def drive(est, steps, cov):
    upd = est.update
    if cov:
        for xp, x, y, Pp, P, xpr, L in steps:
            if xp is None:
                upd(xp, x, y, P_prev=Pp, P=P)
            else:
                upd(xp, x, y, P_prev=Pp, P=P, x_pred=xpr, smoother_gain=L)
    else:
        for xp, x, y, Pp, P, _, _ in steps:
            upd(xp, x, y, P_prev=Pp, P=P)


def trace(est, steps, cov):
    """Â, Ĉ and last_reason after every step."""
    out = []
    for step in steps:
        drive(est, [step], cov)
        out.append((est.A_hat, est.C_hat, est.last_reason))
    return out


def max_rel_diff(a, b):
    worst = 0.0
    for (A1, C1, r1), (A2, C2, r2) in zip(a, b):
        if r1 != r2:
            return float('inf')
        for u, v in ((A1, A2), (C1, C2)):
            d = np.max(np.abs(u - v) / np.maximum(np.abs(v), 1e-300))
            worst = max(worst, float(d))
    return worst


def run(quick=False):
    reps = 3 if quick else 7
    T = 300 if quick else 1500
    rows = []
    worst_eq = 0.0
    for N in (1, 2, 6):
        for P in (1, 3):
            model = bench_model(N, P)
            steps, states = filter_steps(model, T)
            rs_steps, _ = filter_steps(model, min(T, 400), risk_sensitive=True, seed=2)
            for estimate in ('A', 'C', 'both'):
                for stats in ('plugin', 'covariance'):
                    cov = stats == 'covariance'
                    for lam in (1.0, 0.98):
                        kw = dict(estimate=estimate, statistics=stats, forgetting=lam)
                        before = BaselineEstimator(model, **kw)
                        after = AdaptiveEstimator(model, **kw)
                        for data in (steps, rs_steps):
                            before.reset()
                            after.reset()
                            worst_eq = max(worst_eq, max_rel_diff(trace(after, data, cov),
                                                                  trace(before, data, cov)))

                        def job(est):
                            def fn():
                                est.reset()
                                drive(est, steps, cov)
                            return fn

                        res = interleaved({'before': job(before), 'after': job(after)}, reps)
                        b, a = res['before'], res['after']
                        rows.append(dict(
                            what='update', N=N, P=P, estimate=estimate, statistics=stats,
                            forgetting=lam, before_min_us=1e6 * b[0] / T,
                            before_med_us=1e6 * b[1] / T, after_min_us=1e6 * a[0] / T,
                            after_med_us=1e6 * a[1] / T, ratio=b[0] / a[0]))
            if P == 1:
                pairs = states

                def terms(fun):
                    def fn():
                        A = model.A
                        for prev, s in pairs:
                            fun(prev, s, A)
                    return fn

                res = interleaved({'before': terms(baseline_filter_step_terms),
                                   'after': terms(filter_step_terms)}, reps)
                b, a = res['before'], res['after']
                n = len(pairs)
                rows.append(dict(what='filter_step_terms', N=N, P=P, estimate='-',
                                 statistics='covariance', forgetting='-',
                                 before_min_us=1e6 * b[0] / n, before_med_us=1e6 * b[1] / n,
                                 after_min_us=1e6 * a[0] / n, after_med_us=1e6 * a[1] / n,
                                 ratio=b[0] / a[0]))
    return rows, worst_eq


def _smoother_rerun(model, run, k):
    """What 'exact' replaces: an RTS smoother with the lag-one cross term over 0..k, from
    scratch (the statistics' sums at one k), as the test's reference computes them."""
    A = model.A
    xs, Ps = run.x[k], run.P[k]
    J = np.zeros_like(Ps)
    OA = np.zeros_like(Ps)
    for j in range(k - 1, -1, -1):
        L = np.linalg.solve(run.P_pred[j + 1], A @ run.P[j]).T
        xj = run.x[j] + L @ (xs - run.x_pred[j + 1])
        Pj = run.P[j] + L @ (Ps - run.P_pred[j + 1]) @ L.T
        J += np.outer(xs, xj) + Ps @ L.T
        OA += np.outer(xj, xj) + Pj
        xs, Ps = xj, Pj
    return J, OA


def run_exact(quick=False):
    """AdaptationLoop.update per step (KF-driven, Â and Ĉ, λ = 1), plugin / covariance /
    exact, N = 1..6, P = 1, interleaved; memory of the exact forms; one smoother re-run."""
    from rs_estimator.estimation import AdaptationLoop
    import time
    reps = 3 if quick else 5
    T = 200 if quick else 800
    rows = []
    for N in range(1, 7):
        model = bench_model(N, 1)
        Y = simulate(model, T, seed=3).y
        f = KalmanFilter(model)
        pairs = []
        for k in range(T):
            prev = f.state
            f.step(Y[k])
            pairs.append((prev, f.state, Y[k]))
        loops = {s: AdaptationLoop(AdaptiveEstimator(model, estimate='both', statistics=s))
                 for s in ('plugin', 'covariance', 'exact')}

        def job(loop):
            def fn():
                loop.reset()
                A = model.A
                for prev, st, y in pairs:
                    loop.update(prev, st, y, A)
            return fn

        res = interleaved({s: job(lp) for s, lp in loops.items()}, reps)
        run_ = KalmanFilter(model).run_steps(Y)
        t0 = time.perf_counter()
        _smoother_rerun(model, run_, T - 1)
        t_smooth = time.perf_counter() - t0
        n_stats = 3 * N * N + N
        rows.append(dict(N=N, plugin_us=1e6 * res['plugin'][0] / T,
                         covariance_us=1e6 * res['covariance'][0] / T,
                         exact_us=1e6 * res['exact'][0] / T,
                         exact_bytes=8 * n_stats * (N + 1) ** 2,
                         exact_flops=4 * n_stats * (N + 1) ** 3,
                         smoother_rerun_us=1e6 * t_smooth, T=T))
    return rows


def markdown_exact(rows):
    lines = ['AdaptationLoop.update, KF-driven, estimate both, λ = 1, P = 1 (µs/step, min over '
             'repeats, interleaved); exact: memory of the forms and flops per step '
             '(4 (3N²+PN)(N+1)³); one RTS smoother re-run over the whole record at k = T-1 '
             '(what the exact statistics replace at every step):', '',
             '| N | plugin | covariance | exact | exact memory | exact flops/step | '
             'smoother re-run at k = T-1 |', '|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f"| {r['N']} | {r['plugin_us']:.1f} | {r['covariance_us']:.1f} | "
                     f"{r['exact_us']:.1f} | {r['exact_bytes'] / 1024:.1f} KiB | "
                     f"{r['exact_flops']:,} | {r['smoother_rerun_us'] / 1e3:.1f} ms "
                     f"(T = {r['T']}) |")
    return '\n'.join(lines)


def markdown(rows, worst_eq):
    lines = ['| call | N | P | estimate | statistics | λ | before µs/step (min / med) | '
             'after µs/step (min / med) | before/after |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f"| {r['what']} | {r['N']} | {r['P']} | {r['estimate']} | "
                     f"{r['statistics']} | {r['forgetting']} | "
                     f"{r['before_min_us']:.1f} / {r['before_med_us']:.1f} | "
                     f"{r['after_min_us']:.1f} / {r['after_med_us']:.1f} | "
                     f"{r['ratio']:.2f}x |")
    lines.append('')
    lines.append(f'Largest relative difference of Â, Ĉ between before and after over every '
                 f'step of every case (KF and RS data): {worst_eq:.3g}'
                 + (' (last_reason differed!)' if worst_eq == float('inf') else ''))
    return '\n'.join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='fewer steps and repeats')
    ap.add_argument('--json', help='write {"rows", "markdown"} here (for bench/run_all.py)')
    args = ap.parse_args()
    rows, worst_eq = run(args.quick)
    exact_rows = run_exact(args.quick)
    md = markdown(rows, worst_eq) + '\n\n' + markdown_exact(exact_rows)
    print(md)
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump({'rows': rows, 'exact_rows': exact_rows, 'markdown': md,
                       'max_rel_diff': worst_eq}, fh, indent=1)


if __name__ == '__main__':
    main()
