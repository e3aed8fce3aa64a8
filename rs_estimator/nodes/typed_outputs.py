"""The estimate as standard ROS messages, beside the JointState layout: wiring only.

With ``output.frame.position`` / ``output.frame.velocity`` set (the state indices of the
axes), :class:`TypedOutputs` publishes, for every estimate it is handed:

- ``<prefix>/odometry``  nav_msgs/Odometry (pose in ``output.frame_id``, twist in
  ``output.frame.child_frame_id``),
- ``<prefix>/pose``      geometry_msgs/PoseWithCovarianceStamped (with a position mapped),
- ``<prefix>/twist``     geometry_msgs/TwistWithCovarianceStamped (with a velocity mapped),
- ``~/markers``          visualization_msgs/MarkerArray with ``output.markers.enabled``: the
  k-sigma position ellipsoids of the state (ns ``state``) and of the prediction (ns
  ``prediction``), and the latest ground-truth point (ns ``truth``) from
  ``output.markers.truth_topic``.
- ``<prefix>/../plot``   with ``output.plot.enabled`` (``~/plot`` for the estimator):
  sensor_msgs/JointState of named numbers, :class:`msg_adapters.typed.PlotChannels`.

``prefix`` is ``~/state`` for the estimator's per-step output; another output (a fixed-rate
one) makes its own instance with its own prefix and calls :meth:`TypedOutputs.publish` with
any object that has ``stamp_ns, x, P`` (and ``x_pred, P_pred`` for the markers). Message
building is in :mod:`msg_adapters.typed`. Each topic is filled only while it has a
subscriber, like the JointState outputs.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters import fill_vector, stamp_of
from msg_adapters.typed import (covariance_marker, fill_odometry, fill_pose_stamped,
                                fill_twist_stamped, PlotChannels, point_marker)
from rs_estimator.nodes.common import qos_profile
from rs_estimator.pipeline import chi2_ppf

MARKERS_TOPIC = '~/markers'


class _Count:
    """Subscriber count kept by the publisher's matched event (asking rmw costs per call)."""

    __slots__ = ('n',)

    def __init__(self):
        self.n = 0

    def __call__(self, info):
        self.n = info.current_count


