"""Example 2 of the paper: estimating A with Kalman vs risk-sensitive filter states.

The plant is x_k+1 = 0.9 x_k + 0.1 w_k+1, y_k = x_k + 0.1 v_k, x_0 = 0 (covariances BB' =
DD' = 0.01). The assumed model is wrong in C: C̄ = 0.6, B̄ = D̄ = 0.1, so the true system is
not in the model set. From Â^0 = 0.6 the multi-pass (missing-data) estimator filters the
1000-point record with Â^l-1 and refits A from the filtered states, 10 passes, once with a
Kalman filter and once with the risk-sensitive filter (θ = 35, Q = 1).

Existence (Theorem 1): R_k^-1 + C̄²/DD' - θ > 0 at every step. Since R_k^-1 > 0, any
θ <= C̄²/DD' (36 for C̄ = 0.6) is admissible at every step for every Â, whatever R_0 is; the
exact bound is 36 + min_k R_k^-1 and depends on R_0 and Â. The paper's θ = 35 sits under 36.
We take R_0 = P_0 = 0.01 = BB': x_0 = 0 is known, so the prior is tight, and R_0 must be > 0.
For C̄ = 0.8 and 0.9 the uniform bounds are 64 and 81; we report θ = 35 (the paper's value,
admissible for both) and θ = (35/36) C̄²/DD' (the paper's relative margin).

Over many seeds this reports Â and the filtered output error 1/T Σ (y_k - C̄ x̂_k)² for KF
and RS, the fraction of seeds where RS is closer to A = 0.9 and where it has the lower output
error; the online estimator (3.3)/(3.6) on the same data with Â fed back into the filter; and
the convergence speed from a poor guess (Section 3.3) with the true model in the set.

The seeds run in chunks (``--chunk-seeds``) in process or on Dask (``--workers N``,
``--scheduler ADDRESS``, :mod:`rs_estimator.executor`): :func:`per_seed` computes every
per-seed number from the seed's own record, the chunks are joined in seed order and
:func:`summarise` reduces over seeds after that, so the output is the same bit for bit on
any executor and any chunking; a chunk that raises is named by its seeds (exit 1).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from rs_estimator import executor as executors
from rs_estimator.estimation import (
    STATISTICS, AdaptiveEstimator, AdaptiveFilter, BatchAdaptiveRun, batch_adaptive_filter,
    batch_multi_pass, make_filter, steps_to_converge, uniform_theta_bound)
from rs_estimator.filters import batch_filter, existence_bound
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

A_TRUE = 0.9
TRUE = LinearGaussianModel(A=A_TRUE, B=0.1, C=1.0, D=0.1)
PAPER = {'kf_A': 0.9474, 'rs_A': 0.9049, 'kf_output_error': 0.002964,
         'rs_output_error': 0.001879}
R0 = 0.01
A0 = 0.6
PAPER_MARGIN = 35.0 / 36.0
CONVERGENCE_A0 = 0.0
CONVERGENCE_TOL = 0.05


def add_arguments(parser):
    parser.add_argument('--seeds', type=int, default=200, help='number of seeds (default 200)')
    parser.add_argument('--seed-base', type=int, default=0, help='first seed (default 0)')
    parser.add_argument('--length', type=int, default=1000, help='data points (default 1000)')
    parser.add_argument('--passes', type=int, default=10, help='passes (default 10)')
    parser.add_argument('--theta', type=float, default=35.0, help='θ for C̄=0.6 (default 35)')
    parser.add_argument('--statistics', choices=STATISTICS, default='plugin',
                        help='statistics of the fits: plugin (x̂x̂\', the paper), covariance '
                             '(one-step moments), exact (conditional expectations given all '
                             'the data: the smoother, EM for A); default plugin')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--plot', metavar='PNG', help='write Â per pass and Â_k online')
    parser.add_argument('--chunk-seeds', type=int, metavar='N',
                        help='seeds per chunk (default: seeds / 8, at least 16); the result '
                             'does not depend on it')
    executors.add_arguments(parser)


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    return {'mean': float(v.mean()), 'std': float(v.std(ddof=1)) if v.size > 1 else 0.0,
            'median': float(np.median(v))}


# -- per seed (in chunks of seeds, on the executor) ----------------------------------------------

@dataclass(frozen=True)
class _Spec:
    """What every chunk needs: a chunk's own argument is only its seed range."""

    length: int
    passes: int
    theta: float
    seed_base: int
    statistics: str
    traces: bool


