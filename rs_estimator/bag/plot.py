"""PNGs of a replay: estimates against the truth with ±2σ bands (the paper's Figure 1), Â(k).

matplotlib is imported here only, with the Agg backend, so replay without --plot never
loads it.
"""

from __future__ import annotations

import os
from typing import List

import numpy as np


def plot_results(results, truth, out_dir: str, state_names=None) -> List[str]:
    """Write ``estimates.png`` (one panel per state) and ``model.png``; return the paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    if not results or results[0].x.shape[0] == 0:
        return paths
    n = results[0].x.shape[1]
    names = state_names or [f'x{i}' for i in range(n)]
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.6 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        t_ref = results[0].stamps[0]
        if truth is not None:
            st, X = truth
            ax.plot((st - t_ref) / 1e9, X[:, i], color='k', lw=1.0, label='truth')
        for r in results:
            t = (r.stamps - t_ref) / 1e9
            sd = np.sqrt(np.maximum(r.P[:, i, i], 0.0))
            line, = ax.plot(t, r.x[:, i], lw=0.9, label=f'{r.label} ({r.mode}, θ={r.theta:g})')
            ax.fill_between(t, r.x[:, i] - 2 * sd, r.x[:, i] + 2 * sd, color=line.get_color(),
                            alpha=0.18, lw=0)
        ax.set_ylabel(names[i] if i < len(names) else f'x{i}')
        ax.grid(alpha=0.3)
    axes[0, 0].set_title('state estimates with ±2σ bands (cf. Figure 1)')
    axes[0, 0].legend(loc='upper right', fontsize=8)
    axes[-1, 0].set_xlabel('time since first estimate [s]')
    fig.tight_layout()
    p = os.path.join(out_dir, 'estimates.png')
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(9, 3.2))
    for r in results:
        A = r.A_hat if r.A_hat.ndim == 3 else \
            np.broadcast_to(r.A_hat, (r.x.shape[0],) + r.A_hat.shape)
        t = (r.stamps - results[0].stamps[0]) / 1e9
        for a in range(A.shape[1]):
            for b in range(A.shape[2]):
                ax.plot(t, A[:, a, b], lw=0.9, label=f'{r.label} Â[{a},{b}]')
    ax.set_title('model estimate Â over time (3.3)-(3.6)')
    ax.set_xlabel('time since first estimate [s]')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    p = os.path.join(out_dir, 'model.png')
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
