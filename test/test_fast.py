"""Fast filter paths against the reference step code (rs_estimator.filters).

Tolerance: 1e-12 absolute on unit-scale data (the frozen steady-state gain differs from the
Riccati iterate by ~1e-14 relative; see rs_estimator.fast).
"""

import numpy as np
import pytest

from rs_estimator import fast
from rs_estimator.fast import FastStepper, filter_records, gain_sequence, linear_recursion
from rs_estimator.filters import ExistenceError, KalmanFilter, RiskSensitiveFilter
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate
from conftest import is_spd

TOL = 1e-12
FIELDS = ('x', 'P', 'P_prop', 'z', 'x_pred', 'P_pred', 'innovation', 'S')


def random_model(N, P, with_input, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((N, N))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    G = rng.standard_normal((N, 2)) if with_input else None
    return LinearGaussianModel(A, 0.5 * rng.standard_normal((N, N)),
                               rng.standard_normal((P, N)), 0.7 * np.eye(P), G=G)


def make(model, theta):
    if theta:
        return RiskSensitiveFilter(model, theta=theta, Q=np.eye(model.n_states),
                                   x0=0.1 * np.ones(model.n_states))
    return KalmanFilter(model, x0=0.1 * np.ones(model.n_states))


def inputs(model, T):
    if model.G is None:
        return None
    return np.random.default_rng(7).standard_normal((T, model.n_inputs))


CASES = [(N, P, g, th) for N, P in ((1, 1), (2, 1), (2, 3), (6, 1), (6, 3))
         for g in (False, True) for th in (0.0, 0.02)]


@pytest.mark.parametrize('N,P,with_input,theta', CASES)
def test_stepper_equals_reference_step(N, P, with_input, theta):
    model = random_model(N, P, with_input)
    T = 300
    U = inputs(model, T)
    Y = simulate(model, T, seed=3, U=U).y
    ref, fast = make(model, theta), FastStepper(make(model, theta))
    for k in range(T):
        u = None if U is None or k == 0 else U[k - 1]
        np.testing.assert_allclose(fast.step(Y[k], u), ref.step(Y[k], u), rtol=0, atol=TOL)
    assert fast.steady, 'the Riccati should have converged within 300 steps'
    a, b = fast.state, ref.state
    assert a.k == b.k == T - 1
    for f in FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=TOL, err_msg=f)
    u_next = None if U is None else U[-1]
    np.testing.assert_allclose(fast.prediction(u_next), ref.prediction(u_next), atol=TOL)
    np.testing.assert_allclose(fast.nis, ref.nis, atol=1e-10)


@pytest.mark.parametrize('N,P,with_input,theta', CASES)
def test_stepper_accessors_equal_reference_at_every_step(N, P, with_input, theta):
    """What the pipeline reads after each step, through the switch to the fixed gain."""
    model = random_model(N, P, with_input, seed=0)
    T = 250
    U = inputs(model, T)
    Y = simulate(model, T, seed=5, U=U).y
    ref, fast = make(model, theta), FastStepper(make(model, theta))
    was_steady = False
    read = []
    for k in range(T):
        u = None if U is None or k == 0 else U[k - 1]
        u_next = None if U is None else U[k]
        fast.step(Y[k], u)
        ref.step(Y[k], u)
        for arr, copy in read:
            np.testing.assert_array_equal(arr, copy, err_msg='a step changed what was read')
        was_steady |= fast.steady
        assert fast.k == ref.k == k
        # kept for three steps: the stepper double-buffers its product
        read = read[-6:] + [(a, a.copy()) for a in (fast.x, fast.innovation,
                                                    fast.prediction(u_next))]
        for got, want in ((fast.x, ref.x), (fast.P, ref.P), (fast.innovation, ref.innovation),
                          (fast.prediction(u_next), ref.prediction(u_next)),
                          (fast.prediction_cov(), ref.prediction_cov())):
            np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
        assert abs(fast.nis - ref.nis) <= 1e-10 * max(1.0, ref.nis)
        assert fast.prediction_ok == ref.prediction_ok
        if theta:
            assert fast.existence_margin() == pytest.approx(ref.existence_margin(), rel=1e-9)
            assert fast.max_theta_now() == pytest.approx(ref.max_theta_now(), rel=1e-9)
        assert fast.state is fast.state, 'a step is materialised once'
    assert was_steady and fast.steady


