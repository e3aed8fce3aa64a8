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
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence

import numpy as np
import yaml

from rs_estimator.config import (ConfigError, load_config, load_simulator_config,
                                 read_parameters)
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
    sim['simulator.wait_for_truth_subscribers'] = 1
    out = {SIM_NAME: {'ros__parameters': sim}, RS_NAME: {'ros__parameters': est},
           KF_NAME: {'ros__parameters': dict(est, **{'filter.mode': 'kf'})}}
    path = os.path.join(out_dir, 'rs_demo_graph.yaml')
    with open(path, 'w', encoding='utf-8') as f:
        yaml.dump(out, f, Dumper=_NoAliases)
    return path


class _Stats:
    def __init__(self, n: int):
        self.sq_window = np.zeros(n)
        self.count_window = 0
        self.sq_total = np.zeros(n)
        self.count_total = 0

    def add(self, err: np.ndarray):
        sq = err * err
        self.sq_window += sq
        self.sq_total += sq
        self.count_window += 1
        self.count_total += 1

    def rms_window(self) -> np.ndarray:
        return np.sqrt(self.sq_window / max(1, self.count_window))

    def cost(self) -> float:
        # Measured cost (2.7): mean over steps of |x_k - x̂_k|².
        return float(self.sq_total.sum() / max(1, self.count_total))

    def roll(self):
        self.sq_window[:] = 0.0
        self.count_window = 0


def _vec(v) -> str:
    return '[' + ' '.join(f'{x:.4f}' for x in v) + ']'


def run_demo(config_path: str, duration: float, domain_id: int, out=sys.stdout) -> int:
    est_cfg = load_config(config_path, RS_NAME)
    sim_cfg = load_simulator_config(config_path, SIM_NAME)
    n = est_cfg.model.n_states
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
        truth: Dict[int, np.ndarray] = {}
        stats = {RS_NAME: _Stats(n), KF_NAME: _Stats(n)}
        latest = {'A': None, 'k': 0, 'x': None}

        def on_truth(msg):
            truth[stamp_of(msg)] = np.asarray(msg.position, dtype=float)
            latest['k'] += 1
            latest['x'] = truth[stamp_of(msg)]

        def on_state(name):
            def callback(msg):
                stamp, x, _ = decode_vector_cov(msg)
                x_true = truth.get(stamp)
                if x_true is not None:
                    stats[name].add(x - x_true)
            return callback

        def on_model(msg):
            latest['A'] = decode_indexed(msg).get('A')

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
        print(f'{"t [s]":>6} {"k":>6}  ' + '  '.join(f'{s:>10}' for s in names)
              + f'  {"RMS err KF":>22}  {"RMS err RS":>22}  {"W^m KF":>9} {"W^m RS":>9}  Â',
              file=out)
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
                if latest['k']:
                    started = now
                    last_print = now
                elif now > deadline_wait:
                    raise RuntimeError('no data from the simulator within 60 s')
                continue
            if now - last_print >= 1.0:
                last_print = now
                kf, rs = stats[KF_NAME], stats[RS_NAME]
                A = latest['A']
                a_text = '' if A is None else '[' + '; '.join(
                    ' '.join(f'{v:.4f}' for v in row) for row in A) + ']'
                x = latest['x'] if latest['x'] is not None else np.full(n, math.nan)
                print(f'{now - started:6.1f} {latest["k"]:6d}  '
                      + '  '.join(f'{v:10.4f}' for v in x)
                      + f'  {_vec(kf.rms_window()):>22}  {_vec(rs.rms_window()):>22}'
                      + f'  {kf.cost():9.5f} {rs.cost():9.5f}  {a_text}', file=out, flush=True)
                kf.roll()
                rs.roll()
                if len(truth) > 100000:
                    for s in sorted(truth)[:50000]:
                        del truth[s]
            if now - started >= duration:
                break
        kf, rs = stats[KF_NAME], stats[RS_NAME]
        print(f'done: {latest["k"]} samples; measured cost (2.7) W^m: KF {kf.cost():.6g}, '
              f'RS {rs.cost():.6g}', file=out)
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
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error('--duration must be > 0')
    config = args.config or default_config_path()
    try:
        domain = choose_domain(args.domain)
        return run_demo(config, args.duration, domain)
    except ConfigError as exc:
        print(f'rs-demo: invalid configuration: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
