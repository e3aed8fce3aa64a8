"""Hazards inside the filter loop, through the Pipeline API: measurement gating, the divergence
watch (windowed NIS against chi-square bounds, fallback RS -> KF or reset), and θ near the
existence bound of Theorem 1 on a changing (adapted) model.

References are independent of the pipeline: scipy's chi-square quantiles, the core filters
stepped by hand (an update skipped = ``step(None)``), and the state before an event.
"""

import re
from types import SimpleNamespace as NS

import numpy as np
import pytest
from scipy import stats

from rs_estimator.config import ConfigError, load_config
from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter
from rs_estimator.filters import (ExistenceError, FilterState, KalmanFilter,
                                  RiskSensitiveFilter, existence_bound)
from rs_estimator.model import LinearGaussianModel
from rs_estimator.pipeline import Pipeline, chi2_ppf
from rs_estimator.plant import simulate

# The pipeline's filters switch to their fixed steady gain (rs_estimator.fast) once the
# Riccati converges: equal to the reference step to ~1e-13.
FAST = dict(rtol=1e-12, atol=1e-12)

SEC = 1_000_000_000
DT = 10_000_000
MODEL = LinearGaussianModel(A=0.9, B=1.0, C=1.0, D=0.5)

BASE = {
    'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [0.5],
    'filter.mode': 'kf', 'filter.theta': 0.0,
    'measurements.names': ['y'], 'measurements.y.topic': '/y',
    'measurements.y.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.y.fields': ['vector.x'],
}


def config(**over):
    values = dict(BASE)
    values.update({k.replace('__', '.'): v for k, v in over.items()})
    return load_config(values)


