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


# -- several sensors (issue 13 item 8) ------------------------------------------------------

SENSOR_STEPS = 120
T0_NS = 500 * 10 ** 9
SENSORS = {
    # name: (rows, type, fields, divisor, latency s, drop probability, jitter s)
    'fix': ([0, 1], 'geometry_msgs/msg/Vector3Stamped', ['vector.x'], 1, 0.0, 0.3, 0.025),
    'rate': ([1, 2], 'geometry_msgs/msg/Vector3Stamped', ['vector.x'], 4, 0.03, 0.2, 0.0),
    'pair': ([0, 2], 'geometry_msgs/msg/Vector3Stamped', ['vector.x', 'vector.y'], 5, 0.005,
             0.5, 0.05),
}


def _sensor_params():
    p = {'model.dt': 0.01, 'model.A': [0.95, 0.1, 0.0, 0.9], 'model.B': [0.3, 0.0, 0.1, 0.2],
         'model.C': [1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
         'model.D': [0.5, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.1],
         'simulator.seed': 21, 'simulator.rate_factor': 4.0, 'simulator.steps': SENSOR_STEPS,
         'simulator.start_time': T0_NS / 1e9, 'simulator.x0': [1.0, -1.0],
         'simulator.ground_truth.topic': '/sens/truth', 'simulator.measurement.depth': 1000,
         'simulator.sensors.names': list(SENSORS),
         'simulator.wait_for_subscribers': 1, 'simulator.wait_for_truth_subscribers': 1}
    for name, (rows, ty, fields, div, lat, drop, jit) in SENSORS.items():
        q = f'simulator.sensors.{name}.'
        p.update({q + 'rows': rows, q + 'topic': f'/sens/{name}', q + 'type': ty,
                  q + 'fields': fields, q + 'divisor': div, q + 'latency': lat,
                  q + 'drop_probability': drop, q + 'jitter': jit, q + 'qos': 'reliable',
                  q + 'depth': 1000})
    return p


def test_several_sensors_publish_the_pure_schedule(ros_domain, tmp_path):
    """Three sensors (rows of C, divisor, latency, loss, jitter) received by a subscriber
    here: which samples arrive, on which steps, with which values, stamped with the true
    sample time, in the order and not before the time rs_estimator.sensors says."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from rs_estimator.config import load_simulator_config
    from rs_estimator.plant import simulate
    from rs_estimator.sensors import SensorSchedule

    params = _sensor_params()
    path = tmp_path / 'sim.yaml'
    path.write_text(yaml.safe_dump({'gauss_markov_simulator': {'ros__parameters': params}}))
    cfg = load_simulator_config(params)
    # the pure schedule and the core plant: what should arrive
    ref = simulate(cfg.schedule, SENSOR_STEPS, seed=21, x0=[1.0, -1.0])
    sched = SensorSchedule(cfg.sensors, cfg.seed)
    dt_ns = 10 ** 7
    for k in range(SENSOR_STEPS):
        sched.sample(k, T0_NS + k * dt_ns, ref.y[k])
    plan = sched.due(None)
    names = list(SENSORS)

    proc = NodeProcess('simulator_node', ros_domain, ['--params-file', str(path)],
                       log_dir=str(tmp_path))
    rclpy.init()
    node = rclpy.create_node('sensor_probe')
    got = []            # (source timestamp, sensor, msg); sensor None: the truth
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for name in names:
            node.create_subscription(
                Vector3Stamped, f'/sens/{name}',
                lambda m, info, n=name: got.append((info['source_timestamp'], n, m)), qos)
        node.create_subscription(
            JointState, '/sens/truth',
            lambda m, info: got.append((info['source_timestamp'], None, m)), qos)
        spin_until(node, lambda: len(got) >= SENSOR_STEPS + len(plan), 30.0,
                   what=f'{SENSOR_STEPS} truth and {len(plan)} sensor messages')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = proc.wait(15.0)
        proc.stop()
    assert code == 0, proc.output()
    assert len(got) == SENSOR_STEPS + len(plan)

    got.sort(key=lambda e: e[0])            # the simulator's publication order
    stamp = (lambda m: m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec)
    truth = [(t, stamp(m)) for t, n, m in got if n is None]
    assert [s for _, s in truth] == [T0_NS + k * dt_ns for k in range(SENSOR_STEPS)]
    sensors = [(t, n, m) for t, n, m in got if n is not None]
    # which samples, in which order, with which values: the schedule's, y of the core plant
    assert [(n, stamp(m)) for _, n, m in sensors] == [(names[i], s) for _, _, i, s, _ in plan]
    for (_, n, m), (_, k, i, s, values) in zip(sensors, plan):
        rows = SENSORS[n][0]
        v = [m.vector.x, m.vector.y][:rows[1] - rows[0]]
        np.testing.assert_array_equal(v, ref.y[k, rows[0]:rows[1]])
        assert (k % SENSORS[n][3]) == 0 and s == T0_NS + k * dt_ns
    # loss and reordering happened: samples are missing and the fast sensor's jitter (2.5
    # steps) delivered some after a later one
    for n in names:
        ks = [(stamp(m) - T0_NS) // dt_ns for _, nn, m in sensors if nn == n]
        due = range(0, SENSOR_STEPS, SENSORS[n][3])
        assert set(ks) < set(due), n
    fix = [stamp(m) for _, n, m in sensors if n == 'fix']
    assert fix != sorted(fix)
    # never early: a sample delivered at t_k + delay goes out after the truth of the first
    # step at or after that time (the simulator's time is its steps; those due after the
    # last step go out after it)
    truth_sent = {s: t for t, s in truth}
    last = T0_NS + (SENSOR_STEPS - 1) * dt_ns
    for (sent, n, m), (deliver_at, k, i, s, _) in zip(sensors, plan):
        first = min(T0_NS + -(-(deliver_at - T0_NS) // dt_ns) * dt_ns, last)
        assert sent > truth_sent[first], (n, k, deliver_at)
