"""Small plotting helpers for the experiment PNGs (matplotlib is an optional extra).

matplotlib is imported only when a plot is requested, with the non-interactive Agg backend,
so the experiments run (and their tests pass) on machines without it or without a display.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

from rs_estimator.errors import RsEstimatorError


class PlotUnavailable(RsEstimatorError, RuntimeError):
    """matplotlib is not installed (pip install 'rs_estimator[plot]')."""


@dataclass
class Line:
    x: Sequence[float]
    y: Sequence[float]
    label: str
    band: Optional[Tuple[Sequence[float], Sequence[float]]] = None   # (lower, upper)
    style: str = '-'
    color: Optional[str] = None


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    lines: List[Line] = field(default_factory=list)
    hlines: List[Tuple[float, str, str]] = field(default_factory=list)   # (y, label, style)
    vlines: List[Tuple[float, str]] = field(default_factory=list)        # (x, label)
    logy: bool = False


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:     # the plot extra is optional
        raise PlotUnavailable(
            'plotting needs matplotlib: pip install matplotlib (the "plot" extra)') from exc
    matplotlib.use('Agg', force=True)
    import matplotlib.pyplot as plt
    return plt


def save_panels(path: str, panels: Sequence[Panel], title: Optional[str] = None,
                columns: int = 2) -> str:
    """Draw ``panels`` on a grid and write a PNG to ``path``; returns the path."""
    plt = _pyplot()
    columns = max(1, min(columns, len(panels)))
    rows = int(np.ceil(len(panels) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(6.0 * columns, 4.0 * rows), squeeze=False)
    for ax, panel in zip(axes.flat, panels):
        for line in panel.lines:
            drawn = ax.plot(line.x, line.y, line.style, label=line.label, color=line.color,
                            linewidth=1.4)
            if line.band is not None:
                ax.fill_between(line.x, line.band[0], line.band[1], alpha=0.2,
                                color=drawn[0].get_color(), linewidth=0)
        for y, label, style in panel.hlines:
            ax.axhline(y, linestyle=style, color='0.3', linewidth=1.0, label=label)
        for x, label in panel.vlines:
            ax.axvline(x, linestyle=':', color='0.5', linewidth=1.0, label=label)
        if panel.logy:
            ax.set_yscale('log')
        ax.set_title(panel.title, fontsize=10)
        ax.set_xlabel(panel.xlabel)
        ax.set_ylabel(panel.ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def mean_band(values: np.ndarray, axis: int = 0):
    """(mean, (mean - std, mean + std)) over ``axis`` for a band plot."""
    values = np.asarray(values, dtype=float)
    mean = values.mean(axis=axis)
    std = values.std(axis=axis)
    return mean, (mean - std, mean + std)
