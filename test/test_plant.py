"""The simulator of (2.1): streaming == batch, schedules, known inputs, priors."""

import numpy as np
import pytest

from rs_estimator.model import LinearGaussianModel, ModelError
from rs_estimator.plant import PlantSimulator, Schedule, simulate

TWO = LinearGaussianModel(A=[[0.9, 0.3], [-0.2, 0.7]], B=[[0.6, 0.0], [0.2, 0.4]],
                          C=[[1.0, 0.5]], D=0.7, G=[[0.0], [1.0]])


def hand_recursion(models_at, T, seed, x0, U=None):
    """(2.1) written out: per step v_k (for y_k) is drawn, then w_k+1 (for x_k+1)."""
    rng = np.random.default_rng(seed)
    x = np.array(x0, dtype=float)
    X, Y = [], []
    for k in range(T):
        m = models_at(k)
        v = rng.standard_normal(m.D.shape[1])
        w = rng.standard_normal(m.B.shape[1])
        X.append(x)
        Y.append(m.C @ x + m.D @ v)
        x = m.A @ x + m.B @ w + (0 if U is None else m.G @ U[k])
    return np.array(X), np.array(Y)


@pytest.mark.parametrize('seed', [0, 1, 12345])
def test_stream_equals_batch_bit_for_bit(seed):
    U = np.random.default_rng(seed).standard_normal((50, 1))
    sim = simulate(TWO, 50, seed=seed, x0=[1.0, -1.0], U=U)
    stream = PlantSimulator(TWO, seed=seed, x0=[1.0, -1.0])
    for k in range(50):
        x, y = stream.step(U[k])
        np.testing.assert_array_equal(x, sim.x[k])
        np.testing.assert_array_equal(y, sim.y[k])
    assert stream.k == 50
    np.testing.assert_array_equal(sim.u, U)


def test_batch_equals_the_hand_recursion():
    sim = simulate(TWO, 40, seed=3, x0=[0.5, 0.0])
    X, Y = hand_recursion(lambda k: TWO, 40, 3, [0.5, 0.0])
    np.testing.assert_allclose(sim.x, X, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sim.y, Y, rtol=0, atol=1e-14)
    assert sim.x.shape == (40, 2) and sim.y.shape == (40, 1) and sim.u is None


def test_known_input_path():
    U = np.linspace(-1, 1, 30).reshape(30, 1)
    sim = simulate(TWO, 30, seed=9, U=U)
    X, Y = hand_recursion(lambda k: TWO, 30, 9, [0.0, 0.0], U)
    np.testing.assert_allclose(sim.x, X, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sim.y, Y, rtol=0, atol=1e-14)
    # The input moves the state by G u exactly as a noiseless superposition would.
    free = simulate(TWO, 30, seed=9)
    drift = np.zeros(2)
    for k in range(1, 30):
        drift = TWO.A @ drift + TWO.G @ U[k - 1]
        np.testing.assert_allclose(sim.x[k] - free.x[k], drift, rtol=0, atol=1e-12)


def test_schedule_switches_the_model_at_the_given_step():
    damaged = TWO.replace(A=[[0.2, 0.0], [0.0, -0.5]], C=[[0.0, 2.0]])
    sched = Schedule(((0, TWO), (15, damaged)))
    sim = simulate(sched, 30, seed=4, x0=[1.0, 1.0])
    X, Y = hand_recursion(sched.model_at, 30, 4, [1.0, 1.0])
    np.testing.assert_allclose(sim.x, X, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sim.y, Y, rtol=0, atol=1e-14)
    # Up to step 15 it is the undamaged record; from 15 on y uses the new C and x_16 the new A.
    healthy = simulate(TWO, 30, seed=4, x0=[1.0, 1.0])
    np.testing.assert_array_equal(sim.x[:16], healthy.x[:16])
    np.testing.assert_array_equal(sim.y[:15], healthy.y[:15])
    assert not np.allclose(sim.y[15], healthy.y[15])
    assert not np.allclose(sim.x[16], healthy.x[16])
    stream = PlantSimulator(sched, seed=4, x0=[1.0, 1.0])
    for k in range(30):
        assert stream.model is sched.model_at(k)
        x, y = stream.step()
        np.testing.assert_array_equal(y, sim.y[k])


def test_prior_draws_x0():
    mean, cov = [1.0, -2.0], [[0.5, 0.1], [0.1, 0.3]]
    x0s = np.array([simulate(TWO, 1, seed=s, prior=(mean, cov)).x[0] for s in range(3000)])
    np.testing.assert_allclose(x0s.mean(axis=0), mean, atol=0.05)
    np.testing.assert_allclose(np.cov(x0s.T), cov, atol=0.04)
    a = simulate(TWO, 5, seed=7, prior=(mean, cov))
    np.testing.assert_array_equal(a.x, simulate(TWO, 5, seed=7, prior=(mean, cov)).x)


def test_noise_statistics_follow_the_model():
    m = LinearGaussianModel(A=0.0, B=2.0, C=1.0, D=0.5)
    sim = simulate(m, 20000, seed=1)
    # With A = 0, x_k+1 = B w and y = x + D v: variances BB' = 4 and BB' + DD' = 4.25.
    assert np.var(sim.x[1:]) == pytest.approx(4.0, rel=0.05)
    assert np.var(sim.y[1:] - sim.x[1:]) == pytest.approx(0.25, rel=0.05)


def test_seeds_differ_and_repeat():
    a = simulate(TWO, 10, seed=1)
    assert not np.array_equal(a.y, simulate(TWO, 10, seed=2).y)
    np.testing.assert_array_equal(a.y, simulate(TWO, 10, seed=1).y)


@pytest.mark.parametrize('T', [0, -1, 2.5])
def test_bad_lengths(T):
    with pytest.raises(ValueError, match='T must be a positive integer'):
        simulate(TWO, T)


def test_bad_initial_state():
    with pytest.raises(ModelError, match='x0 or prior'):
        PlantSimulator(TWO, x0=[0, 0], prior=([0, 0], np.eye(2)))
    with pytest.raises(ModelError, match='non-finite'):
        PlantSimulator(TWO, x0=[np.inf, 0])
