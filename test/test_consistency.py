"""The windowed NIS test (rs_estimator.consistency.NisWatch) against a window written here,
scipy's χ² quantiles for its bounds, and its checkpoints against replaying the same values."""

import math

import numpy as np
import pytest
from scipy import stats

from rs_estimator.consistency import NisWatch


def _reference(values, clears, W, bounds):
    """(status, total, mean, len) after each value: a plain list of the values since the last
    clear, its last W summed exactly."""
    out, since = [], []
    for i, v in enumerate(values):
        if i in clears:
            since = []
        since.append(v)
        win = since[-W:]
        total = math.fsum(win) if len(since) >= W else None
        status = 'filling' if total is None else \
            'high' if total > bounds[1] else 'low' if total < bounds[0] else 'ok'
        out.append((status, total, math.fsum(win) / len(win), len(win)))
    return out


@pytest.mark.parametrize('W,p', [(1, 1), (10, 2), (50, 1)])
def test_verdicts_totals_and_bounds_equal_a_plain_window(W, p):
    watch = NisWatch(W, p, 0.95)
    np.testing.assert_allclose(watch.bounds, stats.chi2.ppf([0.025, 0.975], W * p), rtol=1e-9)
    rng = np.random.default_rng(W)
    # consistent stretches, an overconfident one and an underconfident one
    values = np.concatenate([rng.chisquare(p, 300), 3.0 * rng.chisquare(p, 200),
                             0.2 * rng.chisquare(p, 200), rng.chisquare(p, 300)]).tolist()
    clears = {250, 610}
    ref = _reference(values, clears, W, watch.bounds)
    statuses = set()
    for i, v in enumerate(values):
        if i in clears:
            watch.clear()
        status = watch.add(v)
        want, total, mean, size = ref[i]
        assert status == watch.status == want, i
        statuses.add(status)
        assert len(watch) == size and watch.mean == pytest.approx(mean, rel=1e-12)
        if total is not None:
            assert watch.total == pytest.approx(total, rel=1e-9, abs=1e-12)
    assert statuses >= {'ok', 'high', 'low'} if W > 1 else statuses >= {'ok', 'high'}


def test_a_restored_checkpoint_replays_the_same_verdicts_through_compactions_and_clears():
    """What the pipeline's history does: a checkpoint per step; a late sample restores an
    earlier one and the same values follow. Every later verdict, total and mean is the one of
    the first pass, bit for bit, also across the list's compactions (every 4 W values)."""
    W = 10
    rng = np.random.default_rng(1)
    values = (rng.chisquare(1, 400) * np.repeat([1.0, 3.0, 0.3, 1.0], 100)).tolist()
    clears = {120, 121, 300}
    watch = NisWatch(W, 1, 0.95)
    kept, first = [], []
    for i, v in enumerate(values):
        kept.append(watch.checkpoint())
        if i in clears:
            watch.clear()
        first.append((watch.add(v), watch.total, watch.mean, len(watch), watch.high_run))
    for back in (399, 350, 301, 200, 118, 37, 0, 250):
        watch.restore(kept[back])
        for i in range(back, len(values)):
            kept[i] = watch.checkpoint()          # as the re-run stores the steps again
            if i in clears:
                watch.clear()
            got = (watch.add(values[i]), watch.total, watch.mean, len(watch), watch.high_run)
            assert got == first[i], (back, i)
