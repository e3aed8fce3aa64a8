"""Shared rclpy plumbing of the nodes: parameters from the config table, QoS, message classes,
and a main loop that shuts down cleanly on SIGINT, SIGTERM and SIGHUP."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from typing import Callable, Dict, Iterable, List, Optional, Sequence

import rclpy
import yaml
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.qos import (HistoryPolicy, QoSProfile, ReliabilityPolicy, DurabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from msg_adapters import normalize_type
from rs_estimator.config import (ConfigError, ParamSpec, QosConfig, check_names,
                                 read_params_files)
from rs_estimator.nodes.entry import STOP_SIGNALS, StopRequest

RCLError = _rclpy.RCLError

_TYPES = {
    'double': (ParameterType.PARAMETER_DOUBLE, Parameter.Type.DOUBLE),
    'integer': (ParameterType.PARAMETER_INTEGER, Parameter.Type.INTEGER),
    'bool': (ParameterType.PARAMETER_BOOL, Parameter.Type.BOOL),
    'string': (ParameterType.PARAMETER_STRING, Parameter.Type.STRING),
    'double_array': (ParameterType.PARAMETER_DOUBLE_ARRAY, Parameter.Type.DOUBLE_ARRAY),
    'integer_array': (ParameterType.PARAMETER_INTEGER_ARRAY, Parameter.Type.INTEGER_ARRAY),
    'string_array': (ParameterType.PARAMETER_STRING_ARRAY, Parameter.Type.STRING_ARRAY),
}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """A ParameterDescriptor with the description, unit, choices and range of ``spec``."""
    text = spec.description
    if spec.unit:
        text += f' [{spec.unit}]'
    if spec.choices:
        text += f' (one of: {", ".join(spec.choices)})'
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.kind][0], description=text,
                            read_only=not spec.dynamic)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.kind == 'double' and (spec.min is not None or spec.max is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min if spec.min is not None else -1e308),
            to_value=float(spec.max if spec.max is not None else 1e308), step=0.0)]
    if spec.kind == 'integer' and (spec.min is not None or spec.max is not None):
        d.integer_range = [IntegerRange(
            from_value=int(spec.min if spec.min is not None else -2 ** 63),
            to_value=int(min(spec.max if spec.max is not None else 2 ** 63 - 1,
                             2 ** 63 - 1)), step=1)]
    return d


def declare(node, specs: Iterable[ParamSpec]) -> Dict[str, object]:
    """Declare every parameter with its descriptor; return the values (overrides applied).

    An empty-array default is declared by type only (rclpy would type ``[]`` as a byte array),
    and reads back as the empty list when no override gave it a value.
    """
    values = {}
    for spec in specs:
        d = descriptor(spec)
        empty_array = spec.kind.endswith('_array') and not spec.default
        try:
            if empty_array:
                p = node.declare_parameter(spec.name, _TYPES[spec.kind][1], d)
            else:
                p = node.declare_parameter(spec.name, spec.default, d)
        except Exception as exc:  # rclpy raises several unrelated types for a bad override
            raise ConfigError(f'parameter {spec.name}: {type(exc).__name__}: {exc}') from exc
        value = p.value
        if value is None and empty_array:
            value = []
        if spec.kind.endswith('_array') and value is not None:
            value = list(value)
        values[spec.name] = value
    return values


def parameter_value(param: Parameter):
    value = param.value
    if param.type_ in (Parameter.Type.DOUBLE_ARRAY, Parameter.Type.INTEGER_ARRAY,
                       Parameter.Type.STRING_ARRAY, Parameter.Type.BOOL_ARRAY,
                       Parameter.Type.BYTE_ARRAY):
        value = list(value)
    return value


def qos_profile(qos: QosConfig) -> QoSProfile:
    """sensor_data: best effort, keep last; reliable / best_effort with the given depth."""
    if qos.profile == 'sensor_data':
        profile = QoSProfile(depth=qos.depth)
        profile.reliability = qos_profile_sensor_data.reliability
        profile.durability = qos_profile_sensor_data.durability
        profile.history = HistoryPolicy.KEEP_LAST
        return profile
    return QoSProfile(
        depth=qos.depth, history=HistoryPolicy.KEEP_LAST,
        reliability=ReliabilityPolicy.RELIABLE if qos.profile == 'reliable'
        else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE)


def message_class(type_name: str):
    """The rclpy class of 'pkg/msg/Name' (or 'pkg/Name'); ConfigError if it is not installed."""
    pkg, name = normalize_type(type_name).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f'message type {type_name!r} is not installed: {exc}') from exc


def make_executor(kind: str):
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == 'single':
        return SingleThreadedExecutor()
    raise ValueError(f'executor must be events or single, got {kind!r}')


SPIN_SLICE_S = 0.2      # the longest a stop request waits for the spin loop to notice it


def run(make_node: Callable, argv: Optional[Sequence[str]], prog: str, description: str,
        stop: Optional[StopRequest] = None, check_config: Optional[Callable] = None) -> int:
    """rclpy.init, build the node, spin until SIGINT/SIGTERM/SIGHUP or the node finishes.

    The stop is ordered (:func:`close_node`): the spin loop returns, timers and subscriptions
    stop, publishers and services are destroyed, the node, and only then the context. A
    publish that still finds the context gone (shut by someone else) is dropped and counted
    in the last log line, not turned into a crash. ``check_config(args, prog)`` may raise
    :class:`ConfigError` before the node exists (the params files, strict; see
    :func:`check_node_parameters`) and return a note to print.

    Exit codes: 0 clean shutdown (any stop signal), 2 invalid configuration or arguments
    (the message names the parameter).
    """
    stop = (stop or StopRequest()).install()
    if stop.signum is not None:     # during the imports (nodes/entry.py): nothing to stop
        print(f'{prog}: stopped by {stop.name} while starting', file=sys.stderr, flush=True)
        return 0
    args = list(sys.argv if argv is None else argv)
    try:
        ros_args_free = rclpy.utilities.remove_ros_args(args)
    except Exception as exc:  # RCLInvalidROSArgsError: e.g. a params file rcl cannot parse
        print(f'{prog}: invalid arguments: {" ".join(str(exc).split())}', file=sys.stderr,
              flush=True)
        return 2
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument('--executor', choices=('events', 'single'), default='events',
                        help='rclpy executor (events: rclpy.experimental.EventsExecutor)')
    parser.add_argument('--defaults', action='store_true',
                        help='run on the built-in defaults where no params file gives a value '
                             '(without it, a params file with a section for this node is '
                             'required)')
    opts = parser.parse_args(ros_args_free[1:])
    if check_config is not None:
        try:
            note = check_config(args, opts.defaults)
        except ConfigError as exc:
            print(f'{prog}: invalid configuration: {exc}', file=sys.stderr, flush=True)
            return 2
        if note:
            print(f'{prog}: {note}', file=sys.stderr, flush=True)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    code = 0
    raced = 0
    try:
        try:
            node = make_node()
        except ConfigError as exc:
            print(f'{prog}: invalid configuration: {exc}', file=sys.stderr, flush=True)
            return 2
        if stop.signum is None:
            executor = make_executor(opts.executor)
            executor.add_node(node)
        # Spin in slices until a stop: this build's EventsExecutor.spin() never runs timers
        # and holds the GIL, while spin_until_future_complete with a timeout runs both (it
        # does not return at the timeout while callbacks are always ready: a stop completes
        # the future, and the simulator cancels its timer when it finishes) and,
        # unlike a spin_once loop, dispatches in C++ between its returns (~12 µs less per
        # message, README.md Performance). A node that finishes (the simulator after
        # simulator.steps) sets ``finished``, which ends the loop like a signal does.
        stop.future = stopped = Future()    # completed by a stop signal (entry.py)
        while stop.signum is None and not getattr(node, 'finished', False) \
                and rclpy.ok(context=node.context):
            try:
                executor.spin_until_future_complete(stopped, timeout_sec=SPIN_SLICE_S)
            except (RCLError, InvalidHandle, ExternalShutdownException):
                if rclpy.ok(context=node.context):
                    raise
                raced += 1      # the context went down under a callback: the run is over
        code = int(getattr(node, 'exit_code', 0))
    except KeyboardInterrupt:   # SIGINT before our handler was installed (cannot happen now)
        pass
    finally:
        # A second signal (a supervisor stopping a node that is already finishing) must not
        # interrupt the teardown or kill the interpreter on its way out.
        _ignore_stop_signals()
        stop.future = None
        if node is not None:
            raced += close_node(node, executor)
            if raced:
                print(f'{prog}: {raced} publish(es) raced the shutdown and were dropped',
                      file=sys.stderr, flush=True)
        rclpy.try_shutdown()
    if stop.signum is not None:
        print(f'{prog}: stopped by {stop.name}', file=sys.stderr, flush=True)
    return code


def close_node(node, executor=None) -> int:
    """Stop ``node`` in order: timers and subscriptions first (no callback can start),
    then publishers and services, then the node. Returns how many entities could not be
    destroyed because the context was already gone (counted, not raised)."""
    failed = 0
    if executor is not None:
        try:
            executor.remove_node(node)
        except Exception:  # the executor's context may already be shut down
            failed += 1
    for timer in list(node.timers):
        timer.cancel()
    for group, destroy in ((node.timers, node.destroy_timer),
                           (node.subscriptions, node.destroy_subscription),
                           (node.publishers, node.destroy_publisher),
                           (node.services, node.destroy_service),
                           (node.clients, node.destroy_client)):
        for entity in list(group):
            try:
                destroy(entity)
            except Exception:
                failed += 1
    try:
        node.destroy_node()
    except Exception:
        failed += 1
    return failed


class RosArguments:
    """What rcl will read from a command line's ``--ros-args`` sections, for the checks that
    rclpy does not make (it ignores an override of an undeclared parameter)."""

    def __init__(self, args: Sequence[str], node_name: str):
        self.params_files: List[str] = []
        self.node_name = node_name
        self.namespace = '/'
        self.overrides: Dict[str, object] = {}
        inside = False
        it = iter(args)
        for arg in it:
            if arg == '--ros-args':
                inside = True
            elif arg == '--':
                inside = False
            elif not inside:
                continue
            elif arg == '--params-file':
                self.params_files.append(next(it, ''))
            elif arg in ('-r', '--remap'):
                self._remap(next(it, ''))
            elif arg in ('-p', '--param'):
                self._param(next(it, ''))
            elif arg in ('--log-level', '--log-config-file', '-e', '--enclave',
                         '--log-file-name'):
                next(it, None)

    def _for_me(self, rule: str):
        """The rule without its node prefix, or None when it is for another node."""
        head, sep, _ = rule.partition(':=')
        if ':' in head:
            prefix, _, rest = rule.partition(':')
            return rest if prefix == self.node_name else None
        return rule

    def _remap(self, rule: str):
        rule = self._for_me(rule)
        if rule is None:
            return
        src, _, dst = rule.partition(':=')
        if src in ('__node', '__name'):
            self.node_name = dst
        elif src == '__ns':
            self.namespace = dst if dst.startswith('/') else '/' + dst

    def _param(self, rule: str):
        rule = self._for_me(rule)
        if rule is not None and ':=' in rule:
            name, _, text = rule.partition(':=')
            try:
                self.overrides[name] = yaml.safe_load(text)
            except yaml.YAMLError:
                self.overrides[name] = text       # rcl reports it

    @property
    def fully_qualified_name(self) -> str:
        return self.namespace.rstrip('/') + '/' + self.node_name


def check_node_parameters(args: Sequence[str], node_name: str, what: str,
                          specs_for: Callable[[Dict[str, object]], Iterable[ParamSpec]],
                          defaults: bool) -> Optional[str]:
    """The strict check of what the node will be given, before rclpy declares anything.

    The params files must be readable and non-empty, one of them must have a section for
    the node's fully qualified name (after ``-r __node:=`` / ``__ns:=``), and every name in
    that section or in ``-p`` must be a parameter of the node (:func:`config.check_names`,
    with the closest valid name). No params file at all needs ``defaults`` (``--defaults``).
    Returns a note for the log, or None.
    """
    ros = RosArguments(args, node_name)
    fq = ros.fully_qualified_name
    if ros.params_files:
        raw = read_params_files(ros.params_files, fq)
        note = None
    elif defaults:
        raw = {}
        note = (f'no params file: running on the built-in defaults (--defaults) except '
                f'{", ".join(ros.overrides) or "nothing"} given by -p')
    else:
        raise ConfigError(f'no params file for node {fq!r}: give --ros-args --params-file '
                          f'FILE (with a section for {fq} or /**), or --defaults to run on '
                          f'the built-in defaults')
    raw.update(ros.overrides)
    check_names(raw, specs_for(raw), what)
    return note


def strict_parameters(node_name: str, what: str, specs_for) -> Callable:
    """The ``check_config`` of :func:`run` for a node of default name ``node_name``."""
    return lambda args, defaults: check_node_parameters(args, node_name, what, specs_for,
                                                        defaults)


def guard_transitions(node) -> None:
    """Answer an invalid lifecycle request as failed instead of crashing the node.

    rclpy 7.1.6's ChangeState service lets rcl's "Transition is not registered" escape from
    its callback (ros2/rclpy#1209), which ends the process (``configure`` twice, ``activate``
    while active). The request is checked against the transitions available in the current
    state first; a refusal is logged and counted in ``node.refused_transitions``.
    """
    service = node._service_change_state          # rclpy.lifecycle.LifecycleNode's server
    machine = node._state_machine
    handle = service.callback
    node.refused_transitions = 0

    def refuse(response, text):
        node.refused_transitions += 1
        node.get_logger().error(text)
        response.success = False
        return response

    def change_state(request, response):
        wanted = request.transition
        state = machine.current_state[1]
        available = [(tid, label) for tid, label, *_ in machine.available_transitions]
        # As rclpy does: a non-empty label is used, else the id.
        ok = any(label == wanted.label for _, label in available) if wanted.label \
            else any(tid == wanted.id for tid, _ in available)
        what = f'label {wanted.label!r}' if wanted.label else f'id {wanted.id}'
        if not ok:
            return refuse(response, f'lifecycle transition {what} refused: not available in '
                          f'state {state} (available: '
                          f'{", ".join(f"{lb} ({tid})" for tid, lb in available) or "none"})')
        try:
            return handle(request, response)
        except Exception as exc:  # RCLError from rcl; the state machine is unchanged
            return refuse(response, f'lifecycle transition {what} failed in state {state}: '
                          f'{" ".join(str(exc).split())}')

    service.callback = change_state


def _ignore_stop_signals():
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    for sig in STOP_SIGNALS + (signal.SIGALRM,):
        signal.signal(sig, signal.SIG_IGN)


def string_list(values) -> List[str]:
    return [str(v) for v in values]
