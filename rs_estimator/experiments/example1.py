"""``rs-experiment example1``: Example 1 of the paper, Tables 1 and 2, over many seeds.

The plant is the scalar (2.1) with A = B = C = D = 1 and x_0 = 0. The Kalman filter (2.4)
and the risk-sensitive filter of Theorem 1 (2.14)-(2.15) with θ = 0.5, Q = 1 assume a wrong
model (D̂ = 1.2 and Â ≠ A). Both filters start from the prior x̂ = 0, P0 = R0 = 1 (the paper
gives x_0 = 0 but no filter prior; any fixed prior is forgotten within a few steps).

- Table 1: assumed Â ∈ {0.8, 0.9, 1.0}, B̂ = Ĉ = 1, D̂ = 1.2, data from the true model.
- Table 2: assumed Â = 0.9, D̂ = 1.2, data from true A ∈ {0.8, 0.9, 1.0} (B = C = D = 1),
  and the expected estimator cost W (2.5) over these three with equal priors P_𝒜.

Each row is the measured cost W^m (2.7), averaged over k = 1..T, for every seed: its mean and
spread over seeds, and the fraction of seeds where the RS filter's W^m is below the KF's. Every
true model is simulated with the same seeds (common random numbers), so the row Â = 0.9 of
Table 1 and the row A = 1.0 of Table 2 are the same experiment, and differences between the
filters are measured on identical noise. The paper's numbers come from one unseeded run, and
they are Σ_k e_k² / T² at T = 250 (W^m divided by T once more): ``--paper-scaling`` runs
that and prints z = (paper - mean) / std over seeds beside each of them (README: every
Table 2 row and W(φ) within |z| <= 0.8; Table 1 likewise on a true A = 0.9).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from rs_estimator import executor as executors
from rs_estimator.filters import batch_filter
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.montecarlo import run_sweep

A_VALUES = (0.8, 0.9, 1.0)     # Â of Table 1 and true A of Table 2
A_TRUE_TABLE1 = 1.0
A_ASSUMED_TABLE2 = 0.9
D_ASSUMED = 1.2
THETA = 0.5
Q = 1.0
X0 = 0.0
P0 = 1.0

# The paper's Tables 1 and 2 (one unseeded run, another scaling): (A, W^m(KF), W^m(RS)).
PAPER_TABLE1 = ((0.8, 0.002515, 0.002505), (0.9, 0.002480, 0.002442),
                (1.0, 0.002618, 0.002529))
PAPER_TABLE2 = ((0.8, 0.002550, 0.002531), (0.9, 0.002480, 0.002442),
                (1.0, 0.004887, 0.003923))
PAPER_EXPECTED = (0.003306, 0.002965)
PAPER_T = 250     # the record length under which the paper's numbers are Σe²/T²


def paper_scaled(result: Dict) -> Dict:
    """``result`` with every cost divided by T once more (Σ_k e_k² / T², the paper's
    scaling) and, per row with a paper value, z = (paper - mean) / std over seeds: where one
    unseeded run of that length would put the paper's number."""
    T = result['config']['steps']
    out = json.loads(json.dumps(result))

    def scale(row):
        for f in ('kf', 'rs'):
            row[f] = {'mean': row[f]['mean'] / T, 'std': row[f]['std'] / T}
        row['rs_minus_kf'] = {k: v / T for k, v in row['rs_minus_kf'].items()}
        if 'paper' in row:
            row['z'] = {f: (row['paper'][f] - row[f]['mean']) / row[f]['std']
                        for f in ('kf', 'rs')}

    # The paper's Table 1 Â = 0.9 row equals its Table 2 A = 0.9 row: as if run on A = 0.9.
    by_pair = {(r['assumed']['A'], r['true']['A']): r for r in out['grid']}
    out['table1_true_0.9'] = []
    for a_hat, p_kf, p_rs in PAPER_TABLE1:
        row = json.loads(json.dumps(by_pair[(a_hat, 0.9)]))
        row['paper'] = {'kf': p_kf, 'rs': p_rs}
        out['table1_true_0.9'].append(row)
    for key in ('table1', 'table2', 'grid', 'table1_true_0.9'):
        for row in out[key]:
            scale(row)
    e = out['expected_cost']
    n = out['config']['seeds']
    for f in ('kf', 'rs'):
        e[f] /= T
        e[f + '_std_error'] /= T
        std = e[f + '_std_error'] * np.sqrt(n)
        e.setdefault('z', {})[f] = (e['paper'][f] - e[f]) / std if std > 0 else float('nan')
    e['rs_minus_kf'] = {k: v / T for k, v in e['rs_minus_kf'].items()}
    out['config']['scaling'] = 'paper: Σ_k=1..T e_k² / T²'
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--seeds', type=_positive_int, default=1000,
                        help='Monte Carlo records per true model (default 1000)')
    parser.add_argument('--steps', type=_positive_int, default=1000,
                        help='T, steps per record; W^m averages k = 1..T (default 1000)')
    parser.add_argument('--seed-base', type=int, default=0,
                        help='first seed; records use seeds seed_base .. seed_base+N-1')
    parser.add_argument('--paper-scaling', action='store_true',
                        help='the paper\'s scaling: T = %d and the costs as Σe²/T² (W^m '
                             'divided by T once more), with z-scores of the paper\'s numbers '
                             'against the spread of one run over seeds' % PAPER_T)
    parser.add_argument('--mm', action='store_true',
                        help='also W(φ) of the RS filter at the tuned θ* and of the '
                             'Bayesian multiple-model bank over the set 𝒜 (with the true '
                             'D = 1, and with the assumed D̂ = 1.2), on the same seeds')
    parser.add_argument('--theta', type=float, default=THETA,
                        help='risk parameter θ of the RS filter (paper: 0.5)')
    parser.add_argument('--json', action='store_true',
                        help='print one JSON object instead of the table')
    parser.add_argument('--plot', metavar='PNG',
                        help='write a Figure-1-like plot (truth, KF and RS, first seed, '
                             'assumed Â = 0.9, D̂ = 1.2) to this PNG file')
    executors.add_arguments(parser)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be a positive integer, got {text}')
    return value


