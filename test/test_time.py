"""Time in the estimator (issue 13): the model.dt grid, lost and multi-rate samples, late
samples re-filtered, every bad stamp class -- against a plain missing-data KF/RS loop written
in conftest (information form, not rs_estimator.kernels), scipy's χ² for the NEES bounds."""

import numpy as np
import pytest
from scipy import stats

from rs_estimator.config import ConfigError, load_config, load_simulator_config
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate
from rs_estimator.timegrid import TimeGrid

from conftest import missing_data_filter, stamped_vector

DT = 0.01
DT_NS = 10_000_000
T0_NS = 7 * 10 ** 9
Q = np.diag([1.0, 0.5])

# position/velocity, Δt = 10 ms; a position fix and a velocity sensor
TWO = {
    'model.dt': DT, 'model.A': [1.0, DT, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.2],
    'filter.mode': 'kf', 'filter.Q': [1.0, 0.0, 0.0, 0.5],
    'measurements.names': ['pos', 'vel'],
    'measurements.pos.topic': '/pos', 'measurements.pos.fields': ['vector.x'],
    'measurements.vel.topic': '/vel', 'measurements.vel.fields': ['vector.y'],
}
ONE = {**{k: v for k, v in TWO.items() if not k.startswith('measurements.vel')},
       'model.C': [1.0, 0.0], 'model.D': [0.5], 'measurements.names': ['pos']}


def pipeline(base, **changes):
    params = dict(base)
    params.update({k.replace('__', '.'): v for k, v in changes.items()})
    cfg = load_config(params)
    return cfg, Pipeline(cfg)


