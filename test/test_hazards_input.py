"""Hazards at the input: bad measurements and control inputs, at msg_adapters and Pipeline.

Each test feeds one kind of bad input (NaN, ±inf, huge values, wrong array length, empty
arrays, zero stamps, stamps going backwards or repeated, a burst after silence, a message of
the wrong type) and checks three things: the pipeline does not raise, the message is counted
under a named reason, and the filter state is *intact* -- bit-equal to a reference pipeline
(or the core filter) that never saw the bad message. The accounting identity

    used + rejected == received      (used = steps that incorporated y = steps - gated)

is checked after every scenario. The hypothesis tests fuzz the same path with random fake
objects and with real rclpy messages.
"""

from types import SimpleNamespace as NS

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from msg_adapters import FieldSpecError, compile_reader
from rs_estimator.config import load_config
from rs_estimator.filters import KalmanFilter
from rs_estimator.pipeline import MAX_ABS, Pipeline

SEC = 1_000_000_000
T0 = 100 * SEC
DT = 10_000_000          # 100 Hz

BASE = {
    'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [0.5],
    'filter.mode': 'rs', 'filter.theta': 0.2,
    'measurements.names': ['y'],
    'measurements.y.topic': '/y',
    'measurements.y.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.y.fields': ['vector.x'],
}


_CONFIGS = {}


def config(**over):
    """load_config on BASE with ``over`` (``a__b`` for ``a.b``), cached: configs are frozen
    and loading one runs the existence-bound bisection."""
    key = repr(sorted(over.items()))
    if key not in _CONFIGS:
        _CONFIGS[key] = _load(over)
    return _CONFIGS[key]


def _load(over):
    values = dict(BASE)
    values.update({k.replace('__', '.'): v for k, v in over.items()})
    if 'y' not in values['measurements.names']:
        values = {k: v for k, v in values.items() if not k.startswith('measurements.y.')}
    return load_config(values)


