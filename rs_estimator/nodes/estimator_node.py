"""``estimator_node``: the risk-sensitive estimator in a ROS 2 graph (default name rs_estimator).

A thin layer: parameters (declared from :mod:`rs_estimator.config` with descriptors) build one
:class:`~rs_estimator.pipeline.Pipeline`; subscriptions feed it, its estimates are published.
No filter mathematics here.

Topics: the configured sensors (``measurements.<name>.topic``) and optional control topic in;
``~/state``, ``~/prediction``, ``~/model`` (sensor_msgs/JointState, layouts in
:mod:`msg_adapters.outputs`; in ``filter.mode`` mm ``~/state`` is the bank's
probability-weighted estimate and ``~/model`` adds the model probabilities, every step;
each published while it has a subscriber, for every
``output.decimation``-th step; with ``output.rate`` > 0, ``~/state`` instead at that rate on
the node clock, predicted to the grid time t_k + m Δt by :meth:`Pipeline.predict_to`) and
``/diagnostics`` out (on wall time while ``use_sim_time`` waits for /clock). Service
``~/reset`` (std_srvs/Trigger).
Run-time parameters: ``filter.mode`` (kf, rs, mm), ``filter.theta``, ``filter.Q``,
``model.A/B/C/D/G``, ``consistency.action``; an inadmissible change is rejected with its
reason, nothing changes; an accepted one takes effect at the next step.
"""

from __future__ import annotations

import sys
import time
from typing import Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from msg_adapters import fill_diagnostics, ModelLayout, VectorCovLayout
from rs_estimator.config import (ConfigError, ESTIMATOR_PARAMS, estimator_specs, load_config,
                                 measurement_names, mm_model_names)
from rs_estimator.nodes.common import (declare, guard_transitions, message_class,
                                       parameter_value, qos_profile, run, strict_parameters)
from rs_estimator.nodes.typed_outputs import TypedOutputs
from rs_estimator.pipeline import Pipeline
from rs_estimator.wire import CdrError, RawReader, RawVectorWriter, Unsupported

NODE_NAME = 'rs_estimator'
WARN_PERIOD_S = 5.0


class _Subscribers:
    """An output's subscriber count, kept by its publisher's matched event: asking rmw
    costs ~1.2 µs per output and message, reading this costs nothing."""

    __slots__ = ('n',)

    def __init__(self):
        self.n = 0

    def __call__(self, info):
        self.n = info.current_count