# -- simulation and filtering ----------------------------------------------------------------

def simulate_scalar(a_true: float, seeds: Sequence[int], T: int):
    """x, y (S, T+1) of the scalar plant (2.1), B = C = D = 1, x_0 = 0, one record per seed.

    The seeded twin of :func:`rs_estimator.plant.simulate` vectorised over seeds: the same
    generator per seed, the same draw order (v_k, then w_k+1) and the same arithmetic, so the
    records equal ``simulate(model, T + 1, seed)`` bit for bit (the test checks this).
    """
    S = len(seeds)
    noise = np.empty((S, T + 1, 2))
    for i, seed in enumerate(seeds):
        noise[i] = np.random.default_rng(seed).standard_normal((T + 1, 2))
    v, w = noise[..., 0], noise[..., 1]
    x = np.empty((S, T + 1))
    x[:, 0] = X0
    for k in range(T):
        x[:, k + 1] = a_true * x[:, k] + 1.0 * w[:, k]
    y = 1.0 * x + 1.0 * v
    return x, y


def measured_costs(a_assumed: Sequence[float], a_true: Sequence[float], thetas: Sequence[float],
                   seeds: Sequence[int], T: int, progress=None, executor=None) -> np.ndarray:
    """W^m (2.7) for every (θ, assumed Â, true A, seed): shape (len θ, len Â, len A, S).

    Runs on the batched Monte Carlo engine (:func:`rs_estimator.montecarlo.run_sweep`): one
    gain sequence (2.15) per (θ, Â), shared by every seed and true model, the estimates of
    all records advanced at once, chunked over runs; the chunks run on ``executor``
    (default in process), with the same result on any.
    """
    return _sweep(a_assumed, a_true, thetas, seeds, T, progress, executor).wm.transpose(
        1, 0, 2, 3)


def _sweep(a_assumed, a_true, thetas, seeds, T, progress=None, executor=None):
    assumed = [LinearGaussianModel(a, 1.0, 1.0, D_ASSUMED) for a in a_assumed]
    true = ModelSet([LinearGaussianModel(a, 1.0, 1.0, 1.0) for a in a_true])
    return run_sweep(assumed, true, thetas, list(seeds), T, x0=np.full(1, X0),
                     Q=np.full((1, 1), Q), filter_x0=[X0], filter_P0=np.full((1, 1), P0),
                     output_error=False, progress=progress, executor=executor, nees=True)


