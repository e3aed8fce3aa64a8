"""The estimator node in the multiple-model mode, across processes: a real rclpy client sets
filter.mode mm through the parameter service while data flow, and reads ~/state and the
model probabilities on ~/model; both equal the library's bank run on the same messages from
the step the switch took effect at. The messages and the node's own /parameter_events,
written to a bag by rosbags' writer, replay (rs-bag replay's step engine, following the
recorded change) to the node's numbers bit for bit, probabilities included."""

import time

import numpy as np
import pytest
import yaml

from rs_estimator.filters import KalmanFilter
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.multiple_model import MultipleModelFilter
from rs_estimator.plant import simulate

pytestmark = pytest.mark.ros

DT = 0.01
NOMINAL = LinearGaussianModel(0.6, 0.1, 1.0, 0.1)
DAMAGED = LinearGaussianModel(0.97, 0.1, 1.0, 0.1)
PRIOR = [0.7, 0.3]
N_KF, N_MM = 15, 35


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_mode_mm_set_at_run_time_publishes_the_bank_and_its_probabilities(ros_domain,
                                                                          tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from rcl_interfaces.msg import ParameterEvent
    from rclpy.serialization import serialize_message

    from msg_adapters import decode_probabilities, decode_vector_cov
    from ros_helpers import NodeProcess, spin_until, wait_matched

    path = tmp_path / 'mm.yaml'
    path.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': {
        'model.dt': DT, 'model.A': [0.6], 'model.B': [0.1], 'model.C': [1.0],
        'model.D': [0.1], 'filter.mode': 'kf', 'mm.models.names': ['nominal', 'damaged'],
        'mm.models.damaged.A': [0.97], 'mm.prior': PRIOR, 'measurements.names': ['meas'],
        'measurements.meas.topic': '/mm_test/y', 'measurements.meas.qos': 'reliable',
        'measurements.meas.depth': 1000}}}))
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])
    rclpy.init()
    node = rclpy.create_node('mm_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        states, models = {}, {}
        subs = [node.create_subscription(JointState, '/rs_estimator/state',
                                         lambda m: states.__setitem__(_stamp(m), m), qos),
                node.create_subscription(JointState, '/rs_estimator/model',
                                         lambda m: models.__setitem__(_stamp(m), m), qos)]
        pub = node.create_publisher(Vector3Stamped, '/mm_test/y', qos)
        diags, events = [], []
        node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        node.create_subscription(ParameterEvent, '/parameter_events', events.append, qos)
        for s in subs:
            wait_matched(node, s, 1, 30.0, [est])
        wait_matched(node, pub, 1, 30.0, [est])
        # The node publishes an output only once its own matched event has counted our
        # subscriber: two diagnostics periods of its executor have run those events.
        spin_until(node, lambda: len(diags) >= 2, 15.0, what='two /diagnostics')
        y = simulate(DAMAGED, N_KF + N_MM, seed=4).y[:, 0]
        sent = []
        t0 = (time.time_ns() // 10 ** 9 - 5) * 10 ** 9       # in the past: never future
        stamps = [t0 + k * 10 ** 7 for k in range(N_KF + N_MM)]

        def publish(k):
            m = Vector3Stamped()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamps[k], 10 ** 9)
            m.vector.x = float(y[k])
            pub.publish(m)
            sent.append(serialize_message(m))
            spin_until(node, lambda: stamps[k] in states, 15.0, what=f'the estimate {k}')

        for k in range(N_KF):
            publish(k)
        client = AsyncParameterClient(node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=15.0)
        future = client.set_parameters([Parameter('filter.mode', value='mm')])
        spin_until(node, future.done, 15.0, what='set filter.mode')
        assert future.result().results[0].successful, future.result()
        spin_until(node, lambda: any(e.node == '/rs_estimator' and any(
            p.name == 'filter.mode' for p in e.changed_parameters) for e in events),
            15.0, what='the parameter event of filter.mode')
        for k in range(N_KF, N_KF + N_MM):
            publish(k)
        spin_until(node, lambda: all(s in models for s in stamps[N_KF:]), 15.0,
                   what='~/model of every mm step')
    finally:
        node.destroy_node()
        rclpy.shutdown()
        est.stop()

    # The library on the same values: the KF, then from step N_KF the bank started from the
    # KF's estimate with μ = mm.prior (the switch takes effect at the next step).
    kf = KalmanFilter(NOMINAL)
    for k in range(N_KF):
        kf.step([y[k]])
        _, x, _ = decode_vector_cov(states[stamps[k]])
        np.testing.assert_allclose(x, kf.x, rtol=1e-13, atol=1e-15)
        assert decode_probabilities(models.get(stamps[k], JointState())) == {}
    bank = MultipleModelFilter(ModelSet([NOMINAL, DAMAGED], probabilities=PRIOR))
    bank.start_from(kf.state)
    for k in range(N_KF, N_KF + N_MM):
        bank.step([y[k]])
        _, x, P = decode_vector_cov(states[stamps[k]])
        np.testing.assert_allclose(x, bank.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(P, bank.P, rtol=1e-12, atol=1e-14)
        mu = decode_probabilities(models[stamps[k]])
        assert list(mu) == ['nominal', 'damaged']
        assert abs(sum(mu.values()) - 1.0) < 1e-12
        np.testing.assert_allclose(list(mu.values()), bank.probabilities, rtol=1e-10,
                                   atol=1e-13)
    assert bank.probabilities[1] > 0.9          # the data are the damaged model's

    # rs-bag replay of the same messages and the node's recorded change: bit for bit.
    from rosbags.rosbag2 import StoragePlugin, Writer

    from rs_estimator.bag.replay import replay, variants
    event = next(e for e in events if e.node == '/rs_estimator' and any(
        p.name == 'filter.mode' for p in e.changed_parameters))
    bag = tmp_path / 'mm_bag'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cy = w.add_connection('/mm_test/y', 'geometry_msgs/msg/Vector3Stamped',
                              typestore=_typestore())
        ce = w.add_connection('/parameter_events', 'rcl_interfaces/msg/ParameterEvent',
                              typestore=_typestore())
        for k, raw in enumerate(sent):
            if k == N_KF:
                w.write(ce, stamps[k] - 5_000_000, serialize_message(event))
            w.write(cy, stamps[k], raw)
    out = tmp_path / 'replayed'
    res = replay(str(bag), variants(str(path)), output=str(out), progress=False)
    assert res.engine == 'step' and res.warnings == [] and res.error is None
    (r,) = res.results
    assert np.array_equal(r.stamps, stamps)
    for k, s in enumerate(stamps):
        _, x, P = decode_vector_cov(states[s])
        assert np.array_equal(r.x[k], x) and np.array_equal(r.P[k], P), k
        if k >= N_KF:
            assert np.array_equal(r.probabilities[k], list(
                decode_probabilities(models[s]).values())), k
        else:
            assert np.all(np.isnan(r.probabilities[k]))
    # and the output bag's /rs_estimator/model carries them, read back by rosbags
    got = _read_model(out, '/rs_estimator/model')
    assert [s for s, _ in got] == stamps
    for (s, mu), k in zip(got, range(len(stamps))):
        if k >= N_KF:
            assert mu == decode_probabilities(models[s])
        else:
            assert mu == {}


def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _read_model(path, topic):
    from rosbags.highlevel import AnyReader

    from msg_adapters import decode_probabilities
    out = []
    with AnyReader([path], default_typestore=_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, t, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            out.append((t, decode_probabilities(m)))
    return out