def v3(stamp_ns, x):
    """A fake geometry_msgs/Vector3Stamped: plain attributes, as msg_adapters expects."""
    return NS(header=NS(stamp=NS(sec=stamp_ns // SEC, nanosec=stamp_ns % SEC), frame_id=''),
              vector=NS(x=x, y=0.0, z=0.0))


def arr(values):
    """A fake std_msgs/Float64MultiArray."""
    return NS(layout=NS(dim=[], data_offset=0), data=list(values))


def accounting(p: Pipeline):
    d = p.diagnostics()
    return d['used'], d['rejected_total'], d['received']


def assert_accounting(p: Pipeline):
    used, rejected, received = accounting(p)
    assert used + rejected == received, (used, rejected, received, p.rejected)


def assert_same_state(a, b):
    sa, sb = a.filter.state, b.filter.state
    assert sa.k == sb.k
    np.testing.assert_array_equal(sa.x, sb.x)
    np.testing.assert_array_equal(sa.P, sb.P)
    np.testing.assert_array_equal(sa.P_prop, sb.P_prop)


def good_stream(n, seed=0, t0=T0):
    rng = np.random.default_rng(seed)
    return [(t0 + k * DT, float(v)) for k, v in enumerate(rng.normal(size=n))]


def feed(p, stream, topic='/y'):
    out = []
    for stamp, x in stream:
        out += p.on_measurement(topic, v3(stamp, x))
    return out


# -- NaN, inf, huge ------------------------------------------------------------------------

@pytest.mark.parametrize('bad', [float('nan'), float('inf'), float('-inf')])
def test_non_finite_measurement_is_counted_and_state_intact(bad):
    p, ref = Pipeline(config()), Pipeline(config())
    stream = good_stream(30)
    feed(p, stream[:10])
    feed(ref, stream[:10])
    before = p.filter.state
    assert p.on_measurement('/y', v3(stream[10][0] - DT // 2, bad)) == []
    assert p.filter.state is before              # not even re-assigned
    assert p.rejected == {'non_finite': 1}
    assert 'non_finite' in p.last_rejection
    # The stream continues; every later estimate equals the reference that never saw it.
    for (stamp, x) in stream[10:]:
        a = p.on_measurement('/y', v3(stamp, x))
        b = ref.on_measurement('/y', v3(stamp, x))
        np.testing.assert_array_equal(a[0].x, b[0].x)
        np.testing.assert_array_equal(a[0].P, b[0].P)
    assert_same_state(p, ref)
    assert_accounting(p)


def test_protection_is_what_keeps_nan_out(monkeypatch):
    """Without the pipeline's value check the bad message reaches the filter and raises."""
    p = Pipeline(config())
    feed(p, good_stream(3))
    monkeypatch.setattr(p._steps, '_check_values', lambda *a: None)
    with pytest.raises(ValueError, match='non-finite'):
        p.on_measurement('/y', v3(T0 + 10 * DT, float('nan')))


@pytest.mark.parametrize('value, reason', [(MAX_ABS * 10.0, 'out_of_range'),
                                           (-1e300, 'out_of_range'),
                                           (1.7e308, 'out_of_range')])
def test_huge_measurement_is_rejected(value, reason):
    p, ref = Pipeline(config()), Pipeline(config())
    stream = good_stream(12)
    feed(p, stream[:5])
    feed(ref, stream[:5])
    assert p.on_measurement('/y', v3(stream[5][0] - 1, value)) == []
    assert p.rejected == {reason: 1}
    feed(p, stream[5:])
    feed(ref, stream[5:])
    assert_same_state(p, ref)
    assert_accounting(p)


def test_large_but_admissible_measurement_keeps_filter_finite():
    """|y| just under MAX_ABS is used; the Riccati products stay finite (no overflow)."""
    p = Pipeline(config())
    feed(p, good_stream(5))
    est = p.on_measurement('/y', v3(T0 + 5 * DT, 0.99 * MAX_ABS))
    assert est and np.all(np.isfinite(est[0].x)) and np.isfinite(est[0].nis)
    est = feed(p, good_stream(20, t0=T0 + 6 * DT))
    assert all(np.all(np.isfinite(e.x)) and np.all(np.isfinite(e.P)) for e in est)
    assert p.rejected_total == 0
    assert_accounting(p)


def test_integer_overflow_in_a_field_is_counted():
    p = Pipeline(config())
    feed(p, good_stream(3))
    assert p.on_measurement('/y', v3(T0 + 3 * DT, 10 ** 400)) == []
    assert p.rejected == {'malformed': 1}


@pytest.mark.parametrize('sec', [float('nan'), float('inf')])
def test_non_finite_header_stamp_is_counted(sec):
    p = Pipeline(config())
    feed(p, good_stream(3))
    msg = NS(header=NS(stamp=NS(sec=sec, nanosec=0), frame_id=''), vector=NS(x=1.0, y=0, z=0))
    assert p.on_measurement('/y', msg) == []
    assert p.rejected_total == 1


# -- wrong length, empty arrays --------------------------------------------------------------

ARRAY_CFG = dict(model__A=[0.9, 0.0, 0.0, 0.8], model__B=[1.0, 0.0, 0.0, 1.0],
                 model__C=[1.0, 0.0, 0.0, 1.0], model__D=[0.5, 0.0, 0.0, 0.5],
                 measurements__y__type='std_msgs/msg/Float64MultiArray',
                 measurements__y__fields=['data'])


@pytest.mark.parametrize('data, reason', [([], 'wrong_length'), ([1.0], 'wrong_length'),
                                          ([1.0, 2.0, 3.0], 'wrong_length'),
                                          ([1.0, float('nan')], 'non_finite')])
def test_wrong_length_and_empty_arrays(data, reason):
    p = Pipeline(config(**ARRAY_CFG))
    ref = Pipeline(config(**ARRAY_CFG))
    for k in range(4):
        p.on_measurement('/y', arr([0.1 * k, -0.1 * k]), stamp_ns=T0 + k * DT)
        ref.on_measurement('/y', arr([0.1 * k, -0.1 * k]), stamp_ns=T0 + k * DT)
    assert p.on_measurement('/y', arr(data), stamp_ns=T0 + 4 * DT) == []
    assert p.rejected == {reason: 1}
    assert_same_state(p, ref)
    assert_accounting(p)


def test_slice_past_the_data_is_wrong_length():
    """data[0:2] on a 1-element array reads 1 value: rejected, not padded or raised."""
    cfg = config(**{**ARRAY_CFG, 'measurements__y__fields': ['data[0:2]']})
    p = Pipeline(cfg)
    assert p.on_measurement('/y', arr([1.0]), stamp_ns=T0) == []
    assert p.rejected == {'wrong_length': 1}
    assert p.on_measurement('/y', arr([1.0, 2.0, 3.0]), stamp_ns=T0 + DT)   # extra ignored
    assert_accounting(p)


def test_index_on_an_empty_array_is_malformed():
    cfg = config(**{**ARRAY_CFG, 'model__A': [0.9], 'model__B': [1.0], 'model__C': [1.0],
                    'model__D': [0.5], 'measurements__y__fields': ['data[1]']})
    p = Pipeline(cfg)
    assert p.on_measurement('/y', arr([]), stamp_ns=T0) == []
    assert p.on_measurement('/y', arr([5.0]), stamp_ns=T0 + DT) == []
    assert sum(p.rejected.values()) == 2 and p.filter.k == -1
    assert p.on_measurement('/y', arr([5.0, 6.0]), stamp_ns=T0 + 2 * DT)
    assert p.filter.x[0] != 0.0
    assert_accounting(p)


# -- stamps: zero, backwards, duplicated, a jump, silence then a burst -------------------------

def test_zero_and_negative_header_stamps_are_rejected():
    p = Pipeline(config())
    assert p.on_measurement('/y', v3(0, 1.0)) == []
    neg = v3(0, 1.0)
    neg.header.stamp.sec = -3
    assert p.on_measurement('/y', neg) == []
    assert p.rejected == {'zero_stamp': 2}
    assert p.filter.k == -1
    assert p.on_measurement('/y', v3(T0, 1.0))
    assert_accounting(p)


def test_duplicated_and_backward_stamps_are_duplicates():
    p, ref = Pipeline(config()), Pipeline(config())
    stream = good_stream(10)
    feed(p, stream[:6])
    feed(ref, stream[:6])
    last = stream[5][0]
    assert p.on_measurement('/y', v3(last, 7.0)) == []              # duplicate
    assert p.on_measurement('/y', v3(last - 3 * DT, 7.0)) == []     # a little back
    assert p.rejected == {'duplicate': 2}        # each step already has this sensor's sample
    assert p.diagnostics()['resets'] == 0
    feed(p, stream[6:])
    feed(ref, stream[6:])
    assert_same_state(p, ref)
    assert_accounting(p)


def test_stamp_jump_back_resets_and_restarts_cleanly():
    """A looping bag: the stamp goes back by more than time.jump_threshold -> reset, then the
    new run equals a fresh pipeline on the same messages (no state carried over)."""
    p = Pipeline(config(time__jump_threshold=1.0))
    feed(p, good_stream(50, seed=1))
    second = good_stream(20, seed=2)              # starts again at T0: 0.5 s back
    p2 = Pipeline(config(time__jump_threshold=0.1, time__history=0.1))
    feed(p2, good_stream(50, seed=1))
    feed(p2, second)
    assert p2.diagnostics()['resets'] == 1
    assert p2.last_reset_reason.startswith('time_jump')
    fresh = Pipeline(config())
    feed(fresh, second)
    assert_same_state(p2, fresh)
    assert_accounting(p2)
    # Within the history (1 s) the same messages are duplicates of their steps, not a reset.
    feed(p, second)
    assert p.diagnostics()['resets'] == 0 and p.rejected['duplicate'] == 20
    assert_accounting(p)


def test_burst_after_silence_equals_the_core_filter():
    """5 s of silence then 200 messages at once: all used, in order; the silence is 500
    predict-only steps (the model's Δt, not one step per message), so the estimates equal
    the core filter's step loop with step(None) there. (A Kalman filter: 5 s of prediction
    takes R_k past what the configured θ admits, where the pipeline would clamp θ.)"""
    cfg = config(filter__mode='kf', filter__theta=0.0)
    p = Pipeline(cfg)
    first = good_stream(20, seed=3)
    burst = good_stream(200, seed=4, t0=first[-1][0] + 5 * SEC)
    ests = feed(p, first) + feed(p, burst)
    assert len(ests) == 220 and p.rejected_total == 0
    fc = cfg.filter
    ref = KalmanFilter(cfg.model, x0=fc.x0, P0=fc.P0)
    X = []
    for y in [x for _, x in first]:
        X.append(ref.step([y]).copy())
    for _ in range(499):
        ref.step(None)
    for y in [x for _, x in burst]:
        X.append(ref.step([y]).copy())
    np.testing.assert_allclose(np.array([e.x for e in ests]), np.array(X), rtol=1e-12,
                               atol=1e-12)
    assert [e.stamp_ns for e in ests] == [s for s, _ in first + burst]
    assert ests[-1].k == 20 + 499 + 199
    assert_accounting(p)


def test_stale_control_after_silence_counts_as_zero():
    cfg = config(model__G=[1.0], control__topic='/u', control__timeout=0.05)
    p = Pipeline(cfg)
    p.on_control('/u', v3(T0, 2.0))
    feed(p, good_stream(3))                              # u fresh for steps within 50 ms
    stale_before = p.diagnostics()['control_stale']
    feed(p, good_stream(3, t0=T0 + 5 * SEC))             # silence: u is 5 s old
    # steps 3..502 are formed now (497 predict-only); those after t_0 + 50 ms (k >= 6) are
    # stale
    assert p.diagnostics()['control_stale'] == stale_before + 497
    np.testing.assert_array_equal(p.last_estimate.u, [0.0])
    assert_accounting(p)


def test_bad_control_input_is_counted_and_keeps_the_last_good_one():
    cfg = config(model__G=[1.0], control__topic='/u', control__timeout=0.0)
    p = Pipeline(cfg)
    p.on_control('/u', v3(T0, 2.0))
    p.on_control('/u', v3(T0 + 1, float('nan')))
    p.on_control('/u', v3(T0 + 2, 1e300))
    p.on_control('/u', NS(header=NS(stamp=NS(sec=100, nanosec=3))))   # no .vector
    p.on_control('/v', v3(T0 + 4, 1.0))                                 # wrong topic
    assert p.control_rejected == {'non_finite': 1, 'out_of_range': 1, 'malformed': 1,
                                  'unknown_topic': 1}
    assert p.rejected == {}                  # the measurement stream's counts are its own
    feed(p, good_stream(3))
    np.testing.assert_array_equal(p.last_estimate.u, [2.0])
    d = p.diagnostics()
    assert d['control_received'] == 5 and d['control_used'] == 1
    assert d['control_rejected_total'] == 4 and d['control_rejected.malformed'] == 1
    assert_accounting(p)
    assert d['used'] + d['rejected_total'] == d['received'] == 3


# -- wrong type --------------------------------------------------------------------------------

def test_message_of_the_wrong_type_is_malformed():
    from geometry_msgs.msg import PointStamped
    from std_msgs.msg import Float64, String
    p, ref = Pipeline(config()), Pipeline(config())
    stream = good_stream(8)
    feed(p, stream[:4])
    feed(ref, stream[:4])
    wrong = PointStamped()
    wrong.header.stamp.sec = 200
    for msg in (wrong, Float64(data=1.0), String(data='1.0'), None, 42, 'x', arr([1.0])):
        assert p.on_measurement('/y', msg) == []
    assert p.rejected == {'malformed': 7}
    assert p.on_measurement('/elsewhere', v3(T0 + 50 * DT, 1.0)) == []
    assert p.rejected['unknown_topic'] == 1
    feed(p, stream[4:])
    feed(ref, stream[4:])
    assert_same_state(p, ref)
    assert_accounting(p)


def test_text_or_object_in_a_scalar_field_is_malformed():
    p = Pipeline(config())
    assert p.on_measurement('/y', v3(T0, 'abc')) == []
    assert p.on_measurement('/y', v3(T0, object())) == []
    assert p.rejected == {'malformed': 2} and p.filter.k == -1


def test_list_in_a_scalar_field_is_rejected():
    p, ref = Pipeline(config()), Pipeline(config())
    assert p.on_measurement('/y', v3(T0, [1.0, 2.0])) == []
    assert p.rejected == {'malformed': 1}
    feed(p, good_stream(3))
    feed(ref, good_stream(3))
    assert_same_state(p, ref)


def test_numeric_string_in_a_field_is_not_parsed():
    p = Pipeline(config())
    assert p.on_measurement('/y', v3(T0, '1e3')) == []
    assert p.rejected == {'malformed': 1}


def test_reader_spec_for_the_wrong_type_fails_at_start_up():
    with pytest.raises(FieldSpecError, match=r"'/imu'.*sensor_msgs/Imu.*vector"):
        compile_reader('sensor_msgs/msg/Imu', ['vector.x'], '/imu')


def test_multi_sensor_steps_use_each_sample_once():
    cfg = config(model__A=[0.9, 0.0, 0.0, 0.8], model__B=[1.0, 0.0, 0.0, 1.0],
                 model__C=[1.0, 0.0, 0.0, 1.0], model__D=[0.5, 0.0, 0.0, 0.5],
                 measurements__names=['a', 'b'],
                 measurements__a__topic='/a', measurements__a__fields=['vector.x'],
                 measurements__b__topic='/b', measurements__b__fields=['vector.x'])
    p = Pipeline(cfg)
    assert p.on_measurement('/a', v3(T0, 1.0))[0].rows == (0,)
    (both,) = p.on_measurement('/b', v3(T0 + 1, 2.0))
    assert both.rows is None and both.k == 0
    np.testing.assert_array_equal(both.y, [1.0, 2.0])
    assert p.on_measurement('/a', v3(T0 + DT, 1.5))
    np.testing.assert_array_equal(p.last_estimate.y, [1.5])       # b's value is not held
    assert p.last_estimate.rows == (0,) and p.rejected == {}


def test_accounting_identity_is_reported_with_several_sensors():
    cfg = config(model__A=[0.9, 0.0, 0.0, 0.8], model__B=[1.0, 0.0, 0.0, 1.0],
                 model__C=[1.0, 0.0, 0.0, 1.0], model__D=[0.5, 0.0, 0.0, 0.5],
                 measurements__names=['a', 'b'],
                 measurements__a__topic='/a', measurements__a__fields=['vector.x'],
                 measurements__b__topic='/b', measurements__b__fields=['vector.x'])
    p = Pipeline(cfg)
    for k in range(10):
        p.on_measurement('/b', v3(T0 + k * DT, 0.1))
        p.on_measurement('/a', v3(T0 + k * DT + 1, 0.2))
    p.on_measurement('/b', v3(T0, float('nan')))
    d = p.diagnostics()
    assert d['used'] + d['rejected_total'] == d['received']


# -- hypothesis: fakes ---------------------------------------------------------------------------

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
garbage_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), finite, finite, finite,
    st.integers(min_value=-2 ** 60, max_value=2 ** 60), st.none(),
    st.text(alphabet='abcxyz_ ', max_size=4), st.booleans(), st.just(object()))
# With sequences in scalar fields too (see test_list_in_a_scalar_field_is_rejected).
garbage_value_full = st.one_of(garbage_value, st.lists(finite, max_size=3))
# Stamps as ints (a string or float sec is a separate hazard, see the tests above).
stamp_sec = st.one_of(st.integers(min_value=-5, max_value=400), st.just(100), st.just(0))


@st.composite
def fake_message(draw, values=garbage_value):
    kind = draw(st.sampled_from(['good', 'good', 'good', 'value', 'no_vector', 'no_header',
                                 'none', 'flat']))
    sec = draw(stamp_sec)
    nsec = draw(st.integers(min_value=0, max_value=SEC - 1))
    header = NS(stamp=NS(sec=sec, nanosec=nsec), frame_id='')
    if kind == 'good':
        return NS(header=header, vector=NS(x=draw(finite), y=0.0, z=0.0))
    if kind == 'value':
        return NS(header=header, vector=NS(x=draw(values), y=0.0, z=0.0))
    if kind == 'no_vector':
        return NS(header=header, point=NS(x=1.0))
    if kind == 'no_header':
        return NS(vector=NS(x=draw(finite)))
    if kind == 'none':
        return None
    return draw(values)


def classify(p, msg, topic='/y'):
    """(used: bool) for one message, and check its accounting."""
    before = (p.diagnostics()['received'], p.rejected_total)
    out = p.on_measurement(topic, msg)
    after = (p.diagnostics()['received'], p.rejected_total)
    assert after[0] == before[0] + 1
    rejected = after[1] - before[1]
    assert rejected == (0 if out else 1)        # used, or rejected once with a reason
    return bool(out)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(fake_message(), min_size=1, max_size=40))
def test_fuzz_fake_messages(messages):
    """Random garbage: never raises; each message used or rejected (with a reason); the
    state equals a fresh pipeline fed only the used messages (rejections leave no trace)."""
    p = Pipeline(config())
    used = [m for m in messages if classify(p, m)]
    assert_accounting(p)
    if used:     # (a time jump may have reset it since, so k can be below len(used) - 1)
        assert p.filter.k >= 0
        assert np.all(np.isfinite(p.filter.x)) and np.all(np.isfinite(p.filter.P))
    ref = Pipeline(config())
    for m in used:
        assert ref.on_measurement('/y', m)
    assert_same_state(p, ref)
    assert set(p.rejected) <= {'malformed', 'non_finite', 'out_of_range', 'zero_stamp',
                               'duplicate', 'too_late', 'below_min_stamp', 'wrong_length'}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(fake_message(garbage_value_full), min_size=1, max_size=40))