def _summary(kf: np.ndarray, rs: np.ndarray) -> Dict:
    diff = rs - kf
    n = len(kf)
    ddof = 1 if n > 1 else 0
    return {
        'kf': {'mean': float(np.mean(kf)), 'std': float(np.std(kf, ddof=ddof))},
        'rs': {'mean': float(np.mean(rs)), 'std': float(np.std(rs, ddof=ddof))},
        'rs_better_fraction': float(np.mean(rs < kf)),
        'rs_minus_kf': {'mean': float(np.mean(diff)),
                        'std_error': float(np.std(diff, ddof=ddof) / np.sqrt(n))},
    }


def _model(a: float, d: float) -> Dict:
    return {'A': a, 'B': 1.0, 'C': 1.0, 'D': d}


def compute(seeds: Sequence[int], T: int, theta: float = THETA, progress=None,
            executor=None) -> Dict:
    """Tables 1 and 2 and the expected cost W, as the JSON object ``--json`` prints."""
    sweep = _sweep(A_VALUES, A_VALUES, (0.0, theta), seeds, T, progress=progress,
                   executor=executor)
    costs = sweep.wm.transpose(1, 0, 2, 3)
    kf, rs = costs[0], costs[1]
    anees = sweep.anees()                       # (Â, θ, A)
    lo, hi = sweep.anees_bounds()
    inside = sweep.nees_in_fraction()

    def consistency(i, j):
        # NEES (2-sided χ² bounds): is the filter's own P / Σ the size of its actual errors?
        return {'kf': float(anees[i, 0, j]), 'rs': float(anees[i, 1, j]),
                'bounds': [float(lo[i, 0, j]), float(hi[i, 0, j])],
                'runs_inside': {'kf': float(inside[i, 0, j]), 'rs': float(inside[i, 1, j])}}
    i_true1 = A_VALUES.index(A_TRUE_TABLE1)
    i_hat2 = A_VALUES.index(A_ASSUMED_TABLE2)
    table1, table2 = [], []
    for i, (a_hat, p_kf, p_rs) in enumerate(PAPER_TABLE1):
        row = {'assumed': _model(a_hat, D_ASSUMED), 'true': _model(A_TRUE_TABLE1, 1.0)}
        row.update(_summary(kf[i, i_true1], rs[i, i_true1]))
        row['paper'] = {'kf': p_kf, 'rs': p_rs}
        row['anees'] = consistency(i, i_true1)
        table1.append(row)
    for j, (a_true, p_kf, p_rs) in enumerate(PAPER_TABLE2):
        row = {'assumed': _model(A_ASSUMED_TABLE2, D_ASSUMED), 'true': _model(a_true, 1.0)}
        row.update(_summary(kf[i_hat2, j], rs[i_hat2, j]))
        row['paper'] = {'kf': p_kf, 'rs': p_rs}
        row['anees'] = consistency(i_hat2, j)
        table2.append(row)
    # W (2.5): equal priors over the three true models; per seed, then over seeds.
    p = np.full(len(A_VALUES), 1.0 / len(A_VALUES))
    w_kf, w_rs = p @ kf[i_hat2], p @ rs[i_hat2]
    w = _summary(w_kf, w_rs)
    expected = {'kf': w['kf']['mean'], 'rs': w['rs']['mean'],
                'kf_std_error': w['kf']['std'] / np.sqrt(len(w_kf)),
                'rs_std_error': w['rs']['std'] / np.sqrt(len(w_rs)),
                'rs_better_fraction': w['rs_better_fraction'],
                'rs_minus_kf': w['rs_minus_kf'],
                'probabilities': p.tolist(),
                'paper': {'kf': PAPER_EXPECTED[0], 'rs': PAPER_EXPECTED[1]}}
    # Every (Â, A) pair, for reading the tables against each other (the paper's Table 1 row
    # Â = 0.9 carries the same numbers as its Table 2 row A = 0.9, i.e. the matched A).
    grid = []
    for i, a_hat in enumerate(A_VALUES):
        for j, a_true in enumerate(A_VALUES):
            row = {'assumed': _model(a_hat, D_ASSUMED), 'true': _model(a_true, 1.0)}
            row.update(_summary(kf[i, j], rs[i, j]))
            row['anees'] = consistency(i, j)
            grid.append(row)
    config = {'seeds': len(seeds), 'seed_base': int(seeds[0]) if len(seeds) else 0,
              'steps': T, 'theta': theta, 'Q': Q, 'x0': X0, 'P0': P0, 'R0': P0,
              'D_assumed': D_ASSUMED}
    return {'table1': table1, 'table2': table2, 'expected_cost': expected, 'grid': grid,
            'config': config}


# -- output ------------------------------------------------------------------------------------

