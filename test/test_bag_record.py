"""rs-bag record: the simulator offline (deterministic, the node's sequence) and live topics.

Bags are read back with `rosbags` (an independent rosbag2/MCAP implementation) and the values
compared with the core simulator; live recording runs the CLI in its own process against a
publisher in this one.
"""

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rs_estimator.bag.record import record_simulation, stamps_ns
from rs_estimator.config import load_simulator_config
from rs_estimator.plant import PlantSimulator, Schedule

REPO = Path(__file__).resolve().parents[1]
RS_BAG = [sys.executable, '-m', 'rs_estimator.bag.cli']

SIM = {'model.dt': 0.02, 'model.A': [1.0, 0.01, 0.0, 0.98], 'model.B': [0.0, 0.0, 0.0, 0.1],
       'model.C': [1.0, 0.0], 'model.D': [0.5], 'model.G': [0.0, 0.01],
       'model.state_names': ['pos', 'vel'], 'simulator.seed': 11, 'simulator.rate': 50.0,
       'simulator.start_time': 20.0, 'simulator.x0': [1.0, -1.0],
       'simulator.control.topic': '/cmd', 'simulator.control.profile': 'sine',
       'simulator.control.amplitude': 2.0, 'simulator.damage.step': 150,
       'simulator.damage.A': [1.0, 0.01, 0.0, 0.9]}


def _rosbags_read(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    out = {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = {c.topic: c for c in r.connections}
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return conns, out


def test_simulated_bag_is_the_simulator_sequence(tmp_path):
    cfg = load_simulator_config(SIM)
    T = 300
    out = str(tmp_path / 'sim')
    record_simulation(cfg, out, T)
    # the reference: the core streaming simulator with the same schedule, seed and inputs
    plant = PlantSimulator(cfg.schedule, seed=11, x0=[1.0, -1.0])
    X, Y, U = [], [], []
    for k in range(T):
        u = cfg.control_at(k)
        x, y = plant.step(u)
        X.append(x)
        Y.append(y)
        U.append(u)
    assert isinstance(cfg.schedule, Schedule) and len(cfg.schedule.segments) == 2
    conns, msgs = _rosbags_read(out)
    assert {t: c.msgtype for t, c in conns.items()} == {
        '/measurement': 'geometry_msgs/msg/Vector3Stamped',
        '/ground_truth': 'sensor_msgs/msg/JointState', '/cmd': 'geometry_msgs/msg/Vector3Stamped'}
    assert {t: c.msgcount for t, c in conns.items()} == {t: T for t in conns}
    st = 20_000_000_000 + np.arange(T) * 20_000_000
    for topic in conns:
        log_times = np.array([t for t, _ in msgs[topic]])
        heads = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                          for _, m in msgs[topic]])
        assert np.array_equal(log_times, st) and np.array_equal(heads, st)
    assert np.array_equal([m.vector.x for _, m in msgs['/measurement']], np.ravel(Y))
    assert np.array_equal([m.position for _, m in msgs['/ground_truth']], np.array(X))
    assert all(list(m.name) == ['pos', 'vel'] for _, m in msgs['/ground_truth'])
    assert np.array_equal([m.vector.x for _, m in msgs['/cmd']], np.array(U)[:, 0])
    # QoS metadata as rosbag2 writes it: the measurement is sensor data (best effort)
    q = conns['/measurement'].ext.offered_qos_profiles[0]
    assert q.reliability.name == 'BEST_EFFORT' and q.depth == 10
    assert conns['/ground_truth'].ext.offered_qos_profiles[0].reliability.name == 'RELIABLE'


def test_stamps_match_the_simulator_node_rule():
    # the simulator node stamps sample k at t0 + k * round(1e9 / rate)
    got = stamps_ns(10, 3.0, np.array([0, 1, 3])).tolist()
    assert got == [10, 10 + 333333333, 10 + 3 * 333333333]


def _digest(path):
    h = hashlib.sha256()
    for name in sorted(os.listdir(path)):
        h.update(name.encode())
        h.update(open(os.path.join(path, name), 'rb').read())
    return h.hexdigest()


