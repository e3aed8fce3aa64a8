"""Soak the estimator node across processes: measurements at a fixed rate, reliable QoS.

    .venv/bin/python bench/soak_node.py --duration 600 --rate 1000 [--domain 61]

This process publishes geometry_msgs/Vector3Stamped measurements at ``--rate`` Hz (absolute
schedule, no drift) and subscribes to the estimator's ``~/state``; ``estimator_node`` runs as
its own process with reliable QoS on every topic. The header stamp of each measurement is
its send time on the system clock, and ``~/state`` carries that stamp, so the one-way
latency measurement -> estimate (transport both ways plus one filter step) is
``receive time - stamp``. At the end the table gives sent, received, lost (sent - received),
the estimator's own count (/diagnostics ``received``), the estimator's RSS after warm-up and
at the end (from /proc), and latency percentiles. Memory growth is judged on the RSS after
the warm-up (the first ``--warmup`` seconds) against the end.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, Optional

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
SEC = 1_000_000_000

ESTIMATOR_YAML = """\
rs_estimator:
  ros__parameters:
    model.dt: {dt!r}
    model.A: [1.0, 0.001, 0.0, 1.0]
    model.B: [0.0000005, 0.0, 0.0, 0.001]
    model.C: [1.0, 0.0]
    model.D: [0.5]
    model.state_names: [position, velocity]
    filter.mode: rs
    filter.theta: 1.0
    filter.Q: [1.0, 0.0, 0.0, 0.01]
    measurements.names: [position]
    measurements.position.topic: /soak/position
    measurements.position.type: geometry_msgs/msg/Vector3Stamped
    measurements.position.fields: [vector.x]
    measurements.position.qos: reliable
    measurements.position.depth: 1000
    output.qos: reliable
    output.depth: 1000
    diagnostics.period: 0.5