def compare_mm(seeds: Sequence[int], T: int, executor=None, points: int = 21) -> Dict:
    """W(φ) (2.5) over Example 1's 𝒜 (equal priors) of: the KF and the RS filter (assumed
    Â = 0.9, D̂ = 1.2) at θ = 0.5 and at θ* (the minimiser over 0..0.98 × the existence
    bound, as rs-tune picks it), and the multiple-model bank of KFs over 𝒜 -- with the true
    D = 1 (the set itself) and with the assumed D̂ = 1.2 -- on the same records."""
    from rs_estimator.filters import existence_bound
    from rs_estimator.multiple_model import mm_sweep
    assumed = LinearGaussianModel(A_ASSUMED_TABLE2, 1.0, 1.0, D_ASSUMED)
    bound = existence_bound(assumed, np.full((1, 1), Q), np.full((1, 1), P0))
    thetas = np.linspace(0.0, 0.98 * bound, points)
    true = ModelSet([LinearGaussianModel(a, 1.0, 1.0, 1.0) for a in A_VALUES])
    sweep = run_sweep(assumed, true, np.concatenate([thetas, [THETA]]), list(seeds), T,
                      x0=np.full(1, X0), Q=np.full((1, 1), Q), filter_x0=[X0],
                      filter_P0=np.full((1, 1), P0), output_error=False, keep_runs=False,
                      executor=executor, nees=True)
    W, se = sweep.expected_cost()
    best = int(np.argmin(W[0, :-1]))
    an = sweep.anees()[0] @ sweep.probabilities
    out = {'theta_star': float(thetas[best]), 'existence_bound': float(bound),
           'kf': {'W': float(W[0, 0]), 'se': float(se[0, 0]), 'anees': float(an[0])},
           'rs_theta_0.5': {'W': float(W[0, -1]), 'se': float(se[0, -1]),
                            'anees': float(an[-1])},
           'rs_theta_star': {'W': float(W[0, best]), 'se': float(se[0, best]),
                             'anees': float(an[best])}}
    for key, d in (('mm_true_set', 1.0), ('mm_assumed_noise', D_ASSUMED)):
        bank = ModelSet([LinearGaussianModel(a, 1.0, 1.0, d) for a in A_VALUES])
        mm = mm_sweep(bank, true, list(seeds), T, x0=np.full(1, X0), filter_x0=[X0],
                      filter_P0=np.full((1, 1), P0), executor=executor)
        w, s = mm.expected_cost()
        out[key] = {'W': w, 'se': s, 'anees': float(mm.probabilities @ mm.anees),
                    'final_probability_of_truth': float(np.mean(np.diag(mm.final_mu)))}
    return out


def format_mm(mm: Dict) -> str:
    lines = [f'W(φ) over 𝒜 (equal priors), same seeds; θ* = {mm["theta_star"]:.4g} '
             f'(0.98 x bound {mm["existence_bound"]:.4g} is the grid top):',
             f'{"filter":<44} {"W(φ)":>9} {"± se":>8} {"ANEES":>7}']
    names = (('kf', 'KF (Â = 0.9, D̂ = 1.2)'), ('rs_theta_0.5', 'RS θ = 0.5'),
             ('rs_theta_star', f'RS θ* = {mm["theta_star"]:.4g}'),
             ('mm_true_set', 'MM bank over 𝒜 (D = 1, the set itself)'),
             ('mm_assumed_noise', 'MM bank, A ∈ 𝒜 with the assumed D̂ = 1.2'))
    for key, label in names:
        r = mm[key]
        lines.append(f'{label:<44} {r["W"]:9.5f} {r["se"]:8.5f} {r["anees"]:7.3f}')
    return '\n'.join(lines)


def _verdict(row: Dict) -> str:
    d = row['rs_minus_kf']
    if d['mean'] < 0 and d['mean'] + 2 * d['std_error'] < 0:
        return 'RS better'
    if d['mean'] > 0 and d['mean'] - 2 * d['std_error'] > 0:
        return 'KF better'
    return 'no clear difference'


