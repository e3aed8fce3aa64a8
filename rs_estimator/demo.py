"""``rs-demo``: the main job -- simulator and estimators as separate processes, compared live.

Starts, in a ROS domain of its own on loopback, the Gauss-Markov simulator and two estimator
nodes on one config: ``rs_estimator`` (the config's risk-sensitive filter) and
``kf_estimator`` (the same section with ``filter.mode: kf``). This process subscribes to the
ground truth and both ``~/state`` topics with plain rclpy and prints, once per second, the
estimation error of each filter against the truth (RMS over the last second and the measured
cost (2.7) so far) and the adaptive estimate Â. Runs ``--duration`` seconds of data, then
stops every child by PID; SIGINT (Ctrl-C), SIGTERM or SIGHUP do the same at any time. The
children share one process group, which is killed last, and die with the demo even if it is
killed (PR_SET_PDEATHSIG): no node outlives it. Exit code 0 on a clean run or a stop signal.

The domain is ``--domain``, else ``ROS_DOMAIN_ID`` when set, else the first free id in
0-101 (the range ROS recommends; from 102 on a domain's discovery ports can collide with
the ephemeral ports) counted from one derived from the PID, so two demos do not meet.
The table, the final summary and the ``--plot`` PNG are made by :mod:`rs_estimator.demo_report`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from typing import List, Optional, Sequence

import yaml

from rs_estimator.config import (ConfigError, load_config, load_simulator_config,
                                 read_parameters)
from rs_estimator.demo_report import DemoMonitor
from rs_estimator.processes import ChildProcess, kill_group

SIM_NAME = 'gauss_markov_simulator'
RS_NAME = 'rs_estimator'
KF_NAME = 'kf_estimator'
MAX_DOMAIN_ID = 101          # ROS 2's recommended range is 0-101 (Fast DDS port formula)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def discovery_port(domain_id: int, participant: int = 0) -> int:
    """The RTPS unicast metatraffic port of a participant (PB 7400, DG 250, PG 2, d1 10)."""
    return 7400 + 250 * domain_id + 10 + 2 * participant


def domain_in_use(domain_id: int, participants: int = 4) -> bool:
    """Whether a DDS participant on this host holds one of the domain's first discovery
    ports (each participant binds its own unicast port: a failed bind means one is there)."""
    import socket
    for p in range(participants):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(('', discovery_port(domain_id, p)))
            except OSError:
                return True
    return False


def free_domain_id(start: Optional[int] = None) -> int:
    """The first domain id in 0-101, from ``start`` on (wrapping), no participant uses."""
    start = (os.getpid() % (MAX_DOMAIN_ID + 1)) if start is None else start
    for i in range(MAX_DOMAIN_ID + 1):
        d = (start + i) % (MAX_DOMAIN_ID + 1)
        if not domain_in_use(d):
            return d
    raise RuntimeError('every ROS domain id in 0-101 is in use on this host')


def choose_domain(explicit: Optional[int], environ=os.environ) -> int:
    """--domain, else ROS_DOMAIN_ID, else a free id (:func:`free_domain_id`)."""
    if explicit is not None:
        value, source = explicit, '--domain'
    elif environ.get('ROS_DOMAIN_ID', '').strip():
        text = environ['ROS_DOMAIN_ID'].strip()
        try:
            value = int(text)
        except ValueError:
            raise ConfigError(f'ROS_DOMAIN_ID={text!r} is not an integer') from None
        source = 'ROS_DOMAIN_ID'
    else:
        return free_domain_id()
    if not 0 <= value <= 232:
        raise ConfigError(f'{source}={value} is outside the valid domain ids 0-232')
    return value


class _Stopped(KeyboardInterrupt):
    """Raised by the demo's stop-signal handler: the main loop ends, children are stopped."""


def _raise_stop(signum, frame):
    raise _Stopped(signal.Signals(signum).name)


