"""rs-bag play: a bag into a live graph with /clock; the estimator node against offline replay.

Everything runs in processes of their own on a private ROS domain (loopback only): the
player is the rs-bag CLI, the estimator is the ``estimator_node`` console script with
use_sim_time, and this test subscribes with a real rclpy client.
"""

import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ros_environment

REPO = Path(__file__).resolve().parents[1]
RS_BAG = [sys.executable, '-m', 'rs_estimator.bag.cli']
BAG = REPO / 'bags' / 'example1'
CONFIG = REPO / 'bags' / 'example1.yaml'

pytestmark = [pytest.mark.ros,
              pytest.mark.skipif(not BAG.is_dir(), reason='bags/example1 not generated')]


def _spin_until(node, cond, timeout):
    import rclpy
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not cond():
        rclpy.spin_once(node, timeout_sec=0.05)
    return cond()


def _reliable(depth=5000):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def test_play_publishes_recorded_bytes_and_clock(ros_domain):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rosgraph_msgs.msg import Clock
    from rs_estimator.bag.play import load_messages
    msgs, types, error = load_messages(str(BAG), ['/measurement'])
    assert error is None and types == {'/measurement': 'geometry_msgs/msg/Vector3Stamped'}
    rclpy.init()
    node = rclpy.create_node('rs_bag_play_test')
    got, clocks = [], []
    try:
        node.create_subscription(Vector3Stamped, '/measurement', got.append, _reliable(),
                                 raw=True)
        node.create_subscription(Clock, '/clock', lambda m: clocks.append(
            m.clock.sec * 10**9 + m.clock.nanosec), _reliable())
        # play the first 2 s twice (--loop), 20x faster than recorded, skipping 8 s
        proc = subprocess.Popen(RS_BAG + ['play', str(BAG), '--rate', '20', '--loop',
                                          '--max-loops', '2', '--start-offset', '8',
                                          '--topics', '/measurement',
                                          '--wait-for-subscribers', '20'],
                                env=ros_environment(ros_domain), cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            tail = [m for m in msgs if m[0] >= msgs[0][0] + 8_000_000_000]
            ok = _spin_until(node, lambda: len(got) >= 2 * len(tail), 40)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert ok, f'received {len(got)} of {2 * len(tail)}; player: {err}'
        assert proc.returncode == 0, err
        assert [bytes(g) for g in got] == [m[2] for m in tail] * 2
        # /clock carries the log times; the second pass jumps back to the first stamp
        want = [m[0] for m in tail]
        assert _spin_until(node, lambda: len(clocks) >= 2 * len(want), 5)
        assert clocks[:len(want)] == want and clocks[len(want):2 * len(want)] == want
    finally:
        node.destroy_node()
        rclpy.shutdown()


@pytest.mark.skipif(shutil.which('estimator_node') is None and
                    not (Path(sys.executable).parent / 'estimator_node').exists(),
                    reason='estimator_node console script not installed')
def test_estimator_node_on_played_bag_equals_offline_replay(ros_domain, tmp_path):
    import rclpy
    from sensor_msgs.msg import JointState
    from rs_estimator.bag.replay import replay, variants
    exe = shutil.which('estimator_node') or str(Path(sys.executable).parent / 'estimator_node')
    offline = replay(str(BAG), variants(str(CONFIG)), engine='step', progress=False)
    ref = offline.results[0]
    env = ros_environment(ros_domain)
    node_proc = subprocess.Popen([exe, '--ros-args', '--params-file', str(CONFIG),
                                  '-p', 'use_sim_time:=true'], env=env, cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node('rs_bag_live_test')
    states = []
    player = None
    try:
        sub = node.create_subscription(JointState, '/rs_estimator/state', states.append,
                                       _reliable())
        assert _spin_until(node, lambda: sub.get_publisher_count() > 0, 30), \
            'estimator_node did not come up'
        # two passes: the clock and the stamps jump back 10 s, which must reset the node
        player = subprocess.run(RS_BAG + ['play', str(BAG), '--rate', '5', '--loop',
                                          '--max-loops', '2', '--topics', '/measurement',
                                          '--wait-for-subscribers', '30'],
                                env=env, cwd=REPO, capture_output=True, text=True, timeout=90)
        assert player.returncode == 0, player.stderr
        n = ref.x.shape[0]
        ok = _spin_until(node, lambda: len(states) >= 2 * n, 30)
        assert ok, f'{len(states)} of {2 * n} estimates arrived'
    finally:
        node.destroy_node()
        rclpy.shutdown()
        node_proc.terminate()
        try:
            node_proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            node_proc.kill()
    st = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states])
    pos = np.array([m.position for m in states])
    assert np.array_equal(st, np.concatenate([ref.stamps, ref.stamps]))
    N = ref.x.shape[1]
    # the node and the offline replay run the same Pipeline on the same messages; after the
    # time-jump reset the second pass starts from the prior again and repeats the first
    for part in (pos[:n], pos[n:]):
        assert np.array_equal(part[:, :N], ref.x)
        assert np.array_equal(part[:, N:].reshape(-1, N, N), ref.P)