def format_table(result: Dict) -> str:
    cfg = result['config']
    scaled = 'scaling' in cfg
    lines = [
        'Example 1 (Ford, DSTO-TR-0764, Section 2): Kalman filter vs risk-sensitive filter '
        f'(θ = {cfg["theta"]:g}, Q = {cfg["Q"]:g})',
        f'{cfg["seeds"]} seeds x {cfg["steps"]} steps; plant x_0 = {cfg["x0"]:g}; filters '
        f'start at x̂ = {cfg["x0"]:g}, P0 = R0 = {cfg["P0"]:g}; W^m averages k = 1..T (2.7).',
        'Columns: W^m mean ± std over seeds; "RS<KF" = fraction of seeds where RS has the '
        'lower W^m;',
        'RS-KF = mean paired difference ± 2 standard errors. Paper: one run. ANEES KF RS '
        '[two-sided 95 % χ² bounds]: NEES e\'P^-1e with each filter\'s own P (RS: Σ).',
        ('Scaling: the paper\'s, Σ e_k² / T² (W^m / T); z = (paper - mean) / std over seeds '
         '(KF, RS).' if scaled else 'Scaling: W^m (2.7); the paper\'s numbers are Σe²/T² at '
         f'T = {PAPER_T} (--paper-scaling).'),
        '',
    ]
    head = (f'{"":16s} {"W^m(KF)":>18s} {"W^m(RS)":>18s} {"RS<KF":>6s} '
            f'{"RS-KF ± 2se":>21s}  {"paper KF":>8s} {"paper RS":>8s}  verdict')

    def row_line(label, row):
        d = row['rs_minus_kf']
        paper = row.get('paper')
        paper = (f'{paper["kf"]:8.6f} {paper["rs"]:8.6f}' if paper else f'{"":17s}')
        z = row.get('z')
        z = f'  z {z["kf"]:+5.2f} {z["rs"]:+5.2f}' if z else ''
        an = row.get('anees')
        if an:
            z += (f'  ANEES {an["kf"]:.2f} {an["rs"]:.2f} '
                  f'[{an["bounds"][0]:.3f}, {an["bounds"][1]:.3f}]')
        if scaled:
            return (f'{label:16s} {row["kf"]["mean"]:9.6f} ± {row["kf"]["std"]:8.6f} '
                    f'{row["rs"]["mean"]:9.6f} ± {row["rs"]["std"]:8.6f} '
                    f'{row["rs_better_fraction"]:6.3f} '
                    f'{d["mean"]:+10.7f} ± {2 * d["std_error"]:9.7f}  {paper}{z}  '
                    f'{_verdict(row)}')
        return (f'{label:16s} {row["kf"]["mean"]:9.5f} ± {row["kf"]["std"]:7.4f} '
                f'{row["rs"]["mean"]:9.5f} ± {row["rs"]["std"]:7.4f} '
                f'{row["rs_better_fraction"]:6.3f} '
                f'{d["mean"]:+10.6f} ± {2 * d["std_error"]:8.6f}  {paper}  {_verdict(row)}{z}')

    lines.append('Table 1: true A = B = C = D = 1; assumed B̂ = Ĉ = 1, D̂ = 1.2')
    lines.append(head)
    for row in result['table1']:
        lines.append(row_line(f'Â = {row["assumed"]["A"]:.1f}', row))
    lines.append('')
    lines.append('Table 2: assumed Â = 0.9, B̂ = Ĉ = 1, D̂ = 1.2; true B = C = D = 1')
    lines.append(head)
    for row in result['table2']:
        lines.append(row_line(f'A = {row["true"]["A"]:.1f}', row))
    e = result['expected_cost']
    w_row = {'kf': {'mean': e['kf'], 'std': e['kf_std_error']},
             'rs': {'mean': e['rs'], 'std': e['rs_std_error']},
             'rs_better_fraction': e['rs_better_fraction'], 'rs_minus_kf': e['rs_minus_kf'],
             'paper': e['paper'], 'z': e.get('z')}
    lines.append(row_line('W(φ) (± s.e.)', w_row))
    if scaled:
        lines.append('')
        lines.append('Table 1 on a true A = 0.9 (B = C = D = 1; the paper\'s Table 1 Â = 0.9 '
                     'row is its Table 2 A = 0.9 row):')
        lines.append(head)
        for row in result['table1_true_0.9']:
            lines.append(row_line(f'Â = {row["assumed"]["A"]:.1f}', row))
    lines.append('')
    lines.append('All pairs (assumed Â, D̂ = 1.2; true A, B = C = D = 1):')
    lines.append(head)
    for row in result['grid']:
        lines.append(row_line(f'Â={row["assumed"]["A"]:.1f} A={row["true"]["A"]:.1f}', row))
    return '\n'.join(lines)


