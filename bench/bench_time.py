"""Issue 13's time costs, measured in one run: the pipeline's per-message cost with the
history of steps on (time.history = 1 s) against history off (0), and the cost of one late
sample re-filtered from 1, 10 and 100 steps back (2-state model, one sensor, KF and RS).

``--output-jitter S``: the fixed-rate output (``output.rate: 100``) across processes, S
seconds. The simulator node feeds the estimator node a 100 Hz sensor; this process receives
the node's ``~/state`` and, in the same window and the same executor, the messages of a bare
rclpy node with a 100 Hz timer publishing a JointState of the same size (the peer: what any
rclpy timer achieves here). For both: the interval between receptions, its deviation from
10 ms (p50, p99, max), and how many came. Every process spins an EventsExecutor, as the
package's nodes do.

Run: .venv/bin/python bench/bench_time.py [--output-jitter 10]  (prints markdown tables)
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

from rs_estimator.config import load_config
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate

DT_NS = 10_000_000
T0 = 10 ** 9
BASE = {'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.001, 0.0, 0.0, 0.1],
        'model.C': [1.0, 0.0], 'model.D': [0.5], 'filter.Q': [1.0, 0.0, 0.0, 0.5],
        'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
        'measurements.pos.type': 'std_msgs/msg/Float64MultiArray',
        'measurements.pos.fields': ['data[0]']}


# N = P = 1, the model of issue 12's "node step" figure (27.9 µs before issue 12, 12.1-12.9
# after it, thread CPU)
ONE = dict(BASE, **{'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.2],
                    'filter.Q': [1.0]})


class Msg:
    __slots__ = ('data',)

    def __init__(self, v):
        self.data = [v]


def per_message(mode, history, n=20000, base=BASE, clock=time.perf_counter):
    cfg = load_config(dict(base, **{'filter.mode': mode, 'filter.theta': 0.01 if mode == 'rs'
                                    else 0.0, 'time.history': history}))
    pipe = Pipeline(cfg)
    Y = simulate(cfg.model, n, seed=1).y[:, 0]
    msgs = [Msg(float(y)) for y in Y]
    t = clock()
    for k, m in enumerate(msgs):
        pipe.on_measurement('/pos', m, T0 + k * DT_NS)
    return (clock() - t) / n * 1e6


def refilter(mode, lag, reps=200):
    cfg = load_config(dict(BASE, **{'filter.mode': mode, 'filter.theta': 0.01 if mode == 'rs'
                                    else 0.0, 'time.history': 2.0}))
    pipe = Pipeline(cfg)
    n = 300
    Y = simulate(cfg.model, n + reps * (lag + 1) + 10, seed=2).y[:, 0]
    k = 0
    # steps with a hole `lag` steps back, filled late: each fill re-runs lag + 1 steps
    for k in range(n):
        pipe.on_measurement('/pos', Msg(float(Y[k])), T0 + k * DT_NS)
    total = 0.0
    for r in range(reps):
        hole = k + 1
        for j in range(hole + 1, hole + lag + 1):
            pipe.on_measurement('/pos', Msg(float(Y[j])), T0 + j * DT_NS)
        t = time.perf_counter()
        pipe.on_measurement('/pos', Msg(float(Y[hole])), T0 + hole * DT_NS)
        total += time.perf_counter() - t
        k = hole + lag
    assert pipe.diagnostics()['late_refiltered'] == reps
    return total / reps * 1e6


def run_timer_echo():
    """The peer: a bare rclpy node, a 100 Hz timer publishing a 6-value JointState."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_timer_echo')
    pub = node.create_publisher(JointState, '/bench/timer',
                                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    msg = JointState()
    msg.name = ['a', 'b', 'c', 'd', 'e', 'f']

    def tick():
        msg.header.stamp = node.get_clock().now().to_msg()
        msg.position = [0.0] * 6
        pub.publish(msg)
    node.create_timer(0.01, tick)
    ex = EventsExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_until_future_complete(Future(), timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    rclpy.try_shutdown()
    return 0


JITTER_SIM = {'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0],
              'model.B': [0.001, 0.0, 0.0, 0.1], 'model.C': [1.0, 0.0], 'model.D': [0.5],
              'simulator.seed': 1, 'simulator.measurement.topic': '/bench/jit_pos',
              'simulator.measurement.qos': 'reliable', 'simulator.wait_for_subscribers': 1}
JITTER_EST = {'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0],
              'model.B': [0.001, 0.0, 0.0, 0.1], 'model.C': [1.0, 0.0], 'model.D': [0.5],
              'filter.mode': 'rs', 'filter.theta': 0.01, 'filter.Q': [1.0, 0.0, 0.0, 0.5],
              'measurements.names': ['pos'], 'measurements.pos.topic': '/bench/jit_pos',
              'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
              'measurements.pos.fields': ['vector.x'], 'measurements.pos.qos': 'reliable',
              'output.rate': 100.0}


def _deviation_ms(t_ns):
    import numpy as np
    d = np.abs(np.diff(np.asarray(t_ns, dtype=np.int64)) / 1e6 - 10.0)
    return np.percentile(d, 50), np.percentile(d, 99), d.max(), d.size


def output_jitter(seconds: float) -> int:
    import rclpy
    import yaml
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    domain = os.environ.get('ROS_DOMAIN_ID') or '38'
    env = dict(os.environ, ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'AMENT_PREFIX_PATH')})
    tmp = tempfile.mkdtemp(prefix='bench-jitter-')
    sim = dict(JITTER_SIM, **{'simulator.steps': int((seconds + 3) * 100)})
    with open(os.path.join(tmp, 'graph.yaml'), 'w') as f:
        yaml.safe_dump({'gauss_markov_simulator': {'ros__parameters': sim},
                        'rs_estimator': {'ros__parameters': JITTER_EST}}, f)
    bindir = os.path.dirname(sys.executable)
    procs = []

    def spawn(name, cmd):
        log = open(os.path.join(tmp, name + '.log'), 'w')
        procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
    spawn('estimator', [os.path.join(bindir, 'estimator_node'), '--ros-args',
                        '--params-file', os.path.join(tmp, 'graph.yaml')])
    spawn('timer', [sys.executable, os.path.abspath(__file__), '--role', 'timer'])
    spawn('simulator', [os.path.join(bindir, 'simulator_node'), '--ros-args',
                        '--params-file', os.path.join(tmp, 'graph.yaml')])
    rclpy.init()
    node = rclpy.create_node('bench_jitter_receiver')
    got = {'node': [], 'timer': []}
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(JointState, '/rs_estimator/state',
                             lambda m: got['node'].append(time.perf_counter_ns()), qos)
    node.create_subscription(JointState, '/bench/timer',
                             lambda m: got['timer'].append(time.perf_counter_ns()), qos)
    ex = EventsExecutor()
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (got['node'] and got['timer']):
            ex.spin_once(timeout_sec=0.05)
        if not (got['node'] and got['timer']):
            print(f'no ~/state or timer messages within 60 s; logs in {tmp}')
            return 1
        # from the first of both on, one common window of `seconds`
        for v in got.values():
            v.clear()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    load = os.getloadavg()[0]
    print(f'\nFixed-rate output at 100 Hz across processes, {seconds:g} s window, load '
          f'average {load:.2f}: deviation of the interval between receptions from 10 ms\n')
    print('| publisher | received | p50 (ms) | p99 (ms) | max (ms) |')
    print('|---|---|---|---|---|')
    for name, label in (('node', 'estimator_node `~/state`, `output.rate: 100`'),
                        ('timer', 'bare rclpy node, 100 Hz timer (peer)')):
        p50, p99, mx, n = _deviation_ms(got[name])
        print(f'| {label} | {n + 1} | {p50:.3f} | {p99:.3f} | {mx:.3f} |')
    return 0