def _settings(theta):
    """(key, C̄, θ, Â^0) of every multi-pass setting: the paper's, other C̄, other Â^0."""
    out = [('main', 0.6, theta, A0)]
    for C_bar in (0.8, 0.9):
        bound = uniform_theta_bound(TRUE.replace(C=C_bar))
        for th in (theta, round(PAPER_MARGIN * bound, 2)):
            out.append((f'C{C_bar}_theta{th:g}', C_bar, th, A0))
    for a0 in (0.3, 0.95):
        out.append((f'A0{a0}', 0.6, theta, a0))
    return out


def common_filter_output_error(Y, A_hat, C_bar) -> np.ndarray:
    """Each seed's estimated Â (S,) scored by one common filter: the Kalman filter with
    (Â, C̄, B̄, D̄) -- 1/T Σ_k=1..T (y_k - C̄ x̂_k)² per seed. (Scoring each model with its own
    filter mixes the model with the filter's θ.)"""
    assumed = TRUE.replace(C=C_bar)
    X = batch_filter(A_hat.reshape(-1, 1, 1), assumed.BBt, assumed.C, assumed.DDt, Y,
                     P0=np.array([[R0]]))
    e = Y[:, 1:, 0] - C_bar * X[:, 1:, 0]
    return np.mean(e * e, axis=1)


def _online(Y, assumed, theta, warmup, a0, statistics='plugin'):
    if statistics != 'exact':
        return batch_adaptive_filter(assumed, Y, theta=theta, P0=R0, estimate='A',
                                     statistics=statistics, warmup=warmup, feedback=True,
                                     A0=np.array([[a0]]))
    # 'exact' has no batched form: AdaptiveFilter seed by seed (the same semantics).
    S, T, _ = Y.shape
    m0 = assumed.replace(A=a0)
    x = np.empty((S, T, 1))
    A = np.empty((S, T, 1, 1))
    for s in range(S):
        af = AdaptiveFilter(make_filter(m0, theta, P0=np.array([[R0]])),
                            AdaptiveEstimator(m0, estimate='A', statistics='exact',
                                              warmup=warmup), feedback=True)
        for k in range(T):
            x[s, k] = af.step(Y[s, k])
            A[s, k] = af.estimator.A_hat
    return BatchAdaptiveRun(x=x, A_hat=A, C_hat=np.broadcast_to(assumed.C, (S, T, 1, 1)),
                            ready=np.ones((S, T), bool), fed_back=np.ones((S, T), bool))


def _online_output_error(run, Y, C_bar):
    e = Y[:, 1:, 0] - C_bar * run.x[:, 1:, 0]
    return np.mean(e * e, axis=1)


def _settling(A_hat, a, tol):
    """First step after which |Â_k - A| < tol for the rest of the record; -1 if never."""
    outside = np.abs(A_hat[..., 0, 0] - a) >= tol
    T = outside.shape[-1]
    last_out = T - 1 - np.argmax(outside[:, ::-1], axis=1)
    settled = np.where(outside.any(axis=1), last_out + 1, 0)
    return np.where(outside[:, -1], -1, settled)


_ERROR_STEPS = (50, 100, 300)
ONLINE_WARMUP = 20
CONVERGENCE_WARMUP = 10
CONVERGENCE_DRIVERS = (('kf', 0.0), ('rs', None), ('rs_theta10', 10.0))


