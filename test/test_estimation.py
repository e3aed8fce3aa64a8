"""Tests for rs_estimator.estimation: ELS (3.2), the adaptive estimator (3.3)-(3.6) and the
multi-pass estimator of Example 2, against least squares, closed forms and own loops."""

import numpy as np
import pytest
from scipy.optimize import brentq

from rs_estimator.estimation import (
    AdaptiveEstimator, AdaptiveFilter, ExtendedLeastSquares, batch_adaptive_filter,
    batch_multi_pass, feedback_existence_problem, least_squares_A, make_filter, multi_pass,
    steps_to_converge, uniform_theta_bound)
from rs_estimator.filters import ExistenceError, KalmanFilter
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import Schedule, simulate

TRUE = LinearGaussianModel(0.9, 0.1, 1.0, 0.1)
TWO = LinearGaussianModel(A=[[0.8, 0.2], [-0.3, 0.7]], B=[[0.1, 0.0], [0.05, 0.1]],
                          C=[[1.0, 0.0], [0.3, 1.0]], D=[[0.1, 0.0], [0.0, 0.2]])


def weighted_lstsq(regressors, targets, lam):
    """min Σ λ^(T-1-i) |target_i - M regressor_i|² by np.linalg.lstsq; returns M."""
    T = regressors.shape[0]
    w = np.sqrt(lam ** np.arange(T - 1, -1, -1))[:, None]
    sol, *_ = np.linalg.lstsq(w * regressors, w * targets, rcond=None)
    return sol.T


# -- with the true states, everything is least squares --------------------------------------

@pytest.mark.parametrize('lam', [1.0, 0.97])
def test_online_estimator_with_true_states_is_least_squares(lam):
    sim = simulate(TWO, 300, seed=3)
    est = AdaptiveEstimator(TWO, estimate='both', forgetting=lam, warmup=5)
    for k in range(300):
        est.update(None if k == 0 else sim.x[k - 1], sim.x[k], sim.y[k])
    assert est.ready and est.last_reason == ''
    A_ls = weighted_lstsq(sim.x[:-1], sim.x[1:], lam)
    C_ls = weighted_lstsq(sim.x, sim.y, lam)
    np.testing.assert_allclose(est.A_hat, A_ls, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.C_hat, C_ls, rtol=1e-9, atol=1e-12)


def test_multi_pass_step_with_true_states_is_least_squares():
    sim = simulate(TWO, 200, seed=4)
    A_hat, _ = least_squares_A(sim.x)
    np.testing.assert_allclose(A_hat, weighted_lstsq(sim.x[:-1], sim.x[1:], 1.0), rtol=1e-10)


@pytest.mark.parametrize('lam', [1.0, 0.95])
def test_els_recursion_equals_least_squares(lam):
    sim = simulate(TWO, 150, seed=5)
    els = ExtendedLeastSquares(2, 2, forgetting=lam)
    assert not els.ready
    for k in range(150):
        C = els.update(sim.x[k], sim.y[k])
        if k >= 2:
            np.testing.assert_allclose(C, weighted_lstsq(sim.x[:k + 1], sim.y[:k + 1], lam),
                                       rtol=1e-7, atol=1e-9)
    assert els.ready


def test_els_fed_by_kalman_estimates_matches_online_estimator_C():
    sim = simulate(TRUE, 400, seed=6)
    X = KalmanFilter(TRUE, P0=0.01).filter(sim.y)
    els = ExtendedLeastSquares(1, 1)
    est = AdaptiveEstimator(TRUE, estimate='C', warmup=1)
    for k in range(400):
        els.update(X[k], sim.y[k])
        est.update(None if k == 0 else X[k - 1], X[k], sim.y[k])
    np.testing.assert_allclose(els.C_hat, est.C_hat, rtol=1e-9)


# -- consistency on a simulated plant with the true model -----------------------------------