"""


def rss_kb(pid: int) -> Optional[int]:
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def ros_env(domain: int) -> Dict[str, str]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('AMENT_PREFIX_PATH', os.path.dirname(BIN))
    env['PYTHONUNBUFFERED'] = '1'
    return env


def soak(duration: float, rate: float, domain: int, warmup: float = 2.0,
         drain_timeout: float = 10.0, executor_kind: str = 'events') -> dict:
    """Run one soak; return the numbers of the table. The caller's environment needs
    ROS_DOMAIN_ID = ``domain`` (set here if rclpy is not yet initialised)."""
    os.environ.update(ros_env(domain))
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    workdir = tempfile.mkdtemp(prefix='rs_soak_')
    cfg = os.path.join(workdir, 'soak.yaml')
    with open(cfg, 'w') as f:
        f.write(ESTIMATOR_YAML.format(dt=1.0 / rate))     # the grid of the source's stamps
    est_log = open(os.path.join(workdir, 'estimator.log'), 'w+')
    est = subprocess.Popen([os.path.join(BIN, 'estimator_node'), '--ros-args', '--params-file',
                            cfg], env=ros_env(domain), stdout=est_log, stderr=subprocess.STDOUT,
                           start_new_session=True)
    rclpy.init()
    node = rclpy.create_node('soak_driver')
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST)
    n_total = int(round(duration * rate))
    latency_ns = np.zeros(n_total, dtype=np.int64)
    seen = np.zeros(n_total, dtype=bool)
    counters = {'received': 0, 'duplicates': 0, 'unknown': 0}
    diag = {}
    t_first = [None]

    def on_state(msg):
        now = time.time_ns()
        stamp = msg.header.stamp.sec * SEC + msg.header.stamp.nanosec
        i = int(round((stamp - t_first[0]) * rate / SEC)) if t_first[0] is not None else -1
        if not 0 <= i < n_total:
            counters['unknown'] += 1
            return
        if seen[i]:
            counters['duplicates'] += 1
            return
        seen[i] = True
        latency_ns[i] = now - stamp
        counters['received'] += 1

    def on_diag(msg):
        for st in msg.status:
            if st.hardware_id == '/rs_estimator':
                diag.update({kv.key: kv.value for kv in st.values})

    pub = node.create_publisher(Vector3Stamped, '/soak/position', qos)
    sub = node.create_subscription(JointState, '/rs_estimator/state', on_state, qos)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    if executor_kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
    else:
        executor = SingleThreadedExecutor()
    executor.add_node(node)
    result = {'rate': rate, 'duration': duration}
    try:
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1:
            if est.poll() is not None:
                est_log.seek(0)
                raise RuntimeError(f'estimator_node exited {est.returncode}:\n{est_log.read()}')
            if time.monotonic() > deadline:
                raise RuntimeError('estimator_node did not match within 60 s')
            executor.spin_once(timeout_sec=0.05)

        sent = [0]
        rss = {'start': None, 'samples': []}
        stop = threading.Event()
        rng = np.random.default_rng(1)
        values = rng.normal(scale=0.5, size=n_total)

        def publish_loop():
            period = 1.0 / rate
            t0 = time.monotonic()
            t_first[0] = time.time_ns()
            wall0 = t_first[0]
            msg = Vector3Stamped()
            for i in range(n_total):
                target = t0 + i * period
                delay = target - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                # The stamp is the scheduled send time on the system clock: unique, increasing,
                # and within microseconds of the real send time.
                stamp = wall0 + int(round(i * SEC / rate))
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, SEC)
                msg.vector.x = float(values[i])
                pub.publish(msg)
                sent[0] = i + 1
                if stop.is_set():
                    break

        thread = threading.Thread(target=publish_loop, daemon=True)
        started = time.monotonic()
        thread.start()
        last_sample = started
        while thread.is_alive():
            executor.spin_once(timeout_sec=0.01)
            now = time.monotonic()
            if rss['start'] is None and now - started >= warmup:
                rss['start'] = rss_kb(est.pid)
            if now - last_sample >= 1.0:
                rss['samples'].append((now - started, rss_kb(est.pid)))
                last_sample = now
            if est.poll() is not None:
                stop.set()
                raise RuntimeError(f'estimator_node died with {est.returncode}')
        thread.join()
        publish_end = time.monotonic()
        drain = time.monotonic() + drain_timeout
        while counters['received'] < sent[0] and time.monotonic() < drain:
            executor.spin_once(timeout_sec=0.01)
        # The estimator's own count, from a /diagnostics published after the last message.
        diag.clear()
        drain = time.monotonic() + 5.0
        while time.monotonic() < drain and int(diag.get('received', -1)) < sent[0]:
            executor.spin_once(timeout_sec=0.05)
        rss_end = rss_kb(est.pid)
        lat = latency_ns[seen] / 1e3
        result.update(
            sent=sent[0], received=counters['received'], lost=sent[0] - counters['received'],
            duplicates=counters['duplicates'], unknown=counters['unknown'],
            node_received=int(diag.get('received', -1)), node_steps=int(diag.get('steps', -1)),
            node_rejected=int(diag.get('rejected_total', -1)),
            rss_start_kb=rss['start'], rss_end_kb=rss_end, rss_samples=rss['samples'],
            publish_seconds=publish_end - started,
            p50_us=float(np.percentile(lat, 50)) if lat.size else float('nan'),
            p90_us=float(np.percentile(lat, 90)) if lat.size else float('nan'),
            p99_us=float(np.percentile(lat, 99)) if lat.size else float('nan'),
            max_us=float(lat.max()) if lat.size else float('nan'),
            estimator_log=est_log.name)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        if est.poll() is None:
            est.terminate()
            try:
                est.wait(timeout=10)
            except subprocess.TimeoutExpired:
                est.kill()
                est.wait()
        est_log.close()
    return result


def table(r: dict) -> str:
    growth = None
    if r.get('rss_start_kb') and r.get('rss_end_kb'):
        growth = r['rss_end_kb'] - r['rss_start_kb']
    rows = [
        '| rate [Hz] | duration [s] | sent | received | lost | node received | '
        'RSS start [MB] | RSS end [MB] | RSS growth [MB] | p50 [µs] | p90 [µs] | p99 [µs] | '
        'max [µs] |',
        '|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|',
        f"| {r['rate']:g} | {r['duration']:g} | {r['sent']} | {r['received']} | {r['lost']} | "
        f"{r['node_received']} | {r['rss_start_kb'] / 1024:.1f} | {r['rss_end_kb'] / 1024:.1f} | "
        f"{'-' if growth is None else format(growth / 1024, '.2f')} | {r['p50_us']:.0f} | "
        f"{r['p90_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} |",
    ]
    return '\n'.join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=600.0, help='seconds of publishing')
    ap.add_argument('--rate', type=float, default=1000.0, help='measurements per second')
    ap.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', '61')))
    ap.add_argument('--warmup', type=float, default=2.0,
                    help='seconds before the start RSS is taken')
    ap.add_argument('--executor', choices=('events', 'single'), default='events',
                    help="this driver's executor (the estimator uses its own default)")
    args = ap.parse_args(argv)
    r = soak(args.duration, args.rate, args.domain, warmup=args.warmup,
             executor_kind=args.executor)
    print(table(r))
    print(f"\nestimator /diagnostics: received {r['node_received']}, steps {r['node_steps']}, "
          f"rejected {r['node_rejected']}; duplicates {r['duplicates']}, unknown stamps "
          f"{r['unknown']}; publishing took {r['publish_seconds']:.2f} s")
    samples = r['rss_samples']
    if len(samples) >= 3:
        t = np.array([s[0] for s in samples if s[1]])
        m = np.array([s[1] for s in samples if s[1]]) / 1024
        slope = np.polyfit(t, m, 1)[0] * 60
        print(f'RSS over the run: min {m.min():.1f} MB, max {m.max():.1f} MB, '
              f'fitted slope {slope:+.3f} MB/min')
        marks = np.linspace(0, len(t) - 1, 6).round().astype(int)
        print('RSS at ' + ', '.join(f'{t[i]:.0f} s: {m[i]:.2f} MB' for i in marks))
    return 0 if r['lost'] == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