def default_config_path() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    candidates = [os.path.join(os.path.dirname(here), 'config', 'default.yaml'),
                  os.path.join(sys.prefix, 'share', 'rs_estimator', 'config', 'default.yaml')]
    for path in candidates:
        if os.path.isfile(path):
            return path
    return candidates[0]


class _NoAliases(yaml.SafeDumper):
    def ignore_aliases(self, data):   # rcl's params-file parser rejects YAML aliases
        return True


def write_graph_config(config_path: str, out_dir: str) -> str:
    """The config with a ``kf_estimator`` section (the estimator's, mode kf) and the
    simulator waiting for both estimators and this process."""
    # The node's loader (strict): the sections that apply to each node, merged.
    est = read_parameters(config_path, RS_NAME)
    sim = read_parameters(config_path, SIM_NAME)
    sim['simulator.wait_for_subscribers'] = 2
    # this process, and both estimators when their markers draw the truth: waiting for one
    # only would let an estimator's subscription start the run before ours has matched
    truth_topic = sim.get('simulator.ground_truth.topic', '/ground_truth')
    drawn = bool(est.get('output.markers.enabled')) and \
        est.get('output.markers.truth_topic') == truth_topic
    sim['simulator.wait_for_truth_subscribers'] = 3 if drawn else 1
    out = {SIM_NAME: {'ros__parameters': sim}, RS_NAME: {'ros__parameters': est},
           KF_NAME: {'ros__parameters': dict(est, **{'filter.mode': 'kf'})}}
    path = os.path.join(out_dir, 'rs_demo_graph.yaml')
    with open(path, 'w', encoding='utf-8') as f:
        yaml.dump(out, f, Dumper=_NoAliases)
    return path


