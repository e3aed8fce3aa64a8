"""``simulator_node``: the Gauss-Markov plant (2.1) as a sensor (default gauss_markov_simulator).

Publishes y_k on ``simulator.measurement.topic`` in the configured message type and fields,
the true state x_k on ``simulator.ground_truth.topic`` (sensor_msgs/JointState, names = state
names), the known input u_k on ``simulator.control.topic`` (optional) and, with
``simulator.publish_clock``, /clock. Sample k is stamped t_0 + k/rate; with ``rate_factor`` > 1
it runs faster than real time (wall period 1/(rate·rate_factor)) for recording. The sequence
comes from :class:`rs_estimator.plant.PlantSimulator`, so two simulators with the same seed
publish the same values (and the same stamps with ``simulator.start_time``). The plant can
change at ``simulator.damage.step`` (a :class:`~rs_estimator.plant.Schedule`).

With ``simulator.sensors.names`` it publishes several sensors instead of the one measurement
topic: each its rows of y on its topic, every ``divisor``-th step, with its latency, loss and
delivery jitter (:mod:`rs_estimator.sensors` decides who publishes what when; header stamp =
the true sample time). Ground truth is published at every step.
"""

from __future__ import annotations

import sys
import time
from typing import Optional, Sequence

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from msg_adapters import compile_writer, fill_vector
from rs_estimator.config import (SIMULATOR_PARAMS, load_simulator_config,
                                 simulator_sensor_params, simulator_specs)
from rs_estimator.nodes.common import (declare, message_class, qos_profile, run,
                                       strict_parameters)
from rs_estimator.plant import PlantSimulator
from rs_estimator.sensors import SensorSchedule

NODE_NAME = 'gauss_markov_simulator'
MAX_BURST = 10000       # samples published per timer tick at most (keeps the executor alive)


