"""NEES / ANEES in the Monte Carlo engine (``run_sweep(..., nees=True)``): against the filter
objects run record by record, χ² bounds against scipy, exact under chunking and merging."""

import numpy as np
import pytest
from scipy import stats

from rs_estimator.consistency import chi2_bounds
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.montecarlo import SweepResult, run_sweep
from rs_estimator.plant import simulate

ASSUMED = LinearGaussianModel(A=0.9, B=1.0, C=1.0, D=1.2)
TRUE = ModelSet([LinearGaussianModel(A=a, B=1.0, C=1.0, D=1.0) for a in (0.8, 1.0)])
TWO = LinearGaussianModel(A=[[0.9, 0.1], [0.0, 0.8]], B=[[0.3, 0.0], [0.1, 0.2]],
                          C=[[1.0, 0.0]], D=[[0.5]])


@pytest.mark.parametrize('dof,p', [(1, 0.95), (250, 0.95), (6000, 0.99), (10 ** 6, 0.95)])
def test_chi2_bounds_equal_scipy(dof, p):
    lo, hi = chi2_bounds(dof, p, scale=dof)
    assert lo == pytest.approx(stats.chi2.ppf((1 - p) / 2, dof) / dof, rel=1e-9)
    assert hi == pytest.approx(stats.chi2.ppf(1 - (1 - p) / 2, dof) / dof, rel=1e-9)


@pytest.mark.parametrize('assumed,true', [(ASSUMED, TRUE), (TWO, ModelSet([TWO]))],
                         ids=['scalar', 'two_state'])
def test_nees_equals_the_filters_own_covariance_run_by_run(assumed, true):
    thetas, seeds, T = [0.0, 0.3], range(5), 120
    r = run_sweep(assumed, true, thetas, seeds, T, nees=True, exact_simulation=True)
    run_lo, run_hi = chi2_bounds(T * assumed.n_states, 0.95, T)
    for m, (_, model, _) in enumerate(true):
        for t, theta in enumerate(thetas):
            vals = []
            for s in seeds:
                sim = simulate(model, T + 1, seed=s)
                f = RiskSensitiveFilter(assumed, theta=theta) if theta else \
                    KalmanFilter(assumed)
                run = f.run_steps(sim.y)
                e = sim.x[1:] - run.x[1:]
                vals.append(np.mean(np.einsum('ki,kij,kj->k', e,
                                              np.linalg.inv(run.P[1:]), e)))
            vals = np.array(vals)
            assert r.anees()[0, t, m] == pytest.approx(vals.mean(), rel=1e-10)
            assert r.nees_in_fraction()[0, t, m] == np.mean((vals >= run_lo) & (vals <= run_hi))
        assert r.kf_anees()[0, m] == r.anees()[0, 0, m]


def test_a_consistent_kf_has_anees_inside_its_bounds_and_model_error_leaves_them():
    """The KF on its own (true) model: ANEES within the two-sided 95 % bounds; the KF and RS
    of Example 1 (Â = 0.9, D̂ = 1.2) on a random-walk truth: above (overconfident)."""
    m = LinearGaussianModel(A=0.9, B=1.0, C=1.0, D=1.0)
    r = run_sweep(m, ModelSet([m]), [0.0], range(200), 300, nees=True)
    lo, hi = r.anees_bounds()
    # steps are correlated, so use a looser check than the bounds' nominal 95 %: 2 x width
    width = hi[0, 0, 0] - lo[0, 0, 0]
    assert lo[0, 0, 0] - width < r.anees()[0, 0, 0] < hi[0, 0, 0] + width
    bad = run_sweep(ASSUMED, ModelSet([LinearGaussianModel(A=1.0, B=1, C=1, D=1)]),
                    [0.0, 0.5], range(50), 300, nees=True)
    lo, hi = bad.anees_bounds()
    anees = bad.anees()[0, :, 0]
    assert np.all(anees > hi[0, :, 0] + width)        # both overconfident under model error
    assert anees[1] < anees[0]                        # the RS Σ less so than the KF's P


def test_nees_statistics_are_exact_under_chunking_and_merge(tmp_path):
    seeds = list(range(12))
    whole = run_sweep(ASSUMED, TRUE, [0.0, 0.4], seeds, 80, nees=True, chunk_runs=12)
    cut = run_sweep(ASSUMED, TRUE, [0.0, 0.4], seeds, 80, nees=True, chunk_runs=5)
    assert whole.stats.equals(cut.stats)
    a = run_sweep(ASSUMED, TRUE, [0.0, 0.4], seeds[:7], 80, nees=True)
    b = run_sweep(ASSUMED, TRUE, [0.0, 0.4], seeds[7:], 80, nees=True)
    path = tmp_path / 'a.npz'
    a.save(str(path))
    merged = SweepResult.load(str(path)).merge(b)
    assert merged.stats.equals(whole.stats)
    np.testing.assert_array_equal(merged.anees(), whole.anees())


def test_without_nees_the_sweep_is_unchanged():
    a = run_sweep(ASSUMED, TRUE, [0.0, 0.4], range(6), 60)
    b = run_sweep(ASSUMED, TRUE, [0.0, 0.4], range(6), 60, nees=True)
    np.testing.assert_array_equal(a.wm, b.wm)
    np.testing.assert_array_equal(a.oe, b.oe)
    assert a.nees_states == 0 and np.all(a.stats.nees1 == 0)