def schedule(Y, loss=0.0, divisor=(1, 1), seed=0):
    """(k, sensor index, value) of the samples delivered, in step order: each sensor samples
    every divisor-th step and loses each sample with probability ``loss``."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(Y.shape[0]):
        for i in range(Y.shape[1]):
            if k % divisor[i] == 0 and not (k > 0 and rng.uniform() < loss):
                out.append((k, i, float(Y[k, i])))
    return out


def feed(pipe, msgs, topics=('/pos', '/vel')):
    """Deliver (k, sensor, value) samples; the estimate after each."""
    ests = []
    for k, i, v in msgs:
        values = (v, 0.0) if i == 0 else (0.0, v)
        ests += pipe.on_measurement(topics[i], stamped_vector(T0_NS + k * DT_NS, *values))
    return ests


def reference(cfg, msgs, T, theta=0.0):
    """The independent loop over the same samples: per step the rows that have one."""
    m = cfg.model
    per = [dict() for _ in range(T)]
    for k, i, v in msgs:
        per[k][i] = v
    samples = []
    for d in per:
        rows = tuple(sorted(d))
        samples.append((rows, [d[r] for r in rows]) if rows else None)
    return missing_data_filter(m.A, m.BBt, m.C, m.DDt, cfg.filter.x0, cfg.filter.P0,
                               samples, theta, cfg.filter.Q)


def by_step(ests):
    """The last estimate published for each step."""
    return {e.k: e for e in ests}


# -- model.dt ---------------------------------------------------------------------------------

def test_model_dt_is_required_and_checked_against_the_simulator_rate():
    params = {k: v for k, v in ONE.items() if k != 'model.dt'}
    with pytest.raises(ConfigError, match=r'model\.dt=0\.0 is required'):
        load_config(params)
    sim = {'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.0]}
    assert load_simulator_config({**sim, 'model.dt': 0.02}).rate == pytest.approx(50.0)
    with pytest.raises(ConfigError, match=r'simulator\.rate=100\.0 disagrees with model\.dt'
                       r'=0\.02'):
        load_simulator_config({**sim, 'model.dt': 0.02, 'simulator.rate': 100.0})
    assert load_simulator_config({**sim, 'model.dt': 0.02, 'simulator.rate': 50.0}).rate == 50.0
    # what the simulator node passes: every parameter declared, the rate at its default 0
    assert load_simulator_config({**sim, 'model.dt': 0.02, 'simulator.rate': 0.0}).rate == \
        pytest.approx(50.0)
    assert load_simulator_config(sim).rate == 100.0      # neither given: 100 Hz


def test_the_held_value_step_keys_are_gone():
    for key in ('step.mode', 'step.primary'):
        with pytest.raises(ConfigError, match=key.replace('.', r'\.')):
            load_config({**ONE, key: 'primary' if key == 'step.mode' else 'pos'})


# -- lost and multi-rate samples ----------------------------------------------------------------

@pytest.mark.parametrize('mode, theta', [('kf', 0.0), ('rs', 0.03)])
def test_30_percent_random_loss_equals_the_missing_data_filter(mode, theta):
    cfg, pipe = pipeline(ONE, filter__mode=mode, filter__theta=theta)
    T = 600
    sim = simulate(cfg.model, T, seed=4)
    msgs = schedule(sim.y, loss=0.3, seed=1)
    ests = by_step(feed(pipe, msgs, ('/pos',)))
    X_ref, P_ref = reference(cfg, msgs, T, theta)
    have = sorted(ests)
    assert len(have) < 0.75 * T
    np.testing.assert_allclose(np.array([ests[k].x for k in have]), X_ref[have],
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.array([ests[k].P for k in have]), P_ref[have],
                               rtol=0, atol=1e-10)
    assert pipe.diagnostics()['steps'] == T


def test_loss_with_the_old_one_step_per_message_is_worse():
    """The issue's measurement: predicting through the gaps against one step per message
    (what the node did). Velocity RMS error, 30 % loss, 2000 steps."""
    cfg, pipe = pipeline(ONE)
    T = 2000
    sim = simulate(cfg.model, T, seed=8)
    msgs = schedule(sim.y, loss=0.3, seed=2)
    ests = by_step(feed(pipe, msgs, ('/pos',)))
    have = np.array(sorted(ests))
    X = np.array([ests[k].x for k in have])
    rms_grid = float(np.sqrt(np.mean((X[:, 1] - sim.x[have, 1]) ** 2)))
    from rs_estimator.filters import KalmanFilter
    X_old = KalmanFilter(cfg.model).filter(sim.y[have, :1])
    rms_old = float(np.sqrt(np.mean((X_old[:, 1] - sim.x[have, 1]) ** 2)))
    print(f'velocity RMS with 30 % loss: grid {rms_grid:.4g}, one step per message '
          f'{rms_old:.4g}')
    assert rms_grid < 0.8 * rms_old


def test_ten_to_one_two_sensors_equal_the_missing_data_filter():
    cfg, pipe = pipeline(TWO, **{'measurements.vel.divisor': 10})
    T = 500
    sim = simulate(cfg.model, T, seed=5)
    msgs = schedule(sim.y, divisor=(1, 10))
    ests = by_step(feed(pipe, msgs))
    X_ref, P_ref = reference(cfg, msgs, T)
    np.testing.assert_allclose(np.array([ests[k].x for k in range(T)]), X_ref,
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.array([ests[k].P for k in range(T)]), P_ref,
                               rtol=0, atol=1e-10)
    assert [ests[k].rows for k in range(3)] == [None, (0,), (0,)]
    d = pipe.diagnostics()
    assert d['used'] == len(msgs) and d['rejected_total'] == 0
    assert d['sensors.vel.missed_steps'] == 0 and d['sensors.pos.missed_steps'] == 0


def test_missed_steps_are_counted_per_sensor_by_its_divisor():
    cfg, pipe = pipeline(TWO, **{'measurements.vel.divisor': 10, 'time.history': 0.05})
    T = 400
    sim = simulate(cfg.model, T, seed=6)
    msgs = [m for m in schedule(sim.y, divisor=(1, 10)) if not (m[1] == 1 and m[0] == 200)
            and not (m[1] == 0 and m[0] in (50, 51))]
    feed(pipe, msgs)
    d = pipe.diagnostics()
    assert d['sensors.vel.missed_steps'] == 1
    assert d['sensors.pos.missed_steps'] == 2


def test_nees_with_loss_and_two_rates_is_inside_the_95_percent_bounds():
    """The KF on the true model, 30 % loss on a 100 Hz position and a 10 Hz velocity sensor:
    Σ over the seeds (160, those with a sample at the step) of the NEES at the last step
    against scipy's two-sided 95 % χ² bounds (independent seeds: χ²_{2n} if consistent)."""
    seeds = 160
    steps = (299,)
    nees = {k: 0.0 for k in steps}
    counts = {k: 0 for k in steps}
    for seed in range(seeds):
        cfg, pipe = pipeline(TWO, **{'measurements.vel.divisor': 10})
        sim = simulate(cfg.model, 300, seed=1000 + seed)
        msgs = schedule(sim.y, loss=0.3, divisor=(1, 10), seed=seed)
        final = by_step(feed(pipe, msgs))
        for k in steps:
            if k not in final:        # no sample at k: no estimate published for it
                continue
            err = final[k].x - sim.x[k]
            nees[k] += float(err @ np.linalg.solve(final[k].P, err))
            counts[k] += 1
    for k in steps:
        assert counts[k] >= 100
        lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * counts[k])
        print(f'NEES at step {k}: {nees[k]:.1f} over {counts[k]} seeds, bounds '
              f'[{lo:.1f}, {hi:.1f}]')
        assert lo < nees[k] < hi, (k, nees[k], lo, hi)