def test_fuzz_fake_messages_with_sequences(messages):
    p = Pipeline(config())
    for m in messages:
        classify(p, m)
    assert_accounting(p)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(['measurement', 'control']),
                          st.sampled_from(['/y', '/u', '/nope']), fake_message()),
                min_size=1, max_size=40),
       st.booleans())
def test_fuzz_measurements_and_control_interleaved(items, gating):
    """Measurements and control inputs, on their topics, each other's and an unknown one,
    interleaved (and the NIS gate on or off): every call is taken or rejected with exactly
    one count in its own stream, and both documented identities hold after every call:
    received = used + rejected_total, control_received = control_used +
    control_rejected_total."""
    cfg = config(model__G=[1.0], control__topic='/u', control__timeout=0.5,
                 gating__enabled=gating, gating__probability=0.9)
    p = Pipeline(cfg)
    n = {'measurement': 0, 'control': 0}
    for call, topic, msg in items:
        before = (p.rejected_total, p.control_rejected_total)
        if call == 'control':
            used_before = p.diagnostics()['control_used']
            p.on_control(topic, msg)
            used = p.diagnostics()['control_used'] - used_before
            assert p.rejected_total == before[0]
            assert p.control_rejected_total - before[1] == 1 - used   # used, or rejected once
        else:
            out = p.on_measurement(topic, msg)
            assert p.control_rejected_total == before[1]
            assert (p.rejected_total - before[0]) == (0 if out and not out[0].gated else 1)
        n[call] += 1
        d = p.diagnostics()
        assert d['received'] == n['measurement'] and d['control_received'] == n['control']
        assert d['used'] + d['rejected_total'] == d['received']
        assert d['control_used'] + d['control_rejected_total'] == d['control_received']
        assert d['rejected_total'] == sum(v for k, v in d.items()
                                          if k.startswith('rejected.'))
        assert d['control_rejected_total'] == sum(v for k, v in d.items()
                                                  if k.startswith('control_rejected.'))
    if p.filter.k >= 0:
        assert np.all(np.isfinite(p.filter.x)) and np.all(np.isfinite(p.filter.P))


