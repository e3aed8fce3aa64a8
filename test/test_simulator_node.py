"""The simulator node: two processes with one seed publish one sequence, and it is the core
plant's sequence (rs_estimator.plant.simulate with the same schedule and seed)."""

import numpy as np
import pytest
import yaml

from ros_helpers import NodeProcess, spin_until

pytestmark = pytest.mark.ros

STEPS = 60
DAMAGE_STEP = 25


def _params(topic, truth, seed):
    return {
        'model.dt': 0.01, 'model.A': [0.9, 0.1, 0.0, 0.8], 'model.B': [0.3, 0.0, 0.1, 0.2],
        'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.25],
        'model.G': [0.0, 1.0],
        'simulator.seed': seed, 'simulator.rate': 100.0, 'simulator.rate_factor': 4.0,
        'simulator.steps': STEPS, 'simulator.start_time': 1000.0,
        'simulator.x0': [1.0, -1.0],
        'simulator.measurement.topic': topic,
        'simulator.measurement.type': 'std_msgs/msg/Float64MultiArray',
        'simulator.measurement.fields': ['data'],
        'simulator.measurement.qos': 'reliable', 'simulator.measurement.depth': 1000,
        'simulator.ground_truth.topic': truth,
        'simulator.control.topic': topic + '_u',
        'simulator.control.type': 'geometry_msgs/msg/Vector3Stamped',
        'simulator.control.profile': 'square', 'simulator.control.amplitude': 0.5,
        'simulator.control.period': 0.2,
        'simulator.damage.step': DAMAGE_STEP, 'simulator.damage.A': [0.5, 0.0, 0.0, 0.5],
        'simulator.wait_for_subscribers': 1, 'simulator.wait_for_truth_subscribers': 1,
    }


def test_same_seed_same_sequence_equal_to_core_plant(ros_domain, tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from rs_estimator.config import load_simulator_config
    from rs_estimator.plant import simulate

    sims, procs = {}, []
    for name, topic, seed in (('sim_a', '/a/y', 11), ('sim_b', '/b/y', 11), ('sim_c', '/c/y', 12)):
        params = _params(topic, topic + '_truth', seed)
        path = tmp_path / f'{name}.yaml'
        path.write_text(yaml.safe_dump({name: {'ros__parameters': params}}))
        sims[name] = (topic, params)
        procs.append(NodeProcess('simulator_node', ros_domain,
                                 ['-r', f'__node:={name}', '--params-file', str(path)]))
    rclpy.init()
    node = rclpy.create_node('sim_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        got = {n: ([], []) for n in sims}
        for name, (topic, _) in sims.items():
            ys, xs = got[name]
            node.create_subscription(Float64MultiArray, topic, ys.append, qos)
            node.create_subscription(JointState, topic + '_truth', xs.append, qos)
        # Each simulator waits for our subscriptions (simulator.wait_for_*subscribers).
        spin_until(node, lambda: all(len(y) >= STEPS and len(x) >= STEPS
                                     for y, x in got.values()), 30.0,
                   what=f'{STEPS} samples from each simulator')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [p.wait(15.0) for p in procs]
        for p in procs:
            p.stop()
    assert codes == [0, 0, 0], [p.output() for p in procs]

    Y = {n: np.array([list(m.data) for m in got[n][0]]) for n in sims}
    X = {n: np.array([list(m.position) for m in got[n][1]]) for n in sims}
    stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in got['sim_a'][1]]
    assert stamps == [1000 * 10 ** 9 + k * 10 ** 7 for k in range(STEPS)]
    np.testing.assert_array_equal(Y['sim_a'], Y['sim_b'])
    np.testing.assert_array_equal(X['sim_a'], X['sim_b'])
    assert not np.array_equal(Y['sim_a'], Y['sim_c'])

    # The reference: the core simulation with the same schedule (damage), seed and input.
    cfg = load_simulator_config(sims['sim_a'][1])
    U = np.array([cfg.control_at(k) for k in range(STEPS)])
    ref = simulate(cfg.schedule, STEPS, seed=11, x0=[1.0, -1.0], U=U)
    np.testing.assert_array_equal(Y['sim_a'], ref.y)
    np.testing.assert_array_equal(X['sim_a'], ref.x)
    assert cfg.schedule.model_at(DAMAGE_STEP).A[0, 0] == 0.5
    assert set(np.unique(U)) == {-0.5, 0.5}