def _steady_kf(m):
    """Scalar steady-state KF: a-priori R, posterior P, gain K, stationary E[x²]."""
    A, C, BB, DD = (float(v) for v in (m.A[0, 0], m.C[0, 0], m.BBt[0, 0], m.DDt[0, 0]))
    R = BB
    for _ in range(10000):
        P = R - R * C * C * R / (C * C * R + DD)
        R = A * A * P + BB
    P = R - R * C * C * R / (C * C * R + DD)
    return R, P, R * C / (C * C * R + DD), BB / (1 - A * A)


SEEDS = range(8)
T_LONG = 4000


@pytest.fixture(scope='module')
def long_records():
    return np.stack([simulate(TRUE, T_LONG, seed=100 + s).y for s in SEEDS])


def test_kf_driven_estimator_converges_to_true_A_and_C(long_records):
    """'covariance' statistics with the true-model KF: both Â and Ĉ consistent. Tolerance:
    5 standard errors of the true-state least-squares fit for this T (the filtered-state fit
    has a comparable spread, ~0.008 here); the seed mean within 5 SE / sqrt(seeds)."""
    run = batch_adaptive_filter(TRUE, long_records, estimate='both', statistics='covariance',
                                P0=0.01)
    A_end, C_end = run.A_hat[:, -1, 0, 0], run.C_hat[:, -1, 0, 0]
    _, _, _, Ex2 = _steady_kf(TRUE)
    se_A = np.sqrt((1 - 0.81) / T_LONG)
    se_C = np.sqrt(0.01 / (T_LONG * Ex2))
    assert np.all(np.abs(A_end - 0.9) < 5 * se_A), A_end
    assert np.all(np.abs(C_end - 1.0) < 5 * se_C), C_end
    assert abs(A_end.mean() - 0.9) < 5 * se_A / np.sqrt(len(SEEDS))
    assert abs(C_end.mean() - 1.0) < 5 * se_C / np.sqrt(len(SEEDS))


def test_plugin_statistics_A_consistent_C_biased_by_closed_form(long_records):
    """Plug-in x̂x̂': Â → A, Ĉ → C + DD'K / E[x̂²] (x̂_k has seen v_k), the steady-state KF."""
    run = batch_adaptive_filter(TRUE, long_records, estimate='both', statistics='plugin',
                                P0=0.01)
    _, P, K, Ex2 = _steady_kf(TRUE)
    C_limit = 1.0 + 0.01 * K / (Ex2 - P)
    se = np.sqrt((1 - 0.81) / T_LONG) / np.sqrt(len(SEEDS))
    assert abs(run.A_hat[:, -1, 0, 0].mean() - 0.9) < 5 * se
    C_end = run.C_hat[:, -1, 0, 0]
    assert abs(C_end.mean() - C_limit) < 5 * C_end.std(ddof=1) / np.sqrt(len(SEEDS))
    assert C_limit - 1.0 > 0.05      # the bias is real, not within noise


# -- the multi-pass fixed point -------------------------------------------------------------

def _scalar_filter(a, y, c, bb, dd, theta, r0):
    """An independent float loop of (2.14)-(2.15) (θ = 0: the Kalman filter)."""
    x, R, out = 0.0, r0, []
    for k, yk in enumerate(y):
        if k > 0:
            x = a * x
        info = 1.0 / R + c * c / dd
        x = x + (c / dd) / info * (yk - c * x)
        out.append(x)
        R = bb + a * a / (info - theta)
    return np.array(out)


def _ls(x):
    return np.dot(x[1:], x[:-1]) / np.dot(x[:-1], x[:-1])