# -- hypothesis: real rclpy messages ---------------------------------------------

any_double = st.floats(allow_nan=True, allow_infinity=True)
int32 = st.integers(min_value=-2 ** 31, max_value=2 ** 31 - 1)
uint32 = st.integers(min_value=0, max_value=2 ** 32 - 1)


@st.composite
def rclpy_vector3_stamped(draw):
    from geometry_msgs.msg import Vector3Stamped
    m = Vector3Stamped()
    m.header.stamp.sec = draw(st.one_of(int32, st.integers(min_value=99, max_value=110)))
    m.header.stamp.nanosec = draw(st.integers(min_value=0, max_value=SEC - 1))
    m.vector.x = draw(st.one_of(any_double, finite, finite))
    m.vector.y = draw(any_double)
    return m


@st.composite
def rclpy_multiarray(draw):
    from std_msgs.msg import Float64MultiArray
    m = Float64MultiArray()
    m.data = draw(st.lists(st.one_of(finite, finite, any_double), max_size=4))
    return m


@settings(max_examples=40, deadline=None)
@given(st.lists(rclpy_vector3_stamped(), min_size=1, max_size=40))
def test_fuzz_rclpy_vector3_stamped(messages):
    p = Pipeline(config())
    used = [m for m in messages if classify(p, m)]
    assert_accounting(p)
    ref = Pipeline(config())
    for m in used:
        assert ref.on_measurement('/y', m)
    assert_same_state(p, ref)


