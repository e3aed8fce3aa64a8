"""Node throughput and latency across processes: the estimator node against a trivial echo
node, in the same run, on the same input stream (issue 6, item 5). Prints numbers and
ratios; asserts nothing.

Processes (one ROS domain, loopback): a *source* publishes Vector3Stamped (stamped with the
wall clock at publish) on /bench/echo_in, where an *echo* node republishes each message
unchanged on /bench/echo, or on /bench/in, which ``estimator_node`` filters and answers on
~/state (~/prediction and ~/model have no subscriber here). This process receives both
outputs. Each phase drives one path at a time with the same stream (same values, same
pacing), so the two paths never compete for the two cores.

- latency: 1 kHz, round trip source -> echo or node -> this process (p50, p99);
- throughput: the source publishes at each rate (10 kHz ...), reliable QoS, depth 1000;
  received count (loss) for both paths.

The source paces itself by sleeping (above 2 kHz it does not spin between messages: a
spinning source took a whole core from the paths it measures) and publishes in bursts when
it falls behind, so the mean rate is the one asked for.

    .venv/bin/python bench/bench_node.py [--domain 19] [--rates 10000,20000] [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

BIN = os.path.dirname(sys.executable)
DEPTH = 1000


def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=DEPTH, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)


def _spin_loop(node, until, timeout):
    import rclpy
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor()
    ex.add_node(node)
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline and rclpy.ok():
        ex.spin_once(timeout_sec=0.05)
    ex.remove_node(node)
    return until()


def run_echo():
    """A trivial node: /bench/in -> /bench/echo, the same message."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    rclpy.init()
    node = rclpy.create_node('bench_echo')
    pub = node.create_publisher(Vector3Stamped, '/bench/echo', _qos())
    node.create_subscription(Vector3Stamped, '/bench/echo_in', pub.publish, _qos())
    ex = EventsExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    rclpy.try_shutdown()
    return 0


