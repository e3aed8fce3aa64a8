"""The consistency watch: the NIS gate and the windowed NIS test, with their χ² quantiles.

NIS ν'S^-1ν is χ²_P for a consistent filter. The gate (:func:`gate_threshold`) is the χ²_P
quantile of ``gating.probability``: a measurement above it is not used for the update (the
step becomes predict-only). :class:`NisWatch` compares the sum of the last W NIS values with
the two-sided χ²_{W·P} bounds of probability ``consistency.probability``: above means the
filter is overconfident or diverging; what then happens (report, fall back to KF, reset) is
the pipeline's ``consistency.action``.

The quantiles are computed here, not with scipy: the runtime dependencies stay numpy and
pyyaml (test_hazards_filter.py checks them against scipy's).
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple


def _gamma_pq(a: float, x: float):
    """Regularised incomplete gammas (P(a, x), Q(a, x)) = (lower, upper), each accurate in
    its own tail: the series below a + 1 gives P, Lentz's continued fraction above gives Q."""
    if x <= 0.0:
        return 0.0, 1.0
    log_pre = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(100000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-17:
                break
        p = min(1.0, total * math.exp(log_pre))
        return p, 1.0 - p
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-17:
            break
    q = min(1.0, math.exp(log_pre) * h)
    return 1.0 - q, q


def chi2_cdf(x: float, dof: float) -> float:
    return _gamma_pq(0.5 * dof, 0.5 * x)[0]


def chi2_sf(x: float, dof: float) -> float:
    """1 - CDF, computed in the upper tail directly (no cancellation near 1)."""
    return _gamma_pq(0.5 * dof, 0.5 * x)[1]


def chi2_ppf(p: float, dof: float) -> float:
    """The χ² quantile by bisection (to ~1e-14 relative): on the CDF below the median, on
    the survival function above it, so quantiles like 1 - 1e-9 keep their precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f'probability must be in (0, 1), got {p!r}')
    upper = p > 0.5
    target = 1.0 - p if upper else p

    def below(x):      # True while x is below the quantile
        return chi2_sf(x, dof) > target if upper else chi2_cdf(x, dof) < target

    lo, hi = 0.0, dof + 10.0 * math.sqrt(2.0 * dof) + 50.0
    while below(hi):
        hi *= 2.0
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if below(mid):
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def chi2_bounds(dof: float, probability: float = 0.95, scale: float = 1.0):
    """Two-sided χ²_dof bounds of ``probability``, divided by ``scale``: e.g. the bounds of
    an average of ``scale`` NEES values of a consistent filter (dof = scale · N)."""
    alpha = 1.0 - probability
    return chi2_ppf(alpha / 2.0, dof) / scale, chi2_ppf(1.0 - alpha / 2.0, dof) / scale


def gate_threshold(probability: float, p: int) -> float:
    """The NIS gate: the χ²_P quantile of ``probability``."""
    return chi2_ppf(probability, p)


class NisWatch:
    """The windowed NIS test: Σ NIS over the last W steps against the χ²_{W·P} bounds.

    :meth:`add` takes one step's NIS and returns the verdict: ``'filling'`` (fewer than W
    values since the last :meth:`clear`), ``'ok'``, ``'low'`` (underconfident) or ``'high'``
    (overconfident or diverging). :attr:`high_run` counts consecutive ``'high'`` verdicts.

    The values are kept in an append-only list (compacted now and then), the window being its
    last W entries since the last clear, so that :meth:`checkpoint` -- which the pipeline's
    history takes at every step -- is the list's length and a few numbers, not a copy of the
    window (a copy of 100 values cost ~2.5 µs of each message).
    """

    def __init__(self, window: int, p: int, probability: float):
        self.window = int(window)
        dof = self.window * p
        alpha = 1.0 - probability
        self.bounds: Tuple[float, float] = (chi2_ppf(alpha / 2.0, dof),
                                            chi2_ppf(1.0 - alpha / 2.0, dof))
        self.reset()

    def reset(self):
        self._values: List[float] = []
        self._start = 0                 # index of the first value since the last clear
        self._sum = 0.0
        self._count = 0
        self.high_run = 0
        self.status = 'filling'
        self.total: Optional[float] = None

    def checkpoint(self) -> tuple:
        """The state now, for :meth:`restore`. Values are only appended to the list after
        it (a restore truncates back to its length; a compaction starts a new list), so the
        checkpoint's prefix stays what it was."""
        return (self._values, len(self._values), self._start, self._sum, self._count,
                self.high_run, self.status, self.total)

    def restore(self, checkpoint: tuple):
        """Back to the state of ``checkpoint``. The checkpoints of later steps are invalid
        after it (the pipeline re-runs and stores those steps again)."""
        (values, n, self._start, self._sum, self._count, self.high_run, self.status,
         self.total) = checkpoint
        del values[n:]
        self._values = values

    def clear(self):
        """Start a new window (after an action changed the filter); the verdict is kept."""
        self._start = len(self._values)
        self._sum = 0.0

    def _window(self) -> List[float]:
        values = self._values
        return values[max(self._start, len(values) - self.window):]

    def __len__(self) -> int:
        return min(len(self._values) - self._start, self.window)

    @property
    def mean(self) -> Optional[float]:
        """Mean NIS over the window so far (None when empty)."""
        win = self._window()
        return (math.fsum(win) / len(win)) if win else None

    def add(self, nis: float) -> str:
        values, W = self._values, self.window
        filled = len(values) - self._start
        if filled >= W:
            self._sum -= values[-W]             # the oldest value leaves the window
        values.append(nis)
        self._sum += nis
        if filled + 1 < W:
            self.status = 'filling'
            return self.status
        lo, hi = self.bounds
        self._count += 1
        if self._count % W == 0:
            self._sum = math.fsum(values[-W:])  # an exact re-sum bounds the running drift
            if len(values) > 4 * W:
                # a new list, so that the checkpoints holding the old one stay valid
                self._values = values[-W:]
                self._start = 0
        self.total = self._sum
        self.status = 'high' if self.total > hi else ('low' if self.total < lo else 'ok')
        self.high_run = self.high_run + 1 if self.status == 'high' else 0
        return self.status
