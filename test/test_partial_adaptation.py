"""Issue 13 item 5: the adaptive estimator on partial steps (some rows of y_k missing).

The stated rule (README: Steps; rs_estimator.estimation, rule 1): a partial step is measurement
updated, so the A regression takes its pair (x̂_k-1, x̂_k); the C regression takes only the
complete steps (its sums T̂, Ô^C are over steps with every row of y_k). Pinned here against a
reference written in the test: the independent missing-data Kalman loop of conftest for x̂_k,
and the plug-in regressions of (3.3)-(3.5) summed by hand.

What the rule buys, measured by bench/partial_adaptation.py (20 seeds x 2000 steps, position
every step, velocity every 10th, KF driver, forgetting 1; README gives the numbers): when
partial steps were skipped, Â never moved from the nominal A (error 0.0200 for a plant decay
of 0.98 against the nominal 1.0); with their pairs 0.0050, against 0.0049 with every step
complete. Ĉ's position row stays a regression over the complete steps (0.0248, against 0.0080
for a per-row regression over every step with the row: not implemented).
"""

import numpy as np
import pytest

from conftest import missing_data_filter, stamped_vector
from rs_estimator.config import load_config
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate

DT_NS = 10_000_000
T0_NS = 3 * 10 ** 9
T = 600
PARAMS = {
    'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.2],
    'filter.mode': 'kf', 'filter.P0': [1.0, 0.0, 0.0, 1.0],
    'measurements.names': ['pos', 'vel'],
    'measurements.pos.topic': '/pos', 'measurements.pos.fields': ['vector.x'],
    'measurements.vel.topic': '/vel', 'measurements.vel.fields': ['vector.y'],
    'measurements.vel.divisor': 10,
    'adaptation.enabled': True, 'adaptation.driver': 'kf', 'adaptation.estimate': 'both',
    'adaptation.statistics': 'plugin', 'adaptation.forgetting': 1.0, 'adaptation.warmup': 5,
}


def test_partial_steps_feed_the_A_pairs_and_not_the_C_regression():
    cfg = load_config(PARAMS)
    m = cfg.model
    Y = simulate(m, T, seed=3).y
    pipe = Pipeline(cfg)
    samples = []
    for k in range(T):
        t = T0_NS + k * DT_NS
        est = pipe.on_measurement('/pos', stamped_vector(t, Y[k, 0]))[-1]
        if k % 10 == 0:
            est = pipe.on_measurement('/vel', stamped_vector(t, 0.0, Y[k, 1]))[-1]
            samples.append(((0, 1), Y[k]))
        else:
            samples.append(((0,), Y[k, :1]))
    X, _ = missing_data_filter(m.A, m.BBt, m.C, m.DDt, cfg.filter.x0, cfg.filter.P0,
                               samples)
    np.testing.assert_allclose(est.x, X[-1], rtol=1e-9, atol=1e-12)
    complete = np.arange(0, T, 10)
    Xc, Yc = X[complete], Y[complete]
    C_ref = (Yc.T @ Xc) @ np.linalg.inv(Xc.T @ Xc)     # (3.5) over the complete steps
    np.testing.assert_allclose(est.C_hat, C_ref, rtol=1e-8, atol=1e-10)
    # every step is measurement updated (position every step): a pair at every k >= 1
    A_ref = (X[1:].T @ X[:-1]) @ np.linalg.inv(X[:-1].T @ X[:-1])     # (3.3)-(3.4)
    np.testing.assert_allclose(est.A_hat, A_ref, rtol=1e-8, atol=1e-10)
    assert not np.allclose(est.A_hat, m.A, rtol=0, atol=1e-6)


@pytest.mark.parametrize('statistics', ['covariance', 'exact'])
def test_partial_steps_feed_the_A_pairs_with_every_statistics(statistics):
    """The same rule with the covariance and exact statistics: Â learns on partial steps
    (it stayed at the nominal A when they were skipped), without an adaptation error, and
    lands near the plug-in Â of the same states (the three differ by the covariance terms)."""
    cfg = load_config(dict(PARAMS, **{'adaptation.statistics': statistics}))
    plug = Pipeline(load_config(PARAMS))
    pipe = Pipeline(cfg)
    Y = simulate(cfg.model, T, seed=3).y
    for k in range(T):
        t = T0_NS + k * DT_NS
        for p in (pipe, plug):
            est = p.on_measurement('/pos', stamped_vector(t, Y[k, 0]))[-1]
            if k % 10 == 0:
                est = p.on_measurement('/vel', stamped_vector(t, 0.0, Y[k, 1]))[-1]
    assert pipe.diagnostics()['adaptation_ready'] and not pipe._adaptation_error
    A_hat = pipe._loop.estimator.A_hat
    assert not np.allclose(A_hat, cfg.model.A, rtol=0, atol=1e-6)
    np.testing.assert_allclose(A_hat, est.A_hat, rtol=0, atol=0.05)