@settings(max_examples=40, deadline=None)
@given(st.lists(rclpy_multiarray(), min_size=1, max_size=30))
def test_fuzz_rclpy_multiarray_lengths(messages):
    cfg = config(**ARRAY_CFG)
    p = Pipeline(cfg)
    used = []
    for k, m in enumerate(messages):
        before = p.rejected_total
        if p.on_measurement('/y', m, stamp_ns=T0 + k * DT):
            used.append((k, m))
        else:
            assert p.rejected_total == before + 1
    for k, m in used:
        assert len(m.data) == 2 and np.all(np.isfinite(m.data))
        assert np.all(np.abs(m.data) <= MAX_ABS)
    assert_accounting(p)


# -- hypothesis: msg_adapters alone ---------------------------------------------------------------

spec_text = st.one_of(
    st.sampled_from(['vector.x', 'vector', 'header.stamp.sec', 'data', 'data[0]', 'data[0:2]',
                     'data[2:1]', 'data[', 'orientation_covariance[0:9]',
                     'orientation_covariance[0:10]', 'linear_acceleration.y', 'point.z',
                     'header.frame_id', 'a..b', '', '__class__', 'vector.x[0]']),
    st.text(max_size=12))
msg_type = st.sampled_from(['geometry_msgs/msg/Vector3Stamped', 'std_msgs/msg/Float64',
                            'std_msgs/msg/Float64MultiArray', 'sensor_msgs/msg/Imu',
                            'geometry_msgs/msg/PointStamped', 'std_msgs/msg/String',
                            'nope/msg/Nope', 'not a type', 'sensor_msgs/Imu'])


