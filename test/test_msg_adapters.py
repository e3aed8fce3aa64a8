"""msg_adapters on real rclpy messages, on plain fakes, and against the .msg definitions."""

import math
import os
from types import SimpleNamespace as NS

import numpy as np
import pytest

from msg_adapters import (FieldSpecError, ModelLayout, VectorCovLayout, compile_reader,
                          compile_writer, decode_diagnostics, decode_indexed, decode_vector_cov,
                          fields_of, fill_diagnostics, has_header, normalize_type)
from msg_adapters.types import _BUILTIN, parse_definition


def _stamped(sec, nsec, **fields):
    return NS(header=NS(stamp=NS(sec=sec, nanosec=nsec), frame_id=''), **fields)


def test_builtin_table_matches_installed_msg_files():
    # The built-in definitions are a cache of the .msg files: compare them where installed.
    share = os.path.join(os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)[0] or
                         os.sys.prefix, 'share')
    checked = 0
    for name, text in _BUILTIN.items():
        pkg, msg = name.split('/')
        path = os.path.join(share, pkg, 'msg', msg + '.msg')
        if not os.path.isfile(path):
            continue
        with open(path) as f:
            assert parse_definition(f.read(), pkg) == parse_definition(text, pkg), name
        checked += 1
    if checked == 0:
        pytest.skip('no .msg files installed')
    assert checked >= 10


def test_rclpy_field_names_agree_with_definitions():
    from geometry_msgs.msg import PointStamped, Vector3Stamped
    from sensor_msgs.msg import Imu
    from std_msgs.msg import Float64, Float64MultiArray
    for cls in (Float64, Float64MultiArray, Vector3Stamped, PointStamped, Imu):
        type_name = cls.__module__.split('.')[0] + '/' + cls.__name__
        assert [n for n, _ in fields_of(type_name)] == list(cls.get_fields_and_field_types())


def test_readers_on_rclpy_messages():
    from geometry_msgs.msg import PointStamped, Vector3Stamped
    from sensor_msgs.msg import Imu
    from std_msgs.msg import Float64, Float64MultiArray
    v = Vector3Stamped()
    v.header.stamp.sec, v.header.stamp.nanosec = 12, 345
    v.vector.x, v.vector.y, v.vector.z = 1.5, -2.0, 3.25
    stamp, y = compile_reader('geometry_msgs/msg/Vector3Stamped', ['vector.z', 'vector.x'],
                              '/v').read(v)
    assert stamp == 12 * 10 ** 9 + 345 and y.tolist() == [3.25, 1.5]
    p = PointStamped()
    p.point.z = 7.0
    assert compile_reader('geometry_msgs/PointStamped', ['point.z'], '/p').read(p)[1] == [7.0]
    imu = Imu()
    imu.linear_acceleration.y = 9.81
    imu.orientation_covariance[4] = 0.5
    r = compile_reader('sensor_msgs/msg/Imu', ['linear_acceleration.y',
                                               'orientation_covariance[3:6]'], '/imu')
    assert r.size == 4 and r.read(imu)[1].tolist() == [9.81, 0.0, 0.5, 0.0]
    f = Float64(data=2.5)
    assert compile_reader('std_msgs/msg/Float64', ['data'], '/f').read(f) == (None, [2.5])
    a = Float64MultiArray(data=[1.0, 2.0, 3.0])
    r = compile_reader('std_msgs/msg/Float64MultiArray', ['data[1:3]'], '/a')
    assert r.size == 2 and r.read(a)[1].tolist() == [2.0, 3.0]
    r = compile_reader('std_msgs/msg/Float64MultiArray', ['data'], '/a')
    assert r.size is None and r.read(a)[1].tolist() == [1.0, 2.0, 3.0]
    assert compile_reader('std_msgs/msg/Float64MultiArray', ['data[2]'], '/a').read(a)[1] == [3.0]


def test_readers_on_fakes_and_mcap_like_objects():
    # Plain attribute access only: a SimpleNamespace (as mcap_ros2 decodes) works the same.
    msg = _stamped(3, 4, vector=NS(x=1.0, y=2.0, z=3.0))
    stamp, y = compile_reader('geometry_msgs/Vector3Stamped', ['vector.y'], '/v').read(msg)
    assert stamp == 3_000_000_004 and y.tolist() == [2.0]
    arr = NS(layout=None, data=(4.0, 5.0))
    assert compile_reader('std_msgs/Float64MultiArray', ['data'], '/a').read(arr)[1].tolist() \
        == [4.0, 5.0]


def test_array_fields_are_read_into_an_owned_array():
    """The estimator keeps what a reader returns in its history: a message written to
    afterwards (an rclpy array field, numpy or array.array, or a fake's) leaves it alone."""
    import array
    from sensor_msgs.msg import Imu
    from std_msgs.msg import Float64MultiArray
    imu = Imu()
    imu.orientation_covariance[4] = 0.5
    r = compile_reader('sensor_msgs/msg/Imu', ['orientation_covariance[3:6]'], '/imu')
    ros = Float64MultiArray(data=[1.0, 2.0, 3.0])
    cases = [(r, imu, lambda: imu.orientation_covariance.__setitem__(4, 9.0), [0.0, 0.5, 0.0]),
             (compile_reader('std_msgs/msg/Float64MultiArray', ['data'], '/a'), ros,
              lambda: ros.data.__setitem__(0, 9.0), [1.0, 2.0, 3.0])]
    for data in (np.array([1.0, 2.0]), array.array('d', [1.0, 2.0])):
        fake = NS(layout=None, data=data)
        cases.append((compile_reader('std_msgs/msg/Float64MultiArray', ['data[0:2]'], '/a'),
                      fake, lambda d=data: d.__setitem__(0, 9.0), [1.0, 2.0]))
    for reader, msg, write, want in cases:
        y = reader.read(msg)[1]
        write()
        assert y.tolist() == want


