"""Damage: the plant's A changes at a known step; the adaptive estimator with forgetting tracks
it, and the filter that uses the estimate (adaptive filtering) recovers its state accuracy.

Scenario (scalar, the noise levels of Example 2, the true model known before the damage):
x_k+1 = A x_k + 0.1 w_k+1, y_k = x_k + 0.1 v_k; A = 0.6 for k < 1000 and A = 0.97 from
k = 1000, 2000 steps, x_0 = 0. The damage removes most of the damping of the mode (its pole
moves towards the unit circle), which is what makes a fixed nominal filter fall behind: the
state wanders further and more slowly than the filter's model expects. (The opposite change,
0.9 -> 0.6, barely affects the state error at these noise levels.) All filters start from the
pre-damage model, which is exact until the damage:

- KF: the Kalman filter with the nominal model (A = 0.6), never updated;
- RS: the risk-sensitive filter with the nominal model, θ = 35, Q = 1 (the uniform existence
  bound C²/DD' is 100, so θ = 35 is admissible at every step for every Â);
- adaptive KF / adaptive RS: the same filters with the online estimator (3.3)/(3.6) of A
  (plug-in statistics, forgetting λ = 0.98, about 50 steps of memory, warm-up 20) fed back
  into their model after every step;
- rs_theta_star: the RS filter (nominal model) at the θ of a grid up to 0.98 × the uniform
  bound with the lowest W^m over the whole run;
- mm / imm: the Bayesian multiple-model rival over 𝒜 = {nominal, damaged} (priors 0.99 /
  0.01): a static bank of Kalman filters weighted by the posterior model probabilities, and
  the IMM with a switching probability of 1/length per step
  (:mod:`rs_estimator.multiple_model`).

Reported over seeds: the tracking delay (steps after the damage until |Â_k - 0.97| < tol, both
the first entry and the step after which it stays inside), Â just before the damage and at the
end, and the state error W^m (2.7) of each filter before the damage, after it, and after it
excluding a transient of 200 steps.

The seeds run in chunks (``--chunk-seeds``) in process or on Dask (``--workers N``,
``--scheduler ADDRESS``, :mod:`rs_estimator.executor`): :func:`per_seed` computes every
per-seed number (W^m of each filter and of every θ of the grid, Â_k, detection steps) from
the seed's own record, the chunks are joined in seed order and :func:`summarise` takes the
statistics and θ* over seeds after that: the same output bit for bit on any executor and
chunking; a chunk that raises is named by its seeds (exit 1).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from rs_estimator import executor as executors
from rs_estimator.estimation import batch_adaptive_filter, steps_to_converge, uniform_theta_bound
from rs_estimator.filters import batch_filter
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.multiple_model import batch_mm_filter
from rs_estimator.plant import Schedule, simulate

NOMINAL = LinearGaussianModel(A=0.6, B=0.1, C=1.0, D=0.1)
A_NEW = 0.97
P0 = 0.01
TRANSIENT = 200


def add_arguments(parser):
    parser.add_argument('--seeds', type=int, default=200, help='number of seeds (default 200)')
    parser.add_argument('--seed-base', type=int, default=0, help='first seed (default 0)')
    parser.add_argument('--length', type=int, default=2000, help='steps (default 2000)')
    parser.add_argument('--damage-step', type=int, default=None,
                        help='step of the change (default: half the length)')
    parser.add_argument('--theta', type=float, default=35.0, help='θ of the RS filters')
    parser.add_argument('--forgetting', type=float, default=0.98, help='λ (default 0.98)')
    parser.add_argument('--tol', type=float, default=0.05, help='|Â_k - A_new| tolerance')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--plot', metavar='PNG', help='write Â_k and the state error')
    parser.add_argument('--chunk-seeds', type=int, metavar='N',
                        help='seeds per chunk (default: seeds / 8, at least 16); the result '
                             'does not depend on it')
    executors.add_arguments(parser)


def _settled(A_hat, a, tol):
    outside = np.abs(A_hat - a) >= tol
    T = outside.shape[-1]
    last_out = T - 1 - np.argmax(outside[:, ::-1], axis=1)
    settled = np.where(outside.any(axis=1), last_out + 1, 0)
    return np.where(outside[:, -1], -1, settled)


def _med(v):
    ok = v >= 0
    return float(np.median(v[ok])) if np.any(ok) else None


def _wm(X, Xh, a, b):
    e = X[:, a:b, 0] - Xh[:, a:b, 0]
    return np.mean(e * e, axis=1)


@dataclass(frozen=True)
class _Spec:
    """What every chunk needs: a chunk's own argument is only its seed range."""

    length: int
    kd: int
    theta: float
    forgetting: float
    tol: float
    seed_base: int
    warmup: int
    traces: bool


