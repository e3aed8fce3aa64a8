"""The pipeline against the core filters: same numbers on the same data, and every rejection,
reset and run-time change leaves the state as the reference says it must be."""

import math
from types import SimpleNamespace as NS

import numpy as np
import pytest
from scipy import stats

from rs_estimator.config import ConfigError, load_config
from rs_estimator.estimation import AdaptiveEstimator, filter_step_terms
from rs_estimator.filters import FilterState, KalmanFilter, RiskSensitiveFilter, batch_filter
from rs_estimator.pipeline import Pipeline, chi2_ppf
from rs_estimator.plant import simulate

# The pipeline steps each filter through rs_estimator.fast.FastStepper: the reference step
# until the Riccati converges, then its fixed gain, equal to the reference to ~1e-13.
FAST = dict(rtol=1e-12, atol=1e-12)

DT_NS = 10_000_000
T0_NS = 5 * 10 ** 9
Q = np.diag([1.0, 0.1])

BASE = {
    'model.dt': 0.01, 'model.A': [1.0, 0.1, 0.0, 0.95], 'model.B': [0.1, 0.0, 0.0, 0.2],
    'model.C': [1.0, 0.0], 'model.D': [0.5], 'model.G': [0.005, 0.1],
    'filter.Q': [1.0, 0.0, 0.0, 0.1],
    'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'],
}


def vec_msg(stamp_ns, *values):
    v = list(values) + [0.0] * (3 - len(values))
    return NS(header=NS(stamp=NS(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)),
              vector=NS(x=v[0], y=v[1], z=v[2]))


def make(**changes):
    params = dict(BASE)
    params.update({k.replace('__', '.'): v for k, v in changes.items()})
    cfg = load_config(params)
    return cfg, Pipeline(cfg)


def feed(pipe, Y, U=None, k0=0, control_topic='/u'):
    out = []
    for k, y in enumerate(Y):
        stamp = T0_NS + (k0 + k) * DT_NS
        out += pipe.on_measurement('/pos', vec_msg(stamp, float(y[0])))
        if U is not None:
            pipe.on_control(control_topic, vec_msg(stamp, float(U[k][0])))
    return out


@pytest.fixture
def data():
    cfg, _ = make()
    U = np.sin(np.arange(200) / 10.0).reshape(-1, 1)
    sim = simulate(cfg.model, 200, seed=3, U=U)
    return cfg.model, sim.y, U


@pytest.mark.parametrize('mode, theta', [('kf', 0.0), ('rs', 0.0), ('rs', 0.8)])
def test_equals_batch_filter_with_known_input(data, mode, theta):
    model, Y, U = data
    _, pipe = make(filter__mode=mode, filter__theta=theta, control__topic='/u',
                   control__timeout=0.0)
    ests = feed(pipe, Y, U)
    assert [e.stamp_ns for e in ests] == [T0_NS + k * DT_NS for k in range(len(Y))]
    assert [e.k for e in ests] == list(range(len(Y)))
    X = np.array([e.x for e in ests])
    ref = batch_filter(model.A, model.BBt, model.C, model.DDt, Y, theta=theta, Q=Q,
                       x0=np.zeros(2), P0=np.eye(2), G=model.G, U=U)
    np.testing.assert_allclose(X, ref, **FAST)
    filt = RiskSensitiveFilter(model, theta=theta, Q=Q) if mode == 'rs' else KalmanFilter(model)
    run = filt.run_steps(Y, U)
    np.testing.assert_allclose(np.array([e.P for e in ests]), run.P, **FAST)
    np.testing.assert_allclose(np.array([e.nis for e in ests]), run.nis, rtol=1e-10, atol=0)
    # x̂_k+1|k with the input known at step k (u_k arrives after y_k: the latest is u_k-1)
    U_known = np.vstack([np.zeros((1, 1)), U[:-1]])
    filt.reset()
    for k in range(len(Y)):
        filt.step(Y[k], None if k == 0 else U[k - 1])
        np.testing.assert_allclose(ests[k].x_pred, filt.prediction(U_known[k]), **FAST)
    assert pipe.diagnostics()['rejected_total'] == 0


