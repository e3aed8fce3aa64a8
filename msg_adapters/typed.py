"""Estimates as the standard ROS estimate messages: Odometry, Pose/TwistWithCovariance, markers.

The JointState layout of :mod:`msg_adapters.outputs` carries any N; these messages carry a
position and a velocity in 3-D, so a :class:`FrameMap` says which state is which axis:
``position = (i_x, i_y, i_z)`` and ``velocity = (j_x, j_y, j_z)``, state indices, shorter
tuples or ``-1`` leaving an axis without a state (``output.frame.position: [0]``,
``output.frame.velocity: [1]`` for the demo's position/velocity model).

Covariances (row-major 6x6, order x, y, z, rotation about X, Y, Z, as
geometry_msgs/PoseWithCovariance says) take the mapped entries of P; an axis with no state
has mean 0, no correlation with anything, and ``unknown_variance`` on the diagonal (default
1e6: "effectively unknown", as ros2_controllers' diff_drive_controller reports the z, roll,
pitch it does not estimate). The -1 marker of sensor_msgs/Imu means "this whole block is
absent"; Pose/TwistWithCovariance define no such value, and a negative variance breaks every
consumer that takes its root (RViz's covariance display), so it is not used. The orientation
is the identity quaternion with ``unknown_variance`` on the three rotation variances: the
states are points, so ``child_frame_id`` is axis-aligned with ``frame_id`` and the twist has
the same components in both. Odometry has no pose-twist cross block: P's position-velocity
covariance is not in the message (it is in the JointState layout).

Markers (visualization_msgs/Marker SPHERE): the k-sigma ellipsoid of the position block
Σ_p (3x3, zero rows for axes without a state): Σ_p = V diag(λ) V' (``numpy.linalg.eigh``),
orientation = the quaternion of V (made a rotation, det +1), scale = 2 k sqrt(λ) (the full
axis lengths), floored at ``min_scale`` so a flat or degenerate ellipsoid stays visible.

Everything works with plain attribute access on rclpy messages, MCAP-decoded messages or fakes;
classes are passed in, so this module imports no ROS package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from msg_adapters.fields import set_stamp

AXES = ('x', 'y', 'z')
SPHERE = 2          # visualization_msgs/Marker.SPHERE
ADD = 0             # visualization_msgs/Marker.ADD

# (r, g, b, a) per marker namespace
COLORS = {'state': (0.1, 0.4, 1.0, 0.45), 'prediction': (1.0, 0.55, 0.0, 0.25),
          'truth': (0.1, 0.8, 0.2, 0.9)}


def _indices(name: str, values: Sequence[int], n_states: int) -> Tuple[int, ...]:
    values = list(values)
    if len(values) > 3:
        raise ValueError(f'{name}={values!r} has {len(values)} entries; at most 3 (x, y, z)')
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f'{name}={values!r}: entries must be integer state indices')
        v = int(v)
        if not -1 <= v < n_states:
            raise ValueError(f'{name}={values!r}: index {v} is not a state (0..{n_states - 1})'
                             f' or -1 (no state on that axis)')
        out.append(v)
    out += [-1] * (3 - len(out))
    return tuple(out)


@dataclass(frozen=True)
class FrameMap:
    """Which state index is position / velocity x, y, z (-1: none); validated once."""

    position: Tuple[int, int, int]
    velocity: Tuple[int, int, int]
    unknown_variance: float = 1e6

    @classmethod
    def build(cls, position: Sequence[int], velocity: Sequence[int], n_states: int,
              unknown_variance: float = 1e6, prefix: str = 'output.frame.') -> 'FrameMap':
        """ValueError naming the parameter and value for a bad index or a state used twice."""
        pos = _indices(prefix + 'position', position, n_states)
        vel = _indices(prefix + 'velocity', velocity, n_states)
        used = [i for i in pos + vel if i >= 0]
        if len(used) != len(set(used)):
            raise ValueError(f'{prefix}position={list(position)!r} and {prefix}velocity='
                             f'{list(velocity)!r} use a state twice')
        if not (math.isfinite(unknown_variance) and unknown_variance > 0.0):
            raise ValueError(f'{prefix}unknown_variance={unknown_variance!r} must be finite '
                             f'and > 0')
        return cls(pos, vel, float(unknown_variance))

    @property
    def has_position(self) -> bool:
        return any(i >= 0 for i in self.position)

    @property
    def has_velocity(self) -> bool:
        return any(i >= 0 for i in self.velocity)

    @property
    def enabled(self) -> bool:
        return self.has_position or self.has_velocity


def axis_block(x, P, idx: Sequence[int], unknown: float = 0.0
               ) -> Tuple[np.ndarray, np.ndarray]:
    """(mean 3, covariance 3x3) of the axes ``idx`` (-1: mean 0, variance ``unknown``)."""
    x = np.asarray(x, dtype=float).reshape(-1)
    P = np.asarray(P, dtype=float)
    mean = np.zeros(3)
    cov = np.zeros((3, 3))
    for a, i in enumerate(idx):
        if i < 0:
            cov[a, a] = unknown
            continue
        mean[a] = x[i]
        for b, j in enumerate(idx):
            if j >= 0:
                cov[a, b] = P[i, j]
    return mean, cov


def covariance6(cov3: np.ndarray, unknown: float) -> np.ndarray:
    """The 36 row-major entries: ``cov3`` as the linear block, ``unknown`` on the rotations
    (a float64 array: rclpy takes it for a float64[36] without a per-element check)."""
    C = np.zeros((6, 6))
    C[:3, :3] = cov3
    C[3, 3] = C[4, 4] = C[5, 5] = unknown
    return C.ravel()


def _set_vector(vec, values):
    vec.x, vec.y, vec.z = (float(v) for v in values)


def fill_pose_with_covariance(pwc, x, P, fmap: FrameMap):
    """geometry_msgs/PoseWithCovariance (the inner message) from x, P."""
    mean, cov = axis_block(x, P, fmap.position, fmap.unknown_variance)
    _set_vector(pwc.pose.position, mean)
    q = pwc.pose.orientation
    q.x = q.y = q.z = 0.0
    q.w = 1.0
    pwc.covariance = covariance6(cov, fmap.unknown_variance)
    return pwc


def fill_twist_with_covariance(twc, x, P, fmap: FrameMap):
    """geometry_msgs/TwistWithCovariance: linear = the mapped velocities, angular 0."""
    mean, cov = axis_block(x, P, fmap.velocity, fmap.unknown_variance)
    _set_vector(twc.twist.linear, mean)
    _set_vector(twc.twist.angular, (0.0, 0.0, 0.0))
    twc.covariance = covariance6(cov, fmap.unknown_variance)
    return twc


def fill_pose_stamped(msg, stamp_ns: int, frame_id: str, x, P, fmap: FrameMap):
    """geometry_msgs/PoseWithCovarianceStamped."""
    set_stamp(msg, stamp_ns, frame_id)
    fill_pose_with_covariance(msg.pose, x, P, fmap)
    return msg


def fill_twist_stamped(msg, stamp_ns: int, frame_id: str, x, P, fmap: FrameMap):
    """geometry_msgs/TwistWithCovarianceStamped (in ``frame_id``; see the module doc)."""
    set_stamp(msg, stamp_ns, frame_id)
    fill_twist_with_covariance(msg.twist, x, P, fmap)
    return msg


def fill_odometry(msg, stamp_ns: int, frame_id: str, child_frame_id: str, x, P,
                  fmap: FrameMap):
    """nav_msgs/Odometry: pose in ``frame_id``, twist in ``child_frame_id`` (axis-aligned)."""
    set_stamp(msg, stamp_ns, frame_id)
    msg.child_frame_id = child_frame_id
    fill_pose_with_covariance(msg.pose, x, P, fmap)
    fill_twist_with_covariance(msg.twist, x, P, fmap)
    return msg


def ellipsoid(cov3, k: float, min_scale: float = 0.0
              ) -> Tuple[Tuple[float, float, float, float], np.ndarray]:
    """(quaternion x, y, z, w; scale 3) of the k-sigma ellipsoid of a 3x3 covariance.

    Axis i of the marker is column i of V (eigh of the symmetrised block), its full length
    2 k sqrt(λ_i) (negative round-off clipped to 0), floored at ``min_scale``.
    """
    S = np.asarray(cov3, dtype=float)
    lam, V = np.linalg.eigh(0.5 * (S + S.T))
    if np.linalg.det(V) < 0.0:
        V[:, 2] = -V[:, 2]      # a rotation, not a reflection: the quaternion needs det +1
    scale = np.maximum(2.0 * k * np.sqrt(np.clip(lam, 0.0, None)), min_scale)
    return rotation_to_quaternion(V), scale


def rotation_to_quaternion(R) -> Tuple[float, float, float, float]:
    """(x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method: the largest pivot)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > max(R[0, 0], R[1, 1], R[2, 2]):
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s
    q = np.asarray(q, dtype=float)
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return tuple(float(v) for v in q)


