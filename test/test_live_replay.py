"""Issue 13 item 9 across processes: a replay of a live recording gives the node's ~/state.

Four processes on one graph: ``simulator_node`` publishes two sensors of one plant at
different rates (velocity every 5th step, position every step), each losing 20 % of its
samples, the velocity delivered with up to 2.5 steps of jitter -- so it arrives after later
position samples (out of stamp order) and the node re-filters; ``estimator_node`` (RS filter
with the adaptive estimator) estimates from them; ``rs-bag record live`` records the sensors
and the node's outputs; this process subscribes to ``~/state`` (a real rclpy subscriber) and
starts the run. Then ``rs-bag replay`` of the recording (the CLI, in its own process) runs.

What "the same messages" means across processes. Each process takes messages in its own
order: a single-threaded rclpy executor takes one message per ready subscription per wait,
in subscription order, so two messages of different topics that arrive together (a process,
or the simulator, stalled for a step on this shared machine) can be taken by the node in one
order and by the recorder in the other. The bag holds the recorder's order; nothing the node
publishes tells which order it used. So the test checks three things, all bit for bit:

1. the node's states are the pipeline run over the recorded messages in an order found here
   that differs from the bag's only by swapping messages a few places apart (at each state,
   the next few unused messages are tried; exactly the one the node took reproduces it);
2. ``rs-bag replay`` gives the pipeline run in the bag's order;
3. hence, and checked: the replay's state equals the node's at every message after which
   both orders have taken the same set of messages -- every state when no swap happened
   (most runs), all but the states inside a swap otherwise. That the set, not the order,
   decides is item 9's point: header stamps, not the order of arrival, place each sample on
   its step, and a late sample re-filters from the stored state of its step.
"""

import copy
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ros_environment
from ros_helpers import NodeProcess, spin_until

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
RS_BAG = [sys.executable, '-m', 'rs_estimator.bag.cli']
STEPS = 150                 # 3 s of data at 50 Hz
DT = 0.02
START = 100.0               # stamp of step 0 (s)
VEL, POS = '/lr/velocity', '/lr/position'
WINDOW = 4                  # how far apart two messages the node took swapped may be

MODEL = {'model.dt': DT, 'model.A': [1.0, DT, 0.0, 0.98], 'model.B': [0.001, 0.0, 0.0, 0.1],
         # y = (velocity, position): the velocity sensor is subscribed first (see below)
         'model.C': [0.0, 1.0, 1.0, 0.0], 'model.D': [0.2, 0.0, 0.0, 0.5],
         'model.state_names': ['position', 'velocity']}

SIM = dict(MODEL, **{
    'simulator.seed': 7, 'simulator.steps': STEPS, 'simulator.start_time': START,
    'simulator.x0': [0.0, 1.0],
    'simulator.sensors.names': ['velocity', 'position'],
    'simulator.sensors.position.rows': [1, 2], 'simulator.sensors.position.topic': POS,
    'simulator.sensors.position.drop_probability': 0.2,
    'simulator.sensors.velocity.rows': [0, 1], 'simulator.sensors.velocity.topic': VEL,
    'simulator.sensors.velocity.divisor': 5,
    'simulator.sensors.velocity.drop_probability': 0.2,
    'simulator.sensors.velocity.jitter': 0.05,
    # the node and the recorder on every sensor, this process on the truth
    'simulator.wait_for_subscribers': 2, 'simulator.wait_for_truth_subscribers': 1})

EST = dict(MODEL, **{
    'model.A': [1.0, DT, 0.0, 1.0],           # the estimator's nominal model
    'filter.mode': 'rs', 'filter.theta': 0.5, 'filter.P0': [1.0, 0.0, 0.0, 1.0],
    'measurements.names': ['velocity', 'position'],
    'measurements.position.topic': POS, 'measurements.velocity.topic': VEL,
    'measurements.velocity.divisor': 5,
    'adaptation.enabled': True, 'adaptation.estimate': 'A', 'adaptation.warmup': 20,
    'output.depth': 1000})
for _n in ('position', 'velocity'):
    # reliable: the node and the recorder get every sample the simulator sends
    SIM[f'simulator.sensors.{_n}.qos'] = EST[f'measurements.{_n}.qos'] = 'reliable'
    SIM[f'simulator.sensors.{_n}.depth'] = EST[f'measurements.{_n}.depth'] = 1000
    EST[f'measurements.{_n}.type'] = 'geometry_msgs/msg/Vector3Stamped'
    EST[f'measurements.{_n}.fields'] = ['vector.x']


def _deliveries(sim_cfg):
    """The pure schedule (rs_estimator.sensors): (deliver_at, k, sensor, stamp) in order."""
    from rs_estimator.sensors import SensorSchedule
    sched = SensorSchedule(sim_cfg.sensors, sim_cfg.seed)
    dt_ns = int(round(DT * 1e9))
    for k in range(STEPS):
        sched.sample(k, int(START * 1e9) + k * dt_ns, np.zeros(2))
    return [d[:4] for d in sched.due(None)]


def _stamp(msg):
    return msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec


def _row(est):
    return np.concatenate([est.x, est.P.ravel()])