def test_stale_control_counts_as_zero(data):
    model, Y, U = data
    _, pipe = make(control__topic='/u', control__timeout=0.015, filter__mode='kf')
    ests = []
    for k in range(20):
        stamp = T0_NS + k * DT_NS
        ests += pipe.on_measurement('/pos', vec_msg(stamp, float(Y[k][0])))
        if k < 10:     # the command stream stops after step 9
            pipe.on_control('/u', vec_msg(stamp, float(U[k][0])))
    U_used = U[:20].copy()
    U_used[10:] = 0.0          # u_10.. never came; u_9 is 20 ms old at step 11 (> 15 ms)
    U_used[9] = U[9]           # step 10 applies u_9, 10 ms old: fresh
    ref = KalmanFilter(model).run_steps(Y[:20], U_used).x
    np.testing.assert_array_equal(np.array([e.x for e in ests]), ref)
    assert pipe.diagnostics()['control_stale'] == 9


def test_two_sensors_update_the_rows_they_have_each_sample_once(data):
    """No held value: a step is updated with the rows of the sensors that have a sample
    for it, jointly when both have one (the second re-runs the step with both rows)."""
    model, Y, _ = data
    cfg, pipe = make(**{'measurements.names': ['pos', 'vel'], 'model.C': [1.0, 0.0, 0.0, 1.0],
                        'model.D': [0.5, 0.0, 0.0, 0.3], 'measurements.vel.topic': '/vel',
                        'measurements.vel.type': 'std_msgs/msg/Float64MultiArray',
                        'measurements.vel.fields': ['data[1]'], 'filter.mode': 'kf'})
    kf = KalmanFilter(cfg.model)
    e0 = pipe.on_measurement('/pos', vec_msg(T0_NS, 1.0))[0]
    assert e0.rows == (0,) and e0.k == 0
    np.testing.assert_array_equal(e0.x, kf.step([1.0], rows=(0,)))
    vel = NS(layout=None, data=[9.0, 0.25])         # unstamped: its receive time
    e0b = pipe.on_measurement('/vel', vel, T0_NS + 1)[0]
    kf.reset()
    np.testing.assert_array_equal(e0b.y, [1.0, 0.25])
    assert e0b.rows is None and e0b.k == 0
    np.testing.assert_array_equal(e0b.x, kf.step([1.0, 0.25]))
    # No new velocity: step 1 has the position row only, never the old velocity again.
    e1 = pipe.on_measurement('/pos', vec_msg(T0_NS + DT_NS, 1.7))[0]
    np.testing.assert_array_equal(e1.x, kf.step([1.7], rows=(0,)))
    assert e1.stamp_ns == T0_NS + DT_NS and e1.rows == (0,)
    d = pipe.diagnostics()
    assert d['used'] == 3 and d['rejected_total'] == 0 and d['late_refiltered'] == 0


@pytest.mark.parametrize('bad, reason', [
    (lambda s: vec_msg(s, math.nan), 'non_finite'),
    (lambda s: vec_msg(s, math.inf), 'non_finite'),
    (lambda s: vec_msg(s, -1e300), 'out_of_range'),
    (lambda s: vec_msg(0, 1.0), 'zero_stamp'),
    (lambda s: vec_msg(s - 2 * DT_NS, 1.0), 'duplicate'),      # step 8 has its sample
    (lambda s: vec_msg(s - DT_NS, 1.0), 'duplicate'),          # a duplicated stamp
    (lambda s: NS(header=NS(stamp=NS(sec=1, nanosec=0)), point=NS(x=1.0)), 'malformed'),
])
def test_bad_input_is_counted_and_skipped(data, bad, reason):
    model, Y, _ = data
    _, pipe = make(filter__mode='rs', filter__theta=0.5)
    feed(pipe, Y[:10])
    state = pipe.filter.state
    assert pipe.on_measurement('/pos', bad(T0_NS + 10 * DT_NS)) == []
    assert pipe.rejected == {reason: 1} and pipe.filter.state is state
    assert pipe.diagnostics()[f'rejected.{reason}'] == 1
    ests = feed(pipe, Y[10:20], k0=10)
    ref = RiskSensitiveFilter(model, theta=0.5, Q=Q).run_steps(Y[:20]).x
    np.testing.assert_array_equal(np.array([e.x for e in ests]), ref[10:])


