"""``rs-experiment convergence``: does the RS-driven adaptive estimator converge faster from a
poor guess than the KF-driven one (the paper's second motivation, Section 3.3)?

The true model is in the set; the filters start from Â₀ (not 0: at Â₀ = 0 with a scalar
plant the first Riccati steps are the KF's whatever θ, so nothing could show) and feed Â back
every step after a warm-up of 10 (estimate A, λ = 1). A seed *settles* at the first step after
which max|Â_k - A| < tol for the rest of the record (tol 0.05; a seed that never settles
counts as T). Per case: the fractions of seeds on which RS settles sooner / later, the median
settling step per driver, and a two-sided paired sign test over the seeds with a difference
(ties dropped): p = min(1, 2 P(X <= min(n+, n-))), X ~ Bin(n+ + n-, 1/2), the binomial tail
written with math.comb (the runtime does not import scipy; the test checks it against
scipy.stats.binomtest).

Plants: the scalar one of Example 2 (A = 0.9, B = D = 0.1, C = 1; θ uniform bound 100), a
2-state oscillator with two outputs (A = 0.95 R(0.3), B = 0.1 I, C = I, D = 0.1 I; bound 100)
and a slower, noisier one (A = 0.98 R(0.2), B = 0.1 I, C = I, D = 0.3 I; bound 11.1), with
R(w) the rotation by w; θ at 10-90 % of the uniform bound.

The seeds run in chunks (``--chunk-seeds``) in process or on Dask (``--workers N``,
``--scheduler ADDRESS``): per-seed settling steps joined in seed order, every statistic over
seeds taken after that (the same output on any executor); a failed chunk names its seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass

import numpy as np

from rs_estimator import executor as executors
from rs_estimator.estimation import batch_adaptive_filter, uniform_theta_bound
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

TOL = 0.05
WARMUP = 10
_W = 0.3
SCALAR = LinearGaussianModel(A=0.9, B=0.1, C=1.0, D=0.1)
OSCILLATOR = LinearGaussianModel(
    A=0.95 * np.array([[math.cos(_W), -math.sin(_W)], [math.sin(_W), math.cos(_W)]]),
    B=0.1 * np.eye(2), C=np.eye(2), D=0.1 * np.eye(2))
_W2 = 0.2
SLOW_OSCILLATOR = LinearGaussianModel(
    A=0.98 * np.array([[math.cos(_W2), -math.sin(_W2)], [math.sin(_W2), math.cos(_W2)]]),
    B=0.1 * np.eye(2), C=np.eye(2), D=0.3 * np.eye(2))
# (name, true model, initial guesses Â₀, θ values)
CASES = (('scalar', SCALAR, (np.array([[0.3]]), np.array([[0.6]])), (10.0, 35.0, 90.0)),
         ('oscillator', OSCILLATOR, (0.5 * np.eye(2),), (25.0, 50.0, 90.0)),
         ('slow_osc', SLOW_OSCILLATOR, (0.5 * np.eye(2),), (1.11, 2.78, 5.56, 10.0)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--seeds', type=int, default=100, help='seeds per case (default 100)')
    parser.add_argument('--steps', type=int, default=1500, help='steps per run (default 1500)')
    parser.add_argument('--statistics', choices=('plugin', 'covariance'), default='plugin',
                        help='statistics of the estimator (default plugin)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--plot', metavar='PNG', help='mean max|Â_k - A| per driver and case')
    parser.add_argument('--chunk-seeds', type=int, metavar='N',
                        help='seeds per chunk (default: seeds / 8, at least 16); the result '
                             'does not depend on it')
    executors.add_arguments(parser)


def sign_test(faster: int, slower: int) -> float:
    """Two-sided exact sign test: p = min(1, 2 P(X <= min(faster, slower))), X ~ Bin(n, 1/2)."""
    n = faster + slower
    if n == 0:
        return 1.0
    k = min(faster, slower)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def settling(A_hat: np.ndarray, A_true: np.ndarray, tol: float = TOL) -> np.ndarray:
    """First step after which max|Â_k - A| < tol for the rest; T where it never does."""
    err = np.max(np.abs(A_hat - A_true), axis=(-2, -1))
    outside = err >= tol
    T = outside.shape[-1]
    last_out = T - 1 - np.argmax(outside[:, ::-1], axis=1)
    return np.where(outside.any(axis=1), last_out + 1, 0)


def _drive(start, Y, theta, statistics, A0):
    return batch_adaptive_filter(start, Y, theta=theta, estimate='A', statistics=statistics,
                                 warmup=WARMUP, feedback=True, A0=A0)


def _error(run, model):
    return np.max(np.abs(run.A_hat - model.A), axis=(-2, -1))           # (S, T)


def _case_summary(model, A0, theta, sk, sr, steps, err=None) -> dict:
    """One case's numbers from the settling steps of every seed (KF- and RS-driven)."""
    seeds = len(sk)
    faster, slower = int(np.sum(sr < sk)), int(np.sum(sr > sk))
    return {'theta': theta, 'A0': np.asarray(A0).tolist(), 'seeds': seeds, 'steps': steps,
            'rs_faster_fraction': faster / seeds, 'rs_slower_fraction': slower / seeds,
            'median_settling': {'kf': float(np.median(sk)), 'rs': float(np.median(sr))},
            'never_settled': {'kf': int(np.sum(sk >= steps)), 'rs': int(np.sum(sr >= steps))},
            'p_value': sign_test(faster, slower), 'faster': faster, 'slower': slower,
            'theta_uniform_bound': uniform_theta_bound(model)}


