"""The estimator node's time (issue 13) across processes: the fixed-rate output on the node
clock, /diagnostics while use_sim_time waits for /clock. Real rclpy clients here, the node
in its own process."""

import time

import numpy as np
import pytest
import yaml

from rs_estimator.config import load_config
from rs_estimator.pipeline import Pipeline

from conftest import stamped_vector
from ros_helpers import NodeProcess, spin_until, wait_matched

pytestmark = pytest.mark.ros

EST = {
    'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0], 'model.D': [0.5], 'filter.mode': 'rs', 'filter.theta': 0.01,
    'filter.Q': [1.0, 0.0, 0.0, 0.5],
    'measurements.names': ['pos'], 'measurements.pos.topic': '/tn/pos',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'], 'measurements.pos.qos': 'reliable',
    'measurements.pos.depth': 1000, 'output.depth': 1000, 'diagnostics.period': 0.2,
    'model.state_names': ['position', 'velocity'],
}


def _start(tmp_path, ros_domain, **params):
    path = tmp_path / 'est.yaml'
    path.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': dict(EST, **params)}}))
    return NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_fixed_rate_output_is_the_prediction_to_the_grid_time(tmp_path, ros_domain):
    """output.rate = 100 Hz: ~/state keeps coming after the samples stop, stamped on the
    grid t_k + m Δt, each equal to Pipeline.predict_to of a pipeline fed the same samples."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    est = _start(tmp_path, ros_domain, **{'output.rate': 100.0})
    rclpy.init()
    node = rclpy.create_node('tn_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Vector3Stamped, '/tn/pos', qos)
        states, diags = [], []
        sub = node.create_subscription(JointState, '/rs_estimator/state', states.append, qos)
        from diagnostic_msgs.msg import DiagnosticArray
        node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        wait_matched(node, pub, 1, 30.0, [est])
        wait_matched(node, sub, 1, 30.0, [est])
        ref = Pipeline(load_config(EST))
        t0 = node.get_clock().now().nanoseconds
        for k in range(20):
            m = stamped_vector(t0 + k * 10_000_000, float(np.sin(0.3 * k)))
            msg = Vector3Stamped()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t0 + k * 10_000_000,
                                                                    1_000_000_000)
            msg.vector.x = m.vector.x
            pub.publish(msg)
            ref.on_measurement('/tn/pos', m, t0 + k * 10_000_000)
        t_last = t0 + 19 * 10_000_000
        try:
            spin_until(node, lambda: len(states) >= 2 and _stamp(states[-1]) > t_last
                       + 300_000_000, 30.0, what='predictions 0.3 s past the last sample')
        except AssertionError as exc:
            raise AssertionError(f'{exc}: {len(states)} states; {est.output()}; '
                                 f'{diags[-1:]}') from None
        later = [s for s in states if _stamp(s) > t_last]
        assert len(later) >= 20
        for s in later:
            st = _stamp(s)
            assert (st - t0) % 10_000_000 == 0, st            # on the grid
            want = ref.predict_to(st)
            assert want.stamp_ns == st
            pos = dict(zip(s.name, s.position))
            np.testing.assert_allclose([pos['position'], pos['velocity']], want.x,
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(pos['P[1,1]'], want.P[1, 1], rtol=1e-12)
        # the stamps of the fixed-rate output only increase (one per timer tick or more)
        stamps = [_stamp(s) for s in later]
        assert stamps == sorted(stamps)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = est.stop()
    assert code == 0, est.output()


def test_use_sim_time_without_clock_still_publishes_diagnostics(tmp_path, ros_domain):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    est = _start(tmp_path, ros_domain, use_sim_time=True)
    rclpy.init()
    node = rclpy.create_node('tn_diag_probe')
    try:
        got = []
        node.create_subscription(DiagnosticArray, '/diagnostics', got.append, 10)
        spin_until(node, lambda: any('waiting for /clock' in st.message for m in got
                                     for st in m.status), 30.0, what='a waiting diagnostic')
        st = next(st for m in got for st in m.status if 'waiting for /clock' in st.message)
        assert st.level == b'\x01'      # WARN
        assert time.time_ns() - _stamp(got[-1]) < 60 * 10 ** 9     # stamped on wall time
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = est.stop()
    assert code == 0, est.output()