def test_record_is_deterministic_and_seed_dependent(tmp_path):
    cfg = load_simulator_config(SIM)
    for d in ('a', 'b', 'c'):
        (tmp_path / d).mkdir()
    record_simulation(cfg, str(tmp_path / 'a' / 'run'), 200)
    record_simulation(cfg, str(tmp_path / 'b' / 'run'), 200)
    record_simulation(cfg, str(tmp_path / 'c' / 'run'), 200, seed=12)
    assert _digest(tmp_path / 'a' / 'run') == _digest(tmp_path / 'b' / 'run')
    assert _digest(tmp_path / 'a' / 'run') != _digest(tmp_path / 'c' / 'run')


def test_sample_bags_regenerate_bit_for_bit(tmp_path):
    sums = (REPO / 'bags' / 'SHA256SUMS').read_text().split('\n')
    want = dict(reversed(line.split()) for line in sums if line.strip())
    for name in ('example1', 'damage'):
        out = tmp_path / name
        r = subprocess.run(RS_BAG + ['record', 'sim', str(out), '--config',
                                     str(REPO / 'bags' / f'{name}.yaml')],
                           capture_output=True, text=True, cwd=REPO, timeout=120)
        assert r.returncode == 0, r.stderr
        got = hashlib.sha256((out / f'{name}_0.mcap').read_bytes()).hexdigest()
        assert got == want[f'bags/{name}/{name}_0.mcap']