@pytest.mark.parametrize('theta', [0.0, 35.0])
def test_multi_pass_reaches_the_fixed_point(theta):
    y = simulate(TRUE, 300, seed=11).y[:, 0]
    assumed = TRUE.replace(C=0.6)
    res = multi_pass(assumed, y, A0=0.6, passes=200, tol=1e-13, theta=theta, P0=0.01)
    assert res.converged
    a = float(res.A_final[0, 0])

    def g(v):
        return _ls(_scalar_filter(v, y, 0.6, 0.01, 0.01, theta, 0.01)) - v

    root = brentq(g, a - 0.05, a + 0.05, xtol=1e-14)
    assert abs(a - root) < 1e-9
    # and the pass-by-pass record is its own independent loop
    v = 0.6
    for ell in range(1, 4):
        v = _ls(_scalar_filter(v, y, 0.6, 0.01, 0.01, theta, 0.01))
        assert abs(res.A_hat[ell, 0, 0] - v) < 1e-10
    x = _scalar_filter(a, y, 0.6, 0.01, 0.01, theta, 0.01)
    assert abs(res.output_error[-1] - np.mean((y[1:] - 0.6 * x[1:]) ** 2)) < 1e-12


@pytest.mark.parametrize('model,theta,tol', [(TRUE.replace(C=0.6), 35.0, None),
                                             (TRUE.replace(C=0.8), 0.0, 1e-4),
                                             (TWO, 0.0, 1e-3), (TWO, 2.0, None)])
