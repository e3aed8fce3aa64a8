"""Cost indices: W^m (2.7), W over a ModelSet (2.5), the filtered output error (Example 2)."""

import numpy as np
import pytest

from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.metrics import expected_cost, measured_cost, output_error
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.plant import simulate


def test_measured_cost_by_hand():
    x = np.array([[1.0, 0.0], [2.0, 1.0], [0.0, 0.0], [1.0, 1.0]])
    x_hat = np.array([[9.0, 9.0], [1.0, 1.0], [0.0, 2.0], [1.0, -1.0]])
    # k = 1..3: errors (1, 0), (0, -2), (0, 2) -> (1 + 4 + 4) / 3; step 0 does not count.
    assert measured_cost(x, x_hat) == pytest.approx(3.0, rel=1e-15)
    assert measured_cost(x, x_hat, start=0) == pytest.approx((64 + 81 + 9) / 4, rel=1e-15)


def test_measured_cost_of_scalar_records():
    x = np.array([0.0, 1.0, 2.0, 3.0])
    x_hat = np.array([5.0, 1.5, 2.0, 2.0])
    assert measured_cost(x, x_hat) == pytest.approx((0.25 + 0 + 1) / 3, rel=1e-15)
    with pytest.raises(ValueError, match='shape'):
        measured_cost(x, x_hat[:3])


def test_output_error_by_hand():
    y = np.array([[1.0], [2.0], [0.5]])
    x_hat = np.array([[0.0, 0.0], [1.0, 2.0], [1.0, -1.0]])
    C = [[0.6, 0.5]]
    # k = 1: 2 - 1.6 = 0.4; k = 2: 0.5 - 0.1 = 0.4.
    assert output_error(y, x_hat, C) == pytest.approx(0.16, rel=1e-12)
    assert output_error([1.0, 2.0], [[0.0], [1.0]], 2.0) == pytest.approx(0.0)


def test_expected_cost_of_one_model_is_the_mean_over_seeds():
    m = LinearGaussianModel(A=0.9, B=1, C=1, D=1.2)
    truth = m.replace(A=1.0)
    seeds = range(6)
    T = 40
    res = expected_cost(lambda: RiskSensitiveFilter(m, theta=0.5, Q=1.0), ModelSet([truth]),
                        T, seeds)
    costs = []
    for s in seeds:
        sim = simulate(truth, T + 1, seed=s)
        x_hat = RiskSensitiveFilter(m, theta=0.5, Q=1.0).filter(sim.y)
        costs.append(np.mean((sim.x[1:, 0] - x_hat[1:, 0]) ** 2))
    assert res.mean == pytest.approx(np.mean(costs), rel=1e-12)
    assert res.per_model_mean[0] == pytest.approx(np.mean(costs), rel=1e-12)
    assert res.per_model_std[0] == pytest.approx(np.std(costs, ddof=1), rel=1e-10)
    assert res.std_error == pytest.approx(np.std(costs, ddof=1) / np.sqrt(6), rel=1e-10)
    assert res.n_seeds == 6


def test_expected_cost_weights_models_by_their_priors():
    m = LinearGaussianModel(A=0.9, B=1, C=1, D=1.2)
    truths = [m.replace(A=a, D=1.0) for a in (0.8, 1.0)]
    seeds = range(4)

    def per_model(truth):
        c = []
        for s in seeds:
            sim = simulate(truth, 21, seed=s)
            c.append(measured_cost(sim.x, KalmanFilter(m).filter(sim.y)))
        return np.mean(c)
    res = expected_cost(lambda: KalmanFilter(m), ModelSet(truths, [0.25, 0.75]), 20, seeds)
    ref = 0.25 * per_model(truths[0]) + 0.75 * per_model(truths[1])
    assert res.mean == pytest.approx(ref, rel=1e-12)