@pytest.mark.parametrize('N,P,with_input,theta', CASES)
def test_checkpoint_restores_the_state_of_its_step(N, P, with_input, theta):
    """A checkpoint taken at every step (what the pipeline's history keeps) stays the state
    of its step while the stepper goes on, through the steady phase: restoring it and
    re-running the same steps gives the same results as the first time."""
    model = random_model(N, P, with_input, seed=1)
    T = 300
    U = inputs(model, T)
    Y = simulate(model, T, seed=8, U=U).y
    fast = FastStepper(make(model, theta))
    kept, states = [], []

    def u(k):
        return None if U is None or k == 0 else U[k - 1]

    for k in range(T):
        kept.append(fast.checkpoint())
        fast.step(Y[k], u(k))
        states.append(fast.state)
    assert fast.steady
    for k in (1, T // 3, T - 20, T - 1):
        reruns = []
        for _ in range(2):
            fast.restore(kept[k])
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(fast.state, f), getattr(states[k - 1], f),
                                              err_msg=f'{f} restored at step {k}')
            reruns.append([fast.step(Y[j], u(j)) for j in range(k, T)])
            # the re-run goes through the reference until the Riccati is fixed again
            np.testing.assert_allclose(fast.state.x, states[-1].x, rtol=0, atol=TOL)
        for a, b in zip(*reruns):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize('N,P,with_input,theta', CASES)
def test_batch_equals_reference_filter(N, P, with_input, theta):
    model = random_model(N, P, with_input, seed=1)
    T = 400
    U = inputs(model, T)
    Y = simulate(model, T, seed=4, U=U).y
    ref = make(model, theta).filter(Y, U)
    Q = np.eye(N) if theta else None
    fast = filter_records(model, Y, theta, Q, x0=0.1 * np.ones(N), U=U)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=TOL)
    # many records at once, each equal to its own serial run
    Ys = np.stack([simulate(model, T, seed=s, U=U).y for s in range(3)])
    many = filter_records(model, Ys, theta, Q, x0=0.1 * np.ones(N), U=U)
    for s in range(3):
        np.testing.assert_allclose(many[s], make(model, theta).filter(Ys[s], U), atol=TOL)


def test_scalar_step_is_float_arithmetic_of_the_same_filter():
    model = LinearGaussianModel(0.9, 1.0, 1.0, 1.2)
    Y = simulate(model, 200, seed=0).y[:, 0]
    ref, fast = RiskSensitiveFilter(model, theta=0.5), FastStepper(
        RiskSensitiveFilter(model, theta=0.5))
    for y in Y:
        x = fast.step_scalar(float(y))
        assert isinstance(x, float)
        assert abs(x - ref.step(y)[0]) <= TOL
    np.testing.assert_allclose(fast.prediction(), ref.prediction(), atol=TOL)
    np.testing.assert_allclose(fast.state.z, ref.state.z, atol=TOL)


def test_fallbacks_dropout_model_and_risk_changes():
    model = random_model(2, 1, True, seed=5)
    T = 400
    U = inputs(model, T)
    Y = simulate(model, T, seed=2, U=U).y
    ref = RiskSensitiveFilter(model, theta=0.01, Q=np.eye(2))
    fast = FastStepper(RiskSensitiveFilter(model, theta=0.01, Q=np.eye(2)))
    model2 = model.replace(A=0.95 * model.A)
    for k in range(T):
        u = None if k == 0 else U[k - 1]
        y = None if k in (150, 151) else Y[k]           # a dropout: predict only
        if k == 200:
            for f in (ref, fast):
                f.set_model(model2)
        if k == 300:
            for f in (ref, fast):
                f.set_risk(0.02)
        np.testing.assert_allclose(fast.step(y, u), ref.step(y, u), atol=TOL)
    assert fast.steady
    for f in FIELDS:
        np.testing.assert_allclose(getattr(fast.state, f), getattr(ref.state, f), atol=TOL)
    # moving the state between filters: the stepper takes it and goes on equal
    fast.state = ref.state
    for k in range(5):
        np.testing.assert_allclose(fast.step(Y[k], U[k]), ref.step(Y[k], U[k]), atol=TOL)