THETA_GRID_POINTS = 11


def _theta_grid():
    return np.linspace(0.0, 0.98 * uniform_theta_bound(NOMINAL), THETA_GRID_POINTS)[1:]


def per_seed(spec: _Spec, bounds) -> dict:
    """Every per-seed number of the damage scenario for seeds seed_base + lo .. + hi - 1: each
    record is simulated from its own seed and every filter, bank and estimator runs seed by
    seed (batched, no value mixes seeds), so a seed's numbers do not depend on its chunk.
    Arrays (seeds first) by name; :func:`summarise` reduces over seeds."""
    lo, hi = bounds
    kd, length = spec.kd, spec.length
    m = NOMINAL
    damaged = m.replace(A=A_NEW)
    schedule = Schedule(((0, m), (kd, damaged)))
    sims = [simulate(schedule, length, seed=spec.seed_base + s) for s in range(lo, hi)]
    X = np.stack([s.x for s in sims])
    Y = np.stack([s.y for s in sims])
    P0m = np.array([[P0]])
    est = {
        'kf': batch_filter(m.A, m.BBt, m.C, m.DDt, Y, theta=0.0, P0=P0m),
        'rs': batch_filter(m.A, m.BBt, m.C, m.DDt, Y, theta=spec.theta, P0=P0m),
    }
    for g, th in enumerate(_theta_grid()):       # RS on a θ grid: θ* is picked over seeds
        est[f'grid{g}'] = batch_filter(m.A, m.BBt, m.C, m.DDt, Y, theta=th, P0=P0m)
    # the Bayesian multiple-model rival over 𝒜 = {nominal, damaged}: a static bank and an
    # IMM with a switching probability of one per run length
    bank = ModelSet([m, damaged], probabilities=[0.99, 0.01])
    est['mm'], _, mu_mm = batch_mm_filter(bank, Y, P0=P0m)
    est['imm'], _, mu_imm = batch_mm_filter(bank, Y, P0=P0m, switching=_switching(length))
    out = {}
    for name, th in (('adaptive_kf', 0.0), ('adaptive_rs', spec.theta)):
        run = batch_adaptive_filter(m, Y, theta=th, P0=P0m, estimate='A',
                                    statistics='plugin', forgetting=spec.forgetting,
                                    warmup=spec.warmup, feedback=True)
        est[name] = run.x
        out[f'{name}.A'] = run.A_hat[:, :, 0, 0]
        out[f'{name}.first'] = steps_to_converge(run.A_hat[:, kd:], A_NEW, spec.tol)
        out[f'{name}.fed_back'] = np.count_nonzero(run.fed_back, axis=1)
    late = min(kd + TRANSIENT, length - 1)
    for name, Xh in est.items():
        out[f'{name}.before'] = _wm(X, Xh, 1, kd)
        out[f'{name}.after'] = _wm(X, Xh, kd, length)
        out[f'{name}.late'] = _wm(X, Xh, late, length)
        if name.startswith('grid'):
            out[f'{name}.whole'] = _wm(X, Xh, 1, length)
        if spec.traces:
            out[f'{name}.sq'] = (X[:, :, 0] - Xh[:, :, 0]) ** 2
    for name, mu in (('mm', mu_mm), ('imm', mu_imm)):
        hit = mu[:, kd:, 1] > 0.5
        out[f'{name}.detect'] = np.where(hit.any(axis=1), np.argmax(hit, axis=1), -1)
    return out


def _switching(length):
    p = 1.0 / length
    return np.array([[1.0 - p, p], [p, 1.0 - p]])


FILTERS = ('kf', 'rs', 'rs_theta_star', 'mm', 'imm', 'adaptive_kf', 'adaptive_rs')