def run_demo(config_path: str, duration: float, domain_id: int, out=sys.stdout,
             plot: Optional[str] = None) -> int:
    est_cfg = load_config(config_path, RS_NAME)
    sim_cfg = load_simulator_config(config_path, SIM_NAME)
    names = list(est_cfg.state_names)
    tmp = tempfile.mkdtemp(prefix='rs-demo-')
    graph = write_graph_config(config_path, tmp)
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env['PYTHONUNBUFFERED'] = '1'
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'AMENT_PREFIX_PATH')})
    bindir = os.path.dirname(sys.executable)
    children: List[ChildProcess] = []

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from msg_adapters import decode_indexed, decode_vector_cov, stamp_of

    from rclpy.signals import SignalHandlerOptions
    print(f'rs-demo: domain {domain_id}, config {config_path}; logs in {tmp}', file=out,
          flush=True)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    group = {'pgid': 0}           # the children's process group: the first child's pid
    code = 0
    try:
        node = rclpy.create_node('rs_demo_monitor')
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        monitor = DemoMonitor(names, est_cfg.state_units, record=plot is not None)

        def on_truth(msg):
            monitor.on_truth(stamp_of(msg), msg.position)

        def on_state(name):
            def callback(msg):
                monitor.on_state(name, *decode_vector_cov(msg))
            return callback

        def on_model(msg):
            monitor.on_model(stamp_of(msg), decode_indexed(msg).get('A'))

        node.create_subscription(JointState, sim_cfg.ground_truth_topic, on_truth, qos)
        state_subs = [node.create_subscription(JointState, f'/{name}/state', on_state(name),
                                               qos) for name in (RS_NAME, KF_NAME)]
        node.create_subscription(JointState, f'/{RS_NAME}/model', on_model, qos)

        def spawn(name, exe, ros_args):
            child = ChildProcess(name, [os.path.join(bindir, exe), '--ros-args', *ros_args],
                                 env, os.path.join(tmp, f'{name}.log'),
                                 process_group=group['pgid'])
            children.append(child)
            group['pgid'] = group['pgid'] or child.pid

        spawn(RS_NAME, 'estimator_node', ['--params-file', graph])
        spawn(KF_NAME, 'estimator_node', ['-r', f'__node:={KF_NAME}', '--params-file', graph])
        # The simulator waits for the estimators' subscriptions; start it once their outputs
        # have matched ours too, so no estimate is published before we listen.
        deadline = time.monotonic() + 60.0
        while not all(sub.get_publisher_count() >= 1 for sub in state_subs):
            for c in children:
                if c.proc.poll() is not None:
                    raise RuntimeError(f'{c.name} exited with {c.proc.returncode}:\n{c.tail()}')
            if time.monotonic() > deadline:
                raise RuntimeError('the estimators did not come up within 60 s')
            rclpy.spin_once(node, timeout_sec=0.05)
        spawn(SIM_NAME, 'simulator_node', ['--params-file', graph])
        print(monitor.header(), file=out)
        started = None
        last_print = time.monotonic()
        deadline_wait = time.monotonic() + 60.0
        while True:
            rclpy.spin_once(node, timeout_sec=0.05)
            now = time.monotonic()
            for c in children:
                if c.proc.poll() is not None:
                    raise RuntimeError(f'{c.name} exited with {c.proc.returncode}:\n{c.tail()}')
            if started is None:
                if monitor.samples:
                    started = now
                    last_print = now
                elif now > deadline_wait:
                    raise RuntimeError('no data from the simulator within 60 s')
                continue
            if now - last_print >= 1.0:
                last_print = now
                print(monitor.row(now - started), file=out, flush=True)
            if now - started >= duration:
                break
        A_true = sim_cfg.schedule.model_at(max(0, monitor.samples - 1)).A
        print(monitor.summary(A_true), file=out, flush=True)
        if plot is not None:
            monitor.plot(plot, A_true, title=f'rs-demo: {os.path.basename(config_path)}, '
                         f'{monitor.samples} samples')
            print(f'plot written to {plot}', file=out)
    except (KeyboardInterrupt, ExternalShutdownException) as exc:
        print(f'rs-demo: {exc or "interrupted"}, shutting down', file=out, flush=True)
    except RuntimeError as exc:
        print(f'rs-demo: {exc}', file=sys.stderr)
        code = 1
    finally:
        # A second signal must not cut the stop of the children short.
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        codes = [c.stop() for c in reversed(children)]
        if group['pgid']:
            kill_group(group['pgid'])      # anything a child left in the group
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    # -SIGINT: a child stopped while still importing, before rclpy installed its handler.
    if code == 0 and any(c not in (0, None, -signal.SIGINT) for c in codes):
        print(f'rs-demo: a child exited with {codes}', file=sys.stderr)
    return code


def main(argv: Optional[Sequence[str]] = None) -> int:
    for sig in STOP_SIGNALS:        # from the start: a stop while importing rclpy is clean too
        signal.signal(sig, _raise_stop)
    try:
        return _main(argv)
    except _Stopped as exc:         # before the graph existed: nothing to stop
        print(f'rs-demo: {exc}, nothing started', file=sys.stderr)
        return 0


def _main(argv: Optional[Sequence[str]]) -> int:
    parser = argparse.ArgumentParser(prog='rs-demo', description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=20.0,
                        help='seconds of data to run (default 20)')
    parser.add_argument('--config', default=None,
                        help='ros__parameters YAML with rs_estimator and '
                             'gauss_markov_simulator sections (default: config/default.yaml)')
    parser.add_argument('--domain', type=int, default=None,
                        help='ROS_DOMAIN_ID for the demo graph (default: $ROS_DOMAIN_ID, else '
                             'a free id in 0-101)')
    parser.add_argument('--plot', metavar='FILE', default=None,
                        help='write a PNG of the run: estimates ±3σ against the truth, '
                             'running W^m, Â')
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error('--duration must be > 0')
    config = args.config or default_config_path()
    try:
        domain = choose_domain(args.domain)
        return run_demo(config, args.duration, domain, plot=args.plot)
    except ConfigError as exc:
        print(f'rs-demo: invalid configuration: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
