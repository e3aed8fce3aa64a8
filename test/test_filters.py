"""The Kalman filter (2.4) and the risk-sensitive filter of Theorem 1 (2.14)-(2.15).

Every filter result is checked against a reference that shares no code with the filters:
closed-form scalar steady states, scipy's discrete algebraic Riccati solver, pykalman, and a
brute-force minimisation of the exponential cost (2.9)-(2.12) over the joint Gaussian
posterior of the whole state sequence x_0..x_k.
"""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.linalg import matrix_power
from scipy.integrate import quad
from scipy.linalg import block_diag, solve_discrete_are
from scipy.optimize import minimize

from rs_estimator.filters import (ExistenceError, KalmanFilter, RiskSensitiveFilter,
                                  batch_filter, existence_bound)
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

SQRT5 = np.sqrt(5.0)


# -- independent references ------------------------------------------------------------------

def random_model(rng, n, p, n_inputs=0, radius=0.95):
    """A random model with spectral radius ``radius`` and well-conditioned noise."""
    A = rng.standard_normal((n, n))
    A *= radius / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
    B = rng.standard_normal((n, n)) + 0.5 * np.eye(n)
    C = rng.standard_normal((p, n))
    D = rng.standard_normal((p, p)) * 0.3 + np.eye(p)
    G = rng.standard_normal((n, n_inputs)) if n_inputs else None
    return LinearGaussianModel(A, B, C, D, G)


def joint_posterior(model, x0, P0, Y, U=None):
    """Mean and covariance of the stacked x_0..x_k given y_0..y_k (assumed model, (2.1)).

    x = m + L ξ with ξ = (x_0 - x0, Bw_1, .., Bw_k) and L[i, l] = A^(i-l); y = C x + D v.
    The posterior comes from conditioning the joint Gaussian of (x, y) in one step.
    """
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    k = Y.shape[0] - 1
    n = model.n_states
    means = [np.asarray(x0, dtype=float)]
    for j in range(1, k + 1):
        nxt = model.A @ means[-1]
        if U is not None:
            nxt = nxt + model.G @ U[j - 1]
        means.append(nxt)
    m = np.concatenate(means)
    L = np.zeros(((k + 1) * n, (k + 1) * n))
    for i in range(k + 1):
        for j in range(i + 1):
            L[i * n:(i + 1) * n, j * n:(j + 1) * n] = matrix_power(model.A, i - j)
    Sxx = L @ block_diag(P0, *[model.BBt] * k) @ L.T
    Cb = block_diag(*[model.C] * (k + 1))
    Syy = Cb @ Sxx @ Cb.T + block_diag(*[model.DDt] * (k + 1))
    Sxy = Sxx @ Cb.T
    gain = np.linalg.solve(Syy, Sxy.T).T
    mean = m + gain @ (Y.reshape(-1) - Cb @ m)
    S = Sxx - gain @ Sxy.T
    return mean, 0.5 * (S + S.T)


def log_gaussian_exp_moment(mean, S, W, a):
    """log E[exp(½ (z-a)'W(z-a))] for z ~ N(mean, S): finite iff S^-1 - W > 0.

    = -½ log|S| - ½ log|S^-1 - W| + ½ d'(W + W (S^-1 - W)^-1 W) d,  d = mean - a.
    """
    info = np.linalg.inv(S) - W
    d = mean - a
    return (-0.5 * np.linalg.slogdet(S)[1] - 0.5 * np.linalg.slogdet(info)[1]
            + 0.5 * d @ (W + W @ np.linalg.solve(info, W)) @ d)


def brute_force_rs_estimate(mean, S, theta, Q, past):
    """argmin_ω E[exp(θ Φ_0,k(ω)) | y_0..y_k] (2.9)-(2.12), with Φ's past terms at ``past``.

    The log of the cost is ½ d'Hd + const in d = mean - (past, ω), H = W + W(S^-1 - W)^-1 W,
    W = θ diag(Q, .., Q); its minimiser sets the last block of d to -H_ll^-1 H_lr d_r.
    """
    n = Q.shape[0]
    blocks = S.shape[0] // n
    W = theta * block_diag(*[Q] * blocks)
    info = np.linalg.inv(S) - W
    assert np.min(np.linalg.eigvalsh(0.5 * (info + info.T))) > 0, 'cost is infinite'
    H = W + W @ np.linalg.solve(info, W)
    d_rest = mean[:-n] - np.asarray(past, dtype=float).reshape(-1)
    return mean[-n:] + np.linalg.solve(H[-n:, -n:], H[-n:, :-n] @ d_rest)