# -- the grid follows drift -------------------------------------------------------------------

@pytest.mark.parametrize('factor', [1.001, 0.999])
def test_a_sensor_0_1_percent_fast_or_slow_loses_and_duplicates_nothing(factor):
    n = 100_000
    grid = TimeGrid(DT)
    ks = []
    rng = np.random.default_rng(3)
    stamps = (T0_NS + np.arange(n) * DT_NS * factor + rng.normal(0, 2e4, n)).astype(np.int64)
    grid.start(int(stamps[0]))
    for t in stamps[1:]:
        k, r = grid.locate(int(t))
        assert grid.on_grid(r)
        grid.accept(k, int(t))
        ks.append(k)
    assert ks == list(range(1, n))
    assert grid.drift_ppm == pytest.approx((factor - 1) * 1e6, abs=50)


def test_without_the_drift_tracker_a_fast_sensor_loses_steps(monkeypatch):
    """The protection seen failing: with the period gain at zero, 0.1 % drift over 10^5
    samples slips steps."""
    import rs_estimator.timegrid as tg
    monkeypatch.setattr(tg, 'BETA', 0.0)
    monkeypatch.setattr(tg, 'ALPHA', 0.0)
    grid = TimeGrid(DT)
    grid.start(T0_NS)
    slipped = 0
    for i in range(1, 100_000):
        t = int(T0_NS + i * DT_NS * 1.001)
        k, r = grid.locate(t)
        slipped += k != i
    assert slipped > 0


def test_pipeline_reports_the_grid_drift():
    cfg, pipe = pipeline(ONE)
    for i in range(3000):
        pipe.on_measurement('/pos', stamped_vector(int(T0_NS + i * DT_NS * 1.002), 0.0))
    d = pipe.diagnostics()
    assert d['steps'] == 3000 and d['rejected_total'] == 0
    assert d['grid_drift_ppm'] == pytest.approx(2000, rel=0.05)


# -- late samples -------------------------------------------------------------------------------

@pytest.mark.parametrize('mode, theta', [('kf', 0.0), ('rs', 0.03)])
def test_samples_late_by_1_to_20_steps_equal_the_in_order_run(mode, theta):
    cfg, in_order = pipeline(TWO, filter__mode=mode, filter__theta=theta,
                             **{'measurements.vel.divisor': 5})
    _, late = pipeline(TWO, filter__mode=mode, filter__theta=theta,
                       **{'measurements.vel.divisor': 5})
    T = 400
    sim = simulate(cfg.model, T, seed=9)
    msgs = schedule(sim.y, loss=0.2, divisor=(1, 5), seed=3)
    rng = np.random.default_rng(4)
    # deliver a quarter of the samples 1..20 steps late (a re-ordering of the same messages)
    due = []
    for i, m in enumerate(msgs):
        lag = int(rng.integers(1, 21)) if rng.uniform() < 0.25 else 0
        due.append((m[0] + lag, i))
    order = [msgs[i] for _, i in sorted(due)]
    assert order != msgs
    feed(in_order, msgs)
    feed(late, order)
    d = late.diagnostics()
    assert d['late_refiltered'] > 50 and d['rejected_total'] == 0
    s_ref, s_got = in_order.filter.state, late.filter.state
    np.testing.assert_allclose(s_got.x, s_ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s_got.P, s_ref.P, rtol=0, atol=1e-12)
    X_ref, _ = reference(cfg, msgs, T, theta)
    np.testing.assert_allclose(s_got.x, X_ref[-1], rtol=0, atol=1e-10)