@pytest.mark.parametrize('spec, fragment', [
    ('vector.w', "has no field 'w'"),
    ('header.frame_id', 'not a numeric field'),
    ('vector', 'not a numeric field'),
    ('vector.x[0]', 'indexes the scalar'),
    ('data', "has no field 'data'"),
    ('vector..x', 'is not of the form'),
    ('vector.x.y', 'has no sub-fields'),
])
def test_bad_field_spec_names_topic_type_and_field(spec, fragment):
    with pytest.raises(FieldSpecError) as info:
        compile_reader('geometry_msgs/msg/Vector3Stamped', [spec], '/imu/acc')
    text = str(info.value)
    assert fragment in text and '/imu/acc' in text and 'geometry_msgs/Vector3Stamped' in text
    assert spec in text


def test_bad_slices_and_types():
    with pytest.raises(FieldSpecError, match='past the end'):
        compile_reader('sensor_msgs/Imu', ['orientation_covariance[0:10]'], '/i')
    with pytest.raises(FieldSpecError, match='selects no entries'):
        compile_reader('std_msgs/Float64MultiArray', ['data[2:2]'], '/a')
    with pytest.raises(FieldSpecError, match='unknown'):
        compile_reader('nosuch_msgs/msg/Thing', ['x'], '/t')
    with pytest.raises(FieldSpecError, match='pkg/msg/Name'):
        normalize_type('Vector3Stamped')
    assert normalize_type('geometry_msgs/msg/Vector3') == 'geometry_msgs/Vector3'


def test_types_from_msg_files_beyond_the_builtin_table():
    # nav_msgs/Odometry is not built in: its definition is parsed from the installed .msg.
    if not has_header('nav_msgs/msg/Odometry'):
        pytest.skip('nav_msgs not installed')
    r = compile_reader('nav_msgs/msg/Odometry', ['twist.twist.linear.x', 'pose.covariance[0]'],
                       '/odom')
    from nav_msgs.msg import Odometry
    o = Odometry()
    o.twist.twist.linear.x = 2.0
    o.pose.covariance[0] = 0.1
    o.header.stamp.sec = 5
    assert r.read(o) == (5 * 10 ** 9, pytest.approx([2.0, 0.1]))


def test_writer_is_the_inverse_of_the_reader():
    from geometry_msgs.msg import Vector3Stamped
    from std_msgs.msg import Float64MultiArray
    for type_name, cls, fields, y in (
            ('geometry_msgs/msg/Vector3Stamped', Vector3Stamped, ['vector.y', 'vector.x'],
             [1.25, -3.5]),
            ('std_msgs/msg/Float64MultiArray', Float64MultiArray, ['data'], [1.0, 2.0, 3.0]),
            ('std_msgs/msg/Float64MultiArray', Float64MultiArray, ['data[0:2]'], [4.0, 5.0])):
        msg = cls()
        compile_writer(type_name, fields, '/t', 'base').write(msg, y, 7_000_000_001)
        stamp, back = compile_reader(type_name, fields, '/t').read(msg)
        assert back.tolist() == y
        if stamp is not None:
            assert stamp == 7_000_000_001 and msg.header.frame_id == 'base'


def test_state_and_model_layouts_round_trip_on_rclpy_and_fakes():
    from sensor_msgs.msg import JointState
    x = np.array([1.0, -2.0])
    P = np.array([[0.5, 0.1], [0.1, 0.25]])
    layout = VectorCovLayout(['position', 'velocity'], 'map')
    for msg in (JointState(), _stamped(0, 0, name=[], position=[])):
        layout.fill(msg, 1_500_000_000, x, P)
        assert list(msg.name) == ['position', 'velocity', 'P[0,0]', 'P[0,1]', 'P[1,0]',
                                  'P[1,1]']
        assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 500_000_000
        stamp, x2, P2 = decode_vector_cov(msg)
        assert stamp == 1_500_000_000
        np.testing.assert_array_equal(x2, x)
        np.testing.assert_array_equal(P2, P)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    C = np.array([[1.0, 0.5]])
    msg = ModelLayout(2, 1).fill(JointState(), 5, A, C)
    mats = decode_indexed(msg)
    np.testing.assert_array_equal(mats['A'], A)
    np.testing.assert_array_equal(mats['C'], C)


def test_diagnostics_round_trip():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    msg = fill_diagnostics(DiagnosticArray(), DiagnosticStatus, KeyValue, 10, 'est', '/est',
                           'WARN', 'hello', {'theta': 0.5, 'mode': 'rs', 'ok': True,
                                             'A_hat': [1.0, 2.0], 'nan': math.nan})
    d = decode_diagnostics(msg)['est']
    assert d['level'] == 1 and d['message'] == 'hello'
    assert d['values'] == {'theta': '0.5', 'mode': 'rs', 'ok': 'true', 'A_hat': '[1.0, 2.0]',
                           'nan': 'nan'}


def test_reused_message_carries_the_latest_values():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    layout = VectorCovLayout(['a', 'b'], 'map')
    msg = JointState()
    sent = []
    for k in range(3):
        layout.fill(msg, 10 + k, [k, -k], np.full((2, 2), float(k)), reuse=True)
        sent.append(deserialize_message(serialize_message(msg), JointState))
    for k, m in enumerate(sent):
        stamp, x, P = decode_vector_cov(m)
        assert stamp == 10 + k and x.tolist() == [k, -k] and P.tolist() == [[k, k], [k, k]]
        assert m.header.frame_id == 'map' and list(m.name)[:2] == ['a', 'b']