class SimulatorNode(Node):

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        values = declare(self, SIMULATOR_PARAMS)
        for name in values['simulator.sensors.names']:
            values.update(declare(self, simulator_sensor_params(name)))
        self.config = cfg = load_simulator_config(values)
        self.plant = PlantSimulator(cfg.schedule, seed=cfg.seed, x0=cfg.x0)
        mc = cfg.measurement
        self._sensors = None
        if not cfg.sensors:
            self._meas_cls = message_class(mc.type)
            self._meas_writer = compile_writer(mc.type, mc.fields, mc.topic,
                                               cfg.frame_id).write
            self._meas_pub = self.create_publisher(self._meas_cls, mc.topic,
                                                   qos_profile(mc.qos))
        else:       # the sensors' topics instead (no idle publisher on the measurement topic)
            self._sensors = SensorSchedule(cfg.sensors, cfg.seed)
            self._sensor_out = [
                (message_class(sc.type), compile_writer(sc.type, sc.fields, sc.topic,
                                                        cfg.frame_id).write,
                 self.create_publisher(message_class(sc.type), sc.topic, qos_profile(sc.qos)))
                for sc in cfg.sensors]
        self._truth_pub = self.create_publisher(JointState, cfg.ground_truth_topic,
                                                QoSProfile(depth=max(10, mc.qos.depth)))
        self._control_pub = None
        if cfg.control_topic and cfg.control_profile != 'none':
            self._control_cls = message_class(cfg.control_type)
            self._control_writer = compile_writer(cfg.control_type, cfg.control_fields,
                                                  cfg.control_topic, cfg.frame_id).write
            self._control_pub = self.create_publisher(self._control_cls, cfg.control_topic,
                                                      QoSProfile(depth=max(10, mc.qos.depth)))
        self._clock_pub = self.create_publisher(Clock, '/clock', 10) \
            if cfg.publish_clock else None
        self._names = list(cfg.state_names)
        self._dt_ns = int(round(1e9 / cfg.rate))
        self._wall_rate = cfg.rate * cfg.rate_factor
        self._t0_ns: Optional[int] = None
        self._wall0 = None
        self.exit_code = 0
        self.finished = False
        self._done_at = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        period = min(0.01, 1.0 / self._wall_rate)
        self._timer = self.create_timer(period, self._tick)
        where = f'{mc.topic} ({mc.type} {list(mc.fields)})' if not cfg.sensors else \
            ', '.join(f'{sc.name} rows {list(sc.rows)} on {sc.topic} every {sc.divisor}'
                      for sc in cfg.sensors)
        self.get_logger().info(
            f'plant N={cfg.model.n_states}, P={cfg.model.n_outputs}, seed={cfg.seed}, '
            f'{cfg.rate:g} Hz x{cfg.rate_factor:g}; y on {where}, x on '
            f'{cfg.ground_truth_topic}')

    @staticmethod
    def _on_set_parameters(params):
        # The plant is fixed for a run (a reproducible sequence from its seed).
        names = [p.name for p in params if p.name != 'use_sim_time']
        if names:
            return SetParametersResult(successful=False, reason=f'the simulator parameters '
                                       f'are fixed for a run: {", ".join(names)}')
        return SetParametersResult(successful=True)

    def _start(self) -> bool:
        cfg = self.config
        subs = self._meas_pub.get_subscription_count() if self._sensors is None else \
            min(p.get_subscription_count() for _, _, p in self._sensor_out)
        if subs < cfg.wait_for_subscribers or \
                self._truth_pub.get_subscription_count() < cfg.wait_for_truth_subscribers:
            return False
        # A use_sim_time subscriber stamps by /clock: samples it gets before its /clock
        # subscription matches have no time and are rejected, so wait for that match too.
        if self._clock_pub is not None and \
                self._clock_pub.get_subscription_count() < cfg.wait_for_subscribers:
            return False
        self._t0_ns = cfg.start_time_ns or self.get_clock().now().nanoseconds
        self._wall0 = time.monotonic()
        return True

    def _tick(self):
        cfg = self.config
        if self._done_at is not None:
            # Linger briefly after the last sample so reliable subscribers get everything.
            if time.monotonic() - self._done_at > 1.0:
                self._timer.cancel()
                self.finished = True        # ends the spin loop of nodes.common.run
            return
        if self._t0_ns is None and not self._start():
            return
        due = int((time.monotonic() - self._wall0) * self._wall_rate) + 1
        if cfg.steps:
            due = min(due, cfg.steps)
        for _ in range(min(MAX_BURST, due - self.plant.k)):
            self._publish_sample()
        if self._sensors is not None:
            last = self._t0_ns + (self.plant.k - 1) * self._dt_ns
            finished = cfg.steps and self.plant.k >= cfg.steps
            self._publish_sensors(None if finished else last)
        if cfg.steps and self.plant.k >= cfg.steps:
            self.get_logger().info(f'published {self.plant.k} samples; done')
            self._done_at = time.monotonic()

    def _publish_sample(self):
        k = self.plant.k
        u = self.config.control_at(k)
        x, y = self.plant.step(u)
        stamp = self._t0_ns + k * self._dt_ns
        if self._clock_pub is not None:
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(stamp, 1_000_000_000)
            self._clock_pub.publish(clock)
        if self._sensors is not None:
            self._sensors.sample(k, stamp, y)
        else:
            msg = self._meas_cls()
            self._meas_writer(msg, y, stamp)
            self._meas_pub.publish(msg)
        self._truth_pub.publish(fill_vector(JointState(), stamp, self._names, x,
                                            self.config.frame_id))
        if self._control_pub is not None and u is not None:
            cmsg = self._control_cls()
            self._control_writer(cmsg, u, stamp)
            self._control_pub.publish(cmsg)

    def _publish_sensors(self, now_ns):
        """The sensor messages due by the simulated time ``now_ns`` (None: all left)."""
        for _, k, i, stamp, values in self._sensors.due(now_ns):
            cls, write, pub = self._sensor_out[i]
            msg = cls()
            write(msg, values, stamp)
            pub.publish(msg)


def main(argv: Optional[Sequence[str]] = None, stop=None) -> int:
    return run(SimulatorNode, argv, 'simulator_node', __doc__.splitlines()[0], stop=stop,
               check_config=strict_parameters(NODE_NAME, 'simulator', simulator_specs))


if __name__ == '__main__':
    sys.exit(main())