def per_seed(spec: _Spec, bounds) -> dict:
    """Every per-seed number of Example 2 for seeds seed_base + lo .. seed_base + hi - 1: each
    record is simulated from its own seed and every filter and estimator below works seed by
    seed (batched, but no value mixes seeds), so a seed's numbers do not depend on the
    chunk it is in. Arrays (seeds first) by name; :func:`summarise` reduces over seeds."""
    lo, hi = bounds
    Y = np.stack([simulate(TRUE, spec.length, seed=spec.seed_base + s).y
                  for s in range(lo, hi)])
    out, kf_runs = {}, {}
    for key, C_bar, th, a0 in _settings(spec.theta):
        assumed = TRUE.replace(A=a0, C=C_bar)
        if (C_bar, a0) not in kf_runs:           # the KF repeats across θ of one C̄, Â^0
            kf_runs[C_bar, a0] = batch_multi_pass(assumed, Y, A0=a0, passes=spec.passes,
                                                  theta=0.0, P0=R0,
                                                  statistics=spec.statistics)
        runs = {'kf': kf_runs[C_bar, a0],
                'rs': batch_multi_pass(assumed, Y, A0=a0, passes=spec.passes, theta=th,
                                       P0=R0, statistics=spec.statistics)}
        for f, res in runs.items():
            out[f'{key}.{f}.A'] = res.A_hat[:, :, 0, 0]
            out[f'{key}.{f}.oe'] = res.output_error_final
            out[f'{key}.{f}.pe'] = res.prediction_error[:, -1]
            out[f'{key}.{f}.common'] = common_filter_output_error(Y, res.A_final[:, 0, 0],
                                                                  C_bar)
    # the online estimator (3.3)/(3.6) on the same data, Â_k fed back into the filter, with
    # the run's statistics and with the covariance added (E[xx'|y] ≈ x̂x̂' + P)
    assumed = TRUE.replace(A=A0, C=0.6)
    for tag, stats in (('online', spec.statistics), ('online_covariance', 'covariance')):
        for f, th in (('kf', 0.0), ('rs', spec.theta)):
            run = _online(Y, assumed, th, ONLINE_WARMUP, A0, stats)
            A = run.A_hat[:, -1, 0, 0]
            out[f'{tag}.{f}.A'] = A
            out[f'{tag}.{f}.oe'] = _online_output_error(run, Y, 0.6)
            if tag == 'online':
                out[f'{tag}.{f}.common'] = common_filter_output_error(Y, A, 0.6)
                if spec.traces:
                    out[f'trace.online_{f}'] = run.A_hat[:, :, 0, 0]
    # convergence from a poor guess with the true model in the set (C̄ = C = 1)
    in_set = TRUE.replace(A=CONVERGENCE_A0)
    T = Y.shape[1]
    at = [k for k in _ERROR_STEPS + (T - 1,) if k < T]
    for f, th in CONVERGENCE_DRIVERS:
        th = spec.theta if th is None else th
        run = _online(Y, in_set, th, CONVERGENCE_WARMUP, CONVERGENCE_A0)
        out[f'conv.{f}.first'] = steps_to_converge(run.A_hat, A_TRUE, CONVERGENCE_TOL)
        out[f'conv.{f}.settle'] = _settling(run.A_hat, A_TRUE, CONVERGENCE_TOL)
        out[f'conv.{f}.err_at'] = np.abs(run.A_hat[:, at, 0, 0] - A_TRUE)
        out[f'conv.{f}.A'] = run.A_hat[:, -1, 0, 0]
        if spec.traces and f in ('kf', 'rs'):
            out[f'trace.conv_{f}'] = run.A_hat[:, :, 0, 0]
    return out


# -- over seeds (after the merge, in seed order) -------------------------------------------------