@pytest.mark.parametrize('N', [1, 3])
def test_bad_measurement_leaves_the_state_unchanged(N):
    model = random_model(N, 1, False)
    fast = FastStepper(KalmanFilter(model))
    Y = simulate(model, 300, seed=0).y
    for y in Y:
        fast.step(y)
    assert fast.steady
    before = fast.state
    for bad in ([np.nan], [np.inf], [-np.inf], [1.0, 2.0]):
        with pytest.raises(ValueError):
            fast.step(np.array(bad))
        after = fast.state
        assert after.k == before.k
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(after, f), getattr(before, f))


def test_existence_error_at_the_same_step_as_reference():
    model = LinearGaussianModel(1.0, 1.0, 1.0, 1.0)
    theta = 3.0                          # beyond the bound: fails after a few steps
    Y = simulate(model, 50, seed=0).y
    ref = RiskSensitiveFilter(model, theta=theta)
    k_fail = None
    for k in range(50):
        try:
            ref.step(Y[k])
        except ExistenceError:
            k_fail = k
            break
    assert k_fail is not None
    fast = FastStepper(RiskSensitiveFilter(model, theta=theta))
    for k in range(k_fail):
        fast.step(Y[k])
    with pytest.raises(ExistenceError):
        fast.step(Y[k_fail])
    with pytest.raises(ExistenceError) as info:
        filter_records(model, Y, theta)
    assert info.value.k == k_fail


def test_gain_sequence_matches_filter_covariances():
    model = random_model(3, 2, False, seed=2)
    seq = gain_sequence(model, 0.05, np.eye(3), None, cache=False)
    assert seq.steady
    f = RiskSensitiveFilter(model, theta=0.05, Q=np.eye(3))
    run = f.run(simulate(model, seq.n, seed=0).y)
    # same formulas with less call overhead: equal to rounding
    np.testing.assert_allclose(seq.P_pred, run.P_pred, rtol=1e-13, atol=0)
    np.testing.assert_allclose(seq.Sigma, run.P, rtol=1e-13, atol=0)


def general_sequence(model, max_steps):
    """The step-by-step Riccati (posterior() and propagation, as the θ > 0 path runs it)."""
    n = model.n_states
    return fast._riccati(model, 0.0, np.eye(n), np.eye(n), fast.DEFAULT_RTOL, max_steps)


@pytest.mark.parametrize('N,seed,max_steps', [(2, 1, 100_000), (3, 1, 100_000), (6, 1, 100_000),
                                              (6, 0, 100_000), (6, 1, 1), (6, 1, 2),
                                              (6, 1, 17)])
def test_scalar_output_kf_sequence_equals_the_general_recursion(N, seed, max_steps):
    # seed 0 of bench_model(6, 1) needs ~560 steps; the bench's slow case
    rng = np.random.default_rng(seed + 10 * N + 1)
    A = rng.standard_normal((N, N))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    model = LinearGaussianModel(A, 0.5 * rng.standard_normal((N, N)) + 0.5 * np.eye(N),
                                rng.standard_normal((1, N)), 0.7)
    seq = gain_sequence(model, max_steps=max_steps, cache=False)
    ref = general_sequence(model, max_steps)
    # the stop test compares two iterates 1e-14 apart: rounding can move it by a step
    assert seq.steady == ref.steady and abs(seq.n - ref.n) <= 1
    assert seq.n <= max_steps
    # and it stops at the first step where its own iterates pass the test
    passed = [fast._converged(seq.P_pred[k], seq.P_pred[k - 1], fast.DEFAULT_RTOL)
              for k in range(1, seq.n)]
    assert passed == [False] * (len(passed) - 1) + [True] if seq.steady else not any(passed)
    n = min(seq.n, ref.n)
    for f in ('K', 'F', 'Sigma', 'P_pred', 'P_prop', 'S'):
        a, b = getattr(seq, f), getattr(ref, f)
        assert a.shape[1:] == b.shape[1:], f
        np.testing.assert_allclose(a[:n], b[:n], rtol=0, atol=1e-13 * np.abs(b).max(),
                                   err_msg=f)