if __name__ == '__main__':
    ap = argparse.ArgumentParser()
    ap.add_argument('--role', choices=('main', 'timer'), default='main')
    ap.add_argument('--output-jitter', type=float, metavar='S',
                    help='measure only the fixed-rate output jitter over S seconds')
    args = ap.parse_args()
    if args.role == 'timer':
        sys.exit(run_timer_echo())
    if args.output_jitter:
        sys.exit(output_jitter(args.output_jitter))
    print('| mode | per message, history 0 (µs) | per message, history 1 s (µs) | '
          're-filter lag 1 (µs) | lag 10 (µs) | lag 100 (µs) |')
    print('|---|---|---|---|---|---|')
    for mode in ('kf', 'rs'):
        a, b = per_message(mode, 0.0), per_message(mode, 1.0)
        r = [refilter(mode, lag) for lag in (1, 10, 100)]
        print(f'| {mode} | {a:.1f} | {b:.1f} | {r[0]:.0f} | {r[1]:.0f} | {r[2]:.0f} |')
    print()
    print('| N = P = 1, history 1 s | per message, thread CPU, best of 3 (µs) |')
    print('|---|---|')
    for mode in ('kf', 'rs'):
        best = min(per_message(mode, 1.0, base=ONE, clock=time.thread_time) for _ in range(3))
        print(f'| {mode} | {best:.1f} |')