def _summary(d, key) -> dict:
    A_hat = d[key + '.A']                                  # (S, passes + 1)
    A, oe, pe = A_hat[:, -1], d[key + '.oe'], d[key + '.pe']
    last_change = np.abs(A_hat[:, -1] - A_hat[:, -2])
    return {'A_mean': float(A.mean()), 'A_std': float(A.std(ddof=1)) if A.size > 1 else 0.0,
            'output_error_mean': float(oe.mean()),
            'output_error_std': float(oe.std(ddof=1)) if oe.size > 1 else 0.0,
            'prediction_error_mean': float(pe.mean()),
            'last_pass_change_max': float(last_change.max()),
            'A_per_pass_mean': A_hat.mean(axis=0).tolist()}


def _compare(d, key) -> dict:
    dk = np.abs(d[key + '.kf.A'][:, -1] - A_TRUE)
    dr = np.abs(d[key + '.rs.A'][:, -1] - A_TRUE)
    return {'rs_closer_fraction': float(np.mean(dr < dk)),
            'rs_lower_output_error_fraction': float(np.mean(d[key + '.rs.oe']
                                                            < d[key + '.kf.oe'])),
            'rs_lower_prediction_error_fraction': float(np.mean(d[key + '.rs.pe']
                                                                < d[key + '.kf.pe']))}


def _common(d, key) -> dict:
    ck, cr = d[key + '.kf.common'], d[key + '.rs.common']
    return {'kf_output_error_mean': float(ck.mean()), 'rs_output_error_mean': float(cr.mean()),
            'rs_higher_fraction': float(np.mean(cr > ck))}


def _multi_pass_setting(d, key, C_bar, theta, a0):
    assumed = TRUE.replace(A=a0, C=C_bar)
    out = {'C_bar': C_bar, 'theta': theta,
           'theta_uniform_bound': uniform_theta_bound(assumed),
           'theta_bound_at_A0': existence_bound(assumed, R0=np.array([[R0]])),
           'kf': _summary(d, key + '.kf'), 'rs': _summary(d, key + '.rs')}
    out.update(_compare(d, key))
    out['common_filter'] = _common(d, key)
    return out


def _online_part(d, tag, setting):
    part = {'setting': setting}
    for f in ('kf', 'rs'):
        A, oe = d[f'{tag}.{f}.A'], d[f'{tag}.{f}.oe']
        part[f] = {'A_mean': float(A.mean()),
                   'A_std': float(A.std(ddof=1)) if A.size > 1 else 0.0,
                   'output_error_mean': float(oe.mean())}
    part['rs_closer_fraction'] = float(np.mean(np.abs(d[f'{tag}.rs.A'] - A_TRUE)
                                               < np.abs(d[f'{tag}.kf.A'] - A_TRUE)))
    part['rs_lower_output_error_fraction'] = float(np.mean(d[f'{tag}.rs.oe']
                                                           < d[f'{tag}.kf.oe']))
    return part


def _speed(d, f, T) -> dict:
    first, settle = d[f'conv.{f}.first'], d[f'conv.{f}.settle']
    err = d[f'conv.{f}.err_at']
    at = [k for k in _ERROR_STEPS + (T - 1,) if k < T]

    def med(v):
        ok = v >= 0
        return float(np.median(v[ok])) if np.any(ok) else None

    return {'first_within_median': med(first), 'first_within_never': int(np.sum(first < 0)),
            'settled_median': med(settle), 'settled_never': int(np.sum(settle < 0)),
            'mean_abs_error_at_step': {str(k): float(err[:, j].mean())
                                       for j, k in enumerate(at)},
            'A_final_mean': float(d[f'conv.{f}.A'].mean())}