class TypedOutputs:
    """Odometry / PoseWithCovarianceStamped / TwistWithCovarianceStamped (and markers) of one
    estimate stream, on topics under ``prefix``."""

    def __init__(self, node, cfg, prefix: str = '~/state', markers: Optional[bool] = None,
                 plot_topic: Optional[str] = '~/plot'):
        typed = cfg.output.typed
        self._node = node
        self._frame_id = cfg.output.frame_id
        self._child = typed.child_frame_id
        self._map = fmap = typed.frame
        self._sigma = typed.sigma
        self._min_scale = typed.min_scale
        self._diameter = typed.point_diameter
        qos = qos_profile(cfg.output.qos)
        self._pubs = []

        def pub(cls, topic):
            count = _Count()
            p = node.create_publisher(cls, topic, qos,
                                      event_callbacks=PublisherEventCallbacks(matched=count))
            count.n = p.get_subscription_count()
            self._pubs.append(p)
            return p, count
        self._odom = pub(Odometry, f'{prefix}/odometry') if fmap is not None else None
        self._pose = pub(PoseWithCovarianceStamped, f'{prefix}/pose') \
            if fmap is not None and fmap.has_position else None
        self._twist = pub(TwistWithCovarianceStamped, f'{prefix}/twist') \
            if fmap is not None and fmap.has_velocity else None
        self._markers = pub(MarkerArray, MARKERS_TOPIC) \
            if (typed.markers if markers is None else markers) else None
        self._plot = None
        if typed.plot and plot_topic:
            # the single-step NIS is χ²_P under the model: its two-sided bounds at the
            # consistency probability (the windowed test's probability, per step)
            alpha = 1.0 - cfg.consistency.probability
            dof = cfg.model.n_outputs
            self.channels = PlotChannels(cfg.state_names, typed.plot_sigma,
                                         (chi2_ppf(alpha / 2.0, dof),
                                          chi2_ppf(1.0 - alpha / 2.0, dof)))
            self._plot = pub(JointState, plot_topic)
        self._msgs = {'odom': Odometry(), 'pose': PoseWithCovarianceStamped(),
                      'twist': TwistWithCovarianceStamped(), 'markers': MarkerArray(),
                      'plot': JointState()}
        self._marker_msgs = (Marker(), Marker(), Marker())
        self._truth = None              # (stamp_ns, x) of the latest ground truth
        self._truth_sub = None
        self.truth_rejected = 0         # ground-truth messages of the wrong length
        if self._markers is not None and typed.truth_topic:
            n = cfg.model.n_states

            def on_truth(msg):
                x = np.asarray(msg.position, dtype=float)
                if x.shape != (n,) or not np.all(np.isfinite(x)):
                    self.truth_rejected += 1
                    node.get_logger().warn(
                        f'{typed.truth_topic}: ground truth with {x.size} entries (N={n}) or '
                        f'not finite, ignored ({self.truth_rejected} so far)',
                        throttle_duration_sec=5.0)
                    return
                self._truth = (stamp_of(msg), x)
            self._truth_sub = node.create_subscription(
                JointState, typed.truth_topic, on_truth, QoSProfile(depth=10))

    @classmethod
    def create(cls, node, cfg) -> Optional['TypedOutputs']:
        """The estimator's ``~/state`` typed outputs, or None when none is configured."""
        return None if cfg.output.typed is None else cls(node, cfg)

    def publish(self, est) -> None:
        """Publish the messages of one estimate (``stamp_ns, x, P[, x_pred, P_pred]``)."""
        fmap, frame = self._map, self._frame_id
        stamp, x, P = est.stamp_ns, est.x, est.P
        # One message instance per topic, refilled: publish serialises it at once, and an
        # rclpy message costs 20-40 µs to construct (README.md Performance).
        m = self._msgs
        if self._odom is not None and self._odom[1].n:
            self._odom[0].publish(fill_odometry(m['odom'], stamp, frame, self._child, x, P,
                                                fmap))
        if self._pose is not None and self._pose[1].n:
            self._pose[0].publish(fill_pose_stamped(m['pose'], stamp, frame, x, P, fmap))
        if self._twist is not None and self._twist[1].n:
            self._twist[0].publish(fill_twist_stamped(m['twist'], stamp, frame, x, P, fmap))
        if self._markers is not None and self._markers[1].n:
            self._markers[0].publish(self.markers(est))
        if self._plot is not None and self._plot[1].n:
            self._plot[0].publish(fill_vector(m['plot'], stamp, self.channels.names,
                                              self.channels.values(est), frame))

    def markers(self, est) -> MarkerArray:
        """The MarkerArray of one estimate (the reused instance, refilled)."""
        fmap, frame, k, floor = self._map, self._frame_id, self._sigma, self._min_scale
        state, pred, truth_marker = self._marker_msgs
        out = [covariance_marker(state, est.stamp_ns, frame, 'state', est.x, est.P, fmap, k,
                                 floor)]
        x_pred = getattr(est, 'x_pred', None)
        if x_pred is not None:
            out.append(covariance_marker(pred, est.stamp_ns, frame, 'prediction', x_pred,
                                         est.P_pred, fmap, k, floor))
        if self._truth is not None:
            stamp, x = self._truth
            out.append(point_marker(truth_marker, stamp, frame, 'truth', x, fmap,
                                    self._diameter))
        msg = self._msgs['markers']
        msg.markers = out
        return msg

    def destroy(self) -> None:
        for p in self._pubs:
            self._node.destroy_publisher(p)
        if self._truth_sub is not None:
            self._node.destroy_subscription(self._truth_sub)
        self._pubs = []
        self._truth_sub = None