def test_play_skips_an_uninstalled_type_and_reports_damage(ros_domain, tmp_path):
    """A bag written by the mcap library with a type this machine does not have, cut short:
    play says so in one line each, publishes the other topic's messages before the cut, and
    exits 1."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from mcap.writer import CompressionType, Writer
    from rs_estimator.bag.msgdef import full_definition
    from rs_estimator.bag import cdr
    path = tmp_path / 'odd.mcap'
    payloads = []
    with open(path, 'wb') as f:
        w = Writer(f, compression=CompressionType.NONE, use_chunking=False)
        w.start('ros2', 'test')
        v = w.register_channel('/measurement', 'cdr', w.register_schema(
            'geometry_msgs/msg/Vector3Stamped', 'ros2msg',
            full_definition('geometry_msgs/msg/Vector3Stamped').encode()))
        t = w.register_channel('/thing', 'cdr', w.register_schema(
            'not_installed_pkg/msg/Thing', 'ros2msg', b'float64 a\n'))
        for k in range(40):
            s = 1_000_000_000 + k * 10_000_000
            data = cdr.encode_one('geometry_msgs/msg/Vector3Stamped', {
                'header.stamp.sec': s // 10**9, 'header.stamp.nanosec': s % 10**9,
                'vector.x': float(k)})
            payloads.append(data)
            w.add_message(v, log_time=s, publish_time=s, data=data)
            w.add_message(t, log_time=s, publish_time=s, data=bytes(12))
        w.finish()
    data = path.read_bytes()
    cut = data.index(payloads[30]) + 10          # inside message 30
    path.write_bytes(data[:cut])
    rclpy.init()
    node = rclpy.create_node('rs_bag_play_odd')
    got = []
    try:
        node.create_subscription(Vector3Stamped, '/measurement', got.append, _reliable(),
                                 raw=True)
        proc = subprocess.Popen(RS_BAG + ['play', str(path), '--rate', '10',
                                          '--wait-for-subscribers', '20'],
                                env=ros_environment(ros_domain), cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            ok = _spin_until(node, lambda: len(got) >= 30, 40)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert ok, f'received {len(got)} of 30; player: {err}'
        assert [bytes(g) for g in got] == payloads[:30]
        assert proc.returncode == 1, (out, err)
        assert 'Traceback' not in err
        lines = err.splitlines()
        assert 'rs-bag play: skipping /thing: type not_installed_pkg/msg/Thing is not ' \
            'installed' in lines
        assert any(ln.startswith(f'rs-bag play: damaged: {path}: truncated at byte {cut}')
                   for ln in lines), err
        assert 'published 30 messages' in out
    finally:
        node.destroy_node()
        rclpy.shutdown()


def _qos(durability, depth):
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
               durability=getattr(QosDurability, durability), deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_latched_depth_reads_rosbags_and_rosbag2_qos(tmp_path, storage):
    """The recorded offered QoS as rosbags writes it (both storages) and as an older rosbag2
    wrote it (numeric enums, the shared fixture's /rosout is transient_local)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from rs_estimator.bag.bag import BagReader
    from rs_estimator.bag.play import latched_depth
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = tmp_path / 'bag'
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        topics = {'/latched': [_qos('TRANSIENT_LOCAL', 3), _qos('TRANSIENT_LOCAL', 7)],
                  '/mixed': [_qos('TRANSIENT_LOCAL', 3), _qos('VOLATILE', 7)],
                  '/stream': [_qos('VOLATILE', 10)], '/none': []}
        for t, q in topics.items():
            c = w.add_connection(t, 'std_msgs/msg/String', typestore=ts,
                                 offered_qos_profiles=q)
            w.write(c, 1, bytes(ts.serialize_cdr(ts.types['std_msgs/msg/String'](data='a'),
                                                 'std_msgs/msg/String')))
    info = BagReader(str(path)).topics()
    assert {t: latched_depth(i.qos) for t, i in info.items()} == \
        {'/latched': 7, '/mixed': None, '/stream': None, '/none': None}
    fixture = REPO.parent / 'shared' / 'fixtures' / 'rosbag2' / 'talker'
    if fixture.is_dir():
        got = {t: latched_depth(i.qos) for t, i in BagReader(str(fixture)).topics().items()}
        assert got['/rosout'] == 1 and got['/topic'] is None, got


def test_play_offers_transient_local_where_the_bag_recorded_it(ros_domain, tmp_path):
    """A latched topic (every recorded publisher transient_local) is played transient_local:
    a transient_local subscriber matches and receives it. A volatile player (the old
    behaviour) is incompatible with that subscriber: nothing arrives."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import String
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = tmp_path / 'latched'
    sent = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection('/map_meta', 'std_msgs/msg/String', typestore=ts,
                             offered_qos_profiles=[_qos('TRANSIENT_LOCAL', 5)])
        for k in range(5):
            data = bytes(ts.serialize_cdr(ts.types['std_msgs/msg/String'](data=f'm{k}'),
                                          'std_msgs/msg/String'))
            sent.append(data)
            w.write(c, 1_000_000_000 + k * 10_000_000, data)
    rclpy.init()
    node = rclpy.create_node('rs_bag_play_latched')
    got = []
    try:
        node.create_subscription(String, '/map_meta', lambda m: got.append(m.data), QoSProfile(
            depth=5, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        proc = subprocess.Popen(RS_BAG + ['play', str(path), '--wait-for-subscribers', '20'],
                                env=ros_environment(ros_domain), cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            ok = _spin_until(node, lambda: len(got) >= len(sent), 40)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert ok, f'received {len(got)} of {len(sent)}; player: {err}'
        assert got == [f'm{k}' for k in range(len(sent))]
        assert proc.returncode == 0 and 'no subscriber' not in err, err
    finally:
        node.destroy_node()
        rclpy.shutdown()