def theta_star(S, Q):
    """The θ at which the cost over this joint posterior becomes infinite: S^-1 - θM
    loses definiteness at θ = 1/λ_max(L'SL), M = diag(Q, ..) = LL'."""
    n = Q.shape[0]
    Lm = block_diag(*[np.linalg.cholesky(Q)] * (S.shape[0] // n))
    return 1.0 / np.max(np.linalg.eigvalsh(Lm.T @ S @ Lm))


def tilted_last_block_min_eig(S, theta, Q):
    """Smallest eigenvalue of the Schur complement of S^-1 - θM onto x_k: the information
    of the tilted marginal of x_k, which Theorem 1 writes as R_k^-1 + C'D^-1C - θQ."""
    n = Q.shape[0]
    Z = np.linalg.inv(S) - theta * block_diag(*[Q] * (S.shape[0] // n))
    schur = Z[-n:, -n:] - Z[-n:, :-n] @ np.linalg.solve(Z[:-n, :-n], Z[:-n, -n:])
    return float(np.min(np.linalg.eigvalsh(0.5 * (schur + schur.T))))


def thresholds(model, x0, P0, Y, Q, U=None):
    """θ*_j of every prefix y_0..y_j (the posterior covariance does not depend on y)."""
    return np.array([theta_star(joint_posterior(model, x0, P0, Y[:j + 1],
                                                U)[1], Q) for j in range(len(Y))])


TWO_STATE = LinearGaussianModel(A=[[0.9, 0.3], [-0.2, 0.7]], B=[[0.6, 0.0], [0.2, 0.4]],
                                C=[[1.0, 0.5]], D=0.7, G=[[0.0], [1.0]])
Q2 = np.array([[1.5, 0.3], [0.3, 0.8]])


# -- the references themselves ---------------------------------------------------------------

def test_gaussian_exp_moment_formula_by_quadrature():
    mean, s2, w, a = 0.3, 0.7, 0.9, -0.4

    def f(z):
        # One exponent: the two factors overflow/underflow separately far out in the tails.
        return np.exp(-0.5 * (z - mean) ** 2 / s2 + 0.5 * w * (z - a) ** 2) / np.sqrt(
            2 * np.pi * s2)
    value = quad(f, -np.inf, np.inf, epsabs=0, epsrel=1e-12)[0]
    ref = log_gaussian_exp_moment(np.array([mean]), np.array([[s2]]), np.array([[w]]),
                                  np.array([a]))
    assert np.log(value) == pytest.approx(ref, rel=1e-10)


def test_joint_posterior_matches_a_hand_scalar_case():
    # x_0 ~ N(0, 1), y_0 = x_0 + v_0: the posterior of x_0 is N(y_0/2, 1/2).
    m = LinearGaussianModel(A=1, B=1, C=1, D=1)
    mean, S = joint_posterior(m, [0.0], np.eye(1), [[0.8]])
    assert mean[0] == pytest.approx(0.4) and S[0, 0] == pytest.approx(0.5)


def test_closed_form_minimiser_agrees_with_numerical_minimisation():
    rng = np.random.default_rng(3)
    sim = simulate(TWO_STATE, 5, seed=11)
    mean, S = joint_posterior(TWO_STATE, np.zeros(2), np.eye(2), sim.y)
    past = rng.standard_normal((4, 2))
    theta = 0.5 * theta_star(S, Q2)
    W = theta * block_diag(*[Q2] * 5)
    ref = brute_force_rs_estimate(mean, S, theta, Q2, past)

    def cost(w):
        return log_gaussian_exp_moment(mean, S, W, np.concatenate([past.reshape(-1), w]))
    found = minimize(cost, np.zeros(2), method='BFGS', options={'gtol': 1e-12}).x
    np.testing.assert_allclose(found, ref, rtol=0, atol=1e-6)
    assert cost(ref) <= cost(ref + [1e-4, 0]) and cost(ref) <= cost(ref - [0, 1e-4])


# -- Kalman filter -----------------------------------------------------------------------------

def test_kf_scalar_steady_state_closed_form():
    # A = B = C = D = 1: a-priori P = P/(1+P) + 1, so P = (1+√5)/2 and posterior P/(1+P).
    kf = KalmanFilter(LinearGaussianModel(A=1, B=1, C=1, D=1), x0=[0.0], P0=[[1.0]])
    for y in np.random.default_rng(0).standard_normal(60):
        kf.step([y])
    assert kf.P[0, 0] == pytest.approx((SQRT5 - 1) / 2, rel=1e-13)
    assert kf.state.P_pred[0, 0] == pytest.approx((1 + SQRT5) / 2, rel=1e-13)
    assert kf.prediction_cov()[0, 0] == pytest.approx((1 + SQRT5) / 2, rel=1e-13)


@pytest.mark.parametrize('seed', range(6))
def test_kf_steady_state_matches_scipy_dare(seed):
    rng = np.random.default_rng(100 + seed)
    n, p = 2 + seed % 3, 1 + seed % 2
    m = random_model(rng, n, p, radius=0.9 + 0.1 * (seed % 2))
    kf = KalmanFilter(m, x0=np.zeros(n), P0=np.eye(n))
    for _ in range(600):
        kf.step(rng.standard_normal(p))
    P_ref = solve_discrete_are(m.A.T, m.C.T, m.BBt, m.DDt)
    np.testing.assert_allclose(kf.prediction_cov(), P_ref, rtol=1e-9, atol=1e-12)
    post = P_ref - P_ref @ m.C.T @ np.linalg.solve(m.C @ P_ref @ m.C.T + m.DDt, m.C @ P_ref)
    np.testing.assert_allclose(kf.P, post, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize('n', [1, 2, 3])
@pytest.mark.parametrize('p', [1, 2])
@pytest.mark.parametrize('with_input', [False, True])
def test_kf_matches_pykalman(n, p, with_input):
    pykalman = pytest.importorskip('pykalman')
    rng = np.random.default_rng(10 * n + p + (5 if with_input else 0))
    m = random_model(rng, n, p, n_inputs=2 if with_input else 0)
    T = 40
    U = rng.standard_normal((T, 2)) if with_input else None
    sim = simulate(m, T, seed=n * p, U=U)
    x0 = rng.standard_normal(n)
    F = rng.standard_normal((n, n))
    P0 = F @ F.T + 0.5 * np.eye(n)
    ref = pykalman.KalmanFilter(
        transition_matrices=m.A, observation_matrices=m.C, transition_covariance=m.BBt,
        observation_covariance=m.DDt, initial_state_mean=x0, initial_state_covariance=P0,
        # pykalman's offsets[t-1] take x_t-1 to x_t: our step k predicts with u_k-1.
        transition_offsets=(U[:-1] @ m.G.T) if with_input else np.zeros(n),
        observation_offsets=np.zeros(p))
    means, covs = ref.filter(sim.y)
    run = KalmanFilter(m, x0=x0, P0=P0).run(sim.y, U)
    np.testing.assert_allclose(run.x, means, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(run.P, covs, rtol=1e-9, atol=1e-11)


def test_kf_step_conventions():
    m = LinearGaussianModel(A=0.5, B=1, C=1, D=1, G=2.0)
    kf = KalmanFilter(m, x0=[1.0], P0=[[2.0]])
    assert kf.k == -1
    # Step 0 updates the prior only: x̂_0 = x0 + P0/(P0+1) (y_0 - x0).
    assert kf.step([4.0])[0] == pytest.approx(1.0 + 2.0 / 3.0 * 3.0)
    assert kf.k == 0 and kf.P[0, 0] == pytest.approx(2.0 / 3.0)
    # Step 1 predicts with u_0, then updates: x̂_1|0 = 0.5 x̂_0 + 2 u_0.
    x1_pred = 0.5 * 3.0 + 2.0 * 0.25
    R1 = 0.25 * (2.0 / 3.0) + 1.0
    assert kf.step([0.0], u=[0.25])[0] == pytest.approx(x1_pred - R1 / (R1 + 1) * x1_pred)
    assert kf.state.x_pred[0] == pytest.approx(x1_pred)
    # A prediction-only step carries the a-priori estimate and covariance.
    x = kf.x.copy()
    P = kf.P.copy()
    kf.step(None, u=[1.0])
    assert kf.x[0] == pytest.approx(0.5 * x[0] + 2.0)
    assert kf.P[0, 0] == pytest.approx(0.25 * P[0, 0] + 1.0)
    assert kf.prediction([1.0])[0] == pytest.approx(0.5 * kf.x[0] + 2.0)


def test_filter_restarts_from_the_prior():
    sim = simulate(TWO_STATE, 30, seed=4)
    for f in (KalmanFilter(TWO_STATE), RiskSensitiveFilter(TWO_STATE, theta=0.2, Q=Q2)):
        first = f.filter(sim.y)
        f.step(sim.y[0])
        np.testing.assert_array_equal(f.filter(sim.y), first)
        assert first.shape == (30, 2)


def test_bad_measurements_leave_the_state_alone():
    kf = KalmanFilter(TWO_STATE)
    kf.step([0.3])
    before = kf.state
    with pytest.raises(ValueError, match='length 2'):
        kf.step([1.0, 2.0])
    with pytest.raises(ValueError, match='non-finite'):
        kf.step([np.nan])
    assert kf.state is before


# -- risk-sensitive filter vs the brute-force exponential-cost minimiser ----------------------

@pytest.mark.parametrize('fraction', [0.05, 0.5, 0.9, 0.99])
@pytest.mark.parametrize('with_input', [False, True])
def test_rs_is_the_exact_minimiser_of_the_exponential_cost(fraction, with_input):
    K = 8
    x0 = np.array([0.5, -0.3])
    R0 = np.array([[0.8, 0.2], [0.2, 0.5]])
    U = np.random.default_rng(2).standard_normal((K + 1, 1)) if with_input else None
    sim = simulate(TWO_STATE, K + 1, seed=21, U=U)
    theta = fraction * np.min(thresholds(TWO_STATE, x0, R0, sim.y, Q2, U))
    rs = RiskSensitiveFilter(TWO_STATE, theta=theta, Q=Q2, x0=x0, R0=R0)
    kf = KalmanFilter(TWO_STATE, x0=x0, P0=R0)
    past = []
    for k in range(K + 1):
        u = None if U is None or k == 0 else U[k - 1]
        x_rs = rs.step(sim.y[k], u)
        x_kf = kf.step(sim.y[k], u)
        mean, S = joint_posterior(TWO_STATE, x0, R0, sim.y[:k + 1], U)
        ref = brute_force_rs_estimate(mean, S, theta, Q2, past)
        np.testing.assert_allclose(x_rs, ref, rtol=1e-8, atol=1e-8 * np.max(np.abs(ref)))
        # The KF is the conditional mean, the θ = 0 member of the family.
        np.testing.assert_allclose(x_kf, mean[-2:], rtol=1e-9, atol=1e-10)
        past.append(x_rs)
    # θ visibly moved the estimate, so the comparison above is not the KF's.
    assert np.max(np.abs(rs.x - kf.x)) > 1e-4 * fraction


def test_rs_differs_from_putting_theta_into_the_gain():
    # The wrong reading of (2.14) puts θ into the gain; the brute force rules it out.
    K = 5
    sim = simulate(TWO_STATE, K + 1, seed=8)
    x0, R0 = np.zeros(2), np.eye(2)
    theta = 0.8 * np.min(thresholds(TWO_STATE, x0, R0, sim.y, Q2))
    rs = RiskSensitiveFilter(TWO_STATE, theta=theta, Q=Q2, x0=x0, R0=R0)
    xs = rs.filter(sim.y)
    m = TWO_STATE
    x, R = x0, R0
    wrong = []
    for k in range(K + 1):
        if k:
            x = m.A @ x
        info = np.linalg.inv(R) + m.C.T @ np.linalg.solve(m.DDt, m.C) - theta * Q2
        x = x + np.linalg.solve(info, m.C.T @ np.linalg.solve(m.DDt, sim.y[k] - m.C @ x))
        R = m.BBt + m.A @ np.linalg.inv(info) @ m.A.T
        wrong.append(x)
    mean, S = joint_posterior(m, x0, R0, sim.y, None)
    ref = brute_force_rs_estimate(mean, S, theta, Q2, xs[:-1])
    np.testing.assert_allclose(xs[-1], ref, rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(wrong[-1] - ref)) > 1e-3


# -- θ -> 0 --------------------------------------------------------------------------------

def test_rs_at_theta_zero_is_bit_equal_to_the_kf():
    U = np.random.default_rng(5).standard_normal((50, 1))
    sim = simulate(TWO_STATE, 50, seed=5, U=U)
    a = KalmanFilter(TWO_STATE, x0=[0.1, 0.2], P0=np.eye(2)).run(sim.y, U)
    b = RiskSensitiveFilter(TWO_STATE, theta=0.0, Q=Q2, x0=[0.1, 0.2], R0=np.eye(2)).run(
        sim.y, U)
    for name in ('x', 'P', 'x_pred', 'P_pred', 'innovation', 'nis'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(a.prediction, b.prediction, rtol=1e-13, atol=1e-15)


def test_rs_prediction_at_theta_zero_is_bit_equal_to_the_kf():
    sim = simulate(TWO_STATE, 50, seed=5)
    a = KalmanFilter(TWO_STATE).run(sim.y)
    b = RiskSensitiveFilter(TWO_STATE, theta=0.0, Q=Q2).run(sim.y)
    np.testing.assert_array_equal(a.prediction, b.prediction)


def test_rs_is_continuous_in_theta_at_zero():
    sim = simulate(TWO_STATE, 80, seed=6)
    x_kf = KalmanFilter(TWO_STATE).filter(sim.y)

    def rs(theta):
        return RiskSensitiveFilter(TWO_STATE, theta=theta, Q=Q2).filter(sim.y)
    assert np.max(np.abs(rs(1e-9) - x_kf)) < 1e-7
    # Differentiable at 0: (x(θ) - x_KF)/θ has a limit, and it is not zero.
    d1 = (rs(1e-5) - x_kf) / 1e-5
    d2 = (rs(1e-6) - x_kf) / 1e-6
    assert np.max(np.abs(d1 - d2)) < 1e-3 * np.max(np.abs(d2))
    assert np.max(np.abs(d2)) > 1e-3


# -- existence (Theorem 1's condition) -----------------------------------------------------

@pytest.mark.parametrize('R0_scale', [0.05, 1.0, 20.0])
def test_existence_error_where_the_cost_becomes_infinite(R0_scale):
    K = 10
    x0, R0 = np.zeros(2), R0_scale * np.eye(2)
    sim = simulate(TWO_STATE, K + 1, seed=31)
    stars = thresholds(TWO_STATE, x0, R0, sim.y, Q2)
    crit = np.min(stars)
    # Just under: every J_k up to K is finite, the filter runs through.
    rs = RiskSensitiveFilter(TWO_STATE, theta=crit * (1 - 1e-6), Q=Q2, x0=x0, R0=R0)
    rs.filter(sim.y)
    # Just over and well over: it raises at the first step whose cost is infinite.
    for theta in (crit * (1 + 1e-6), crit * 1.3):
        first = int(np.argmax(theta >= stars))
        rs = RiskSensitiveFilter(TWO_STATE, theta=theta, Q=Q2, x0=x0, R0=R0)
        for k in range(first):
            rs.step(sim.y[k])
        before = rs.state
        with pytest.raises(ExistenceError) as info:
            rs.step(sim.y[first])
        err = info.value
        assert rs.state is before and rs.k == first - 1
        assert err.k == first and err.theta == theta
        S = joint_posterior(TWO_STATE, x0, R0, sim.y[:first + 1])[1]
        ref_eig = tilted_last_block_min_eig(S, theta, Q2)
        assert ref_eig <= 0 and err.min_eig <= 0
        assert err.min_eig == pytest.approx(ref_eig, rel=1e-6, abs=1e-12)
        msg = str(err)
        assert f'k={first}' in msg and f'{theta:.6g}' in msg and f'{err.min_eig:.6g}' in msg
        assert err.max_theta == pytest.approx(stars[first] if first == 0 else err.max_theta)
        assert err.max_theta < theta
        # After the raise the filter continues from where it was, with a smaller θ.
        rs.set_risk(theta=0.5 * crit)
        rs.step(sim.y[first])
        assert rs.k == first
    assert isinstance(err, ValueError)


def test_existence_error_never_returns_nan():
    rs = RiskSensitiveFilter(LinearGaussianModel(A=1, B=1, C=1, D=1), theta=10.0)
    with pytest.raises(ExistenceError):
        rs.filter(np.zeros((5, 1)))


def test_set_risk_is_atomic():
    sim = simulate(TWO_STATE, 5, seed=2)
    rs = RiskSensitiveFilter(TWO_STATE, theta=0.1, Q=Q2)
    rs.filter(sim.y)
    before = rs.state
    too_big = 2.0 * rs.max_theta_now()
    with pytest.raises(ExistenceError):
        rs.set_risk(theta=too_big)
    assert rs.theta == 0.1 and rs.state is before
    np.testing.assert_array_equal(rs.Q, Q2)


FAST = LinearGaussianModel(A=[[0.5, 0.2], [-0.1, 0.4]], B=[[0.6, 0.0], [0.2, 0.4]],
                           C=[[1.0, 0.5]], D=0.7)


@pytest.mark.parametrize('R0_scale, K', [(1.0, 25), (30.0, 8)])
def test_existence_bound_matches_brute_force(R0_scale, K):
    # A fast-mixing model whose θ*_k reaches its minimum within the brute-force horizon:
    # from R0 = I at a middle step (θ*_k then settles above it), from R0 = 30 I at step 0
    # (θ*_k then rises).
    R0 = R0_scale * np.eye(2)
    stars = thresholds(FAST, np.zeros(2), R0, np.zeros((K, 1)), Q2)
    if R0_scale == 1.0:
        assert 0 < np.argmin(stars) < K - 5
        assert abs(stars[-1] - stars[-2]) < 1e-6 * stars[-1] and stars[-1] > np.min(stars)
    else:
        assert np.argmin(stars) == 0 and np.all(np.diff(stars) > 0)
    bound = existence_bound(FAST, Q=Q2, R0=R0)
    # Its contract: admissible (never above the true bound) and within rtol = 1e-4 below it.
    assert np.min(stars) * (1 - 1e-4) <= bound <= np.min(stars)


def test_existence_bound_under_a_slowly_settling_threshold():
    # From a small R0, θ*_k decreases towards its limit only slowly (the tilted Riccati
    # settles slowly near the bound): the bound lies below every finite-horizon threshold,
    # and close to the last one.
    stars = thresholds(FAST, np.zeros(2), 0.05 * np.eye(2), np.zeros((30, 1)), Q2)
    assert np.all(np.diff(stars) < 0)
    bound = existence_bound(FAST, Q=Q2, R0=0.05 * np.eye(2))
    assert bound < stars[-1] and bound == pytest.approx(stars[-1], rel=5e-3)


def test_existence_bound_when_the_step_zero_bound_is_exactly_one():
    # Σ_0 has λ_max = 1 here, so the first trial θ is the step-0 bound itself, where
    # I - θL'ΣL is singular to round-off: the bound must still come back, not raise.
    m = random_model(np.random.default_rng(0), 3, 2, radius=0.1)
    stars = thresholds(m, np.zeros(3), np.eye(3), np.zeros((12, 2)), np.eye(3))
    assert stars[0] == pytest.approx(1.0, abs=1e-12) and np.all(np.diff(stars) < 0)
    bound = existence_bound(m, Q=np.eye(3))
    assert bound < stars[-1] and bound == pytest.approx(stars[-1], rel=5e-3)
    RiskSensitiveFilter(m, theta=bound * (1 - 1e-6)).filter(np.zeros((200, 2)))
    with pytest.raises(ExistenceError):
        RiskSensitiveFilter(m, theta=stars[-1]).filter(np.zeros((200, 2)))


# -- the predictive (a-priori) risk-sensitive estimate -------------------------------------

@pytest.mark.parametrize('theta, P_ss, K_ss', [
    (0.0, 1.618, 0.618), (0.1, 5.0 / 3.0, 2.0 / 3.0), (1.0 / 3.0, 1.8229, 0.8229),
    (0.5, 2.0, 1.0)])
def test_predictive_rs_matches_simon_11_89(theta, P_ss, K_ss):
    # Simon, Optimal State Estimation, eq. 11.89 with F = H = Q = R = S = 1 (steady state).
    rs = RiskSensitiveFilter(LinearGaussianModel(A=1, B=1, C=1, D=1), theta=theta, Q=1.0)
    rng = np.random.default_rng(7)
    for _ in range(300):
        rs.step(rng.standard_normal(1))
    assert rs.prediction_cov()[0, 0] == pytest.approx(P_ss, abs=6e-5)
    # The gain the prediction recursion applies to y_k: difference two updates of one state.
    before = rs.state
    rs.step([1.0])
    z1 = rs.prediction()[0]
    rs.state = before
    rs.step([-2.0])
    z2 = rs.prediction()[0]
    assert (z1 - z2) / 3.0 == pytest.approx(K_ss, abs=6e-5)
    # The filtered estimate keeps the Kalman gain Σ C'D^-1 = R/(1+R) (θ only in (2.15)).
    rs.state = before
    R = rs.prediction_cov()[0, 0]
    x1 = rs.step([1.0])[0]
    rs.state = before
    x2 = rs.step([-2.0])[0]
    assert (x1 - x2) / 3.0 == pytest.approx(R / (1 + R), rel=1e-12)


def test_prediction_applies_the_known_input():
    m = TWO_STATE
    rs = RiskSensitiveFilter(m, theta=0.1, Q=Q2)
    rs.step([0.4])
    np.testing.assert_allclose(rs.prediction([2.0]) - rs.prediction(), 2.0 * m.G[:, 0],
                               rtol=0, atol=1e-14)
    kf = KalmanFilter(m)
    kf.step([0.4])
    np.testing.assert_allclose(kf.prediction([2.0]), m.A @ kf.x + 2.0 * m.G[:, 0],
                               rtol=0, atol=1e-14)


# -- batch engine --------------------------------------------------------------------------

@pytest.mark.parametrize('with_input', [False, True])
def test_batch_filter_equals_the_filter_objects(with_input):
    rng = np.random.default_rng(44)
    T, seeds = 60, 5
    models = [random_model(rng, 2, 1, radius=r) for r in (0.6, 0.95, 1.02)]
    truth = random_model(rng, 2, 1)
    G = np.array([[0.5], [-1.0]])
    if with_input:
        models = [m.replace(G=G) for m in models]
        truth = truth.replace(G=G)
    U = rng.standard_normal((seeds, T, 1)) if with_input else None
    Y = np.stack([simulate(truth, T, seed=s, U=None if U is None else U[s]).y
                  for s in range(seeds)])
    Q = np.array([[1.0, 0.2], [0.2, 0.5]])
    x0 = np.array([0.3, -0.1])
    P0 = np.array([[2.0, 0.1], [0.1, 1.0]])
    # existence_bound of these models: 0.194, 0.354, 0.0486.
    thetas = np.array([0.0, 0.01, 0.04])
    stack = {name: np.stack([getattr(m, name) for m in models])[None, :, None]
             for name in ('A', 'BBt', 'C', 'DDt')}
    out = batch_filter(stack['A'], stack['BBt'], stack['C'], stack['DDt'], Y[None, None],
                       theta=thetas[:, None, None], Q=Q, x0=x0, P0=P0, G=G,
                       U=None if U is None else U[None, None])
    assert out.shape == (3, 3, seeds, T, 2)
    for i, theta in enumerate(thetas):
        for j, m in enumerate(models):
            for s in range(seeds):
                f = (KalmanFilter(m, x0=x0, P0=P0) if theta == 0 else
                     RiskSensitiveFilter(m, theta=theta, Q=Q, x0=x0, R0=P0))
                ref = f.run_steps(Y[s], None if U is None else U[s]).x
                np.testing.assert_array_equal(out[i, j, s], ref,
                                              err_msg=f'theta={theta} model={j} seed={s}')


def test_batch_filter_raises_existence_error():
    m = LinearGaussianModel(A=1, B=1, C=1, D=1)
    with pytest.raises(ExistenceError) as info:
        batch_filter(m.A, m.BBt, m.C, m.DDt, np.zeros((3, 10, 1)),
                     theta=np.array([[0.1], [5.0]]))
    assert info.value.theta == 5.0 and info.value.k == 0


# -- properties over random stable models --------------------------------------------------

def _is_pd(M):
    return np.all(np.isfinite(M)) and np.min(np.linalg.eigvalsh(M)) > 0


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 3), p=st.integers(1, 2), seed=st.integers(0, 2 ** 31),
       fraction=st.floats(0.0, 0.9), radius=st.floats(0.1, 0.99))
def test_carried_covariances_stay_symmetric_positive_definite(n, p, seed, fraction, radius):
    rng = np.random.default_rng(seed)
    m = random_model(rng, n, p, radius=radius)
    Q = np.eye(n) * rng.uniform(0.2, 2.0)
    T = 25
    Y = simulate(m, T, seed=seed).y
    # θ under the bound for this horizon: the step-0 bound scaled down until the run exists
    # (existence_bound is checked against the brute force above, and is slow per model).
    rs = RiskSensitiveFilter(m, theta=0.0, Q=Q)
    rs.step(Y[0])
    theta = fraction * rs.max_theta_now()
    for _ in range(60):
        try:
            RiskSensitiveFilter(m, theta=theta, Q=Q).filter(Y)
            break
        except ExistenceError:
            theta *= 0.5
    for f in (KalmanFilter(m), RiskSensitiveFilter(m, theta=theta, Q=Q)):
        for k in range(T):
            x = f.step(Y[k])
            assert x.shape == (n,) and np.all(np.isfinite(x))
            s = f.state
            for name, M in (('P', s.P), ('P_pred', s.P_pred), ('P_prop', s.P_prop),
                            ('prediction_cov', f.prediction_cov())):
                assert M.shape == (n, n), name
                np.testing.assert_array_equal(M, M.T, err_msg=name)
                assert _is_pd(M), (name, k, M)
            assert np.all(np.isfinite(f.prediction())) and f.nis >= 0
            if isinstance(f, RiskSensitiveFilter):
                assert f.existence_margin() > 0
                np.testing.assert_array_equal(f.R, s.P_pred)
        run = f.run(Y)
        assert run.x.shape == (T, n) and run.P.shape == (T, n, n)
        assert run.innovation.shape == (T, p) and run.nis.shape == (T,)
        assert run.prediction.shape == (T, n) and run.P_pred.shape == (T, n, n)
        assert not any(np.any(np.isnan(getattr(run, a))) for a in
                       ('x', 'P', 'x_pred', 'P_pred', 'innovation', 'nis', 'prediction'))


@pytest.mark.parametrize('cls, theta', [(KalmanFilter, None), (RiskSensitiveFilter, 0.5)])
def test_a_periodic_pattern_of_rows_runs_from_the_memo_bit_for_bit(cls, theta, monkeypatch):
    """Two sensors, the second every 7th step, and every 5th step lost: the Riccati reaches a
    cycle of transitions (period 35). Once there, no step recomputes a covariance (before,
    the memo held one transition and a periodic pattern recomputed every step), and every
    state equals a filter that recomputes every step (its memo cleared) bit for bit."""
    from rs_estimator import filters as filters_module
    m = LinearGaussianModel(A=[[1.0, 0.1], [0.0, 0.95]], B=[[0.05, 0.0], [0.0, 0.2]],
                            C=np.eye(2), D=[[0.5, 0.0], [0.0, 0.3]])
    kw = {} if theta is None else {'theta': theta, 'Q': np.diag([1.0, 0.1])}
    Y = simulate(m, 700, seed=4).y
    pattern = [None if k % 5 == 4 else ((0, 1) if k % 7 == 0 else (0,)) for k in range(700)]
    calls = []
    real = filters_module.kernels.time_update
    monkeypatch.setattr(filters_module.kernels, 'time_update',
                        lambda *a, **k: calls.append(1) or real(*a, **k))

    def run(clear):
        f, states, late = cls(m, **kw), [], None
        for k, rows in enumerate(pattern):
            if k == 600:
                late = len(calls)
            if clear:
                f._memo = None
            f.step(None) if rows is None else f.step(Y[k, list(rows)], rows=rows)
            states.append(f.state)
        return states, len(calls) - late
    memo_states, memo_calls = run(False)
    fresh_states, fresh_calls = run(True)
    assert memo_calls == 0 and fresh_calls >= 100
    for a, b in zip(memo_states, fresh_states):
        for u, v in zip(a.__dict__.values(), b.__dict__.values()):
            if isinstance(u, np.ndarray):
                np.testing.assert_array_equal(u, v)