def run_source(rate: float, count: int, topic: str, subscribers: int = 1):
    """Publish ``count`` messages at ``rate`` on ``topic`` once ``subscribers`` matched."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    rclpy.init()
    node = rclpy.create_node('bench_source')
    pub = node.create_publisher(Vector3Stamped, topic, _qos())
    deadline = time.monotonic() + 60.0
    while pub.get_subscription_count() < subscribers:
        if time.monotonic() > deadline:
            print('source: subscribers did not match', file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)     # let the subscribers' readers settle after matching
    msg = Vector3Stamped()
    period = 1.0 / rate
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    values = rng.standard_normal(count).tolist()
    spin = rate <= 2000.0
    for i in range(count):
        target = t0 + i * period
        now = time.perf_counter()
        if target > now:
            if not spin:
                time.sleep(target - now)
            else:
                if target - now > 2e-4:
                    time.sleep(target - now - 1e-4)
                while time.perf_counter() < target:
                    pass
        stamp = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.vector.x = values[i]
        pub.publish(msg)
    elapsed = time.perf_counter() - t0
    print(f'source: {count} messages in {elapsed:.3f} s ({count / elapsed:.0f} msg/s)',
          flush=True)
    time.sleep(2.0)     # keep the writer alive while reliable samples drain
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _write_config(path):
    with open(path, 'w') as f:
        f.write('''rs_estimator:
  ros__parameters:
    model.A: [1.0, 0.01, 0.0, 1.0]
    model.B: [0.0005, 0.0, 0.0, 0.05]
    model.C: [1.0, 0.0]
    model.D: [0.5]
    filter.mode: rs
    filter.theta: 1.0
    filter.Q: [1.0, 0.0, 0.0, 0.01]
    measurements.names: [pos]
    measurements.pos.topic: /bench/in
    measurements.pos.type: geometry_msgs/msg/Vector3Stamped
    measurements.pos.fields: [vector.x]
    measurements.pos.qos: reliable
    measurements.pos.depth: 1000
    output.depth: 1000
''')


def _drain(node, received, count, src, timeout):
    """Spin until ``count`` arrived, or the source ended and nothing came for 2 s."""
    state = {'n': -1, 't': time.monotonic()}

    def done():
        if len(received) >= count:
            return True
        now = time.monotonic()
        if len(received) != state['n']:
            state['n'], state['t'] = len(received), now
        return src.poll() is not None and now - state['t'] > 2.0

    _spin_loop(node, done, timeout)


def _cpu_s(pid=None) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _percentiles(lat_ns):
    if not lat_ns:
        return float('nan'), float('nan')
    a = np.asarray(lat_ns, dtype=float) / 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--role', choices=('main', 'echo', 'source'), default='main')
    parser.add_argument('--domain', type=int, default=19)
    parser.add_argument('--rates', default='10000,20000')
    parser.add_argument('--seconds', type=float, default=2.0)
    parser.add_argument('--latency-count', type=int, default=2000)
    parser.add_argument('--rate', type=float, default=1000.0)
    parser.add_argument('--count', type=int, default=1000)
    parser.add_argument('--topic', default='/bench/in')
    parser.add_argument('--executor', default='events', choices=('events', 'single'))
    args = parser.parse_args(argv)
    if args.role == 'echo':
        return run_echo()
    if args.role == 'source':
        return run_source(args.rate, args.count, args.topic)

    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    os.environ.update(env)
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    tmp = tempfile.mkdtemp(prefix='bench-node-')
    cfg = os.path.join(tmp, 'bench.yaml')
    _write_config(cfg)
    me = os.path.abspath(__file__)
    logs = []

    def spawn(name, cmd):
        log = open(os.path.join(tmp, name + '.log'), 'w')
        logs.append(log)
        return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)

    procs = [spawn('echo', [sys.executable, me, '--role', 'echo']),
             spawn('estimator', [os.path.join(BIN, 'estimator_node'), '--executor',
                                 args.executor, '--ros-args', '--params-file', cfg])]
    path_pid = {'echo': procs[0].pid, 'node': procs[1].pid}
    rclpy.init()
    node = rclpy.create_node('bench_main')
    got = {'echo': [], 'node': []}

    def on(name):
        lst = got[name]

        def cb(msg):
            lst.append(time.time_ns() - (msg.header.stamp.sec * 1_000_000_000
                                         + msg.header.stamp.nanosec))
        return cb

    subs = [node.create_subscription(Vector3Stamped, '/bench/echo', on('echo'), _qos()),
            node.create_subscription(JointState, '/rs_estimator/state', on('node'), _qos())]
    try:
        ok = _spin_loop(node, lambda: all(s.get_publisher_count() >= 1 for s in subs), 60.0)
        if not ok:
            print('the echo and estimator outputs did not match within 60 s')
            return 1
        print(f'# node bench: domain {args.domain}, estimator executor {args.executor}, '
              f'reliable QoS depth {DEPTH}; load average {os.getloadavg()[0]:.2f}')
        phases = [('latency', args.rate, args.latency_count)] + [
            ('throughput', float(r), int(float(r) * args.seconds))
            for r in args.rates.split(',') if r]
        rows = []
        for phase, rate, count in phases:
            res, cpu = {}, {}
            for path, topic in (('echo', '/bench/echo_in'), ('node', '/bench/in')):
                lst = got[path]
                lst.clear()
                pid = path_pid[path]
                c0 = (_cpu_s(pid), _cpu_s())
                src = spawn(f'source-{phase}-{int(rate)}-{path}',
                            [sys.executable, me, '--role', 'source', '--rate', str(rate),
                             '--count', str(count), '--topic', topic])
                _drain(node, lst, count, src, count / rate + 60.0)
                src.wait(timeout=30)
                res[path] = list(lst)
                # CPU per message sent: where the time goes when a path falls behind.
                cpu[path] = ((_cpu_s(pid) - c0[0]) / count * 1e6,
                             (_cpu_s() - c0[1]) / count * 1e6)
            rows.append((phase, rate, count, res, cpu))
        print()
        print('| phase | rate [msg/s] | sent | path | received | lost | p50 [ms] | p99 [ms] | '
              'path CPU [µs/msg] | receiver CPU [µs/msg] |')
        print('|---|---|---|---|---|---|---|---|---|---|')
        summary = []
        for phase, rate, count, res, cpu in rows:
            for path in ('echo', 'node'):
                lat = res[path]
                p50, p99 = _percentiles(lat)
                print(f'| {phase} | {rate:.0f} | {count} | {path} | {len(lat)} | '
                      f'{count - len(lat)} | {p50:.3f} | {p99:.3f} | {cpu[path][0]:.0f} | '
                      f'{cpu[path][1]:.0f} |')
            e50, e99 = _percentiles(res['echo'])
            n50, n99 = _percentiles(res['node'])
            summary.append((phase, rate, len(res['echo']) / count, len(res['node']) / count,
                            n50 - e50, n99 - e99, n99 / e99 if e99 else float('nan')))
        print()
        print('| phase | rate | delivered echo | delivered node | node - echo p50 [ms] | '
              'node - echo p99 [ms] | p99 ratio node/echo |')
        print('|---|---|---|---|---|---|---|')
        for phase, rate, de, dn, d50, d99, r99 in summary:
            print(f'| {phase} | {rate:.0f} | {de:.4f} | {dn:.4f} | {d50:+.3f} | {d99:+.3f} | '
                  f'{r99:.2f} |')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        for log in logs:
            log.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