def test_the_stored_states_are_exactly_the_steps_of_the_history():
    """The pipeline keeps one stored state per step of the history, in the step's record,
    through late samples, duplicates, a jump back (reset) and a restart: the history is the
    steps latest - history .. latest, each with the state stored before it (memory stays
    bounded)."""
    cfg, pipe = pipeline(TWO, time__history=0.1, **{'measurements.vel.divisor': 5})
    sim = simulate(cfg.model, 300, seed=2)
    msgs = schedule(sim.y, loss=0.2, divisor=(1, 5), seed=5)
    rng = np.random.default_rng(6)
    order = [msgs[i] for _, i in sorted((m[0] + (int(rng.integers(1, 15))
                                                 if rng.uniform() < 0.3 else 0), i)
                                        for i, m in enumerate(msgs))]
    order = order[:200] + [(k - 150, i, v) for k, i, v in order[200:260]] + order[260:]
    seen = 0
    for k, i, v in order:
        values = (v, 0.0) if i == 0 else (0.0, v)
        pipe.on_measurement(('/pos', '/vel')[i], stamped_vector(T0_NS + k * DT_NS, *values))
        steps = pipe._steps
        if steps.latest_k is not None:
            records = list(steps._records)
            assert [r.k for r in records] == list(range(steps.oldest_k, steps.latest_k + 1))
            assert len(records) <= 11 and all(r.state is not None for r in records)
            seen += 1
    d = pipe.diagnostics()
    assert seen > 250 and d['late_refiltered'] > 20 and d['resets'] >= 1, d


def test_adaptive_estimator_is_restored_exactly_on_a_refilter():
    params = dict(TWO, **{'adaptation.enabled': True, 'adaptation.driver': 'kf',
                          'adaptation.estimate': 'A', 'adaptation.warmup': 5})
    cfg, in_order = pipeline(params)
    _, late = pipeline(params)
    sim = simulate(cfg.model, 200, seed=2)
    msgs = schedule(sim.y, loss=0.1, seed=5)
    order = list(msgs)
    for j in range(10, len(order) - 5, 17):          # swap neighbours: late by one message
        order[j], order[j + 3] = order[j + 3], order[j]
    feed(in_order, msgs)
    feed(late, order)
    assert late.diagnostics()['late_refiltered'] > 0
    np.testing.assert_allclose(late.estimator.A_hat, in_order.estimator.A_hat,
                               rtol=0, atol=1e-12)


# -- bad stamps -------------------------------------------------------------------------------

def _started(**changes):
    cfg, pipe = pipeline(ONE, **changes)
    sim = simulate(cfg.model, 60, seed=1)
    feed(pipe, schedule(sim.y), ('/pos',))
    return pipe


def _check_refused(pipe, msg, stamp_ns, reason):
    state = pipe.filter.state
    resets = pipe.diagnostics()['resets']
    assert pipe.on_measurement('/pos', msg, stamp_ns) == []
    d = pipe.diagnostics()
    assert d[f'rejected.{reason}'] == 1 and d['rejected_total'] == 1, d
    assert pipe.filter.state is state and d['resets'] == resets