def test_wrong_length_array_is_rejected():
    _, pipe = make(**{'measurements.pos.type': 'std_msgs/msg/Float64MultiArray',
                      'measurements.pos.fields': ['data'], 'filter.mode': 'kf'})
    assert pipe.on_measurement('/pos', NS(data=[1.0, 2.0]), T0_NS) == []
    assert pipe.on_measurement('/pos', NS(data=[]), T0_NS + 1) == []
    assert pipe.rejected == {'wrong_length': 2}
    assert len(pipe.on_measurement('/pos', NS(data=[1.0]), T0_NS + 2)) == 1
    assert pipe.on_measurement('/other', NS(data=[1.0]), T0_NS + 3) == []
    assert pipe.rejected['unknown_topic'] == 1


def test_time_jump_resets_and_restarts_from_the_prior(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='kf', time__jump_threshold=0.3, time__history=0.1)
    feed(pipe, Y[:50])
    # 0.2 s back is older than the history (too late); a looping bag (back to T0, 0.49 s,
    # beyond the history and the threshold) is a time jump.
    assert pipe.on_measurement('/pos', vec_msg(T0_NS + 49 * DT_NS - 200_000_000, 1.0)) == []
    assert pipe.rejected == {'too_late': 1}
    ests = feed(pipe, Y[:30])
    assert pipe.last_reset_reason.startswith('time_jump: /pos stamp went back 0.49 s')
    assert pipe.diagnostics()['resets'] == 1
    np.testing.assert_array_equal(np.array([e.x for e in ests]), KalmanFilter(model).run_steps(
        Y[:30]).x)
    assert ests[0].k == 0


def test_mode_switch_keeps_the_state(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='kf', filter__theta=0.6)
    feed(pipe, Y[:40])
    pipe.set_mode('rs')
    ests = feed(pipe, Y[40:80], k0=40)
    kf = KalmanFilter(model)
    kf.run_steps(Y[:40]).x
    rs = RiskSensitiveFilter(model, theta=0.6, Q=Q)
    rs.state = FilterState(**{**kf.state.__dict__, 'P_prop': kf.state.P})
    rs.set_risk(0.6)
    np.testing.assert_array_equal(np.array([e.x for e in ests]),
                                  np.array([rs.step(y) for y in Y[40:80]]))
    assert ests[0].k == 40 and ests[0].mode == 'rs'
    pipe.set_mode('kf')
    ests = feed(pipe, Y[80:90], k0=80)
    s = rs.state
    kf.state = FilterState(**{**s.__dict__, 'P_prop': s.P, 'z': model.A @ s.x})
    np.testing.assert_array_equal(np.array([e.x for e in ests]),
                                  np.array([kf.step(y) for y in Y[80:90]]))