@settings(max_examples=150, deadline=None)
@given(msg_type, st.lists(spec_text, min_size=0, max_size=3))
def test_fuzz_field_specs_fail_only_with_field_spec_error(type_name, specs):
    """Any spec text either compiles or raises FieldSpecError naming the topic; nothing else."""
    try:
        reader = compile_reader(type_name, specs, '/fuzz')
    except FieldSpecError as exc:
        assert "'/fuzz'" in str(exc)
        return
    if any(s.is_array and s.size is None for s in reader.specs):
        assert reader.size is None               # a whole unbounded array: data-dependent
    else:
        assert reader.size == sum(s.size for s in reader.specs) >= 1
    assert all(s.text in specs for s in reader.specs)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(any_double, finite), min_size=0, max_size=12),
       st.sampled_from(['data', 'data[0]', 'data[1:3]', 'data[2:]']))
def test_fuzz_reader_on_real_multiarray(values, spec):
    """The compiled reader returns exactly the slice numpy would, or raises IndexError."""
    from std_msgs.msg import Float64MultiArray
    m = Float64MultiArray()
    m.data = values
    reader = compile_reader('std_msgs/msg/Float64MultiArray', [spec], '/a')
    expected = np.asarray(values, dtype=float)
    idx = {'data': slice(None), 'data[0]': slice(0, 1), 'data[1:3]': slice(1, 3),
           'data[2:]': slice(2, None)}[spec]
    stamp, y = reader.read(m)
    assert stamp is None
    np.testing.assert_array_equal(y, expected[idx])