def test_off_grid_stamp_is_refused():
    pipe = _started(time__grid_tolerance=0.25)
    _check_refused(pipe, stamped_vector(T0_NS + 60 * DT_NS + 4 * DT_NS // 10, 1.0), None,
                   'off_grid')


def test_too_late_sample_is_refused_not_a_reset():
    pipe = _started(time__history=0.1)
    _check_refused(pipe, stamped_vector(T0_NS + 20 * DT_NS, 1.0), None, 'too_late')


def test_duplicate_sample_is_refused():
    pipe = _started()
    _check_refused(pipe, stamped_vector(T0_NS + 59 * DT_NS, 1.0), None, 'duplicate')


@pytest.mark.parametrize('ahead_ns', [1, 100 * 10 ** 9])
def test_future_stamp_is_refused_never_a_reset(ahead_ns):
    """The issue: a stamp 1 ns or 100 s in the future reset the filter. A stamp ahead of the
    receive time by more than time.max_future is refused; 1 ns ahead is a normal sample."""
    pipe = _started()
    now = T0_NS + 60 * DT_NS
    msg = stamped_vector(now + ahead_ns, 1.0)
    if ahead_ns == 1:
        (est,) = pipe.on_measurement('/pos', msg, now)
        assert est.k == 60 and pipe.diagnostics()['resets'] == 0
        return
    _check_refused(pipe, msg, now, 'future_stamp')


def test_a_clock_read_on_demand_gives_the_verdicts_of_a_clock_read_per_message():
    """The node hands the pipeline its clock as a function, read only when a stamp is more
    than time.max_future past the highest reading so far. Against the same stream with the
    time read for every message: the same estimates and the same refusals (future stamps
    included, with a clock running behind the stamps and jumping back), and the clock read
    for a small part of the messages."""
    rng = np.random.default_rng(3)
    sim = simulate(load_config(dict(ONE)).model, 400, seed=4)
    stream = []
    for k in range(400):
        # a clock that wanders 30 ms about the sample times and jumps back 0.2 s at step 250
        clock = T0_NS + k * DT_NS + int(rng.integers(-3 * DT_NS, 3 * DT_NS)) \
            - (2 * 10 ** 8 if k >= 250 else 0)
        ahead = 10 ** 9 if rng.uniform() < 0.05 else 0   # now and then a stamp 1 s ahead
        stream.append((stamped_vector(T0_NS + k * DT_NS + ahead, float(sim.y[k, 0])), clock))
    _, per_message = pipeline(ONE, time__max_future=0.3)
    _, on_demand = pipeline(ONE, time__max_future=0.3)
    reads = []

    def reader(t):
        def now():
            reads.append(t)
            return t
        return now
    for msg, t in stream:
        a = per_message.on_measurement('/pos', msg, t)
        b = on_demand.on_measurement('/pos', msg, reader(t))
        assert [(e.k, e.x.tolist()) for e in a] == [(e.k, e.x.tolist()) for e in b]
    da, db = per_message.diagnostics(), on_demand.diagnostics()
    assert da['rejected.future_stamp'] > 10 and da['used'] > 300
    assert {k: v for k, v in da.items() if k.startswith(('rejected', 'used', 'steps'))} == \
        {k: v for k, v in db.items() if k.startswith(('rejected', 'used', 'steps'))}
    assert len(reads) < len(stream) // 2, len(reads)


def test_zero_and_below_min_stamp_are_refused_never_a_reset():
    pipe = _started(time__min_stamp=1.0)
    _check_refused(pipe, stamped_vector(0, 1.0), None, 'zero_stamp')
    pipe = _started(time__min_stamp=1.0)
    _check_refused(pipe, stamped_vector(500_000_000, 1.0), None, 'below_min_stamp')


def test_a_long_forward_gap_resets_with_its_reason():
    pipe = _started(time__max_gap=2.0)
    (est,) = pipe.on_measurement('/pos', stamped_vector(T0_NS + 60 * DT_NS + 3 * 10 ** 9, 1.0))
    d = pipe.diagnostics()
    assert d['resets'] == 1 and d['last_reset_reason'].startswith('time_gap:')
    assert est.k == 0 and d['steps'] == 60 + 1


def test_a_gap_below_max_gap_predicts_through():
    pipe = _started(time__max_gap=2.0)
    (est,) = pipe.on_measurement('/pos', stamped_vector(T0_NS + 60 * DT_NS + 10 ** 9, 1.0))
    assert est.k == 160 and pipe.diagnostics()['resets'] == 0


# -- the adaptive estimator under lost samples and re-filtering ------------------------------

@pytest.mark.parametrize('mode, theta, feedback', [('kf', 0.0, False), ('rs', 0.02, True)])
def test_adaptive_estimator_with_loss_and_late_samples_equals_the_library(mode, theta,
                                                                          feedback):
    """Â of the node's pipeline (30 % loss, a fifth of the samples 1..10 steps late) equals
    the library's AdaptiveFilter run on the same data with None at the missing steps."""
    from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter
    from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
    params = dict(ONE, **{'filter.mode': mode, 'filter.theta': theta,
                          'adaptation.enabled': True, 'adaptation.driver': mode,
                          'adaptation.estimate': 'A', 'adaptation.warmup': 20,
                          'adaptation.feedback': feedback, 'model.A': [1.0, DT, 0.0, 0.98]})
    cfg, pipe = pipeline(params)
    T = 400
    sim = simulate(cfg.model, T, seed=12)
    msgs = schedule(sim.y, loss=0.3, seed=7)
    rng = np.random.default_rng(8)
    due = sorted((m[0] + (int(rng.integers(1, 11)) if rng.uniform() < 0.2 else 0), i)
                 for i, m in enumerate(msgs))
    feed(pipe, [msgs[i] for _, i in due], ('/pos',))
    assert pipe.diagnostics()['late_refiltered'] > 10
    fc, ac = cfg.filter, cfg.adaptation
    filt = KalmanFilter(cfg.model, x0=fc.x0, P0=fc.P0) if mode == 'kf' else \
        RiskSensitiveFilter(cfg.model, theta=theta, Q=fc.Q, x0=fc.x0, R0=fc.P0)
    af = AdaptiveFilter(filt, AdaptiveEstimator(cfg.model, estimate='A',
                                                statistics=ac.statistics,
                                                forgetting=ac.forgetting, warmup=20),
                        feedback=feedback)
    have = {k: v for k, _, v in msgs}
    for k in range(T):
        af.step(np.array([have[k]]) if k in have else None)
    np.testing.assert_allclose(pipe.estimator.A_hat, af.estimator.A_hat, rtol=0, atol=1e-12)
    assert pipe.estimator.pairs == af.estimator.pairs
    if feedback:
        np.testing.assert_allclose(pipe.model.A, af.filter.model.A, rtol=0, atol=1e-12)


def test_a_run_of_lost_samples_past_the_bound_of_theta_predicts_at_theta_zero():
    """Theorem 1 fails for the user's θ a few steps into a run of lost samples. The last resort
    clamps θ once, to 0, for the rest of the run; the covariance then grows as the KF's time
    update, and the user's θ comes back at the first measured step that admits it. Before,
    every step of the run clamped θ to 0.9 of its own bound, which inflates (2.15) 10x per
    step: Σ reached ~1e16 and its posterior went singular (LinAlgError in the node). Against a
    loop of (2.14)-(2.15) in the information form, written here."""
    cfg, probe = pipeline(ONE, filter__mode='kf')
    sim = simulate(cfg.model, 200, seed=9)
    theta = 0.9 * probe.max_theta()        # the bound along (2.15) from the prior
    cfg, pipe = pipeline(ONE, filter__mode='rs', filter__theta=theta)
    before = feed(pipe, schedule(sim.y))[-1]
    assert before.theta == theta and pipe.diagnostics()['theta_clamped'] == 0
    gap, y = 300, 0.7
    (est,) = pipe.on_measurement('/pos', stamped_vector(T0_NS + (199 + gap) * DT_NS, y))
    m = cfg.model
    A, BBt, C, DDt, Q = m.A, m.BBt, m.C, m.DDt, cfg.filter.Q
    x, Sigma, th, clamped_at = before.x, before.P, theta, None

    def step(Sigma, th, measured):
        Pp = np.linalg.inv(np.linalg.inv(Sigma) - th * Q) if th else Sigma
        R = A @ Pp @ A.T + BBt
        return np.linalg.inv(np.linalg.inv(R) + C.T @ np.linalg.solve(DDt, C)) if measured \
            else R
    for j in range(1, gap + 1):
        new = step(Sigma, th, j == gap)
        if th and np.linalg.eigvalsh(np.linalg.inv(new) - th * Q).min() <= 0.0:
            th, clamped_at = 0.0, j              # Theorem 1 fails at this step: θ = 0 from it
            new = step(Sigma, th, j == gap)
        Sigma = new
    x = np.linalg.matrix_power(A, gap) @ x
    x = x + Sigma @ C.T @ np.linalg.solve(DDt, y - C @ x)
    assert clamped_at is not None and clamped_at < 50, 'the test needs θ to fail in the gap'
    d = pipe.diagnostics()
    assert d['theta_clamped'] == 1, d['last_event']
    np.testing.assert_allclose(est.P, Sigma, rtol=1e-9)
    np.testing.assert_allclose(est.x, x, rtol=1e-9)
    admitted = np.linalg.eigvalsh(np.linalg.inv(Sigma) - theta * Q).min() > 0.0
    assert est.theta == (theta if admitted else 0.0)


# -- fixed-rate output and sensor health --------------------------------------------------------

def test_predict_to_is_the_filter_predicted_through_m_steps_and_changes_nothing():
    from rs_estimator.filters import RiskSensitiveFilter
    cfg, pipe = pipeline(ONE, filter__mode='rs', filter__theta=0.03)
    sim = simulate(cfg.model, 50, seed=2)
    feed(pipe, schedule(sim.y), ('/pos',))
    state = pipe.filter.state
    t_k = T0_NS + 49 * DT_NS
    assert pipe.predict_to(t_k + DT_NS - 1).stamp_ns == t_k        # m = 0: the latest
    est = pipe.predict_to(t_k + 3 * DT_NS + 4_000_000)              # m = 3
    assert est.stamp_ns == t_k + 3 * DT_NS and est.k == 52
    fc = cfg.filter
    ref = RiskSensitiveFilter(cfg.model, theta=0.03, Q=fc.Q, x0=fc.x0, R0=fc.P0)
    for k in range(50):
        ref.step(sim.y[k])
    for _ in range(3):
        ref.step(None)
    np.testing.assert_allclose(est.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.P, ref.P, rtol=0, atol=1e-12)
    assert pipe.filter.state is state and pipe.filter.k == 49


def test_a_silent_sensor_warns_and_every_silent_sensor_is_an_error():
    cfg, pipe = pipeline(TWO, **{'measurements.pos.timeout': 0.1,
                                 'measurements.vel.timeout': 0.5})
    sim = simulate(cfg.model, 100, seed=3)
    feed(pipe, schedule(sim.y))
    t = T0_NS + 99 * DT_NS
    assert pipe.diagnostics(now_ns=t + 50_000_000)['level'] == 'OK'
    d = pipe.diagnostics(now_ns=t + 200_000_000)
    assert d['level'] == 'WARN' and 'sensor silent past its timeout: pos' in d['message']
    d = pipe.diagnostics(now_ns=t + 600_000_000)
    assert d['level'] == 'ERROR' and 'pos, vel' in d['message']


def test_a_stale_control_input_warns():
    cfg, pipe = pipeline(ONE, **{'model.G': [0.0, 0.01], 'control.topic': '/u',
                                 'control.timeout': 0.1})
    pipe.on_control('/u', stamped_vector(T0_NS, 1.0))
    feed(pipe, [(0, 0, 0.0), (1, 0, 0.0)], ('/pos',))
    assert pipe.diagnostics(now_ns=T0_NS + 50_000_000)['level'] == 'OK'
    d = pipe.diagnostics(now_ns=T0_NS + 300_000_000)
    assert d['level'] == 'WARN' and 'control input stale' in d['message']


# -- the simulator's sensors ------------------------------------------------------------------

def test_sensor_schedule_divisor_loss_jitter_and_stamps():
    from rs_estimator.sensors import SensorSchedule
    sim = load_simulator_config({
        'model.dt': DT, 'model.A': [1.0, DT, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
        'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.2],
        'simulator.sensors.names': ['pos', 'vel'],
        'simulator.sensors.pos.rows': [0, 1], 'simulator.sensors.pos.topic': '/pos',
        'simulator.sensors.pos.drop_probability': 0.2,
        'simulator.sensors.vel.rows': [1, 2], 'simulator.sensors.vel.topic': '/vel',
        'simulator.sensors.vel.fields': ['vector.y'], 'simulator.sensors.vel.divisor': 10,
        'simulator.sensors.vel.jitter': 0.05})
    sched = SensorSchedule(sim.sensors, seed=4)
    Y = simulate(sim.model, 2000, seed=1).y
    delivered = []
    for k in range(2000):
        sched.sample(k, T0_NS + k * DT_NS, Y[k])
        delivered += sched.due(T0_NS + k * DT_NS)
    delivered += sched.due(None)
    pos = [d for d in delivered if d[2] == 0]
    vel = [d for d in delivered if d[2] == 1]
    assert len(vel) == 200 and all(d[1] % 10 == 0 for d in vel)
    assert 0.15 < 1 - len(pos) / 2000 < 0.25 and sched.dropped[0] == 2000 - len(pos)
    for at, k, i, stamp, values in delivered:        # header stamp = the true sample time
        assert stamp == T0_NS + k * DT_NS and at >= stamp
        np.testing.assert_array_equal(values, Y[k, i:i + 1])
    order = [d[1] for d in delivered if d[2] == 1]
    assert [d[0] for d in delivered] == sorted(d[0] for d in delivered)
    assert order == sorted(order)          # vel alone keeps its order (jitter < 10 steps)
    # jitter reorders vel against pos: some vel sample arrives after a later pos sample
    ks = [d[1] for d in delivered]
    assert ks != sorted(ks)
    # the plant's noise does not depend on the sensors: same seed, same y
    np.testing.assert_array_equal(simulate(sim.model, 2000, seed=1).y, Y)