def fill_marker(marker, stamp_ns: int, frame_id: str, ns: str, center, quaternion, scale,
                color: Optional[Tuple[float, float, float, float]] = None):
    """One SPHERE marker (id 0 of ``ns``), added or replaced in place."""
    set_stamp(marker, stamp_ns, frame_id)
    marker.ns = ns
    marker.id = 0
    marker.type = SPHERE
    marker.action = ADD
    _set_vector(marker.pose.position, center)
    q = marker.pose.orientation
    q.x, q.y, q.z, q.w = quaternion
    _set_vector(marker.scale, scale)
    c = marker.color
    c.r, c.g, c.b, c.a = color or COLORS.get(ns, (1.0, 1.0, 1.0, 0.5))
    return marker


def covariance_marker(marker, stamp_ns: int, frame_id: str, ns: str, x, P, fmap: FrameMap,
                      k: float, min_scale: float):
    """The k-sigma position ellipsoid of (x, P) as a marker (axes without a state: flat)."""
    mean, cov = axis_block(x, P, fmap.position, 0.0)
    q, scale = ellipsoid(cov, k, min_scale)
    return fill_marker(marker, stamp_ns, frame_id, ns, mean, q, scale)


def point_marker(marker, stamp_ns: int, frame_id: str, ns: str, x, fmap: FrameMap,
                 diameter: float):
    """A sphere of ``diameter`` at the mapped position of x (the ground truth)."""
    mean, _ = axis_block(x, np.zeros((len(x), len(x))), fmap.position, 0.0)
    return fill_marker(marker, stamp_ns, frame_id, ns, mean, (0.0, 0.0, 0.0, 1.0),
                       (diameter, diameter, diameter))


