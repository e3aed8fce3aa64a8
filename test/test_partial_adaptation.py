"""Issue 13 item 5: the adaptive estimator on partial steps (some rows of y_k missing).

The stated rule (README: Steps; rs_estimator.estimation, rule 1): a partial step is, for the
estimator, a step without measurement update -- neither the A regression (no pair across it)
nor the C regression takes it. Pinned here against a reference written in the test: the
independent missing-data Kalman loop of conftest for x̂_k, and the plug-in regression of
(3.3)-(3.5) summed by hand over the complete steps only. With a sensor at 1 in 10 no two
consecutive steps are complete, so Â never moves from the initial A; Ĉ is the regression
over the complete steps (1 in 10).

What it costs, measured by bench/partial_adaptation.py (20 seeds x 2000 steps, position
every step, velocity every 10th, KF driver, forgetting 1; README gives the numbers): Â
stays at the nominal A (error 0.0200 for a plant decay of 0.98 against the nominal 1.0;
0.0050 if every pair of consecutive
measurement-updated steps were used, 0.0049 with every step complete); Ĉ's position row
0.0248 against 0.0080 from a per-row regression over every step with the row.
"""

import numpy as np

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


def test_partial_steps_leave_both_regressions_untouched():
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
    # no pair of consecutive complete steps: the A regression never gets a term
    np.testing.assert_array_equal(est.A_hat, m.A)
    # the same estimator with every step complete does move Â (the rule, not the data)
    full = Pipeline(load_config(dict(PARAMS, **{'measurements.vel.divisor': 1})))
    for k in range(T):
        t = T0_NS + k * DT_NS
        full.on_measurement('/pos', stamped_vector(t, Y[k, 0]))
        e = full.on_measurement('/vel', stamped_vector(t, 0.0, Y[k, 1]))[-1]
    assert not np.array_equal(e.A_hat, m.A)
