"""rs_estimator.wire against rclpy's own serialisation and the typed msg_adapters path."""

import numpy as np
import pytest

from msg_adapters import compile_reader, ModelLayout, VectorCovLayout
from rs_estimator.wire import CdrError, RawReader, RawVectorWriter, Unsupported

rclpy_serialization = pytest.importorskip('rclpy.serialization')
serialize, deserialize = rclpy_serialization.serialize_message, \
    rclpy_serialization.deserialize_message

FRAMES = ['', 'a', 'map', 'base_link', 'imu_link_0123456789', 'x' * 37]


def _stamp(msg, rng):
    msg.header.stamp.sec = int(rng.integers(0, 2**31 - 1))
    msg.header.stamp.nanosec = int(rng.integers(0, 999_999_999))
    msg.header.frame_id = str(rng.choice(FRAMES))


def _vector3(rng):
    from geometry_msgs.msg import Vector3Stamped
    m = Vector3Stamped()
    _stamp(m, rng)
    m.vector.x, m.vector.y, m.vector.z = (float(v) for v in rng.standard_normal(3))
    return m


def _point(rng):
    from geometry_msgs.msg import PointStamped
    m = PointStamped()
    _stamp(m, rng)
    m.point.x, m.point.y, m.point.z = (float(v) for v in rng.standard_normal(3) * 1e3)
    return m


def _imu(rng):
    from sensor_msgs.msg import Imu
    m = Imu()
    _stamp(m, rng)
    m.orientation.w = float(rng.standard_normal())
    m.angular_velocity.x, m.angular_velocity.z = (float(v) for v in rng.standard_normal(2))
    m.linear_acceleration.y = float(rng.standard_normal())
    m.orientation_covariance = rng.standard_normal(9).tolist()
    m.angular_velocity_covariance = rng.standard_normal(9).tolist()
    return m


def _float64(rng):
    from std_msgs.msg import Float64
    return Float64(data=float(rng.standard_normal()))


def _multi(rng):
    from std_msgs.msg import Float64MultiArray
    m = Float64MultiArray()
    m.layout.data_offset = int(rng.integers(0, 5))
    m.data = rng.standard_normal(int(rng.integers(0, 7))).tolist()
    return m


CASES = [
    ('geometry_msgs/msg/Vector3Stamped', ['vector.x'], _vector3),
    ('geometry_msgs/msg/Vector3Stamped', ['vector.z', 'vector.x', 'vector.y'], _vector3),
    ('geometry_msgs/msg/PointStamped', ['point.z'], _point),
    ('sensor_msgs/msg/Imu', ['linear_acceleration.y'], _imu),
    ('sensor_msgs/msg/Imu', ['angular_velocity.x', 'orientation_covariance[2:5]',
                             'angular_velocity_covariance[8]', 'orientation.w'], _imu),
    ('std_msgs/msg/Float64', ['data'], _float64),
    ('std_msgs/msg/Float64MultiArray', ['data'], _multi),
    ('std_msgs/msg/Float64MultiArray', ['data[1]', 'data[0:3]', 'layout.data_offset'], _multi),
]


@pytest.mark.parametrize('type_name,fields,make', CASES)
def test_raw_read_equals_the_typed_reader(type_name, fields, make):
    """Random messages, frame ids and sequence lengths changing from one to the next (each
    change re-plans the layout): stamp and values equal the attribute-access reader's."""
    raw_reader = RawReader(type_name, fields)
    typed = compile_reader(type_name, fields).read
    rng = np.random.default_rng(len(fields))
    for _ in range(200):
        msg = make(rng)
        stamp, values = raw_reader.read(serialize(msg))
        want_stamp, want = typed(msg)
        assert stamp == want_stamp
        np.testing.assert_array_equal(values, want)
        assert values.dtype == np.float64


def test_a_layout_the_reader_cannot_plan_goes_to_the_fallback():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    msg = Float64MultiArray(data=[1.0, 2.0, 3.0])
    msg.layout.dim = [MultiArrayDimension(label='x', size=3, stride=3)]
    raw = serialize(msg)
    with pytest.raises(CdrError):
        RawReader('std_msgs/msg/Float64MultiArray', ['data']).read(raw)
    typed = compile_reader('std_msgs/msg/Float64MultiArray', ['data']).read
    reader = RawReader('std_msgs/msg/Float64MultiArray', ['data'],
                       fallback=lambda b: typed(deserialize(b, Float64MultiArray)))
    stamp, values = reader.read(raw)
    assert stamp is None and values.tolist() == [1.0, 2.0, 3.0]


def test_garbled_bytes_raise_a_value_error():
    from geometry_msgs.msg import Vector3Stamped
    reader = RawReader('geometry_msgs/msg/Vector3Stamped', ['vector.x'])
    good = serialize(Vector3Stamped())
    reader.read(good)
    for bad in (good[:20], b'', b'\x00\x00\x00\x00' + good[4:], good[:12] + b'\xff' * 32):
        with pytest.raises(ValueError):
            reader.read(bad)
    assert reader.read(good)[1].tolist() == [0.0]      # and a good one still reads


def test_non_numeric_fields_are_left_to_the_typed_path():
    with pytest.raises(Exception) as info:
        RawReader('sensor_msgs/msg/JointState', ['name'])
    assert info.type.__name__ == 'FieldSpecError'
    assert issubclass(Unsupported, ValueError)


@pytest.mark.parametrize('N', [1, 2, 6])
def test_output_bytes_deserialise_to_the_typed_outputs(N):
    from sensor_msgs.msg import JointState
    rng = np.random.default_rng(N)
    names = [f's{i}' for i in range(N)]
    state = VectorCovLayout(names, 'odom')
    writer = RawVectorWriter(state.names, 'odom')
    for stamp in (0, 1, 1_700_000_000_123_456_789, 2**31 * 1_000_000_000 - 1):
        x, P = rng.standard_normal(N), rng.standard_normal((N, N))
        got = deserialize(writer.encode(stamp, x, P), JointState)
        want = state.fill(JointState(), stamp, x, P)
        assert (got.header.stamp.sec, got.header.stamp.nanosec) == \
            (want.header.stamp.sec, want.header.stamp.nanosec)
        assert got.header.frame_id == want.header.frame_id == 'odom'
        assert list(got.name) == list(want.name)
        np.testing.assert_array_equal(got.position, want.position)
        assert len(got.velocity) == len(got.effort) == 0
    model = ModelLayout(N, 3, 'odom')
    mw = RawVectorWriter(model.names, 'odom')
    A, C = rng.standard_normal((N, N)), rng.standard_normal((3, N))
    got = deserialize(mw.encode(5, A, C), JointState)
    want = model.fill(JointState(), 5, A, C)
    assert list(got.name) == list(want.name)
    np.testing.assert_array_equal(got.position, want.position)
    with pytest.raises(ValueError):
        mw.encode(5, A)