def msg(k, x):
    t = SEC + k * DT
    return NS(header=NS(stamp=NS(sec=t // SEC, nanosec=t % SEC)), vector=NS(x=float(x)))


def run(p, Y, k0=0):
    out = []
    for k, y in enumerate(np.ravel(Y)):
        out += p.on_measurement('/y', msg(k0 + k, y))
    return out


# -- the chi-square quantiles the gate and the watch use ------------------------------------

@pytest.mark.parametrize('p', [0.5, 0.9, 0.99, 0.9999, 1 - 1e-9])
@pytest.mark.parametrize('dof', [1, 2, 3, 6, 100, 600])
def test_chi2_quantile_matches_scipy(p, dof):
    # Near p = 1 the CDF is known only to ~1e-16 absolute, i.e. 1e-7 relative in 1 - p.
    assert chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-7)


# -- gating ----------------------------------------------------

def test_gate_skips_the_update_of_an_outlier_and_counts_it():
    cfg = config(gating__enabled=True, gating__probability=0.999)
    p = Pipeline(cfg)
    Y = simulate(MODEL, 60, seed=3).y[:, 0]
    Y_bad = Y.copy()
    Y_bad[30] = 50.0                                    # NIS ~ 1e4 >> χ²_1(0.999) = 10.8
    ests = run(p, Y_bad)
    assert len(ests) == 60 and ests[30].gated and ests[30].nis is None
    assert sum(e.gated for e in ests) == 1
    d = p.diagnostics()
    assert d['rejected.gated'] == 1 and 'gated' in d['last_rejection']
    assert '10.8276' in d['last_rejection']             # the documented quantile
    # Reference: the core KF with a predict-only step at k = 30.
    kf = KalmanFilter(cfg.model, x0=cfg.filter.x0, P0=cfg.filter.P0)
    ref = [kf.step(None if k == 30 else y).copy() for k, y in enumerate(Y)]
    np.testing.assert_allclose(np.array([e.x for e in ests]), np.array(ref), **FAST)


def test_without_the_gate_the_outlier_drags_the_estimate():
    """The same data with gating off: the outlier is used (the gate is what protects)."""
    p = Pipeline(config())
    Y = simulate(MODEL, 60, seed=3).y[:, 0]
    Y[30] = 50.0
    ests = run(p, Y)
    assert not any(e.gated for e in ests) and ests[30].x[0] > 20.0
    assert p.rejected_total == 0


@pytest.mark.parametrize('mode, theta', [('kf', 0.0), ('rs', 0.5)])
def test_gate_boundary_is_the_quantile(mode, theta):
    """A measurement with NIS just under the χ² quantile passes, just over is gated."""
    prob = 0.99
    gate = stats.chi2.ppf(prob, 1)
    for factor, gated in ((1 - 1e-6, False), (1 + 1e-6, True)):
        p = Pipeline(config(filter__mode=mode, filter__theta=theta, gating__enabled=True,
                            gating__probability=prob))
        run(p, simulate(MODEL, 20, seed=1).y)
        f = p.filter
        x_prior = MODEL.A @ f.x
        S = MODEL.C @ f.prediction_cov() @ MODEL.C.T + MODEL.DDt
        y = (MODEL.C @ x_prior).item() + np.sqrt(factor * gate * S[0, 0])
        est = p.on_measurement('/y', msg(20, y))[0]
        assert est.gated is gated
        if not gated:
            assert est.nis == pytest.approx(factor * gate, rel=1e-9)
        assert p.rejected.get('gated', 0) == int(gated)


def test_gated_steps_keep_the_accounting():
    p = Pipeline(config(gating__enabled=True, gating__probability=0.9))
    ests = run(p, simulate(MODEL, 300, seed=5).y)
    d = p.diagnostics()
    gated = sum(e.gated for e in ests)
    assert gated == d['rejected.gated'] > 0
    # About 10% of consistent measurements fall outside the 0.9 quantile.
    assert 0.04 < gated / 300 < 0.2
    assert d['steps'] - gated + d['rejected_total'] == d['received']


# -- divergence watch ----------------------------------------------------

def inconsistent_data(T, seed=7):
    """The plant's measurement noise is 6x the model's: NIS ~ 36x its expectation."""
    return simulate(LinearGaussianModel(A=0.9, B=1.0, C=1.0, D=3.0), T, seed=seed).y


def test_windowed_nis_bounds_are_the_chi_square_quantiles():
    W, prob = 25, 0.99
    p = Pipeline(config(consistency__window=W, consistency__probability=prob))
    lo, hi = p.diagnostics()['nis_window_bounds']
    assert lo == pytest.approx(stats.chi2.ppf(0.005, W) / W, rel=1e-9)
    assert hi == pytest.approx(stats.chi2.ppf(0.995, W) / W, rel=1e-9)


def test_consistent_filter_stays_ok():
    p = Pipeline(config(consistency__window=50))
    states = []
    for k, y in enumerate(simulate(MODEL, 3000, seed=11).y[:, 0]):
        p.on_measurement('/y', msg(k, y))
        states.append(p.diagnostics()['consistency'])
    full = states[49:]
    assert full.count('high') / len(full) < 0.03
    assert full[-1] != 'high' and p.diagnostics()['level'] == 'OK'


def test_inconsistent_filter_is_reported_warn():
    p = Pipeline(config(filter__mode='rs', filter__theta=0.2, consistency__window=20))
    run(p, inconsistent_data(19))
    assert p.diagnostics()['consistency'] == 'filling'
    run(p, inconsistent_data(30, seed=8), k0=19)
    d = p.diagnostics()
    assert d['consistency'] == 'high' and d['level'] == 'WARN'
    assert 'NIS above its bound' in d['message']
    assert d['nis_window_mean'] > d['nis_window_bounds'][1]
    assert p.mode == 'rs' and d['consistency_actions'] == 0      # action 'none': report only


def test_underconfident_filter_is_low():
    p = Pipeline(config(model__D=[3.0], consistency__window=30))
    run(p, simulate(MODEL, 100, seed=2).y)
    assert p.diagnostics()['consistency'] == 'low'


def test_fallback_to_kf_at_the_first_full_window():
    p = Pipeline(config(filter__mode='rs', filter__theta=0.2, consistency__window=20,
                        consistency__action='fallback_kf'))
    Y = inconsistent_data(40)
    modes, xs = [], []
    for k, y in enumerate(Y[:, 0]):
        p.on_measurement('/y', msg(k, y))
        modes.append(p.mode)
        xs.append(p.filter.x.copy())
    switch = modes.index('kf')
    assert switch == 19                                   # the first full window
    assert all(m == 'kf' for m in modes[switch:])
    d = p.diagnostics()
    assert d['consistency_actions'] >= 1 and d['last_event'].startswith('fallback_kf')
    assert np.all(np.isfinite(xs[-1]))


def test_fallback_state_continuity_against_a_hand_switch():
    """After the fallback the pipeline's KF equals a core KF seeded (FilterState) with a core
    RS filter's x̂_k, Σ_k at the switch and stepped on the same measurements."""
    cfg = config(filter__mode='rs', filter__theta=0.2, consistency__window=20,
                 consistency__action='fallback_kf')
    p = Pipeline(cfg)
    Y = inconsistent_data(60)[:, 0]
    run(p, Y[:20])
    assert p.mode == 'kf'
    rs = RiskSensitiveFilter(cfg.model, theta=0.2, Q=cfg.filter.Q, x0=cfg.filter.x0,
                             R0=cfg.filter.P0)
    for y in Y[:20]:
        rs.step(y)
    s = rs.state
    np.testing.assert_array_equal(p.filter.x, s.x)
    np.testing.assert_array_equal(p.filter.P, s.P)
    kf = KalmanFilter(cfg.model)
    kf.state = FilterState(**{**s.__dict__, 'P_prop': s.P, 'z': cfg.model.A @ s.x})
    ests = run(p, Y[20:], k0=20)
    ref = [kf.step(y).copy() for y in Y[20:]]
    np.testing.assert_allclose(np.array([e.x for e in ests]), np.array(ref), **FAST)


def test_consistency_reset_action():
    p = Pipeline(config(consistency__window=20, consistency__action='reset'))
    run(p, inconsistent_data(25))
    d = p.diagnostics()
    assert d['resets'] >= 1 and d['last_reset_reason'].startswith('consistency')
    assert p.filter.k < 25


def test_action_is_a_run_time_parameter():
    p = Pipeline(config(consistency__window=20))
    run(p, inconsistent_data(20))
    assert p.mode == 'kf' and p.diagnostics()['resets'] == 0
    p.apply({'consistency.action': 'reset'})
    run(p, inconsistent_data(20, seed=9), k0=20)
    assert p.diagnostics()['resets'] >= 1


def test_persistent_inconsistency_is_error():
    p = Pipeline(config(consistency__window=20))
    run(p, inconsistent_data(80))
    assert p.diagnostics()['level'] == 'ERROR'


# -- θ near the existence bound ----------------------------------------------------

def adapted_config(theta, **over):
    return config(filter__mode='rs', filter__theta=theta, model__A=[0.5],
                  adaptation__enabled=True, adaptation__feedback=True,
                  adaptation__warmup=5, adaptation__forgetting=0.99, **over)


@pytest.fixture(scope='module')
def adapted_run():
    """The plant's A is 0.99; the filter starts from 0.5 with θ between the two models'
    bounds, and the estimator feeds Â back after 5 steps. (Short: with feedback on, every step
    runs the existence-bound bisection, about 0.25 s here; see docs/HAZARDS.md.)"""
    b_start = existence_bound(LinearGaussianModel(0.5, 1.0, 1.0, 0.5), Q=np.eye(1),
                              R0=np.eye(1))
    b_true = existence_bound(LinearGaussianModel(0.99, 1.0, 1.0, 0.5), Q=np.eye(1),
                             R0=np.eye(1))
    assert b_true < b_start
    theta = 0.5 * (b_start + b_true)
    p = Pipeline(adapted_config(theta, consistency__window=1000))
    with np.errstate(all='ignore'):
        ests = run(p, simulate(LinearGaussianModel(0.99, 1.0, 1.0, 0.5), 14, seed=1).y)
    return p, ests, theta, b_true


def test_adapted_model_never_violates_theorem_1(adapted_run):
    """Every step keeps the existence condition with the user's θ: an adapted model under
    which θ would be inadmissible is refused, and a step that fails under a fed-back model
    is redone under the user's model (rule 2 of rs_estimator.estimation)."""
    p, ests, theta, _ = adapted_run
    assert min(e.existence_margin for e in ests) > 0.0
    assert all(e.theta == theta for e in ests)
    d = p.diagnostics()
    assert d['feedback_rejected'] >= 1 and d['model_reverted'] >= 1
    assert d['theta_clamped'] == 0
    assert np.all(np.isfinite(p.filter.x)) and np.all(np.isfinite(p.filter.P))


def test_a_model_changed_under_theta_reverts_to_the_users_model():
    """A model changed on the filter object (no admissibility check) makes the next step
    violate Theorem 1: the step is redone under the user's model, θ stays."""
    theta = 4.2            # admissible for A = 0.5 (bound 4.25), not for A = 3
    p = Pipeline(config(filter__mode='rs', filter__theta=theta, model__A=[0.5]))
    run(p, simulate(MODEL, 30, seed=4).y)
    user_model = p.model
    worse = LinearGaussianModel(A=3.0, B=3.0, C=1.0, D=0.5)
    before = p.filter.state
    p.filter.set_model(worse)
    probe = RiskSensitiveFilter(worse, theta=theta, Q=p.Q)
    probe.state = before
    with pytest.raises(ExistenceError):              # the unprotected step fails
        probe.step(0.1)
    est = p.on_measurement('/y', msg(30, 0.1))[0]
    ref = RiskSensitiveFilter(user_model, theta=theta, Q=p.Q)
    ref.state = before
    np.testing.assert_allclose(est.x, ref.step(0.1), **FAST)
    d = p.diagnostics()
    assert d['model_reverted'] == 1 and d['theta_clamped'] == 0
    assert 'model_reverted' in d['last_event'] and p.filter.model is user_model
    assert est.theta == theta and est.existence_margin > 0.0


def test_last_resort_theta_fails_under_the_users_model_is_clamped_and_warned():
    """The last resort of rule 2: θ fails Theorem 1 under the user's own model (here from a
    state whose propagated covariance is large): θ is lowered to 0.9 of that step's bound,
    WARN."""
    theta = 4.2
    p = Pipeline(config(filter__mode='rs', filter__theta=theta, model__A=[0.5]))
    run(p, simulate(MODEL, 30, seed=4).y)
    s = p.filter.state
    # Σ with Σ^-1 - θQ = 1/100: the propagated covariance (Σ^-1 - θQ)^-1 is 100.
    p.filter.state = FilterState(**{**s.__dict__, 'P': np.array([[1.0 / (theta + 0.01)]]),
                                    'P_prop': np.array([[100.0]])})
    probe = RiskSensitiveFilter(p.model, theta=theta, Q=p.Q)
    probe.state = p.filter.state
    with pytest.raises(ExistenceError) as info:
        probe.step(0.1)
    est = p.on_measurement('/y', msg(30, 0.1))[0]
    d = p.diagnostics()
    assert d['theta_clamped'] == 1 and d['model_reverted'] == 0 and d['level'] == 'WARN'
    assert 'clamped' in d['last_event'] and 'theta is clamped' in d['message']
    assert est.theta == pytest.approx(0.9 * info.value.max_theta, rel=1e-12)
    assert est.existence_margin > 0.0 and np.all(np.isfinite(est.x))
    # then the user's θ again, at the first measurement-updated step whose Σ_k admits it
    # (a filter run beside it at the clamped θ, tried with θ after every step)
    ref = RiskSensitiveFilter(p.model, theta=est.theta, Q=p.Q)
    ref.state = p.filter.state
    Y = simulate(MODEL, 40, seed=5).y[:, 0]
    for k, y in enumerate(Y):
        ref.step(y)
        trial = RiskSensitiveFilter(p.model, theta=ref.theta, Q=p.Q)
        trial.state = ref.state
        try:
            trial.set_risk(theta)
            restored_at = k
            break
        except ExistenceError:
            pass
    else:
        pytest.fail('the reference never admits θ again: the test needs that step')
    for k, y in enumerate(Y[:restored_at + 1]):
        est = p.on_measurement('/y', msg(31 + k, y))[0]
        assert est.theta == (theta if k == restored_at else pytest.approx(
            0.9 * info.value.max_theta, rel=1e-12)), k
    np.testing.assert_allclose(est.x, ref.x, rtol=1e-12, atol=1e-12)
    d = p.diagnostics()
    assert d['theta_restored'] == 1 and d['last_event'].startswith('theta_restored')
    assert d['level'] == 'OK', d['message']


def test_theta_near_the_bound_on_the_adapted_model_is_kept_and_the_feedback_refused():
    """Rule 2 in the node and in the library on the same data: the same Â and the same model
    in the filter at every step, the same refusals, θ unchanged; at the step where θ fails
    under the user's model itself, the library raises and the node clamps θ (last resort)."""
    assumed = LinearGaussianModel(0.5, 1.0, 1.0, 0.5)
    b_start = existence_bound(assumed, Q=np.eye(1), R0=np.eye(1))
    b_true = existence_bound(LinearGaussianModel(0.99, 1.0, 1.0, 0.5), Q=np.eye(1),
                             R0=np.eye(1))
    theta = 0.5 * (b_start + b_true)
    cfg = adapted_config(theta, consistency__window=1000)
    p = Pipeline(cfg)
    af = AdaptiveFilter(RiskSensitiveFilter(cfg.model, theta=theta, x0=cfg.filter.x0,
                                            R0=cfg.filter.P0),
                        AdaptiveEstimator(cfg.model, estimate='A', forgetting=0.99, warmup=5),
                        feedback=True)
    Y = simulate(LinearGaussianModel(0.99, 1.0, 1.0, 0.5), 40, seed=1).y[:, 0]
    refused = reverted = 0
    for k, y in enumerate(Y):
        try:
            af.step(np.array([y]))
        except ExistenceError as exc:
            last_resort = (k, exc.max_theta)
            break
        est = p.on_measurement('/y', msg(k, y))[0]
        refused += 'feedback skipped' in af.last_reason
        reverted += 'reverted to the initial model' in af.last_reason
        np.testing.assert_allclose(est.A_hat, af.estimator.A_hat, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(p.model.A, af.filter.model.A, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(est.x, af.filter.x, **FAST)
        assert est.theta == theta
        d = p.diagnostics()
        assert (d['feedback_rejected'], d['model_reverted']) == (refused, reverted)
        assert (d['level'] == 'WARN') == ('feedback skipped' in af.last_reason)
    assert refused >= 2 and reverted >= 1
    k, bound = last_resort
    est = p.on_measurement('/y', msg(k, Y[k]))[0]
    assert est.theta == pytest.approx(0.9 * bound, rel=1e-9)
    assert p.diagnostics()['theta_clamped'] == 1


@pytest.mark.parametrize('mode, theta, over', [
    ('kf', 0.0, {}),
    ('rs', 0.5, dict(adaptation__feedback=True, adaptation__statistics='covariance',
                     adaptation__estimate='both', adaptation__forgetting=0.995)),
])
def test_gating_and_adaptation_node_equals_library(mode, theta, over):
    """A gated outlier is a step without measurement update for the estimator too (rule 1):
    the node's Â equals AdaptiveFilter's with None at that step, to 1e-12, with the same
    number of (x̂_k-1, x̂_k) pairs (KF-driven; RS-driven with feedback of Â and Ĉ)."""
    cfg = config(filter__mode=mode, filter__theta=theta, gating__enabled=True,
                 gating__probability=0.999, adaptation__enabled=True, adaptation__driver=mode,
                 adaptation__warmup=10, model__A=[0.8], **over)
    ac = cfg.adaptation
    p = Pipeline(cfg)
    Y = simulate(MODEL, 200, seed=3).y[:, 0]
    Y[30] = 50.0                                    # NIS ~ 1e4 >> χ²_1(0.999) = 10.8
    ests = run(p, Y)
    assert [k for k, e in enumerate(ests) if e.gated] == [30]
    filt = KalmanFilter(cfg.model, x0=cfg.filter.x0, P0=cfg.filter.P0) if mode == 'kf' else \
        RiskSensitiveFilter(cfg.model, theta=theta, Q=cfg.filter.Q, x0=cfg.filter.x0,
                            R0=cfg.filter.P0)
    af = AdaptiveFilter(filt, AdaptiveEstimator(cfg.model, estimate=ac.estimate,
                                                statistics=ac.statistics,
                                                forgetting=ac.forgetting, warmup=10),
                        feedback=ac.feedback)
    for k, y in enumerate(Y):
        af.step(None if k == 30 else np.array([y]))
        np.testing.assert_allclose(ests[k].A_hat, af.estimator.A_hat, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ests[k].C_hat, af.estimator.C_hat, rtol=1e-12, atol=1e-12)
    assert p.estimator.pairs == af.estimator.pairs == 197
    if ac.feedback:                                  # the loop was closed, in both
        assert p.model.A[0, 0] != 0.8
        np.testing.assert_allclose(p.model.A, af.filter.model.A, rtol=1e-12)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_prediction_stays_finite_for_every_admissible_theta():
    model = LinearGaussianModel(A=0.9, B=1.0, C=1.0, D=0.5)
    bound = existence_bound(model, Q=np.eye(1), R0=np.eye(1))
    p = Pipeline(config(filter__mode='rs', filter__theta=0.95 * bound))
    ests = run(p, simulate(model, 500, seed=1).y)
    assert all(np.all(np.isfinite(e.x)) for e in ests)
    assert all(np.all(np.isfinite(e.x_pred)) for e in ests)


def test_feedback_check_does_not_bisect_every_step(monkeypatch):
    """Counts the bisections (the real one is replaced by a counter, so this is quick)."""
    import rs_estimator.config as config_module
    calls = []

    def counting_bound(model, Q=None, R0=None, **kw):
        calls.append(1)
        return np.inf

    cfg = config(filter__mode='rs', filter__theta=0.5, adaptation__enabled=True,
                 adaptation__feedback=True, adaptation__warmup=5)
    monkeypatch.setattr(config_module, 'existence_bound', counting_bound)
    p = Pipeline(cfg)
    run(p, simulate(MODEL, 30, seed=2).y)
    assert p.diagnostics()['feedback_rejected'] == 0
    assert len(calls) <= 1, f'{len(calls)} bisections in 30 steps'


# -- one θ bound ----------------------------------------------------

def _quoted_bound(p, theta):
    with pytest.raises(ConfigError) as info:
        p.set_theta(theta)
    m = re.search(r'largest admissible θ is ([-+.e0-9]+)$', str(info.value))
    assert m and 'along (2.15)' in str(info.value), str(info.value)
    return float(m.group(1))


def _survives(model, state, theta, steps=3000):
    """Brute force, independent of the bound's search: the reference RS filter from
    ``state`` at ``theta`` for ``steps`` steps (the Riccati does not depend on y)."""
    rs = RiskSensitiveFilter(model, theta=0.0, Q=np.eye(1))
    if state is not None:
        rs.state = FilterState(**{**state.__dict__, 'P_prop': state.P})
    try:
        rs.set_risk(theta)
        for _ in range(steps):
            rs.step(0.0)
    except ExistenceError:
        return False
    return True


@pytest.mark.parametrize('mode, steps, gate_last', [('rs', 0, False), ('rs', 3, False),
                                                    ('rs', 200, False), ('kf', 20, False),
                                                    ('rs', 40, True)])
def test_one_theta_bound_quoted_reported_and_applied(mode, steps, gate_last):
    """θ = 10, 51, 21 are rejected quoting one bound b, the one diagnostics report as
    max_theta; b (1 - 1e-3) is accepted and b (1 + 1e-3) rejected, from several states
    (the prior, the Riccati transient, the steady state, KF mode, after a gated step). The
    brute-force run of the reference filter from the same state agrees on both sides."""
    A = LinearGaussianModel(A=0.99, B=1.0, C=1.0, D=0.5)   # the true bound is well below 10
    p = Pipeline(config(filter__mode=mode, filter__theta=0.5 if mode == 'rs' else 0.0,
                        model__A=[0.99], gating__enabled=gate_last,
                        gating__probability=0.999))
    Y = simulate(A, max(steps, 1), seed=6).y[:steps, 0]
    if gate_last:
        Y[-1] = 100.0
    ests = run(p, Y)
    assert not gate_last or ests[-1].gated
    state = p.filter.state if steps else None
    bounds = [_quoted_bound(p, theta) for theta in (10.0, 51.0, 21.0)]
    b = bounds[0]
    assert bounds == [b, b, b] and b < 10.0
    d = p.diagnostics()
    assert f'{d["max_theta"]:.6g}' == f'{b:.6g}' and d['max_theta_k'] == steps - 1
    if mode == 'rs' and steps:
        assert d['max_theta_step'] >= d['max_theta']    # the one-step bound, named so
    assert _survives(p.model, state, b * (1 - 1e-3))
    assert not _survives(p.model, state, b * (1 + 1e-3))
    assert _quoted_bound(p, b * (1 + 1e-3)) == b
    p.set_theta(b * (1 - 1e-3))
    assert p.theta == b * (1 - 1e-3)
    assert _quoted_bound(p, b * (1 + 1e-3)) == b
    if mode == 'rs' and steps:
        est = p.on_measurement('/y', msg(steps, 0.0))[0]
        assert est.existence_margin > 0.0 and p.diagnostics()['theta_clamped'] == 0


def test_theta_bound_is_computed_once_per_state(monkeypatch):
    """Diagnostics run once a second and must not block the node for the search (up to ~2 s):
    they report the bound from the table when the state's inputs are in it (in the steady
    state, always), else the latest value with its step while one worker thread computes the
    current one, at most every refresh_s; another pipeline on the same configuration finds
    it computed; a parameter set computes it for the current state."""
    import rs_estimator.tuning as tuning
    calls = []
    real = tuning.existence_bound

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(tuning, 'existence_bound', counting)
    monkeypatch.setattr(tuning, '_BOUNDS', type(tuning._BOUNDS)())
    p = Pipeline(config(filter__mode='rs', filter__theta=0.5))
    run(p, simulate(MODEL, 400, seed=2).y)
    assert p.filter.steady
    assert p.diagnostics()['max_theta'] is None          # computing, not waited for
    assert p.theta_bound.wait(60)
    for _ in range(5):
        d = p.diagnostics()
    run(p, simulate(MODEL, 50, seed=3).y, k0=400)
    for _ in range(5):
        d = p.diagnostics()
    assert len(calls) == 1 and d['max_theta_k'] == 449
    assert d['max_theta'] == p.max_theta()               # the synchronous value, the same

    q = Pipeline(config(filter__mode='rs', filter__theta=0.5))
    q.diagnostics()
    assert q.theta_bound.wait(60) and len(calls) == 2    # the prior's bound
    run(q, simulate(MODEL, 3, seed=4).y)
    d = q.diagnostics()                                  # a transient: refresh_s not over
    assert q.theta_bound.wait(60) and len(calls) == 2 and d['max_theta_k'] == -1
    q.theta_bound.refresh_s = 0.0
    q.diagnostics()
    assert q.theta_bound.wait(60) and len(calls) == 3
    assert q.diagnostics()['max_theta_k'] == 2
    assert Pipeline(config(filter__mode='rs', filter__theta=0.5)).max_theta() == \
        pytest.approx(existence_bound(MODEL, Q=np.eye(1), R0=np.eye(1)))
    assert len(calls) == 3                               # from the table