def summarise(d, spec: _Spec, seeds: int) -> dict:
    """The Example 2 JSON from the per-seed arrays of every seed (in seed order)."""
    theta, statistics = spec.theta, spec.statistics
    settings = _settings(theta)
    key, C_bar, th, a0 = settings[0]
    out = _multi_pass_setting(d, key, C_bar, th, a0)
    out['setting'] = {'A': A_TRUE, 'C': 1.0, 'B': 0.1, 'D': 0.1, 'C_bar': 0.6, 'B_bar': 0.1,
                      'D_bar': 0.1, 'A0': A0, 'length': spec.length, 'passes': spec.passes,
                      'theta': theta, 'Q': 1.0, 'R0': R0, 'seeds': seeds,
                      'seed_base': spec.seed_base, 'statistics': statistics}
    out['paper'] = PAPER
    out['other_settings'] = [_multi_pass_setting(d, *s) for s in settings[1:5]]
    out['initial_guesses'] = []
    for key, C_bar, th, a0 in settings[5:]:
        o = _multi_pass_setting(d, key, C_bar, th, a0)
        out['initial_guesses'].append({'A0': a0, 'kf_A_mean': o['kf']['A_mean'],
                                       'rs_A_mean': o['rs']['A_mean']})
    online = _online_part(d, 'online', {'C_bar': 0.6, 'A0': A0, 'theta': theta,
                                        'warmup': ONLINE_WARMUP, 'forgetting': 1.0,
                                        'statistics': statistics, 'feedback': True})
    online['common_filter'] = _common(d, 'online')
    out['online'] = online
    out['online_covariance'] = _online_part(d, 'online_covariance',
                                            dict(online['setting'], statistics='covariance'))
    conv = {'setting': {'C_bar': 1.0, 'A0': CONVERGENCE_A0, 'tol': CONVERGENCE_TOL,
                        'warmup': CONVERGENCE_WARMUP, 'forgetting': 1.0,
                        'statistics': 'plugin', 'feedback': True,
                        'theta_uniform_bound': uniform_theta_bound(TRUE)}}
    for f, th in CONVERGENCE_DRIVERS:
        conv[f] = _speed(d, f, spec.length)
        conv[f]['theta'] = theta if th is None else th
    sk, sr = d['conv.kf.settle'], d['conv.rs.settle']
    both = (sk >= 0) & (sr >= 0)
    conv['rs_settles_sooner_fraction'] = float(np.mean(sr[both] < sk[both])) if np.any(
        both) else None
    out['convergence'] = conv
    return out


def compute(seeds=200, length=1000, passes=10, theta=35.0, seed_base=0, statistics='plugin',
            executor=None, chunk_seeds=None, traces=True, progress=None):
    """All Example 2 numbers; returns (summary dict, traces for plotting or None).

    The seeds run in chunks (``chunk_seeds``, default :func:`default_chunk_seeds`) on
    ``executor`` (default in process): the per-seed numbers are joined in seed order and
    every mean, std, median and fraction over seeds is taken after that, so the result is
    the same bit for bit whatever the chunks and the workers. A chunk that raises is
    :class:`rs_estimator.executor.ChunkError` naming its seeds."""
    t0 = time.perf_counter()
    spec = _Spec(length=int(length), passes=int(passes), theta=float(theta),
                 seed_base=int(seed_base), statistics=statistics, traces=bool(traces))
    executor = executors.InProcessExecutor() if executor is None else executor
    chunk = executors.default_chunk_seeds(seeds) if chunk_seeds is None else int(chunk_seeds)
    d = executors.map_seed_chunks(executor, per_seed, spec, seeds, chunk, seed_base,
                                  progress=progress)
    out = summarise(d, spec, seeds)
    out['elapsed_s'] = round(time.perf_counter() - t0, 2)
    if not traces:
        return out, None
    return out, {'kf_passes': d['main.kf.A'], 'rs_passes': d['main.rs.A'],
                 'online_kf': d['trace.online_kf'], 'online_rs': d['trace.online_rs'],
                 'conv_kf': d['trace.conv_kf'], 'conv_rs': d['trace.conv_rs']}


def _fmt_row(name, d):
    return (f'  {name:<4} Â = {d["A_mean"]:.4f} ± {d["A_std"]:.4f}   output error '
            f'{d["output_error_mean"]:.6f}')


