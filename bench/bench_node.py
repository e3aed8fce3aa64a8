"""Node throughput and latency across processes: the estimator node against a trivial echo
node, in the same run, on the same input stream (issue 6, item 5). Prints numbers and
ratios; asserts nothing.

Processes (one ROS domain, loopback): a *source* publishes Vector3Stamped to one of three
paths, each answering to this process:

- ``echo``: a trivial rclpy node that republishes each message unchanged (typed messages);
- ``echo_raw``: the same with CDR bytes in and out (``raw=True``), the least a Python node
  can do per message: the floor rclpy and the middleware set;
- ``node``: ``estimator_node`` (bytes in and out, rs_estimator.wire), answering on ~/state
  (~/prediction and ~/model have no subscriber here, so the node skips them);
- ``node_dec10`` (throughput phases only): the same node with ``output.decimation: 10``,
  which filters every measurement and answers every 10th; every measurement counts as
  filtered when the answers carry the stamps of every 10th one sent, none skipped (one lost
  measurement shifts every later answer).

The latency phase drives the three paths in the same window, each message of the stream to
each path in turn (staggered by a third of the period), so that the machine's stalls fall on
all of them alike; a throughput phase drives one path at a time with the same stream, so the
paths never compete for the two cores. Every phase runs ``--repeats`` times, medians
reported: this VM stops a running thread for > 0.1 ms about every 10 ms (measured at start),
and other tenants come and go.

- callback: the estimator's measurement callback in a process of its own, fed CDR bytes,
  against rclpy's own work on one typed message (deserialise + serialise);
- warm-up: 2000 messages at 2 kHz through every path, not measured (the estimator's
  Riccati converges in the first ~700);
- latency: 1 kHz, round trip source -> path -> this process (p50, p99);
- throughput: the source publishes at each rate (10 kHz ...), reliable QoS, depth 1000;
  received count (loss).

The source writes the stamps it sent, and the wall time it sent each, to a file; a latency is
the wall time of an answer minus the send time of the stamp it carries, and a message missing
from a latency phase is reported by its position in the stream. The stamps are on the
estimator's grid (``model.dt`` = 100 µs), one step per message and continuous per path across
the phases, so that the node filters one step per message as a sensor on its own period does:
stamped with the wall clock, the pauses between phases (seconds) were gaps the node predicted
through (issue 13) -- 10^4 steps a second -- before the first message of a phase.

The echoes spin as the nodes do (in ``spin_until_future_complete`` slices); the receiver
keeps one executor for the whole run (an EventsExecutor removed and re-added forgets a
message that arrived in between, which once showed here as a lost last message of every
phase).

The source paces itself by sleeping (above 2 kHz it does not spin between messages: a
spinning source took a whole core from the paths it measures) and publishes in bursts when
it falls behind, so the mean rate is the one asked for.

    .venv/bin/python bench/bench_node.py [--domain 19] [--rates 10000,20000] [--seconds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from typing import Sequence

import numpy as np

BIN = os.path.dirname(sys.executable)
DEPTH = 1000
GRID_NS = 100_000     # the estimators' model.dt, 100 µs


def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=DEPTH, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)


_EXECUTORS = {}


def _spin_loop(node, until, timeout):
    import rclpy
    from rclpy.experimental import EventsExecutor
    # One executor for the receiver's whole life. An EventsExecutor removed from the node
    # forgets a message that arrived but was not taken; the next executor is not told about
    # it, so it waits for the next arrival and every later one comes out one behind (this
    # was the 'last message lost' of the latency phase: the receiver's, not the paths').
    ex = _EXECUTORS.get(id(node))
    if ex is None:
        ex = _EXECUTORS[id(node)] = EventsExecutor()
        ex.add_node(node)
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline and rclpy.ok():
        ex.spin_once(timeout_sec=0.05)
    return until()


def run_echo(raw: bool = False):
    """A trivial node: the same message back, as an rclpy message (``raw``: as CDR bytes,
    which is as little as a Python node can do per message)."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    rclpy.init()
    node = rclpy.create_node('bench_echo_raw' if raw else 'bench_echo')
    tag = 'echo_raw' if raw else 'echo'
    pub = node.create_publisher(Vector3Stamped, f'/bench/{tag}', _qos())
    node.create_subscription(Vector3Stamped, f'/bench/{tag}_in', pub.publish, _qos(), raw=raw)
    ex = EventsExecutor()
    ex.add_node(node)
    never = Future()
    try:
        while rclpy.ok():
            # as the nodes spin (rs_estimator.nodes.common.run): dispatch stays in C++
            ex.spin_until_future_complete(never, timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    rclpy.try_shutdown()
    return 0


def run_source(rate: float, count: int, topics: Sequence[str], stamps_out: str = '',
               stamp_base: int = 0, stamp_step: int = 0):
    """Publish ``count`` messages at ``rate`` on each of ``topics`` once each has matched a
    subscriber; with several topics the same message goes to each in turn, staggered by
    1/(rate * len(topics)), so that a stall of the machine falls on all of them alike.
    Message i is stamped ``stamp_base + i * stamp_step`` (the wall clock if ``stamp_step``
    is 0); ``stamps_out`` receives the stamps and the wall times they were sent."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.serialization import serialize_message
    rclpy.init()
    node = rclpy.create_node('bench_source')
    pubs = [node.create_publisher(Vector3Stamped, t, _qos()) for t in topics]
    deadline = time.monotonic() + 60.0
    while any(p.get_subscription_count() < 1 for p in pubs):
        if time.monotonic() > deadline:
            print('source: subscribers did not match', file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)
    # Matching is not symmetric: the readers may see this writer later than it sees them, and
    # a reliable volatile reader drops what comes before; 0.5 s lost one message in ~20 runs.
    time.sleep(1.5)
    # The source is apparatus: it publishes the CDR bytes of each message (rclpy's own
    # serialisation, done before the clock starts) with the stamp patched in at publish.
    rng = np.random.default_rng(0)
    frames = []
    for v in rng.standard_normal(count).tolist():
        msg = Vector3Stamped()
        msg.vector.x = v
        frames.append(bytearray(serialize_message(msg)))
    stamp_at = struct.Struct('<iI')     # header.stamp: right after the encapsulation
    period = 1.0 / (rate * len(pubs))
    sent, sent_ns = [], []
    t0 = time.perf_counter()
    spin = rate * len(pubs) <= 5000.0
    for i in range(count * len(pubs)):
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
        frame = frames[i // len(pubs)]
        stamp = stamp_base + (i // len(pubs)) * stamp_step if stamp_step else time.time_ns()
        stamp_at.pack_into(frame, 4, *divmod(stamp, 1_000_000_000))
        sent_ns.append(time.time_ns())
        pubs[i % len(pubs)].publish(bytes(frame))
        sent.append(stamp)
    elapsed = time.perf_counter() - t0
    print(f'source: {count} messages on {len(pubs)} topic(s) in {elapsed:.3f} s '
          f'({count / elapsed:.0f} msg/s each)', flush=True)
    if stamps_out:
        with open(stamps_out, 'w') as f:
            json.dump({'stamps': [sent[i::len(pubs)] for i in range(len(pubs))],
                       'sent_ns': [sent_ns[i::len(pubs)] for i in range(len(pubs))]}, f)
    time.sleep(2.0)     # keep the writers alive while reliable samples drain
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


CALLBACK_VARIANTS = (
    ('filter only', {}),
    ('+ adaptive estimator (plugin)', {'adaptation.enabled': True, 'adaptation.estimate': 'A'}),
    ('+ adaptive estimator (covariance)', {'adaptation.enabled': True,
                                           'adaptation.estimate': 'A',
                                           'adaptation.statistics': 'covariance'}),
)


def run_callback(cfg_path: str, count: int = 20000, repeats: int = 3):
    """The node's measurement callback in this process, fed CDR bytes directly: µs per
    message, steady state, ~/state subscribed (published), against what rclpy itself does
    with one typed message (deserialise on take, serialise on publish) in the same process."""
    import rclpy
    import yaml
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from rs_estimator.nodes.estimator_node import EstimatorNode
    with open(cfg_path) as f:
        base = yaml.safe_load(f)['rs_estimator']['ros__parameters']
    rclpy.init()
    rng = np.random.default_rng(0)
    frames = []
    for i, v in enumerate(rng.standard_normal(3000 + repeats * count).tolist()):
        msg = Vector3Stamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(
            1_000_000_000 + i * 100_000, 1_000_000_000)
        msg.vector.x = v
        frames.append(serialize_message(msg))

    def per_message(fn, batch):
        t0 = time.perf_counter()
        for f in batch:
            fn(f)
        return (time.perf_counter() - t0) / len(batch) * 1e6

    def typed(raw):
        return serialize_message(deserialize_message(raw, Vector3Stamped))
    rows = []
    base_us = [per_message(typed, frames[:count]) for _ in range(repeats)]
    rows.append(('rclpy: deserialise + serialise one Vector3Stamped', base_us))
    for label, extra in CALLBACK_VARIANTS:
        params = [Parameter(k, value=v) for k, v in dict(base, **extra).items()]
        node = EstimatorNode(parameter_overrides=params)
        sink = node.create_subscription(JointState, '/rs_estimator/state', lambda m: None,
                                        10, raw=True)
        # the node counts subscribers from the matched event: spin until it has seen it
        deadline = time.monotonic() + 30.0
        while node._state_subs.n < 1 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        callback = node._subs[0].callback
        per_message(callback, frames[:3000])       # the Riccati converges in the first ~700
        us = [per_message(callback, frames[3000 + r * count:3000 + (r + 1) * count])
              for r in range(repeats)]
        rows.append((f'estimator_node callback, {label}', us))
        node.destroy_subscription(sink)
        node.destroy_node()
    rclpy.try_shutdown()
    print('| in-process, per message | µs (min / median) | × the rclpy typed round |')
    print('|---|---|---|')
    b = min(base_us)
    for label, us in rows:
        print(f'| {label} | {min(us):.1f} / {float(np.median(us)):.1f} | '
              f'{min(us) / b:.2f} |')
    return 0


def _write_config(path):
    with open(path, 'w') as f:
        f.write(_estimator_section('rs_estimator', '/bench/in', 1))
        f.write(_estimator_section('rs_estimator_dec', '/bench/in_dec',
                                   DECIMATION['node_dec10']))


def _estimator_section(name, topic, decimation):
    # model.dt: the grid the source stamps on (GRID_NS), one step per message at every rate
    return f'''{name}:
  ros__parameters:
    model.dt: {GRID_NS / 1e9}
    model.A: [1.0, 0.01, 0.0, 1.0]
    model.B: [0.0005, 0.0, 0.0, 0.05]
    model.C: [1.0, 0.0]
    model.D: [0.5]
    filter.mode: rs
    filter.theta: 1.0
    filter.Q: [1.0, 0.0, 0.0, 0.01]
    measurements.names: [pos]
    measurements.pos.topic: {topic}
    measurements.pos.type: geometry_msgs/msg/Vector3Stamped
    measurements.pos.fields: [vector.x]
    measurements.pos.qos: reliable
    measurements.pos.depth: 1000
    output.depth: 1000
    output.decimation: {decimation}
'''


def _fail(what: str, procs, tmp: str):
    """A phase cannot be measured: say why (which process exited, its log's end) and stop."""
    lines = [f'bench_node: {what}; logs in {tmp}']
    for name, proc in procs.items():
        if proc.poll() is not None:
            lines.append(f'  {name} exited with {proc.returncode}')
    print('\n'.join(lines), file=sys.stderr)
    raise SystemExit(1)             # main's finally stops the processes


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


def _stalls(seconds: float = 1.0):
    """How often this VM stops a running thread: (stalls > 100 µs per second, longest ms)."""
    ts = []
    end = time.perf_counter() + seconds
    while True:
        t = time.perf_counter()
        ts.append(t)
        if t > end:
            break
    gaps = np.diff(np.asarray(ts))
    return float(np.sum(gaps > 1e-4)) / seconds, float(gaps.max() * 1e3)


PATHS = (('echo', '/bench/echo_in', 'geometry_msgs', '/bench/echo'),
         ('echo_raw', '/bench/echo_raw_in', 'geometry_msgs', '/bench/echo_raw'),
         ('node', '/bench/in', 'sensor_msgs', '/rs_estimator/state'),
         ('node_dec10', '/bench/in_dec', 'sensor_msgs', '/rs_estimator_dec/state'))
# output.decimation of a path: it answers every n-th message (throughput phases only)
DECIMATION = {'node_dec10': 10}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--role', choices=('main', 'echo', 'echo_raw', 'source', 'callback'),
                        default='main')
    parser.add_argument('--config', help='role callback: the estimator parameters file')
    parser.add_argument('--domain', type=int, default=19)
    parser.add_argument('--rates', default='10000,20000')
    parser.add_argument('--seconds', type=float, default=2.0)
    parser.add_argument('--latency-count', type=int, default=2000)
    parser.add_argument('--repeats', type=int, default=3,
                        help='runs of every phase and path, interleaved; medians reported')
    parser.add_argument('--rate', type=float, default=1000.0)
    parser.add_argument('--count', type=int, default=1000)
    parser.add_argument('--topic', default='/bench/in', help='comma-separated for several')
    parser.add_argument('--stamp-base', type=int, default=0,
                        help='role source: the first stamp (ns); with --stamp-step')
    parser.add_argument('--stamp-step', type=int, default=0,
                        help='role source: ns between stamps (0: the wall clock)')
    parser.add_argument('--stamps-out', default='',
                        help='role source: write the stamps sent on each topic (JSON)')
    parser.add_argument('--executor', default='events', choices=('events', 'single'))
    args = parser.parse_args(argv)
    if args.role in ('echo', 'echo_raw'):
        return run_echo(raw=args.role == 'echo_raw')
    if args.role == 'source':
        return run_source(args.rate, args.count, args.topic.split(','), args.stamps_out,
                          args.stamp_base, args.stamp_step)
    if args.role == 'callback':
        return run_callback(args.config)

    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    os.environ.update(env)
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    tmp = tempfile.mkdtemp(prefix='bench-node-')
    cfg = os.path.join(tmp, 'bench.yaml')
    stamps_file = os.path.join(tmp, 'sent.json')
    _write_config(cfg)
    me = os.path.abspath(__file__)
    logs = []
    # The callback alone first, in a process of its own, before the graph starts.
    cb = subprocess.run([sys.executable, me, '--role', 'callback', '--config', cfg], env=env,
                        capture_output=True, text=True, timeout=900)
    callback_table = cb.stdout.strip() if cb.returncode == 0 else \
        f'(the callback bench failed: {cb.stderr.strip()[-500:]})'

    def spawn(name, cmd):
        log = open(os.path.join(tmp, name + '.log'), 'w')
        logs.append(log)
        return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)

    procs = {'echo': spawn('echo', [sys.executable, me, '--role', 'echo']),
             'echo_raw': spawn('echo_raw', [sys.executable, me, '--role', 'echo_raw']),
             'node': spawn('estimator', [os.path.join(BIN, 'estimator_node'), '--executor',
                                         args.executor, '--ros-args', '--params-file', cfg]),
             'node_dec10': spawn('estimator_dec', [
                 os.path.join(BIN, 'estimator_node'), '--executor', args.executor,
                 '--ros-args', '-r', '__node:=rs_estimator_dec', '--params-file', cfg])}
    rclpy.init()
    node = rclpy.create_node('bench_main')
    got = {path: [] for path, _, _, _ in PATHS}
    stamp_at = struct.Struct('<iI')

    def on(name):
        # The receiver is apparatus too: raw CDR, only the header stamp is read, so the
        # heavier JointState costs this process no more than the echo's Vector3Stamped.
        lst = got[name]

        def cb(raw):
            sec, nanosec = stamp_at.unpack_from(raw, 4)
            lst.append((time.time_ns(), sec * 1_000_000_000 + nanosec))
        return cb

    subs = [node.create_subscription(JointState if pkg == 'sensor_msgs' else Vector3Stamped,
                                     out, on(path), _qos(), raw=True)
            for path, _, pkg, out in PATHS]
    try:
        ok = _spin_loop(node, lambda: all(s.get_publisher_count() >= 1 for s in subs), 60.0)
        if not ok:
            print('the echo and estimator outputs did not match within 60 s')
            return 1
        stalls, longest = _stalls()
        print(f'# node bench: domain {args.domain}, estimator executor {args.executor}, '
              f'reliable QoS depth {DEPTH}, {args.repeats} repeats (medians); load average '
              f'{os.getloadavg()[0]:.2f}; this VM stalls a running thread for > 0.1 ms '
              f'{stalls:.0f} times a second (longest {longest:.1f} ms)')
        print()
        print(callback_table)
        print()
        phases = [('latency', args.rate, args.latency_count)] + [
            ('throughput', float(r), int(float(r) * args.seconds))
            for r in args.rates.split(',') if r]
        # Warm-up, not measured: the estimator runs its reference step until the Riccati
        # (2.15) converges (~700 steps here), then the fixed gain the phases measure.
        # each path's stamps: continuous on the 100 µs grid, in the past of the node clock
        next_stamp = {path: time.time_ns() - 10**9 for path, _, _, _ in PATHS}

        def stamps_for(group, count):
            base = max(next_stamp[p] for p, _, _, _ in group)
            for p, _, _, _ in group:
                next_stamp[p] = base + count * GRID_NS
            return ['--stamp-base', str(base), '--stamp-step', str(GRID_NS)]
        for path, topic, _, _ in PATHS:
            got[path].clear()
            src = spawn(f'source-warmup-{path}', [sys.executable, me, '--role', 'source',
                                                  '--rate', '2000', '--count', '2000',
                                                  '--topic', topic] +
                        stamps_for([(path, topic, None, None)], 2000))
            _drain(node, got[path], 2000 // DECIMATION.get(path, 1), src, 60.0)
            src.wait(timeout=30)
        runs = {}       # (phase, rate, path) -> [(latencies, path CPU, receiver CPU)]
        for rep in range(args.repeats):
            for phase, rate, count in phases:
                # Latency: the three paths in the same window (staggered); throughput: one
                # path at a time, so that they do not compete for the cores.
                groups = [[p for p in PATHS if p[0] not in DECIMATION]] \
                    if phase == 'latency' else [(p,) for p in PATHS]
                for group in groups:
                    for path, _, _, _ in group:
                        got[path].clear()
                    c0 = {path: (_cpu_s(procs[path].pid), _cpu_s()) for path, _, _, _ in group}
                    tag = '+'.join(path for path, _, _, _ in group)
                    src = spawn(f'source-{phase}-{int(rate)}-{tag}-{rep}',
                                [sys.executable, me, '--role', 'source', '--rate', str(rate),
                                 '--count', str(count), '--stamps-out', stamps_file,
                                 '--topic', ','.join(t for _, t, _, _ in group)] +
                                stamps_for(group, count))
                    for path, _, _, _ in group:
                        _drain(node, got[path], count // DECIMATION.get(path, 1), src,
                               count / rate + 60.0)
                    src.wait(timeout=30)
                    if src.returncode != 0:
                        _fail(f'the source of {phase} {int(rate)} {tag} (run {rep + 1}) exited '
                              f'with {src.returncode}', procs, tmp)
                    with open(stamps_file) as f:
                        record = json.load(f)
                    os.remove(stamps_file)          # never read by the next phase
                    sent = record['stamps']
                    for j, (path, _, _, _) in enumerate(group):
                        when = dict(zip(sent[j], record['sent_ns'][j]))
                        foreign = sum(st not in when for _, st in got[path])
                        if foreign:
                            print(f'note: {foreign} answers on {path} carried a stamp this '
                                  f'phase did not send (not counted)')
                        got[path][:] = [(t - when[st], st) for t, st in got[path]
                                        if st in when]
                        # which messages went missing, by their stamps
                        d = DECIMATION.get(path, 1)
                        if d == 1:
                            seen = set(st for _, st in got[path])
                            missing = [i for i, st in enumerate(sent[j]) if st not in seen]
                        else:
                            # The node answers every d-th of its steps: d filtered measurements
                            # per answer. With none lost the answers carry exactly the stamps
                            # sent[o::d], o < d (o: what an earlier phase left of its count).
                            stamps = [st for _, st in got[path]]
                            o = sent[j].index(stamps[0]) if stamps and \
                                stamps[0] in sent[j][:d] else -1
                            aligned = o >= 0 and stamps == sent[j][o::d]
                            missing = (0 if aligned else count - len(stamps) * d, aligned)
                        # CPU per message sent: where the time goes when a path falls behind
                        # (for the latency group the receiver's is shared by the paths).
                        pid = procs[path].pid
                        runs.setdefault((phase, rate, count, path), []).append(
                            ([lat for lat, _ in got[path]], missing,
                             (_cpu_s(pid) - c0[path][0]) / count * 1e6,
                             (_cpu_s() - c0[path][1]) / count * 1e6))
        _report(runs)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        for log in logs:
            log.close()
    return 0


def _report(runs):
    print()
    print('| phase | rate [msg/s] | sent | path | received (each run) | p50 [ms] | p99 [ms] | '
          'path CPU [µs/msg] | receiver CPU [µs/msg] |')
    print('|---|---|---|---|---|---|---|---|---|')
    med = {}
    losses, notes = [], []
    for (phase, rate, count, path), rs in runs.items():
        pct = [_percentiles(lat) for lat, _, _, _ in rs]
        p50 = float(np.median([p[0] for p in pct]))
        p99 = float(np.median([p[1] for p in pct]))
        d = DECIMATION.get(path, 1)
        # a decimated path: the measurements its aligned answers account for
        delivered = float(np.median([len(lat) for lat, _, _, _ in rs])) / count if d == 1 \
            else float(np.median([count - m[0] for _, m, _, _ in rs])) / count
        if d > 1:
            aligned = sum(m[1] for _, m, _, _ in rs)
            notes.append(f'{path} at {rate:.0f} msg/s: the answers carried the stamps of every '
                         f'{d}th measurement, none skipped, in {aligned} of {len(rs)} runs')
        med[(phase, rate, path)] = (delivered, p50, p99)
        print(f'| {phase} | {rate:.0f} | {count} | {path} | '
              f'{", ".join(str(len(lat)) for lat, _, _, _ in rs)} | {p50:.3f} | {p99:.3f} | '
              f'{np.median([c for _, _, c, _ in rs]):.0f} | '
              f'{np.median([c for _, _, _, c in rs]):.0f} |')
        if phase == 'latency':
            for rep, (_, missing, _, _) in enumerate(rs):
                if missing:
                    where = ', '.join(f'#{i}' for i in missing[:8])
                    losses.append(f'{path} run {rep + 1}: {where} of {count}')
    if losses:
        print()
        print('Latency-phase losses (the messages that never came back, by their stamps): '
              + '; '.join(losses))
    if notes:
        print()
        print('; '.join(notes) + '.')
    print()
    print('| phase | rate | delivered echo / echo_raw / node | node - echo p50 [ms] | '
          'node - echo p99 [ms] | node - echo_raw p99 [ms] | node, output.decimation 10: '
          'measurements filtered |')
    print('|---|---|---|---|---|---|---|')
    for phase, rate in dict.fromkeys((ph, r) for ph, r, _, _ in runs):
        e, er, n = (med[(phase, rate, p)] for p in ('echo', 'echo_raw', 'node'))
        dec = med.get((phase, rate, 'node_dec10'))
        print(f'| {phase} | {rate:.0f} | {e[0]:.4f} / {er[0]:.4f} / {n[0]:.4f} | '
              f'{n[1] - e[1]:+.3f} | {n[2] - e[2]:+.3f} | {n[2] - er[2]:+.3f} | '
              f'{"–" if dec is None else f"{dec[0]:.4f}"} |')


if __name__ == '__main__':
    sys.exit(main())