def summarise(d, spec: _Spec, seeds: int):
    """The damage JSON from the per-seed arrays of every seed (in seed order), and which
    grid column is θ*."""
    kd, length = spec.kd, spec.length
    grid = _theta_grid()
    whole = [float(d[f'grid{g}.whole'].mean()) for g in range(len(grid))]
    best = int(np.argmin(whole))
    alias = {'rs_theta_star': f'grid{best}'}
    filters = {}
    for name in FILTERS:
        key = alias.get(name, name)
        after = d[f'{key}.after']
        filters[name] = {'Wm_before': float(d[f'{key}.before'].mean()),
                         'Wm_after': float(after.mean()),
                         'Wm_after_transient': float(d[f'{key}.late'].mean()),
                         'Wm_after_std': float(after.std(ddof=1)) if seeds > 1 else 0.0}
    tracking = {}
    for name in ('adaptive_kf', 'adaptive_rs'):
        A = d[f'{name}.A']
        first = d[f'{name}.first']
        settle = _settled(A[:, kd:], A_NEW, spec.tol)
        tracking[name] = {
            'first_within_median': _med(first), 'first_within_never': int(np.sum(first < 0)),
            'first_within_p90': float(np.percentile(first[first >= 0], 90))
            if np.any(first >= 0) else None,
            'settled_median': _med(settle), 'settled_never': int(np.sum(settle < 0)),
            'A_before_damage_mean': float(A[:, kd - 1].mean()),
            'A_before_damage_std': float(A[:, kd - 1].std(ddof=1)) if seeds > 1 else 0.0,
            'A_after_transient_mean_abs_error': float(np.mean(np.abs(
                A[:, min(kd + TRANSIENT, length - 1):] - A_NEW))),
            'A_final_mean': float(A[:, -1].mean()),
            'A_final_std': float(A[:, -1].std(ddof=1)) if seeds > 1 else 0.0,
            # a count per seed: the fraction is exact whatever the chunks
            'feedback_fraction': float(d[f'{name}.fed_back'].sum() / (seeds * length))}
    out = {'setting': {'A_before': float(NOMINAL.A[0, 0]), 'A_after': A_NEW, 'C': 1.0,
                       'B': 0.1, 'D': 0.1, 'damage_step': kd, 'length': length,
                       'seeds': seeds, 'seed_base': spec.seed_base, 'theta': spec.theta,
                       'Q': 1.0, 'theta_uniform_bound': uniform_theta_bound(NOMINAL),
                       'forgetting': spec.forgetting, 'warmup': spec.warmup, 'tol': spec.tol,
                       'P0': P0, 'statistics': 'plugin', 'transient': TRANSIENT},
           'filters': filters, 'tracking': tracking}
    out['setting']['theta_star'] = float(grid[best])
    out['setting']['imm_switching_probability'] = 1.0 / length
    out['mm_detection'] = {}
    for name in ('mm', 'imm'):
        first = d[f'{name}.detect']
        out['mm_detection'][name] = {'median_steps_to_damaged_model': _med(first),
                                     'never': int(np.sum(first < 0))}
    out['adaptive_rs_vs_rs_after_fraction'] = float(np.mean(d['adaptive_rs.after']
                                                            < d['rs.after']))
    return out, alias


def compute(seeds=200, length=2000, damage_step=None, theta=35.0, forgetting=0.98,
            tol=0.05, seed_base=0, warmup=20, executor=None, chunk_seeds=None, traces=True,
            progress=None):
    """All the damage numbers; returns (summary dict, traces for plotting or None).

    The seeds run in chunks (``chunk_seeds``, default
    :func:`rs_estimator.executor.default_chunk_seeds`) on ``executor`` (default in process):
    the per-seed numbers are joined in seed order and every mean, std, median, percentile,
    fraction and the choice of θ* over seeds is taken after that, so the result is the same
    bit for bit whatever the chunks and the workers. A chunk that raises is
    :class:`rs_estimator.executor.ChunkError` naming its seeds."""
    t0 = time.perf_counter()
    kd = length // 2 if damage_step is None else int(damage_step)
    if not (warmup < kd < length - 1):
        raise ValueError(f'damage step {kd} must lie between the warm-up {warmup} and the '
                         f'last step {length - 1}')
    spec = _Spec(length=int(length), kd=kd, theta=float(theta), forgetting=float(forgetting),
                 tol=float(tol), seed_base=int(seed_base), warmup=int(warmup),
                 traces=bool(traces))
    executor = executors.InProcessExecutor() if executor is None else executor
    chunk = executors.default_chunk_seeds(seeds) if chunk_seeds is None else int(chunk_seeds)
    d = executors.map_seed_chunks(executor, per_seed, spec, seeds, chunk, seed_base,
                                  progress=progress)
    out, alias = summarise(d, spec, seeds)
    out['elapsed_s'] = round(time.perf_counter() - t0, 2)
    if not traces:
        return out, None
    return out, {'sq': {name: d[f'{alias.get(name, name)}.sq'] for name in FILTERS},
                 'A': {name: d[f'{name}.A'] for name in ('adaptive_kf', 'adaptive_rs')},
                 'kd': kd}