def _read(path, topics):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        return [(c.topic, r.deserialize(raw, c.msgtype), t) for c, t, raw in r.messages()
                if c.topic in topics]


def test_replay_of_a_live_recording_gives_the_published_states(ros_domain, tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from rs_estimator.config import load_config, load_simulator_config
    from rs_estimator.pipeline import Pipeline
    plan = _deliveries(load_simulator_config(SIM))
    n_msgs = len(plan)

    sim_yaml, est_yaml = tmp_path / 'sim.yaml', tmp_path / 'est.yaml'
    sim_yaml.write_text(yaml.safe_dump({'gauss_markov_simulator': {'ros__parameters': SIM}}))
    est_yaml.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': EST}}))
    bag = tmp_path / 'live'
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', str(est_yaml)],
                      log_dir=str(tmp_path))
    rec = subprocess.Popen(RS_BAG + ['record', 'live', str(bag), '--topics', VEL, POS,
                                     '--wait', '60'],
                           env=ros_environment(ros_domain), cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = None
    rclpy.init()
    node = rclpy.create_node('live_replay_probe')
    states = []
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        sub = node.create_subscription(JointState, '/rs_estimator/state', states.append, qos)
        spin_until(node, lambda: sub.get_publisher_count() >= 1, 60.0,
                   what='the estimator node\'s ~/state')
        sim = NodeProcess('simulator_node', ros_domain, ['--params-file', str(sim_yaml)],
                          log_dir=str(tmp_path))
        # the recorder subscribes once the simulator's topics exist (the simulator waits for
        # it and the node on every sensor); its ~/state subscription is made with them
        spin_until(node, lambda: node.count_subscribers('/rs_estimator/state') >= 2, 60.0,
                   what='the recorder on ~/state')
        # our ground-truth subscription starts the run (simulator.wait_for_truth_subscribers)
        node.create_subscription(JointState, '/ground_truth', lambda m: None, qos)
        spin_until(node, lambda: len(states) >= n_msgs or sim.proc.poll() is not None, 60.0,
                   what=f'{n_msgs} states (one per delivered sample)')
        assert sim.wait(30.0) == 0, sim.output()
        spin_until(node, lambda: len(states) >= n_msgs, 20.0,
                   what=f'{n_msgs} states, got {len(states)}')
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=30)
        assert rec.returncode == 0, err
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        if rec.poll() is None:
            rec.kill()
            rec.communicate()
        est.stop()
        if sim is not None:
            sim.stop()
    assert len(states) == n_msgs, (len(states), n_msgs, est.output())
    live_st = np.array([_stamp(m) for m in states])
    live = np.array([list(m.position) for m in states])

    # the recording holds every sample the schedule delivered (reliable), reordered: some
    # velocity sample was taken after a position sample stamped later
    msgs = _read(bag, (POS, VEL))
    names = (VEL, POS)
    assert sorted((t, _stamp(m)) for t, m, _ in msgs) == \
        sorted((names[i], stamp) for _, _, i, stamp in plan)
    st = np.array([_stamp(m) for _, m, _ in msgs])
    assert np.any(st < np.maximum.accumulate(st))

    # 1. the node's order: at each of its states, the one of the next unused messages (bag
    # order) that reproduces it bit for bit
    cfg = load_config(str(est_yaml))
    pipe, pending, taken = Pipeline(cfg), list(range(len(msgs))), []
    for i, want in enumerate(live):
        for j in pending[:WINDOW]:
            trial = copy.deepcopy(pipe)
            out = trial.on_measurement(*msgs[j])
            if out and out[-1].stamp_ns == live_st[i] and np.array_equal(_row(out[-1]), want):
                break
        else:
            raise AssertionError(f'state #{i} (stamp {live_st[i]}) is no replay of the next '
                                 f'{WINDOW} recorded messages\n{est.output()[-2000:]}')
        pipe = trial
        pending.remove(j)
        taken.append(j)
    assert pipe.diagnostics()['late_refiltered'] > 0

    # 2. rs-bag replay (the CLI) is the pipeline in the bag's order
    out = tmp_path / 'replayed'
    run = subprocess.run(RS_BAG + ['replay', str(bag), '--config', str(est_yaml), '--engine',
                                   'step', '--output', str(out), '--quiet'],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    # the bag's own ~/state (the node's, recorded) is replaced by the replay's
    replayed = [m for _, m, _ in _read(out, ('/rs_estimator/state',))]
    assert len(replayed) == n_msgs
    bag_order = Pipeline(cfg)
    ref = np.array([_row(bag_order.on_measurement(*m)[-1]) for m in msgs])
    got = np.array([list(m.position) for m in replayed])
    np.testing.assert_array_equal(got, ref)

    # 3. the replay equals the node wherever both had taken the same messages
    same = np.array([set(taken[:i + 1]) == set(range(i + 1)) for i in range(n_msgs)])
    np.testing.assert_array_equal(np.array([_stamp(m) for m in replayed])[same], live_st[same])
    np.testing.assert_array_equal(got[same], live[same])
    print(f'{n_msgs} states; the node took {int(np.sum(np.array(taken) != np.arange(n_msgs)))}'
          f' messages in another place than the bag; replay == node at {int(same.sum())}')