def run_case(model, A0, theta, seeds, steps, statistics='plugin'):
    """One case over seeds 0..seeds-1 in one batch: (numbers, mean max|Â_k - A| per driver)."""
    Y = np.stack([simulate(model, steps, seed=s).y for s in range(seeds)])
    start = model.replace(A=A0)
    runs = {d: _drive(start, Y, th, statistics, A0) for d, th in (('kf', 0.0), ('rs', theta))}
    sk, sr = settling(runs['kf'].A_hat, model.A), settling(runs['rs'].A_hat, model.A)
    return (_case_summary(model, A0, theta, sk, sr, steps),
            {d: _error(r, model).mean(axis=0) for d, r in runs.items()})


@dataclass(frozen=True)
class _Spec:
    steps: int
    statistics: str
    traces: bool


def per_seed(spec: _Spec, bounds) -> dict:
    """The settling steps (and with ``traces`` max|Â_k - A| per step) of every case for
    seeds lo..hi-1: each record simulated from its own seed, every estimator run per seed, so
    a seed's numbers do not depend on its chunk. The KF-driven run of a plant and Â₀ is the
    same for every θ: run once."""
    lo, hi = bounds
    out = {}
    for name, model, guesses, thetas in CASES:
        Y = np.stack([simulate(model, spec.steps, seed=s).y for s in range(lo, hi)])
        for g, A0 in enumerate(guesses):
            start = model.replace(A=A0)
            kf = _drive(start, Y, 0.0, spec.statistics, A0)
            for theta in thetas:
                key = f'{name}.{g}.{theta:g}'
                rs = _drive(start, Y, theta, spec.statistics, A0)
                out[key + '.kf'] = settling(kf.A_hat, model.A)
                out[key + '.rs'] = settling(rs.A_hat, model.A)
                if spec.traces:
                    out[key + '.err_kf'] = _error(kf, model)
                    out[key + '.err_rs'] = _error(rs, model)
    return out


def compute(seeds=100, steps=1500, statistics='plugin', executor=None, chunk_seeds=None,
            traces=True):
    """Every case over seeds 0..seeds-1, the seeds in chunks (``chunk_seeds``, default
    :func:`rs_estimator.executor.default_chunk_seeds`) on ``executor`` (default in
    process): per-seed settling steps joined in seed order, the medians, fractions and sign
    tests taken after the join, so the result is the same bit for bit on any executor and
    chunking. A chunk that raises is :class:`rs_estimator.executor.ChunkError`."""
    spec = _Spec(steps=int(steps), statistics=statistics, traces=bool(traces))
    executor = executors.InProcessExecutor() if executor is None else executor
    chunk = executors.default_chunk_seeds(seeds) if chunk_seeds is None else int(chunk_seeds)
    d = executors.map_seed_chunks(executor, per_seed, spec, seeds, chunk)
    cases, trace_list = [], []
    for name, model, guesses, thetas in CASES:
        for g, A0 in enumerate(guesses):
            for theta in thetas:
                key = f'{name}.{g}.{theta:g}'
                res = _case_summary(model, A0, theta, d[key + '.kf'], d[key + '.rs'], steps)
                res['plant'] = name
                cases.append(res)
                if traces:
                    trace_list.append((name, A0, theta,
                                       {dr: d[f'{key}.err_{dr}'].mean(axis=0)
                                        for dr in ('kf', 'rs')}))
    return {'setting': {'tol': TOL, 'warmup': WARMUP, 'statistics': statistics,
                        'feedback': True, 'forgetting': 1.0}, 'cases': cases}, trace_list