def format_text(out) -> str:
    s = out['setting']
    lines = [f'Damage: A {s["A_before"]} -> {s["A_after"]} at k = {s["damage_step"]} of '
             f'{s["length"]}, {s["seeds"]} seeds; θ = {s["theta"]:g} (uniform bound '
             f'{s["theta_uniform_bound"]:.4g}), λ = {s["forgetting"]}, warm-up {s["warmup"]}',
             'State error W^m (2.7), mean over seeds:',
             f'  {"filter":<12} {"before":>10} {"after":>10} '
             f'{"after+" + str(s["transient"]):>10}']
    for name, f in out['filters'].items():
        lines.append(f'  {name:<12} {f["Wm_before"]:10.6f} {f["Wm_after"]:10.6f} '
                     f'{f["Wm_after_transient"]:10.6f}')
    lines.append(f'Tracking (|Â_k - {s["A_after"]}| < {s["tol"]} after the damage):')
    for name, t in out['tracking'].items():
        p90 = 'n/a' if t['first_within_p90'] is None else f'{t["first_within_p90"]:.0f}'
        lines.append(f'  {name:<12} first within: median {t["first_within_median"]} steps '
                     f'(p90 {p90}, never {t["first_within_never"]}); stays within from: '
                     f'median {t["settled_median"]} (never {t["settled_never"]})')
        lines.append(f'  {"":<12} Â before the damage {t["A_before_damage_mean"]:.3f} ± '
                     f'{t["A_before_damage_std"]:.3f}; final {t["A_final_mean"]:.3f} ± '
                     f'{t["A_final_std"]:.3f}; mean |Â_k - A| after the transient '
                     f'{t["A_after_transient_mean_abs_error"]:.4f}')
    lines.append(f'rs_theta_star: θ* = {s["theta_star"]:.4g} (lowest W^m over the run); mm: a '
                 'static bank of KFs over {nominal, damaged}; imm: with switching probability '
                 f'{s["imm_switching_probability"]:.3g} per step')
    for name, d in out['mm_detection'].items():
        lines.append(f'  {name}: μ(damaged) > 0.5 a median {d["median_steps_to_damaged_model"]}'
                     f' steps after the damage (never {d["never"]})')
    lines.append(f'adaptive RS has lower W^m after the damage than RS in '
                 f'{out["adaptive_rs_vs_rs_after_fraction"]:.1%} of seeds')
    lines.append(f'({out["elapsed_s"]} s)')
    return '\n'.join(lines)


def plot(path, out, traces):
    from rs_estimator.experiments.plotting import Line, Panel, mean_band, save_panels
    kd = traces['kd']
    T = next(iter(traces['A'].values())).shape[1]
    k = np.arange(T)
    p1 = Panel('Online Â_k with forgetting, fed back (mean ± std over seeds)', 'step k', 'Â_k')
    for name, A in traces['A'].items():
        m, band = mean_band(A)
        p1.lines.append(Line(k, m, name.replace('_', ' '), band=band))
    p1.lines.append(Line(k, np.where(k < kd, out['setting']['A_before'], A_NEW), 'true A',
                         color='k'))
    w = 50
    p2 = Panel(f'Squared state error, mean over seeds, {w}-step moving average', 'step k',
               '(x_k - x̂_k)²', logy=True)
    kernel = np.ones(w) / w
    for name, sq in traces['sq'].items():
        e = np.mean(sq, axis=0)
        p2.lines.append(Line(k[w - 1:], np.convolve(e, kernel, mode='valid'),
                             name.replace('_', ' ')))
    for p in (p1, p2):
        p.vlines.append((kd, 'damage'))
    title = (f'Damage: A {out["setting"]["A_before"]} -> {A_NEW} at k = {kd}, tracked by the '
             'adaptive estimator')
    save_panels(path, [p1, p2], title=title)
    return path


def run(args) -> int:
    if args.seeds < 2 or args.length < 60:
        print('damage: need --seeds >= 2 and --length >= 60', file=sys.stderr)
        return 2
    chunk = getattr(args, 'chunk_seeds', None)
    if chunk is not None and chunk < 1:
        print(f'damage: --chunk-seeds must be >= 1, got {chunk}', file=sys.stderr)
        return 2
    try:
        with executors.make_executor(getattr(args, 'workers', None),
                                     getattr(args, 'scheduler', None)) as ex:
            out, traces = compute(seeds=args.seeds, length=args.length,
                                  damage_step=args.damage_step, theta=args.theta,
                                  forgetting=args.forgetting, tol=args.tol,
                                  seed_base=args.seed_base, executor=ex, chunk_seeds=chunk,
                                  traces=bool(args.plot))
    except executors.ChunkError as exc:          # named by its seeds; nothing is printed
        print(f'damage: {exc}', file=sys.stderr)
        return 1
    except (ValueError, executors.ExecutorError) as exc:
        print(f'damage: {exc}', file=sys.stderr)
        return 2
    if args.plot:
        out['plot'] = plot(args.plot, out, traces)
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(format_text(out))
        if args.plot:
            print(f'plot written to {args.plot}')
    return 0