def format_text(out) -> str:
    s = out['setting']
    cf = out['common_filter']
    lines = [f'Example 2: multi-pass estimation of A (true A = {A_TRUE}), {s["seeds"]} seeds '
             f'x {s["length"]} points, {s["passes"]} passes, Â^0 = {s["A0"]}, R0 = {s["R0"]}, '
             f'statistics {s["statistics"]}',
             f'C̄ = 0.6, θ = {out["theta"]:g} (uniform bound {out["theta_uniform_bound"]:.4g}, '
             f'bound at Â^0 {out["theta_bound_at_A0"]:.4g})',
             _fmt_row('KF', out['kf']) + f'   (paper: Â = {PAPER["kf_A"]}, '
             f'{PAPER["kf_output_error"]})',
             _fmt_row('RS', out['rs']) + f'   (paper: Â = {PAPER["rs_A"]}, '
             f'{PAPER["rs_output_error"]})',
             f'  RS closer to A in {out["rs_closer_fraction"]:.1%} of seeds; lower output '
             f'error in {out["rs_lower_output_error_fraction"]:.1%}; lower prediction error '
             f'|y - C̄Âx̂_k-1|² in {out["rs_lower_prediction_error_fraction"]:.1%}',
             f'  each Â scored by one common Kalman filter: output error KF-estimated '
             f'{cf["kf_output_error_mean"]:.6f}, RS-estimated {cf["rs_output_error_mean"]:.6f}'
             f' (RS-estimated higher on {cf["rs_higher_fraction"]:.1%} of seeds)',
             f'  largest |Â^{s["passes"]} - Â^{s["passes"] - 1}|: KF '
             f'{out["kf"]["last_pass_change_max"]:.2e}, '
             f'RS {out["rs"]["last_pass_change_max"]:.2e}',
             'Other assumed C̄:']
    for o in out['other_settings']:
        lines.append(f'  C̄ = {o["C_bar"]}, θ = {o["theta"]:g} (uniform bound '
                     f'{o["theta_uniform_bound"]:.4g}): KF Â = {o["kf"]["A_mean"]:.4f}, oe '
                     f'{o["kf"]["output_error_mean"]:.6f}; RS Â = {o["rs"]["A_mean"]:.4f}, oe '
                     f'{o["rs"]["output_error_mean"]:.6f}; RS closer {o["rs_closer_fraction"]:.1%}'
                     f', lower oe {o["rs_lower_output_error_fraction"]:.1%}')
    lines.append('Other initial guesses (C̄ = 0.6): ' + '; '.join(
        f'Â^0 = {g["A0"]}: KF {g["kf_A_mean"]:.4f}, RS {g["rs_A_mean"]:.4f}'
        for g in out['initial_guesses']))
    on = out['online']
    ocf = on['common_filter']
    lines += [f'Online estimator (3.3)/(3.6), Â_k fed back, {on["setting"]["statistics"]} '
              f'statistics, warm-up {on["setting"]["warmup"]}:',
              _fmt_row('KF', on['kf']), _fmt_row('RS', on['rs']),
              f'  RS closer in {on["rs_closer_fraction"]:.1%}, lower output error in '
              f'{on["rs_lower_output_error_fraction"]:.1%}; one common KF: KF-estimated '
              f'{ocf["kf_output_error_mean"]:.6f}, RS-estimated {ocf["rs_output_error_mean"]:.6f}'
              f' (RS higher on {ocf["rs_higher_fraction"]:.1%})']
    oc = out['online_covariance']
    lines += ['Online estimator with covariance statistics (x̂x̂\' + P):',
              _fmt_row('KF', oc['kf']), _fmt_row('RS', oc['rs']),
              f'  RS closer in {oc["rs_closer_fraction"]:.1%}, lower output error in '
              f'{oc["rs_lower_output_error_fraction"]:.1%}']
    cv = out['convergence']
    lines.append(f'Convergence from Â_0 = {cv["setting"]["A0"]} with the true model in the set '
                 f'(C̄ = 1), plug-in statistics, |Â_k - A| < {cv["setting"]["tol"]} '
                 '(see rs-experiment convergence):')
    for name in ('kf', 'rs', 'rs_theta10'):
        c = cv[name]
        lines.append(f'  {name:<10} θ={c["theta"]:<5g} first within: median '
                     f'{c["first_within_median"]} (never {c["first_within_never"]}); settled: '
                     f'median {c["settled_median"]} (never {c["settled_never"]}); mean |err| '
                     + ', '.join(f'k={k}: {v:.4f}' for k, v in c['mean_abs_error_at_step'].items())
                     + f'; final Â {c["A_final_mean"]:.4f}')
    if cv['rs_settles_sooner_fraction'] is not None:
        lines.append(f'  RS settles sooner than KF in {cv["rs_settles_sooner_fraction"]:.1%} of '
                     'seeds where both settle')
    lines.append(f'({out["elapsed_s"]} s)')
    return '\n'.join(lines)