def plot_figure1(path: str, seed: int, T: int, theta: float = THETA, shown: int = 100) -> None:
    """Truth vs KF and RS estimates for one seed, assumed Â = 0.9, D̂ = 1.2 (Figure 1)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    x, y = simulate_scalar(A_TRUE_TABLE1, [seed], T)
    x_hat = batch_filter(np.full((1, 1), A_ASSUMED_TABLE2), np.ones((1, 1)), np.ones((1, 1)),
                         np.full((1, 1), D_ASSUMED ** 2), y[None, :, :, None],
                         theta=np.array([0.0, theta]).reshape(2, 1), Q=np.full((1, 1), Q),
                         x0=np.full(1, X0), P0=np.full((1, 1), P0))[:, 0, :, 0]
    w = np.mean((x[0, 1:] - x_hat[:, 1:]) ** 2, axis=-1)
    n = min(shown, T + 1)
    k = np.arange(n)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(k, x[0, :n], 'k-', lw=1.6, label='true state $x_k$')
    ax.plot(k, x_hat[0, :n], '--', color='tab:blue', lw=1.2, label=f'Kalman filter '
            f'($W^m$ = {w[0]:.4f})')
    ax.plot(k, x_hat[1, :n], '-', color='tab:red', lw=1.0, label=f'risk-sensitive θ = '
            f'{theta:g}, Q = 1 ($W^m$ = {w[1]:.4f})')
    ax.set_xlabel('k')
    ax.set_ylabel('x')
    ax.set_title(r'Example 1: assumed $\hat A$ = 0.9, $\hat D$ = 1.2, true A = B = C = D = 1 '
                 f'(seed {seed}; $W^m$ over k = 1..{T})', fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class _Progress:
    """Progress on stderr, only once a run has taken more than a couple of seconds."""

    def __init__(self, stream=None, after: float = 2.0, every: float = 2.0):
        self.stream = sys.stderr if stream is None else stream
        self.after = after
        self.every = every           # a log (not a terminal) gets a line this often
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self.t0 = time.monotonic()
        self.last = None

    def __call__(self, done: int, total: int):
        now = time.monotonic()
        elapsed = now - self.t0
        if elapsed < self.after and self.last is None:
            return
        final = done == total
        if not (self.tty or final or self.last is None or now - self.last >= self.every):
            return
        self.last = now
        text = f'example1: {done}/{total} chunks, {elapsed:.1f} s'
        if self.tty:
            self.stream.write('\r' + text + ('\n' if final else ''))
        else:
            self.stream.write(text + '\n')
        self.stream.flush()


def run(args: argparse.Namespace, out=None) -> int:
    out = sys.stdout if out is None else out
    if not np.isfinite(args.theta) or args.theta < 0:
        sys.stderr.write(f'example1: --theta must be finite and >= 0, got {args.theta}\n')
        return 2
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    paper = getattr(args, 'paper_scaling', False)
    if paper:
        args.steps = PAPER_T
    try:
        with executors.make_executor(getattr(args, 'workers', None),
                                     getattr(args, 'scheduler', None)) as ex:
            result = compute(seeds, args.steps, theta=args.theta, progress=_Progress(),
                             executor=ex)
            if getattr(args, 'mm', False):       # its sweeps on the same executor
                mm = compare_mm(seeds, args.steps, executor=ex)
    except executors.ChunkError as exc:     # incl. a Monte Carlo chunk: named by its seeds
        sys.stderr.write(f'example1: {exc}\n')
        return 1
    except executors.ExecutorError as exc:
        sys.stderr.write(f'example1: {exc}\n')
        return 2
    if args.plot:
        try:
            plot_figure1(args.plot, seeds[0], args.steps, theta=args.theta)
        except ImportError as exc:
            sys.stderr.write(f'example1: --plot needs matplotlib '
                             f'(pip install "rs_estimator[plot]"): {exc}\n')
            return 1
    if paper:
        result = paper_scaled(result)
    if getattr(args, 'mm', False):
        result['multiple_model'] = mm
    if args.json:
        out.write(json.dumps(result) + '\n')
    else:
        out.write(format_table(result) + '\n')
        if 'multiple_model' in result:
            out.write('\n' + format_mm(result['multiple_model']) + '\n')
        if args.plot:
            out.write(f'\nFigure 1 written to {args.plot}\n')
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """Run this experiment alone (``python -m rs_estimator.experiments.example1``)."""
    parser = argparse.ArgumentParser(prog='rs-experiment example1',
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