def format_text(result) -> str:
    s = result['setting']
    lines = [f'Convergence from a poor guess (true model in the set), {s["statistics"]} '
             f'statistics, Â fed back, settled: max|Â_k - A| < {s["tol"]} from then on',
             f'{"plant":<11} {"Â0":<14} {"θ":>5} {"median KF":>9} {"median RS":>9} '
             f'{"RS faster":>9} {"RS slower":>9} {"p (sign)":>9}']
    for c in result['cases']:
        a0 = np.asarray(c['A0'])
        a0s = f'{a0.item():.2f}' if a0.size == 1 else f'{a0[0, 0]:.2f} I'
        lines.append(f'{c["plant"]:<11} {a0s:<14} {c["theta"]:>5g} '
                     f'{c["median_settling"]["kf"]:>9.1f} {c["median_settling"]["rs"]:>9.1f} '
                     f'{c["rs_faster_fraction"]:>9.1%} {c["rs_slower_fraction"]:>9.1%} '
                     f'{c["p_value"]:>9.2g}')
    return '\n'.join(lines)


def plot(path, traces):
    from rs_estimator.experiments.plotting import Line, Panel, save_panels
    panels = []
    for name, A0, theta, err in traces:
        a0 = np.asarray(A0)
        label = f'{a0.item():.2f}' if a0.size == 1 else f'{a0[0, 0]:.2f} I'
        p = Panel(f'{name}, Â0 = {label}, θ = {theta:g}', 'step k', 'mean max|Â_k - A|',
                  logy=True)
        k = np.arange(err['kf'].shape[0])
        p.lines += [Line(k, err['kf'], 'KF-driven'), Line(k, err['rs'], 'RS-driven')]
        p.hlines.append((TOL, 'tol', ':'))
        panels.append(p)
    save_panels(path, panels, title='Convergence of the adaptive estimator from a poor guess',
                columns=3)


def run(args: argparse.Namespace, out=None) -> int:
    out = sys.stdout if out is None else out
    if args.seeds < 1 or args.steps <= WARMUP:
        print(f'rs-experiment convergence: --seeds must be >= 1 and --steps > {WARMUP}, got '
              f'{args.seeds}, {args.steps}', file=sys.stderr)
        return 2
    chunk = getattr(args, 'chunk_seeds', None)
    if chunk is not None and chunk < 1:
        print(f'rs-experiment convergence: --chunk-seeds must be >= 1, got {chunk}',
              file=sys.stderr)
        return 2
    try:
        with executors.make_executor(getattr(args, 'workers', None),
                                     getattr(args, 'scheduler', None)) as ex:
            result, traces = compute(args.seeds, args.steps, args.statistics, executor=ex,
                                     chunk_seeds=chunk, traces=bool(args.plot))
    except executors.ChunkError as exc:          # named by its seeds; nothing is printed
        print(f'rs-experiment convergence: {exc}', file=sys.stderr)
        return 1
    except executors.ExecutorError as exc:
        print(f'rs-experiment convergence: {exc}', file=sys.stderr)
        return 2
    if args.plot:
        try:
            plot(args.plot, traces)
        except ImportError as exc:
            print(f'rs-experiment convergence: --plot needs matplotlib: {exc}', file=sys.stderr)
            return 1
    if args.json:
        json.dump(result, out)
        out.write('\n')
    else:
        out.write(format_text(result) + '\n')
        if args.plot:
            out.write(f'plot written to {args.plot}\n')
    return 0