def test_batched_multi_pass_equals_serial(model, theta, tol):
    Y = np.stack([simulate(model, 120, seed=s).y for s in range(4)])
    A0 = 0.5 * np.eye(model.n_states)
    b = batch_multi_pass(model, Y, A0=A0, passes=6, tol=tol, theta=theta)
    for s in range(4):
        r = multi_pass(model, Y[s], A0=A0, passes=6, tol=tol, theta=theta)
        assert b.passes[s] == r.passes and b.converged[s] == r.converged
        np.testing.assert_allclose(b.A_hat[s, :r.passes + 1], r.A_hat, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(b.A_final[s], r.A_final, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(b.output_error[s, :r.passes + 1], r.output_error,
                                   rtol=1e-10)
        np.testing.assert_allclose(b.output_error_final[s], r.output_error[-1], rtol=1e-10)


def test_multi_pass_inadmissible_theta_raises_existence_error():
    y = simulate(TRUE, 50, seed=1).y
    with pytest.raises(ExistenceError, match='pass 0'):
        multi_pass(TRUE.replace(C=0.6), y, A0=0.6, theta=40.0, P0=1.0)
    with pytest.raises(ExistenceError):
        batch_multi_pass(TRUE.replace(C=0.6), y[None], A0=0.6, theta=40.0, P0=1.0)


# -- batched online equals serial -----------------------------------------------------------

@pytest.mark.parametrize('model,theta,kwargs', [
    (TRUE.replace(A=0.5), 35.0, dict(estimate='A', statistics='plugin', forgetting=0.99)),
    (TRUE.replace(A=0.5, C=0.8), 35.0, dict(estimate='both', statistics='covariance')),
    (TWO.replace(A=0.5 * np.eye(2)), 0.0, dict(estimate='both', statistics='covariance',
                                               forgetting=0.995)),
])
def test_batched_adaptive_filter_equals_serial(model, theta, kwargs):
    Y = np.stack([simulate(TRUE if model.n_states == 1 else TWO, 200, seed=s).y
                  for s in range(3)])
    b = batch_adaptive_filter(model, Y, theta=theta, P0=0.01 * np.eye(model.n_states),
                              feedback=True, **kwargs)
    for s in range(3):
        af = AdaptiveFilter(make_filter(model, theta, P0=0.01 * np.eye(model.n_states)),
                            AdaptiveEstimator(model, **kwargs), feedback=True)
        r = af.run(Y[s])
        np.testing.assert_allclose(r.x, b.x[s], rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(r.A_hat, b.A_hat[s], rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(r.C_hat, b.C_hat[s], rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(r.fed_back, b.fed_back[s])
        np.testing.assert_array_equal(r.ready, b.ready[s])


def test_covariance_fallback_cross_term_equals_exact_terms_for_a_kf():
    sim = simulate(TWO, 60, seed=8)
    kf = KalmanFilter(TWO, P0=np.eye(2))
    exact = AdaptiveEstimator(TWO, estimate='A', statistics='covariance', warmup=3)
    fallback = AdaptiveEstimator(TWO, estimate='A', statistics='covariance', warmup=3)
    af = AdaptiveFilter(KalmanFilter(TWO, P0=np.eye(2)), exact)
    for k in range(60):
        prev = kf.state
        kf.step(sim.y[k])
        af.step(sim.y[k])
        fallback.update(None if k == 0 else prev.x, kf.x, sim.y[k], P_prev=prev.P, P=kf.P)
    np.testing.assert_allclose(fallback.A_hat, exact.A_hat, rtol=1e-10)


# -- forgetting -----------------------------------------------------------------------------

def test_forgetting_tracks_a_step_change_and_lambda_one_does_not():
    before, after = TRUE, TRUE.replace(A=0.5)
    sim = simulate(Schedule(((0, before), (2000, after))), 4000, seed=21)
    ests = {lam: AdaptiveEstimator(TRUE, forgetting=lam) for lam in (1.0, 0.995)}
    for k in range(4000):
        for e in ests.values():
            e.update(None if k == 0 else sim.x[k - 1], sim.x[k], sim.y[k])
    # λ = 0.995: memory ~200 steps, SE ~ sqrt((1 - 0.25) / 200) = 0.06
    assert abs(ests[0.995].A_hat[0, 0] - 0.5) < 4 * np.sqrt(0.75 / 200)
    # λ = 1 remembers everything: the full-record least-squares value, far from 0.5
    np.testing.assert_allclose(ests[1.0].A_hat, least_squares_A(sim.x)[0], rtol=1e-9)
    assert ests[1.0].A_hat[0, 0] - 0.5 > 0.15


def test_forgetting_kf_driven_with_feedback_moves_to_new_A():
    before, after = TRUE, TRUE.replace(A=0.5)
    Y = np.stack([simulate(Schedule(((0, before), (1500, after))), 3000, seed=s).y
                  for s in range(6)])
    runs = {lam: batch_adaptive_filter(TRUE, Y, P0=0.01, forgetting=lam, feedback=True,
                                       warmup=20) for lam in (1.0, 0.99)}
    end_forget = runs[0.99].A_hat[:, -1, 0, 0]
    end_keep = runs[1.0].A_hat[:, -1, 0, 0]
    assert np.all(np.abs(end_forget - 0.5) < 0.2), end_forget
    assert np.all(end_keep > 0.65), end_keep
    delay = steps_to_converge(runs[0.99].A_hat[:, 1500:], 0.5, 0.2)
    assert np.all(delay >= 0)


# -- guards: singular Ô, NaN, existence -----------------------------------------------------

def test_singular_O_leaves_estimate_and_says_why():
    est = AdaptiveEstimator(TWO, estimate='both', warmup=2, A0=0.3 * np.eye(2))
    for k in range(20):           # collinear states: Ô has rank 1
        x_prev, x = np.array([k, 2 * k], float), np.array([k + 1, 2 * k + 2], float)
        A = est.update(x_prev, x, np.zeros(2))
        assert np.all(np.isfinite(A))
    assert 'singular' in est.last_reason
    np.testing.assert_array_equal(est.A_hat, 0.3 * np.eye(2))
    assert not est.ready
    zero = AdaptiveEstimator(TRUE, warmup=1)
    zero.update(np.zeros(1), np.zeros(1), np.zeros(1))
    assert 'singular' in zero.last_reason and zero.A_hat[0, 0] == 0.9


def test_warmup_then_ready():
    sim = simulate(TRUE, 30, seed=2)
    est = AdaptiveEstimator(TRUE, warmup=10, A0=0.2)
    for k in range(30):
        est.update(None if k == 0 else sim.x[k - 1], sim.x[k], sim.y[k])
        if k < 10:
            assert not est.ready and 'warm-up' in est.last_reason and est.A_hat[0, 0] == 0.2
    assert est.ready and est.k == 30
    est.reset()
    assert est.k == 0 and not est.ready and est.A_hat[0, 0] == 0.2


@pytest.mark.parametrize('arg', ['x_prev', 'x', 'y', 'P'])
def test_nan_input_raises_and_changes_nothing(arg):
    est = AdaptiveEstimator(TRUE, estimate='both', statistics='covariance', warmup=1)
    good = dict(x_prev=np.array([0.1]), x=np.array([0.2]), y=np.array([0.25]),
                P_prev=np.array([[0.01]]), P=np.array([[0.01]]))
    est.update(**good)
    before = est.statistics_arrays
    bad = dict(good, **{arg: np.full_like(good[arg], np.nan)})
    with pytest.raises(ValueError, match=f'{arg} has non-finite'):
        est.update(**bad)
    assert est.k == 1
    for key, value in est.statistics_arrays.items():
        np.testing.assert_array_equal(value, before[key])
    with pytest.raises(ValueError, match='non-finite'):
        ExtendedLeastSquares(1).update([np.nan], [1.0])
    with pytest.raises(ValueError, match='non-finite'):
        batch_multi_pass(TRUE, np.full((1, 5, 1), np.nan))


def test_covariance_mode_requires_covariances():
    est = AdaptiveEstimator(TRUE, statistics='covariance')
    with pytest.raises(ValueError, match='needs P'):
        est.update([0.1], [0.2], [0.3])


def test_bad_options_raise():
    for kwargs in (dict(estimate='B'), dict(statistics='smoothed'), dict(forgetting=0.0),
                   dict(forgetting=1.5), dict(warmup=0)):
        with pytest.raises(ValueError):
            AdaptiveEstimator(TRUE, **kwargs)


def test_rs_adaptive_filter_with_inadmissible_theta_raises():
    y = simulate(TRUE, 20, seed=1).y
    af = AdaptiveFilter(make_filter(TRUE.replace(C=0.6), 40.0, P0=1.0),
                        AdaptiveEstimator(TRUE.replace(C=0.6)))
    with pytest.raises(ExistenceError):
        af.run(y)


def test_feedback_refused_when_estimated_C_would_break_existence():
    # θ = 35 is uniformly admissible for C̄ = 0.6 (bound 36) but not for Ĉ ≈ 0.5 (bound 25).
    assumed = TRUE.replace(C=0.6)
    assert uniform_theta_bound(assumed) == pytest.approx(36.0)
    assert feedback_existence_problem(35.0, np.eye(1), np.array([[0.005]]),
                                      assumed.replace(C=0.5), assumed)
    assert feedback_existence_problem(35.0, np.eye(1), np.array([[0.005]]),
                                      assumed.replace(C=0.7), assumed) == ''
    y = simulate(TRUE.replace(C=0.5), 400, seed=3).y
    af = AdaptiveFilter(make_filter(assumed, 35.0, P0=0.01),
                        AdaptiveEstimator(assumed, estimate='C', statistics='covariance'),
                        feedback=True)
    run = af.run(y)
    assert any('feedback skipped' in r for r in run.reasons)
    assert np.all(np.isfinite(run.C_hat)) and np.all(np.isfinite(run.x))
    assert af.filter.model.C[0, 0] ** 2 / 0.01 >= 35.0
    b = batch_adaptive_filter(assumed, y[None], theta=35.0, P0=0.01, estimate='C',
                              statistics='covariance', feedback=True)
    np.testing.assert_array_equal(b.fed_back[0], run.fed_back)


def test_model_with_estimates_replaces_only_estimated():
    est = AdaptiveEstimator(TWO, estimate='A', A0=0.5 * np.eye(2))
    m = est.model_with_estimates()
    np.testing.assert_array_equal(m.A, 0.5 * np.eye(2))
    np.testing.assert_array_equal(m.C, TWO.C)
    np.testing.assert_array_equal(m.B, TWO.B)


def test_steps_to_converge():
    A_hat = np.array([0.0, 0.5, 0.86, 0.95, 0.99, 0.9])[None, :, None, None]
    assert steps_to_converge(A_hat, 0.9, 0.05)[0] == 2
    assert steps_to_converge(A_hat, 0.9, 0.001)[0] == 5
    assert steps_to_converge(A_hat[:, :3], 0.2, 0.01)[0] == -1