@pytest.mark.ros
def test_record_live_topics(tmp_path, ros_domain):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from std_msgs.msg import Float64
    from conftest import ros_environment
    out = tmp_path / 'live'
    proc = subprocess.Popen(RS_BAG + ['record', 'live', str(out), '--topics', '/v', '/f',
                                      '--count', '40', '--wait', '20'],
                            env=ros_environment(ros_domain), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rclpy.init()
    node = rclpy.create_node('rs_bag_test_pub')
    try:
        pv = node.create_publisher(Vector3Stamped, '/v', 100)
        pf = node.create_publisher(Float64, '/f', 100)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (pv.get_subscription_count() == 0 or
                                               pf.get_subscription_count() == 0):
            rclpy.spin_once(node, timeout_sec=0.05)
        assert pv.get_subscription_count() and pf.get_subscription_count(), \
            'recorder did not subscribe'
        sent = 0
        while proc.poll() is None and time.monotonic() < deadline:
            v = Vector3Stamped()
            v.header.stamp.sec = 1 + sent
            v.vector.x = float(sent)
            pv.publish(v)
            pf.publish(Float64(data=-float(sent)))
            sent += 1
            time.sleep(0.01)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.shutdown()
    assert proc.returncode == 0, err
    conns, msgs = _rosbags_read(out)
    assert conns['/v'].msgtype == 'geometry_msgs/msg/Vector3Stamped'
    assert conns['/f'].msgtype == 'std_msgs/msg/Float64'
    n = len(msgs['/v']) + len(msgs['/f'])
    assert n >= 40
    xs = [m.vector.x for _, m in msgs['/v']]
    assert xs == sorted(xs) and xs == [float(i) for i in range(int(xs[0]), int(xs[0]) + len(xs))]
    assert conns['/v'].ext.offered_qos_profiles[0].reliability.name == 'RELIABLE'


@pytest.mark.ros
@pytest.mark.parametrize('sim_time', [False, True], ids=['wall_clock', 'use_sim_time'])
def test_replay_reproduces_live_tuning(tmp_path, ros_domain, sim_time):
    """estimator_node, `rs-bag record live` and this process (the sensor and the operator)
    on one graph: θ and then the mode change while the node runs; the replay of the
    recording, following the recorded /parameter_events, equals what the node published.
    With --use-sim-time this process also publishes /clock (the stamp of each measurement,
    before it): the recorder logs in sim time and records /clock."""
    import shutil
    import signal
    import rclpy
    import yaml
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosgraph_msgs.msg import Clock
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from conftest import ros_environment
    from rs_estimator.bag.replay import replay, variants
    exe = shutil.which('estimator_node') or str(Path(sys.executable).parent / 'estimator_node')
    params = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0],
              'model.D': [1.2],
              'filter.mode': 'rs', 'filter.theta': 0.5, 'filter.P0': [2.0],
              'measurements.names': ['imu'], 'measurements.imu.topic': '/measurement',
              'measurements.imu.type': 'geometry_msgs/msg/Vector3Stamped',
              'measurements.imu.fields': ['vector.x'], 'measurements.imu.qos': 'reliable'}
    cfg = tmp_path / 'est.yaml'
    cfg.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': params}}))
    env = ros_environment(ros_domain)
    est = subprocess.Popen([exe, '--ros-args', '--params-file', str(cfg)], env=env, cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rec = None
    out = tmp_path / 'live'
    rclpy.init()
    node = rclpy.create_node('rs_bag_operator')
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    try:
        pub = node.create_publisher(Vector3Stamped, '/measurement', reliable)
        clock = node.create_publisher(Clock, '/clock', reliable)

        def until(cond, timeout=30.0):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not cond():
                rclpy.spin_once(node, timeout_sec=0.05)
            return cond()
        assert until(lambda: node.count_publishers('/rs_estimator/state') > 0), \
            f'no estimator_node: {est.poll() is not None and est.communicate()[0]}'
        rec = subprocess.Popen(RS_BAG + ['record', 'live', str(out), '--topics',
                                         '/measurement', '--wait', '30'] +
                               (['--use-sim-time'] if sim_time else []),
                               env=env, cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        assert until(lambda: pub.get_subscription_count() >= 2 and
                     node.count_subscribers('/parameter_events') >= 1 and
                     node.count_subscribers('/rs_estimator/state') >= 1, 40), \
            'recorder did not subscribe'
        # let the recorder's subscriptions match the node's publishers (discovery can lag;
        # states it misses at the start are left out of the comparison below)
        time.sleep(1.5)
        client = AsyncParameterClient(node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=20)

        def change(name, value):
            fut = client.set_parameters([Parameter(name, value=value)])
            assert until(fut.done, 20)
            assert fut.result().results[0].successful, fut.result()
            time.sleep(0.1)
        k = 0
        for stop, tune in ((40, ('filter.theta', 0.1)), (80, ('filter.mode', 'kf')),
                           (120, None)):
            while k < stop:
                m = Vector3Stamped()
                s = 5_000_000_000 + k * 20_000_000
                m.header.stamp.sec, m.header.stamp.nanosec = s // 10**9, s % 10**9
                m.vector.x = float(np.sin(0.3 * k) + 0.1 * k % 1.0)
                if sim_time:
                    c = Clock()
                    c.clock.sec, c.clock.nanosec = m.header.stamp.sec, m.header.stamp.nanosec
                    clock.publish(c)
                    time.sleep(0.002)
                pub.publish(m)
                k += 1
                time.sleep(0.02)
            if tune:
                change(*tune)
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=30)
        assert rec.returncode == 0, err
    finally:
        if rec is not None and rec.poll() is None:
            rec.kill()
        node.destroy_node()
        rclpy.shutdown()
        est.terminate()
        try:
            est.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            est.kill()
    conns, msgs = _rosbags_read(out)
    assert {'/measurement', '/parameter_events', '/diagnostics', '/rs_estimator/state',
            '/rs_estimator/prediction', '/rs_estimator/model'} <= set(conns)
    assert len(msgs['/measurement']) == 120
    logged = np.array([t for t, _ in msgs['/measurement']])
    if sim_time:     # log times are the sim clock's: the stamps of this run, not wall time
        assert '/clock' in conns and len(msgs['/clock']) >= 100
        assert np.all((logged >= 5_000_000_000) & (logged <= 5_000_000_000 + 119 * 20_000_000))
    else:
        assert '/clock' not in conns and logged.min() > 1_600_000_000 * 10**9
    live = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: np.array(m.position)
            for _, m in msgs['/rs_estimator/state']}
    ks = {(s - 5_000_000_000) // 20_000_000 for s in live}
    # every state after the mode change, and some after the θ change, were recorded
    assert set(range(80, 120)) <= ks and len(ks & set(range(40, 80))) >= 20, sorted(ks)
    r = replay(str(out), variants(str(cfg)), progress=False).results[0]
    got = {int(s): np.concatenate([x, P.ravel()]) for s, x, P in zip(r.stamps, r.x, r.P)}
    assert len(got) == 120
    for s, pos in live.items():
        assert np.array_equal(got[s], pos), s
    # without the recorded changes the replay is another run after the first change
    plain = replay(str(out), variants(str(cfg)), progress=False, engine='step',
                   parameter_events=False).results[0]
    assert np.array_equal(plain.x[:40], r.x[:40]) and not np.allclose(plain.x[41:], r.x[41:])