def test_scalar_output_kf_sequence_on_an_ill_conditioned_model():
    """A precise scalar measurement (D = 1e-7) of a slow 3-state plant: cond(Σ) ~ 1e13.
    Every carried covariance stays SPD and equals the reference filter's to rounding."""
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    model = LinearGaussianModel(U @ np.diag([0.99999, 0.999, 0.99]) @ U.T,
                                np.diag([1e-4, 1e-2, 1e-2]), np.ones((1, 3)), 1e-7)
    T = 3000
    seq = gain_sequence(model, max_steps=T, cache=False)
    assert seq.n == T and not seq.steady
    assert np.linalg.cond(seq.Sigma[-1]) > 1e12, 'the model must really be ill-conditioned'
    for k in range(T):
        assert is_spd(seq.Sigma[k]) and is_spd(seq.P_pred[k]), f'not SPD at step {k}'
    run = KalmanFilter(model).run(simulate(model, T, seed=0).y)
    np.testing.assert_allclose(seq.Sigma, run.P, rtol=0, atol=1e-11 * np.abs(run.P).max())
    np.testing.assert_allclose(seq.P_pred, run.P_pred, rtol=0,
                               atol=1e-11 * np.abs(run.P_pred).max())


@pytest.mark.parametrize('R', [1, 3, 300])
def test_linear_recursion_against_a_plain_loop(R):
    rng = np.random.default_rng(0)
    F = 0.3 * rng.standard_normal((4, 4))
    V = rng.standard_normal((1000, R, 4))
    x_prev = rng.standard_normal((R, 4))
    expected = np.empty_like(V)
    x = x_prev
    for k in range(V.shape[0]):
        x = x @ F.T + V[k]
        expected[k] = x
    np.testing.assert_allclose(linear_recursion(F, V, x_prev), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize('T,R', [(1000, 1), (563, 3), (50, 2), (300, 200)])
def test_varying_recursion_against_a_plain_loop(T, R):
    rng = np.random.default_rng(1)
    F = 0.3 * rng.standard_normal((T, 4, 4))
    V = rng.standard_normal((T, R, 4))
    x_prev = rng.standard_normal((R, 4))
    expected = np.empty_like(V)
    x = x_prev
    for k in range(T):
        x = x @ F[k].T + V[k]
        expected[k] = x
    np.testing.assert_allclose(fast.varying_recursion(F, V, x_prev), expected, rtol=0,
                               atol=1e-12)


def test_rs_filter_at_theta_zero_and_after_set_risk():
    model = random_model(2, 1, False, seed=4)
    Y = simulate(model, 400, seed=9).y
    ref = RiskSensitiveFilter(model, theta=0.0)
    fast = FastStepper(RiskSensitiveFilter(model, theta=0.0))
    for k, y in enumerate(Y):
        if k == 200:                  # θ > 0 from here on: the predictor gets its own recursion
            ref.set_risk(0.01)
            fast.set_risk(0.01)
        np.testing.assert_allclose(fast.step(y), ref.step(y), atol=TOL)
        if k in (199, 399):
            assert fast.steady
            np.testing.assert_allclose(fast.state.z, ref.state.z, atol=TOL)
            np.testing.assert_allclose(fast.prediction(), ref.prediction(), atol=TOL)
    np.testing.assert_allclose(fast.filter(Y), ref.filter(Y), atol=TOL)
