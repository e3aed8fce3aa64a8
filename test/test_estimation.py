"""Tests for rs_estimator.estimation: ELS (3.2), the adaptive estimator (3.3)-(3.6) and the
multi-pass estimator of Example 2, against least squares, closed forms and own loops."""

import warnings

import numpy as np
import pytest
from scipy.optimize import brentq

from rs_estimator.estimation import (
    AdaptiveEstimator, AdaptiveFilter, ExtendedLeastSquares, batch_adaptive_filter,
    batch_multi_pass, feedback_existence_problem, least_squares_A, make_filter, multi_pass,
    steps_to_converge, uniform_theta_bound)
from rs_estimator.filters import ExistenceError, KalmanFilter, existence_bound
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


def test_batched_adaptive_filter_follows_rule_2_like_the_serial_one():
    """θ between the bounds of the assumed (A = 0.5) and the true (A = 0.99) model, Â fed
    back: per seed some feedback is refused, some steps fail under the fed-back model and are
    redone under the initial one (rule 2 of the module docstring). The batch does the same,
    seed by seed; a seed failing under the initial model raises in both."""
    plant = LinearGaussianModel(0.99, 1.0, 1.0, 0.5)
    assumed = plant.replace(A=0.5)
    theta = 0.5 * (existence_bound(assumed, R0=np.eye(1)) + existence_bound(plant, R0=np.eye(1)))
    kwargs = dict(estimate='A', forgetting=0.99, warmup=5)
    seeds = [0, 1, 4, 5, 7]            # none, and several of both events
    Y = np.stack([simulate(plant, 14, seed=s).y for s in seeds])
    b = batch_adaptive_filter(assumed, Y, theta=theta, P0=1.0, feedback=True, **kwargs)
    events = np.zeros(2, dtype=int)
    for i in range(len(seeds)):
        af = AdaptiveFilter(make_filter(assumed, theta, P0=1.0),
                            AdaptiveEstimator(assumed, **kwargs), feedback=True)
        r = af.run(Y[i])
        events += [sum('reverted' in x for x in r.reasons),
                   sum('feedback skipped' in x for x in r.reasons)]
        np.testing.assert_allclose(r.x, b.x[i], rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(r.A_hat, b.A_hat[i], rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(r.fed_back, b.fed_back[i])
    assert events[0] >= 4 and events[1] >= 10
    y2 = simulate(plant, 14, seed=2).y      # fails under the initial model at some step
    with pytest.raises(ExistenceError):
        AdaptiveFilter(make_filter(assumed, theta, P0=1.0), AdaptiveEstimator(assumed, **kwargs),
                       feedback=True).run(y2)
    with pytest.raises(ExistenceError):
        batch_adaptive_filter(assumed, np.stack([Y[0], y2]), theta=theta, P0=1.0,
                              feedback=True, **kwargs)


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


# -- the per-step update against the closed-form batch estimate -----------------------------

def _six_state_model():
    rng = np.random.default_rng(60)
    A = rng.standard_normal((6, 6))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return LinearGaussianModel(A, 0.5 * rng.standard_normal((6, 6)) + 0.5 * np.eye(6),
                               rng.standard_normal((3, 6)), 0.7 * np.eye(3))


MODELS = {1: TRUE, 2: TWO, 6: _six_state_model()}
GAP = 37        # a step without x_prev (a gap): only the C statistics move there


def _filtered_history(model, T, theta):
    """Per step what the pipeline hands to update: a KF (θ = 0) or RS filter run."""
    Y = simulate(model, T, seed=31).y
    f = make_filter(model, theta)
    hist = []
    for k in range(T):
        prev = f.state
        f.step(Y[k])
        s = f.state
        if prev.k < 0 or k == GAP:
            hist.append(dict(x_prev=None, x=s.x, y=Y[k], P_prev=None, P=s.P))
        else:
            L = np.linalg.solve(s.P_pred, model.A @ prev.P_prop).T
            hist.append(dict(x_prev=prev.x, x=s.x, y=Y[k], P_prev=prev.P, P=s.P,
                             x_pred=s.x_pred, smoother_gain=L))
    return hist


def _closed_form(hist, lam, cov):
    """Ĵ_k, Ô^A_k, T̂_k, Ô^C_k as λ-weighted sums over the whole history (einsum over stored
    arrays), after every step (Ĵ, Ô^A None before the first pair)."""
    X = np.array([h['x'] for h in hist])
    Y = np.array([h['y'] for h in hist])
    Ps = np.array([h['P'] for h in hist])
    pairs = [h for h in hist if h['x_prev'] is not None]
    Xp = np.array([h['x_prev'] for h in pairs])
    Xa = np.array([h['x'] for h in pairs])
    if cov:
        Pp = np.array([h['P_prev'] for h in pairs])
        Pa = np.array([h['P'] for h in pairs])
        Ls = np.array([h['smoother_gain'] for h in pairs])
        Xs = Xp + np.einsum('kij,kj->ki', Ls, Xa - np.array([h['x_pred'] for h in pairs]))
        cross = np.einsum('kij,klj->kil', Pa, Ls)           # P_k L_k'
    else:
        Xs = Xp
    out, n_pairs = [], 0
    for k, h in enumerate(hist):
        n_pairs += h['x_prev'] is not None
        w = lam ** np.arange(k, -1, -1.0)                    # λ^(k-i), i = 0..k
        T_ = np.einsum('k,ki,kj->ij', w, Y[:k + 1], X[:k + 1])
        OC = np.einsum('k,ki,kj->ij', w, X[:k + 1], X[:k + 1])
        if cov:
            OC = OC + np.einsum('k,kij->ij', w, Ps[:k + 1])
        J = OA = None
        if n_pairs:
            wa = lam ** np.arange(n_pairs - 1, -1, -1.0)    # decayed on pair steps only
            J = np.einsum('k,ki,kj->ij', wa, Xa[:n_pairs], Xs[:n_pairs])
            OA = np.einsum('k,ki,kj->ij', wa, Xp[:n_pairs], Xp[:n_pairs])
            if cov:
                J = J + np.einsum('k,kij->ij', wa, cross[:n_pairs])
                OA = OA + np.einsum('k,kij->ij', wa, Pp[:n_pairs])
        out.append((J, OA, T_, OC, n_pairs))
    return out


def _close(a, b, rtol):
    return np.max(np.abs(a - b)) <= rtol * np.max(np.abs(b))


@pytest.mark.parametrize('n', [1, 2, 6])
@pytest.mark.parametrize('statistics', ['plugin', 'covariance'])
@pytest.mark.parametrize('lam', [1.0, 0.98])
@pytest.mark.parametrize('estimate', ['both', 'A', 'C'])
def test_update_equals_closed_form_batch_estimate_at_every_step(n, statistics, lam, estimate):
    model = MODELS[n]
    theta = 0.0 if statistics == 'plugin' else 0.3 * uniform_theta_bound(model) + 0.01
    hist = _filtered_history(model, 120, theta)
    warmup = 8
    est = AdaptiveEstimator(model, estimate=estimate, statistics=statistics, forgetting=lam,
                            warmup=warmup, A0=0.5 * np.eye(n), C0=np.ones_like(model.C))
    ref = _closed_form(hist, lam, statistics == 'covariance')
    for k, (h, (J, OA, T_, OC, n_pairs)) in enumerate(zip(hist, ref)):
        A = est.update(**h)
        np.testing.assert_array_equal(A, est.A_hat)
        if estimate in ('A', 'both'):
            if n_pairs >= warmup:
                A_ref = np.linalg.solve(OA.T, J.T).T         # Â_k = Ĵ_k Ô^A_k^-1
                assert _close(A, A_ref, 1e-10), (k, A, A_ref)
            else:
                np.testing.assert_array_equal(A, 0.5 * np.eye(n))
                assert f'warm-up: {n_pairs} of {warmup} state pairs' in est.last_reason
        else:
            np.testing.assert_array_equal(A, 0.5 * np.eye(n))
        if estimate in ('C', 'both'):
            if k + 1 >= warmup:
                C_ref = np.linalg.solve(OC.T, T_.T).T        # Ĉ_k = T̂_k Ô^C_k^-1
                assert _close(est.C_hat, C_ref, 1e-10), (k, est.C_hat, C_ref)
            else:
                np.testing.assert_array_equal(est.C_hat, np.ones_like(model.C))
                assert f'warm-up: {k + 1} of {warmup} states' in est.last_reason
        else:
            np.testing.assert_array_equal(est.C_hat, np.ones_like(model.C))
        if k + 1 >= warmup + 1:
            assert est.last_reason == '' and est.ready
    assert est.k == len(hist)


@pytest.mark.parametrize('statistics', ['plugin', 'covariance'])
def test_converted_inputs_give_the_same_estimates_as_float_arrays(statistics):
    """Lists, (N, 1) columns and integer arrays take the full validation; float64 (N,) arrays
    the fast path: the same numbers in, the same estimates out (bit for bit but for the
    memory layout of L, which changes the summation order of L @ v in BLAS)."""
    hist = _filtered_history(TWO, 40, 0.0)
    fast = AdaptiveEstimator(TWO, estimate='both', statistics=statistics, warmup=3)
    slow = AdaptiveEstimator(TWO, estimate='both', statistics=statistics, warmup=3)
    for h in hist:
        fast.update(**h)
        conv = {k: (None if v is None else
                    v.reshape(-1, 1) if v.ndim == 1 and k != 'y' else v.tolist())
                for k, v in h.items()}
        slow.update(**conv)
        exact = statistics == 'plugin'
        for a, b in ((fast.A_hat, slow.A_hat), (fast.C_hat, slow.C_hat)):
            assert np.array_equal(a, b) if exact else _close(a, b, 1e-13)
        assert fast.last_reason == slow.last_reason
    ints = AdaptiveEstimator(TRUE, estimate='both', warmup=1)
    flts = AdaptiveEstimator(TRUE, estimate='both', warmup=1)
    for k in range(1, 6):
        ints.update(np.array([k]), np.array([k + 1]), np.array([2 * k]))
        flts.update(np.array([k], float), np.array([k + 1], float), np.array([2 * k], float))
        np.testing.assert_array_equal(ints.A_hat, flts.A_hat)
        np.testing.assert_array_equal(ints.C_hat, flts.C_hat)


@pytest.mark.parametrize('arg', ['x_prev', 'x', 'y', 'P_prev', 'P', 'x_pred', 'smoother_gain'])
@pytest.mark.parametrize('bad', [np.nan, np.inf])
def test_non_finite_two_state_input_raises_and_accumulates_nothing(arg, bad):
    hist = _filtered_history(TWO, 12, 0.0)
    est = AdaptiveEstimator(TWO, estimate='both', statistics='covariance', warmup=2)
    for h in hist[:6]:
        est.update(**h)
    before, A0, C0, k0 = est.statistics_arrays, est.A_hat, est.C_hat, est.k
    h = dict(hist[6])
    h[arg] = h[arg].copy()
    h[arg].reshape(-1)[-1] = bad
    with pytest.raises(ValueError, match=f'update: {arg} has non-finite'):
        est.update(**h)
    assert est.k == k0
    for key, value in est.statistics_arrays.items():
        np.testing.assert_array_equal(value, before[key])
    np.testing.assert_array_equal(est.A_hat, A0)
    np.testing.assert_array_equal(est.C_hat, C0)
    with pytest.raises(ValueError, match='x has length 3, expected 2'):
        est.update(**dict(hist[6], x=np.zeros(3)))
    with pytest.raises(ValueError, match=r'P has shape \(2, 3\)'):
        est.update(**dict(hist[6], P=np.zeros((2, 3))))
    assert est.k == k0


def test_huge_finite_inputs_are_accepted_and_overflow_is_reported():
    """A finite input whose sum overflows is not mistaken for NaN/inf: it is accumulated,
    and the overflowed Ô refuses the estimate with the reason, as the checks say."""
    est = AdaptiveEstimator(TWO, estimate='A', warmup=1, A0=0.3 * np.eye(2))
    with pytest.warns(RuntimeWarning, match='overflow'):       # x̂ x̂' overflows, as before
        est.update(np.array([1e308, 1e308]), np.array([1e308, -1e308]), np.zeros(2))
    assert est.k == 1
    assert est.last_reason == 'A: Ô has non-finite entries'
    np.testing.assert_array_equal(est.A_hat, 0.3 * np.eye(2))


def _guarded_estimator(n, max_condition, P_prev, x):
    """One covariance-mode step with x_prev = 0, x_pred = 0, L = I: then Ô^A = P_prev exactly
    and Ĵ = x x' + P (P = I), so the condition number of Ô is the one of P_prev."""
    est = AdaptiveEstimator(MODELS[n], estimate='A', statistics='covariance', warmup=1,
                            max_condition=max_condition, A0=0.25 * np.eye(n))
    est.update(np.zeros(n), x, np.zeros(MODELS[n].n_outputs), P_prev=P_prev, P=np.eye(n),
               x_pred=np.zeros(n), smoother_gain=np.eye(n))
    return est


@pytest.mark.parametrize('n', [2, 6])
def test_conditioning_guard_refuses_exactly_above_max_condition(n):
    mc = 1e6
    x = np.linspace(0.5, 1.5, n)
    for c, refused in ((np.nextafter(mc, np.inf), True), (mc, False),
                       (np.nextafter(mc, 0.0), False), (0.5 * mc, False), (2 * mc, True)):
        Og = np.diag(np.r_[c, np.linspace(1.0, 2.0, n - 1)])
        lam = np.linalg.eigvalsh(Og)
        assert lam[-1] / lam[0] == c            # diagonal: eigvalsh is exact
        est = _guarded_estimator(n, mc, Og, x)
        if refused:
            assert est.last_reason == (f'A: Ô is singular or ill-conditioned (cond {c:.3g} > '
                                       f'max_condition {mc:.3g}); estimate not updated')
            np.testing.assert_array_equal(est.A_hat, 0.25 * np.eye(n))
            assert not est.ready
        else:
            assert est.last_reason == '' and est.ready
            ref = np.linalg.solve(Og.T, (np.outer(x, x) + np.eye(n)).T).T
            assert _close(est.A_hat, ref, 1e-12)
    # A full (rotated) Ô: the decision is the one of eigvalsh's λ_max/λ_min, both sides.
    Q, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((n, n)))
    for factor, refused in ((1 + 1e-6, True), (1 - 1e-6, False)):
        d = np.r_[mc * factor, np.ones(n - 1)]
        Og = _sym_exact(Q @ np.diag(d) @ Q.T)
        lam = np.linalg.eigvalsh(Og)
        assert (lam[-1] / lam[0] > mc) == refused
        est = _guarded_estimator(n, mc, Og, x)
        assert ('ill-conditioned' in est.last_reason) == refused
        assert est.ready != refused
    # an indefinite Ô (a non-PSD P_prev) is refused as singular, whatever its |λ| ratio
    est = _guarded_estimator(n, mc, np.diag(np.r_[-1.0, np.ones(n - 1)]), x)
    assert 'cond inf' in est.last_reason and not est.ready
    # eigvalsh reads the lower triangle; a non-symmetric P_prev can make the full Ô singular
    # behind a well-conditioned lower triangle: np.linalg's LinAlgError, as before, and no
    # stray floating-point warning
    Og = np.eye(n)
    Og[1, 0], Og[0, 1] = 0.5, 2.0
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with pytest.raises(np.linalg.LinAlgError, match='Singular matrix'):
            _guarded_estimator(n, mc, Og, x)


def _sym_exact(M):
    return np.tril(M) + np.tril(M, -1).T


def test_conditioning_guard_one_state():
    for o, refused in ((1e-300, False), (0.0, True), (-1e-3, True), (2.0, False)):
        est = _guarded_estimator(1, 1e6, np.array([[o]]), np.array([0.7]))
        assert ('cond inf > max_condition' in est.last_reason) == refused
        if not refused:
            # 1 / 1e-300 * (0.49 + 1) is finite; the estimate is formed
            np.testing.assert_allclose(est.A_hat, [[1.49 / o]], rtol=1e-15)
    est = _guarded_estimator(1, 1e6, np.array([[1e-310]]), np.array([0.7]))
    assert est.last_reason == 'A: estimate would be non-finite; not updated'


@pytest.mark.parametrize('statistics', ['plugin', 'covariance', 'exact'])
def test_deepcopy_and_pickle_keep_the_statistics_working(statistics):
    """Each copy evolves exactly as the original on the same data, and independently of it."""
    import copy
    import pickle
    hist = _filtered_history(TWO, 30, 0.0)
    est = AdaptiveEstimator(TWO, estimate='both', statistics=statistics, warmup=3)
    for h in hist[:15]:
        est.update(**h)
    twins = [copy.deepcopy(est), pickle.loads(pickle.dumps(est))]
    for h in hist[15:-1]:
        for e in [est] + twins:
            e.update(**h)
    frozen = {k: v.copy() for k, v in est.statistics_arrays.items()}
    est.update(**hist[-1])                  # the original moves on, its copies do not
    assert any(not np.array_equal(v, est.statistics_arrays[k]) for k, v in frozen.items())
    for t in twins:
        for key, value in t.statistics_arrays.items():
            np.testing.assert_array_equal(value, frozen[key])
        t.update(**hist[-1])
        np.testing.assert_array_equal(t.A_hat, est.A_hat)
        np.testing.assert_array_equal(t.C_hat, est.C_hat)
        for key, value in t.statistics_arrays.items():
            np.testing.assert_array_equal(value, est.statistics_arrays[key])


@pytest.mark.parametrize('statistics', ['plugin', 'covariance', 'exact'])
def test_restore_of_a_checkpoint_replays_the_updates_bit_for_bit(statistics):
    """``restore(checkpoint())`` is what the pipeline's history re-runs a late sample from:
    after it, the same updates give the same statistics and estimates as the first time, and
    the checkpoint stays valid for a second restore -- from before the first update (where
    'exact' edits its forms in place) and from the middle of the run."""
    hist = _filtered_history(TWO, 30, 0.0)
    for start in (0, 12):
        est = AdaptiveEstimator(TWO, estimate='both', statistics=statistics, warmup=3)
        for h in hist[:start]:
            est.update(**h)
        cp = est.checkpoint()
        runs = []
        for _ in range(2):
            est.restore(cp)
            seen = []
            for h in hist[start:]:
                est.update(**h)
                seen.append((est.A_hat, est.C_hat, est.last_reason,
                             {k: v.copy() for k, v in est.statistics_arrays.items()}))
            runs.append(seen)
        ref = AdaptiveEstimator(TWO, estimate='both', statistics=statistics, warmup=3)
        for h in hist[:start]:
            ref.update(**h)
        for i, h in enumerate(hist[start:]):
            ref.update(**h)
            for seen in runs:
                A, C, reason, arrays = seen[i]
                np.testing.assert_array_equal(A, ref.A_hat)
                np.testing.assert_array_equal(C, ref.C_hat)
                assert reason == ref.last_reason
                for key, value in ref.statistics_arrays.items():
                    np.testing.assert_array_equal(arrays[key], value)


def test_filter_step_terms_is_the_smoother_gain_and_raises_on_singular_P_pred():
    from rs_estimator.estimation import filter_step_terms
    kf = KalmanFilter(TWO, P0=np.eye(2))
    y = simulate(TWO, 5, seed=2).y
    for k in range(5):
        prev = kf.state
        kf.step(y[k])
        if k:
            x_pred, L = filter_step_terms(prev, kf.state, TWO.A)
            ref = prev.P_prop @ TWO.A.T @ np.linalg.inv(kf.state.P_pred)
            np.testing.assert_allclose(L, ref, rtol=1e-12)
            np.testing.assert_array_equal(x_pred, kf.state.x_pred)
    import dataclasses
    singular = dataclasses.replace(kf.state, P_pred=np.zeros((2, 2)))
    with warnings.catch_warnings():
        warnings.simplefilter('error')          # np.linalg's error, and no stray warning
        with pytest.raises(np.linalg.LinAlgError, match='Singular matrix'):
            filter_step_terms(prev, singular, TWO.A)


@pytest.mark.parametrize('n', [1, 2, 6])
@pytest.mark.parametrize('rows', [1, 3])
def test_solve_right_equals_np_linalg_solve(n, rows):
    """The guarded solve equals np.linalg.solve (N = 1 is Python float arithmetic: the same
    as this venv's OpenBLAS bit for bit, within an ulp of any other BLAS)."""
    from rs_estimator.estimation import _solve_right
    rng = np.random.default_rng(10 * n + rows)
    for _ in range(200):
        X = rng.standard_normal((n + 3, n)) * 10.0 ** rng.uniform(-3, 3)
        Og, M = X.T @ X, rng.standard_normal((rows, n))
        est, reason = _solve_right(M, Og, 1e12)
        assert reason == ''
        np.testing.assert_allclose(est, np.linalg.solve(Og.T, M.T).T, rtol=1e-15, atol=0)