MODE_VALUE = {'kf': 0.0, 'rs': 1.0, 'mm': 2.0}


class PlotChannels:
    """The named channels of ``~/plot`` (sensor_msgs/JointState ``name`` / ``position``), one
    message per estimate, for plotting tools that cannot compute a band or parse a string:

    ``[s, s.lower, s.upper]`` for each state s (x̂ ± k·sqrt(P_ss), so state i is at 3i, 3i+1,
    3i+2), then ``nis``, ``nis.lower``, ``nis.upper`` (the NIS of the step and the two-sided
    χ²_P quantiles at the consistency probability; NaN on a step without a NIS), ``theta``,
    ``mode`` (0 kf, 1 rs, 2 mm), ``existence_margin`` (NaN in kf, mm), then Â row-major
    (``A[i,j]``).
    """

    def __init__(self, state_names: Sequence[str], sigma: float,
                 nis_bounds: Tuple[float, float]):
        n = len(state_names)
        self.n = n
        self.sigma = float(sigma)
        self.nis_bounds = (float(nis_bounds[0]), float(nis_bounds[1]))
        names = []
        for s in state_names:
            names += [s, f'{s}.lower', f'{s}.upper']
        names += ['nis', 'nis.lower', 'nis.upper', 'theta', 'mode', 'existence_margin']
        names += [f'A[{i},{j}]' for i in range(n) for j in range(n)]
        self.names = names
        self._values = np.empty(len(names))

    def index(self, name: str) -> int:
        return self.names.index(name)

    def values(self, est) -> np.ndarray:
        """The channel values of one estimate (a fresh array)."""
        n, v = self.n, self._values
        x = np.asarray(est.x, dtype=float).reshape(-1)
        half = self.sigma * np.sqrt(np.clip(np.diag(np.asarray(est.P, dtype=float)), 0.0,
                                            None))
        v[0:3 * n:3] = x
        v[1:3 * n:3] = x - half
        v[2:3 * n:3] = x + half
        k = 3 * n
        v[k] = math.nan if est.nis is None else est.nis
        v[k + 1], v[k + 2] = self.nis_bounds
        v[k + 3] = est.theta
        v[k + 4] = MODE_VALUE.get(est.mode, math.nan)
        margin = est.existence_margin
        v[k + 5] = math.nan if margin is None else margin
        v[k + 6:] = np.asarray(est.A_hat, dtype=float).ravel()
        return v.copy()