class _EstimatorMixin:
    """Parameters, pipeline and ROS entities; shared by the plain and the lifecycle node."""

    _active = True
    pipeline = None
    _syncing = False            # set while the node writes back the pipeline's own mode
    _dropped_inactive = 0       # messages that arrived while a lifecycle node was inactive
    _typed = None               # nodes.typed_outputs.TypedOutputs, when configured

    def _declare_all(self):
        # the names that make parameters first: each sensor's and each bank model's
        lists = declare(self, [s for s in ESTIMATOR_PARAMS
                               if s.name in ('measurements.names', 'mm.models.names')])
        names = lists['measurements.names']
        try:
            mm_names = mm_model_names(lists)
        except ConfigError:
            mm_names = []           # load_config reports it (with the node's other errors)
        all_specs = estimator_specs(names, mm_names)
        declare(self, [s for s in all_specs if s.name not in lists])
        self._names = names
        self._specs = {s.name: s for s in all_specs}
        # Read-only, read once: nothing at run time can unlock it.
        self._locked = bool(self.get_parameter('tuning.locked').value)
        self._refused_locked = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _current_values(self):
        values = {}
        for name, spec in self._specs.items():
            # get_parameter_or: an empty-array parameter declared by type only reads as unset.
            value = self.get_parameter_or(name, None).value
            if spec.kind.endswith('_array'):
                value = [] if value is None else list(value)
            values[name] = value
        return values

    def _build(self):
        """Config -> pipeline, publishers, subscriptions, service, timer."""
        self.config = cfg = load_config(self._current_values())
        self.pipeline = Pipeline(cfg)
        out_qos = qos_profile(cfg.output.qos)

        def output(topic):
            count = _Subscribers()
            pub = self.create_publisher(JointState, topic, out_qos,
                                        event_callbacks=PublisherEventCallbacks(matched=count))
            count.n = pub.get_subscription_count()
            return pub, count
        self._state_pub, self._state_subs = output('~/state')
        self._pred_pub, self._pred_subs = output('~/prediction') \
            if cfg.output.prediction else (None, None)
        self._model_pub, self._model_subs = output('~/model') \
            if cfg.output.model else (None, None)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        frame = cfg.output.frame_id
        self._state_layout = VectorCovLayout(cfg.state_names, frame)
        self._model_layout = ModelLayout(cfg.model.n_states, cfg.model.n_outputs, frame,
                                         () if cfg.mm is None else cfg.mm.names)
        # Outputs are written as CDR bytes (rs_estimator.wire) where the message definitions
        # are installed, else filled as messages: one instance per topic, reused.
        self._state_msg, self._pred_msg, self._model_msg = JointState(), JointState(), \
            JointState()
        try:
            self._state_wire = RawVectorWriter(self._state_layout.names, frame)
            self._model_wire = RawVectorWriter(self._model_layout.names, frame)
            self._mm_model_wire = RawVectorWriter(self._model_layout.mm_names, frame)
        except (Unsupported, CdrError) as exc:
            self.get_logger().info(f'outputs published as messages ({exc})')
            self._state_wire = self._model_wire = self._mm_model_wire = None
        self._subs = []
        for mc in cfg.measurements:
            cls = message_class(mc.type)
            raw = self._raw_reader(mc, cls)
            if raw is not None:
                self.pipeline.set_reader(mc.topic, raw.read)
            self._subs.append(self.create_subscription(
                cls, mc.topic, self._measurement_callback(mc.topic),
                qos_profile(mc.qos), raw=raw is not None))
        if cfg.control.enabled:
            cls = message_class(cfg.control.type)
            topic = cfg.control.topic
            now_ns = self._now_ns()

            def on_control(msg):
                if not self._active:
                    return
                pipe = self.pipeline
                pipe.on_control(topic, msg, now_ns)
                if pipe.control_rejected_total != self._control_rejected_seen:
                    self._control_rejected_seen = pipe.control_rejected_total
                    self.get_logger().warn(
                        f'control input rejected ({pipe.control_rejected_total} so far): '
                        f'{pipe.last_rejection}', throttle_duration_sec=WARN_PERIOD_S)
            self._subs.append(self.create_subscription(cls, topic, on_control,
                                                       qos_profile(cfg.control.qos)))
        # Odometry / Pose / Twist and markers beside the JointState layout (opt-in).
        self._typed = TypedOutputs.create(self, cfg)
        self._reset_srv = self.create_service(Trigger, '~/reset', self._on_reset)
        self._diag_timer = self.create_timer(cfg.output.diagnostics_period_ns / 1e9,
                                             self._publish_diagnostics)
        # Under use_sim_time without /clock the node clock stands at zero and its timers
        # never fire: a wall-clock timer says on /diagnostics that the node waits for /clock.
        self._wall_timer = self.create_timer(
            cfg.output.diagnostics_period_ns / 1e9, self._diagnostics_without_clock,
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._rate = cfg.output.rate
        self._rate_timer = self.create_timer(1.0 / self._rate, self._publish_fixed_rate) \
            if self._rate > 0 else None
        self._fixed_published = 0
        self._rate_mark = (time.monotonic(), 0)
        self._achieved_rate = None
        self._adapting = self.pipeline.estimator is not None
        self._decimation = cfg.output.decimation
        self._unpublished = 0           # estimates since the last one published (decimation)
        self._model_dirty = True
        self._rejected_seen = self._control_rejected_seen = 0
        self._event_seen = ''
        self._mode_param, self._theta_param = self.pipeline.mode, self.pipeline.theta
        self.get_logger().info(
            f'{cfg.filter.mode} filter, N={cfg.model.n_states}, P={cfg.model.n_outputs}, '
            f'θ={cfg.filter.theta:g}; sensors: '
            + ', '.join(f'{m.name} on {m.topic} ({m.type} {list(m.fields)})'
                        for m in cfg.measurements))

    def _raw_reader(self, mc, cls):
        """A reader of the sensor's CDR bytes, or None (then rclpy builds the messages)."""
        typed = self.pipeline.reader(mc.topic)

        def fallback(raw):
            # a message whose layout the byte reader cannot plan: let rclpy decode it; what
            # rclpy cannot decode is counted as malformed like any unreadable message
            try:
                msg = deserialize_message(raw, cls)
            except Exception as exc:    # rclpy raises its own error types here
                raise CdrError(f'{mc.topic}: {type(exc).__name__}: {exc}') from None
            return typed(msg)
        try:
            return RawReader(mc.type, mc.fields, mc.topic, fallback=fallback)
        except Unsupported as exc:
            self.get_logger().info(f'{mc.topic}: messages decoded by rclpy ({exc})')
            return None

    def _teardown(self):
        for sub in self._subs:
            self.destroy_subscription(sub)
        for pub in (self._state_pub, self._pred_pub, self._model_pub, self._diag_pub):
            if pub is not None:
                self.destroy_publisher(pub)
        self.destroy_service(self._reset_srv)
        if self._typed is not None:
            self._typed.destroy()
        self.destroy_timer(self._diag_timer)
        self.destroy_timer(self._wall_timer)
        if self._rate_timer is not None:
            self.destroy_timer(self._rate_timer)
        self._subs = []
        self.pipeline = None

    # -- input ----------------------------------------------------------------------------
    def _measurement_callback(self, topic: str):
        on_measurement = self.pipeline.on_measurement
        publish = self._publish
        now_ns = self._now_ns()

        def callback(msg):
            if not self._active:
                self._dropped_inactive += 1
                return
            # the receive time stamps a header-less sample; for one with a header it bounds
            # the header stamp (future_stamp): the pipeline reads the clock when it needs to
            for est in on_measurement(topic, msg, now_ns):
                publish(est)
            self._after_input()
        return callback

    def _now_ns(self):
        """The node clock's time in ns, as a function (the pipeline calls it only when a
        stamp needs it: rclpy's Clock.now costs ~2.5 µs of each message)."""
        clock = self.get_clock()

        def now_ns():
            return clock.now().nanoseconds
        return now_ns

    def _after_input(self):
        pipe = self.pipeline
        if pipe.rejected_total != self._rejected_seen:
            self._rejected_seen = pipe.rejected_total
            self.get_logger().warn(f'measurement rejected ({pipe.rejected_total} so far): '
                                   f'{pipe.last_rejection}',
                                   throttle_duration_sec=WARN_PERIOD_S)
        if pipe.last_event != self._event_seen:
            self._event_seen = pipe.last_event
            self.get_logger().warn(pipe.last_event)
        if pipe.mode != self._mode_param:
            self._mode_param = pipe.mode
            self._sync('filter.mode', pipe.mode)
        if pipe.theta != self._theta_param:
            self._theta_param = pipe.theta
            self._sync('filter.theta', pipe.theta)

    def _sync(self, name, value):
        """The pipeline changed a parameter by itself (the mode by consistency.action
        fallback_kf, θ by the last-resort clamp of Theorem 1): the ROS parameter follows, with
        its parameter event, so that a parameter client reads what runs. Not a request: the
        set-parameters callback lets it pass."""
        self._syncing = True
        try:
            self.set_parameters([Parameter(name, value=value)])
        finally:
            self._syncing = False
        self.get_logger().info(f'{name} now reads {value!r} (automatic change)')

    # -- output ----------------------------------------------------------------------------
    def _publish(self, est):
        if self._decimation > 1:
            # A fast sensor, estimates consumed at a lower rate: a cross-process publish
            # costs more than the step (README.md Performance): only every n-th goes out.
            self._unpublished += 1
            if self._unpublished < self._decimation:
                return
            self._unpublished = 0
        # Lazy publishing: an output nobody subscribes to is not filled or serialised (~8 µs).
        # Outputs are volatile, so no subscriber misses anything it could have received; the
        # model is sent once one appears.
        if self._rate <= 0:
            if self._state_subs.n:
                self._state_pub.publish(self._vector_out(self._state_msg, est.stamp_ns, est.x,
                                                         est.P))
            if self._typed is not None:
                self._typed.publish(est)
        pred = self._pred_pub
        if pred is not None and self._pred_subs.n:
            pred.publish(self._vector_out(self._pred_msg, est.stamp_ns, est.x_pred,
                                          est.P_pred))
        if self._model_pub is not None:
            # Â, Ĉ change every step only while the adaptive estimator runs (and the bank's
            # probabilities in mode mm); otherwise they are published when they change (a
            # parameter set) and with the diagnostics.
            if self._adapting or self._model_dirty or est.probabilities is not None:
                self._publish_model(est.stamp_ns, est.A_hat, est.C_hat, est.probabilities)

    def _publish_fixed_rate(self):
        """``output.rate``: ~/state (and the typed outputs) predicted to the grid time of the
        latest step + m Δt, m = floor((now - t_k)/Δt), header.stamp = that time."""
        if not self._active or self.pipeline is None:
            return
        est = self.pipeline.predict_to(self.get_clock().now().nanoseconds)
        if est is None:
            return
        if self._state_subs.n:
            self._state_pub.publish(self._vector_out(self._state_msg, est.stamp_ns, est.x,
                                                     est.P))
        if self._typed is not None:
            self._typed.publish(est)
        self._fixed_published += 1

    def _diagnostics_without_clock(self):
        if self.pipeline is None or self.get_clock().now().nanoseconds > 0:
            return
        now = time.time_ns()
        msg = fill_diagnostics(DiagnosticArray(), DiagnosticStatus, KeyValue, now,
                               f'{self.get_name()}: estimator', self.get_fully_qualified_name(),
                               'WARN', 'use_sim_time: waiting for /clock',
                               {'waiting_for_clock': True, 'active': self._active})
        self._diag_pub.publish(msg)

    def _vector_out(self, msg, stamp_ns, x, P):
        if self._state_wire is not None:
            return self._state_wire.encode(stamp_ns, x, P)
        return self._state_layout.fill(msg, stamp_ns, x, P, True)

    def _publish_model(self, stamp_ns, A, C, probabilities=None):
        if self._model_subs.n:
            if self._model_wire is None:
                msg = self._model_layout.fill(self._model_msg, stamp_ns, A, C, probabilities)
            elif probabilities is None:
                msg = self._model_wire.encode(stamp_ns, A, C)
            else:
                msg = self._mm_model_wire.encode(stamp_ns, A, C, probabilities)
            self._model_pub.publish(msg)
            self._model_dirty = False

    def _publish_diagnostics(self):
        now = self.get_clock().now().nanoseconds
        d = self.pipeline.diagnostics(now_ns=now)
        level, message = d.pop('level'), d.pop('message')
        d['active'] = self._active
        d['dropped_inactive'] = self._dropped_inactive
        if self._rate > 0:
            t, n = time.monotonic(), self._fixed_published
            t0, n0 = self._rate_mark
            if t > t0:
                d['output_rate'] = (n - n0) / (t - t0)
            self._rate_mark = (t, n)
        d['tuning_locked'] = self._locked
        d['refused_locked'] = self._refused_locked
        if hasattr(self, 'refused_transitions'):
            d['refused_transitions'] = self.refused_transitions
        msg = fill_diagnostics(DiagnosticArray(), DiagnosticStatus, KeyValue, now,
                               f'{self.get_name()}: estimator', self.get_fully_qualified_name(),
                               level, message, {k: v for k, v in d.items() if v is not None})
        self._diag_pub.publish(msg)
        est = self.pipeline.last_estimate
        if self._model_pub is not None and not self._adapting and est is not None:
            if est.probabilities is not None:
                self._publish_model(est.stamp_ns, est.A_hat, est.C_hat, est.probabilities)
            else:
                self._publish_model(est.stamp_ns, self.pipeline.model.A,
                                    self.pipeline.model.C)

    # -- services and parameters ------------------------------------------------------------
    def _on_reset(self, request, response):
        self.pipeline.reset('reset service')
        response.success = True
        response.message = 'filter and estimator reset to the prior'
        self.get_logger().info('reset by service')
        return response

    def _on_set_parameters(self, params):
        if self._syncing:
            return SetParametersResult(successful=True)     # the pipeline's own change
        if self._locked:
            # Anyone on the domain can call the parameter service (no SROS2 here): an
            # operational node refuses every change, before anything is validated.
            self._refused_locked += 1
            names = ', '.join(p.name for p in params)
            self.get_logger().warn(f'refused parameter change of {names}: tuning.locked is '
                                   f'true ({self._refused_locked} refused so far)',
                                   throttle_duration_sec=WARN_PERIOD_S)
            return SetParametersResult(
                successful=False, reason=f'tuning.locked is true: run-time changes are '
                f'refused ({names}); restart the node with tuning.locked false to tune')
        changes = {}
        for p in params:
            if p.name == 'use_sim_time':
                continue
            spec = self._specs.get(p.name)
            if spec is None or not spec.dynamic:
                return SetParametersResult(
                    successful=False, reason=f'parameter {p.name} cannot change at run time')
            changes[p.name] = parameter_value(p)
        if not changes or self.pipeline is None:
            return SetParametersResult(successful=True)   # validated at configure
        try:
            self.pipeline.apply(changes)
        except ConfigError as exc:
            self.get_logger().warn(f'rejected parameter change: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._model_dirty = True
        self._mode_param, self._theta_param = self.pipeline.mode, self.pipeline.theta
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{k}={v!r}' for k, v in changes.items()))
        return SetParametersResult(successful=True)


class EstimatorNode(_EstimatorMixin, Node):
    """The estimator node; ``pipeline`` is the shared estimation path."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._declare_all()
        self._build()


class LifecycleEstimatorNode(_EstimatorMixin, LifecycleNode):
    """The estimator as a managed node (``estimator_node --lifecycle``): parameters are
    declared at start; configure builds the pipeline (a bad config fails the transition with
    the reason), activate starts filtering, deactivate drops input (state kept), cleanup
    destroys the pipeline. /diagnostics runs from configure on and reports ``active``.
    A transition not available in the current state is answered as failed, logged and
    counted (``refused_transitions``); an exception in a callback goes through on_error,
    which tears down to unconfigured."""

    _active = False

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        guard_transitions(self)
        self._declare_all()

    def on_configure(self, state):
        try:
            self._build()
        except ConfigError as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state):
        self._active = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state):
        self._active = False
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state):
        self._active = False
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state):
        self._active = False
        if self.pipeline is not None:
            self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state):
        self.get_logger().error(f'error while leaving {state.label}: back to unconfigured')
        self._active = False
        if self.pipeline is not None:
            try:
                self._teardown()
            except Exception as exc:  # a _build that failed half-way left some entities out
                self.get_logger().error(f'teardown after the error: {exc}')
                self.pipeline = None
        return TransitionCallbackReturn.SUCCESS


def main(argv: Optional[Sequence[str]] = None, stop=None) -> int:
    args = list(sys.argv if argv is None else argv)
    flags = {flag: flag in args for flag in ('--lifecycle', '--autostart')}
    for flag, given in flags.items():
        if given:
            args.remove(flag)
    if flags['--autostart'] and not flags['--lifecycle']:
        print('estimator_node: --autostart needs --lifecycle', file=sys.stderr)
        return 2
    make = LifecycleEstimatorNode if flags['--lifecycle'] else EstimatorNode
    if flags['--autostart']:
        make = _autostarted
    description = (__doc__.splitlines()[0] + ' (--lifecycle: a managed node; --autostart: '
                   'configured and activated at start, as a launch file wants it)')
    return run(make, args, 'estimator_node', description, stop=stop,
               check_config=strict_parameters(NODE_NAME, 'estimator', _estimator_specs))


def _autostarted():
    """A managed node taken through configure and activate at once (a failed configure
    is logged and leaves it unconfigured, for a lifecycle client to retry)."""
    node = LifecycleEstimatorNode()
    if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
        node.trigger_activate()
    return node


def _estimator_specs(raw):
    return estimator_specs(measurement_names(raw), mm_model_names(raw))


if __name__ == '__main__':
    sys.exit(main())