def test_inadmissible_theta_is_rejected_with_the_bound_and_changes_nothing(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='rs', filter__theta=0.5)
    feed(pipe, Y[:30])
    state, theta = pipe.filter.state, pipe.theta
    bound = pipe.filter.max_theta_now()
    with pytest.raises(ConfigError) as info:
        pipe.set_theta(2 * bound)
    assert 'largest admissible θ' in str(info.value) and 'filter.theta' in str(info.value)
    assert pipe.filter.state is state and pipe.theta == theta
    with pytest.raises(ConfigError, match='filter.Q'):
        pipe.set_Q(-np.eye(2))
    with pytest.raises(ConfigError, match='dimensions'):
        pipe.apply({'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [1.0, 0.0, 0.0, 1.0]})
    with pytest.raises(ConfigError, match='cannot change at run time'):
        pipe.apply({'filter.x0': [1.0, 2.0]})
    with pytest.raises(ConfigError, match='filter.mode'):
        pipe.set_mode('ukf')
    assert pipe.filter.state is state and pipe.mode == 'rs'
    # An admissible change takes effect from the next step, from the same state.
    pipe.set_theta(0.7)
    ests = feed(pipe, Y[30:40], k0=30)
    rs = RiskSensitiveFilter(model, theta=0.5, Q=Q)
    rs.run_steps(Y[:30]).x
    rs.set_risk(0.7)
    np.testing.assert_array_equal(np.array([e.x for e in ests]),
                                  np.array([rs.step(y) for y in Y[30:40]]))
    # A new model matrix (admissible) is used from the next step on.
    pipe.set_model(A=[[1.0, 0.1], [0.0, 0.9]])
    assert pipe.model.A[1, 1] == 0.9


def test_reset_returns_to_the_prior(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='kf')
    feed(pipe, Y[:20])
    pipe.reset('test')
    assert pipe.filter.k == -1 and pipe.last_reset_reason == 'test'
    ests = feed(pipe, Y[:5], k0=20)
    np.testing.assert_array_equal(np.array([e.x for e in ests]),
                                  KalmanFilter(model).run_steps(Y[:5]).x)


def test_gate_skips_an_outlier_as_a_prediction(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='kf', gating__enabled=True, gating__probability=0.999)
    feed(pipe, Y[:30])
    est = pipe.on_measurement('/pos', vec_msg(T0_NS + 30 * DT_NS, 50.0))[0]
    kf = KalmanFilter(model)
    kf.run_steps(Y[:30]).x
    x_ref = kf.step(None)
    assert est.gated and est.nis is None
    np.testing.assert_array_equal(est.x, x_ref)
    assert pipe.rejected == {'gated': 1}
    assert pipe.diagnostics()['steps'] == 31


def test_windowed_nis_detects_an_overconfident_filter_and_acts():
    cfg, _ = make()
    true = cfg.model.replace(D=[[3.0]])     # the sensor is six times noisier than modelled
    Y = simulate(true, 300, seed=5).y
    _, pipe = make(filter__mode='rs', filter__theta=0.5, consistency__window=50)
    feed(pipe, Y[:60])
    assert pipe.diagnostics()['consistency'] == 'high'
    assert pipe.diagnostics()['level'] == 'WARN'
    _, pipe = make(filter__mode='rs', filter__theta=0.5, consistency__window=50,
                   consistency__action='fallback_kf')
    feed(pipe, Y[:60])
    assert pipe.mode == 'kf' and pipe.last_event.startswith('fallback_kf: consistency')
    _, pipe = make(filter__mode='kf', consistency__window=50, consistency__action='reset')
    feed(pipe, Y[:60])
    assert pipe.last_reset_reason.startswith('consistency: windowed NIS')
    # And a consistent filter stays 'ok' on data from its own model.
    _, pipe = make(filter__mode='kf', consistency__window=100)
    feed(pipe, simulate(cfg.model, 300, seed=5).y)
    assert pipe.diagnostics()['consistency'] == 'ok'


def test_adaptive_estimates_equal_the_estimator_on_the_filter_states(data):
    model, Y, _ = data
    _, pipe = make(filter__mode='kf', adaptation__enabled=True, adaptation__driver='rs',
                   filter__theta=0.5, adaptation__warmup=5, adaptation__estimate='A')
    ests = feed(pipe, Y[:100])
    rs = RiskSensitiveFilter(model, theta=0.5, Q=Q)
    est = AdaptiveEstimator(model, estimate='A', warmup=5)
    x_prev = None
    for k in range(100):
        x = rs.step(Y[k])
        est.update(x_prev, x, Y[k])
        x_prev = x
        np.testing.assert_allclose(ests[k].A_hat, est.A_hat, **FAST)
    assert pipe.diagnostics()['adaptation_ready'] is True
    # The KF is the active filter; the RS filter only drives the estimator.
    np.testing.assert_allclose(ests[-1].x, KalmanFilter(model).run_steps(Y[:100]).x[-1], **FAST)


@pytest.mark.parametrize('p', [0.001, 0.025, 0.5, 0.975, 0.9999, 1 - 1e-9])
@pytest.mark.parametrize('dof', [1, 2, 5, 100, 5000])
def test_chi2_quantile_matches_scipy(p, dof):
    assert chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-10)


def test_unstamped_sensor_before_the_clock_runs_is_rejected():
    _, pipe = make(**{'measurements.pos.type': 'std_msgs/msg/Float64',
                      'measurements.pos.fields': ['data'], 'filter.mode': 'kf'})
    assert pipe.on_measurement('/pos', NS(data=1.0), 0) == []     # sim time, no /clock yet
    assert pipe.rejected == {'zero_stamp': 1}
    assert pipe.on_measurement('/pos', NS(data=1.0), 7)[0].stamp_ns == 7


def test_covariance_statistics_use_the_steps_own_prediction_and_smoother_gain(data):
    """With a known input the cross term of Ĵ needs x̂_k|k-1 = A x̂_k-1 + G u_k-1: the
    estimator's fallback (A x̂_k-1, no input) would be wrong, so the pipeline passes the
    step's own terms (estimation.filter_step_terms)."""
    model, Y, U = data
    _, pipe = make(filter__mode='kf', adaptation__enabled=True, adaptation__driver='kf',
                   adaptation__statistics='covariance', adaptation__warmup=5,
                   adaptation__estimate='A', control__topic='/u', control__timeout=0.0)
    ests = feed(pipe, Y[:100], U)
    kf = KalmanFilter(model)
    est = AdaptiveEstimator(model, estimate='A', statistics='covariance', warmup=5)
    naive = AdaptiveEstimator(model, estimate='A', statistics='covariance', warmup=5)
    for k in range(100):
        prev = kf.state
        kf.step(Y[k], None if k == 0 else U[k - 1])
        s = kf.state
        if k == 0:
            est.update(None, s.x, Y[k], P=s.P)
            naive.update(None, s.x, Y[k], P=s.P)
        else:
            x_pred, L = filter_step_terms(prev, s, model.A)
            est.update(prev.x, s.x, Y[k], P_prev=prev.P, P=s.P, x_pred=x_pred, smoother_gain=L)
            naive.update(prev.x, s.x, Y[k], P_prev=prev.P, P=s.P)
        np.testing.assert_allclose(ests[k].A_hat, est.A_hat, **FAST)
    assert not np.allclose(naive.A_hat, est.A_hat, rtol=0, atol=1e-9)


def test_unstamped_messages_within_one_clock_tick_share_one_step():
    """A std_msgs/Float64 sensor is stamped by its receive time; under use_sim_time two
    messages can arrive before the next /clock message. On the model's grid both belong to
    the same step: the second is a duplicate (each step has one sample per sensor), as a
    header-stamped duplicate is."""
    _, pipe = make(measurements__pos__type='std_msgs/msg/Float64',
                   measurements__pos__fields=['data'])
    t = T0_NS
    out = pipe.on_measurement('/pos', NS(data=0.5), t)
    out += pipe.on_measurement('/pos', NS(data=0.7), t)
    out += pipe.on_measurement('/pos', NS(data=0.9), t + DT_NS)
    assert [e.stamp_ns for e in out] == [t, t + DT_NS]
    d = pipe.diagnostics()
    assert d['used'] == 2 and d['rejected.duplicate'] == 1
    _, stamped = make()
    stamped.on_measurement('/pos', vec_msg(t, 0.5))
    assert stamped.on_measurement('/pos', vec_msg(t, 0.7)) == []
    assert stamped.diagnostics()['rejected.duplicate'] == 1


def test_a_change_to_the_values_in_force_keeps_the_history(data):
    """Replay applies the node's own write-back of an automatic change (filter.mode after
    fallback_kf, filter.theta after the last-resort clamp), values the pipeline already
    runs: the history stays, so a late sample is re-filtered as it was live. A real change
    makes the steps before it too_late."""
    model, Y, _ = data
    _, in_order = make(filter__mode='rs', filter__theta=0.5)
    _, pipe = make(filter__mode='rs', filter__theta=0.5)
    for k in range(30):
        if k != 20:
            in_order.on_measurement('/pos', vec_msg(T0_NS + k * DT_NS, float(Y[k, 0])))
        if k not in (20, 25):
            pipe.on_measurement('/pos', vec_msg(T0_NS + k * DT_NS, float(Y[k, 0])))
    pipe.apply({'filter.theta': 0.5, 'filter.mode': 'rs'})
    est = pipe.on_measurement('/pos', vec_msg(T0_NS + 25 * DT_NS, float(Y[25, 0])))
    assert len(est) == 1 and pipe.diagnostics()['late_refiltered'] == 1 and not pipe.rejected
    np.testing.assert_array_equal(est[0].x, in_order.filter.state.x)
    pipe.apply({'filter.theta': 0.4})
    assert pipe.on_measurement('/pos', vec_msg(T0_NS + 20 * DT_NS, float(Y[20, 0]))) == []
    assert pipe.rejected == {'too_late': 1}