def plot(path, out, traces):
    from rs_estimator.experiments.plotting import Line, Panel, mean_band, save_panels
    passes = np.arange(traces['kf_passes'].shape[1])
    p1 = Panel('Multi-pass Â^l (C̄ = 0.6), mean ± std over seeds', 'pass l', 'Â^l')
    for key, label in (('kf_passes', 'KF states'), ('rs_passes', f'RS states θ={out["theta"]:g}')):
        m, band = mean_band(traces[key])
        p1.lines.append(Line(passes, m, label, band=band, style='o-'))
    p1.hlines += [(A_TRUE, 'true A', '-'), (PAPER['kf_A'], 'paper KF', '--'),
                  (PAPER['rs_A'], 'paper RS', ':')]
    k = np.arange(traces['online_kf'].shape[1])
    p2 = Panel('Online Â_k (C̄ = 0.6, fed back), mean ± std', 'step k', 'Â_k')
    p3 = Panel(f'Online Â_k from Â_0 = {CONVERGENCE_A0}, true model in set (C̄ = 1)', 'step k',
               'Â_k')
    for panel, kk, rr in ((p2, 'online_kf', 'online_rs'), (p3, 'conv_kf', 'conv_rs')):
        for key, label in ((kk, 'KF-driven'), (rr, 'RS-driven')):
            m, band = mean_band(traces[key])
            panel.lines.append(Line(k, m, label, band=band))
        panel.hlines.append((A_TRUE, 'true A', '-'))
    save_panels(path, [p1, p2, p3], title='Example 2 (DSTO-TR-0764): KF vs RS states for '
                'estimating A', columns=3)
    return path


def run(args) -> int:
    if args.seeds < 2 or args.length < 20 or args.passes < 1:
        print('example2: need --seeds >= 2, --length >= 20, --passes >= 1', file=sys.stderr)
        return 2
    chunk = getattr(args, 'chunk_seeds', None)
    if chunk is not None and chunk < 1:
        print(f'example2: --chunk-seeds must be >= 1, got {chunk}', file=sys.stderr)
        return 2
    try:
        with executors.make_executor(getattr(args, 'workers', None),
                                     getattr(args, 'scheduler', None)) as ex:
            out, traces = compute(seeds=args.seeds, length=args.length, passes=args.passes,
                                  theta=args.theta, seed_base=args.seed_base,
                                  statistics=getattr(args, 'statistics', 'plugin'),
                                  executor=ex, chunk_seeds=chunk, traces=bool(args.plot))
    except executors.ChunkError as exc:          # named by its seeds; nothing is printed
        print(f'example2: {exc}', file=sys.stderr)
        return 1
    except executors.ExecutorError as exc:
        print(f'example2: {exc}', file=sys.stderr)
        return 2
    if args.plot:
        out['plot'] = plot(args.plot, out, traces)
    if args.json:
        print(json.dumps(out, indent=None, sort_keys=True))
    else:
        print(format_text(out))
        if args.plot:
            print(f'plot written to {args.plot}')
    return 0
