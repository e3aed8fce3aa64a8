"""Shared test fixtures: an isolated ROS environment for every test that starts processes.

Each ROS test gets a ROS_DOMAIN_ID of its own and loopback-only discovery, so parallel runs
(and a developer's own graph) never see each other's traffic. Set RS_TEST_DOMAIN_BASE to move
the block of ids a run uses (each run takes up to 20 from its base).
"""

import itertools
import os
import sys

import numpy as np
import pytest

from rs_estimator import LinearGaussianModel

_DOMAIN_BASE = int(os.environ.get('RS_TEST_DOMAIN_BASE', '20'))
_domains = itertools.count()

VENV_PREFIX = os.path.dirname(os.path.dirname(sys.executable))


def ros_environment(domain_id: int) -> dict:
    """The environment for one ROS process of a test: loopback, its own domain."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('AMENT_PREFIX_PATH', VENV_PREFIX)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """A fresh ROS_DOMAIN_ID, set in this process's environment (for rclpy.init here)."""
    domain_id = _DOMAIN_BASE + next(_domains) % 20
    for key, value in ros_environment(domain_id).items():
        monkeypatch.setenv(key, value)
    return domain_id


# -- models and checks shared by the numerics tests ------------------------------------------

DELTA = 1e-4


def ill_conditioned_measurement_model() -> LinearGaussianModel:
    """Two measurements that differ by DELTA in one column (Grewal & Andrews' example), with
    DD' = DELTA² I: the posterior covariance has condition number ~1e7."""
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    A = U @ np.diag([0.9999, 0.999, 0.99]) @ U.T
    C = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0 + DELTA]])
    return LinearGaussianModel(A, 1e-2 * np.eye(3), C, DELTA * np.eye(2))


def nearly_unobservable_model() -> LinearGaussianModel:
    """A slow mode (0.99999) seen through a 1e-4 coefficient; cond(BB') = 1e8."""
    return LinearGaussianModel(np.diag([0.99999, 0.9, 0.5]), np.diag([1e-4, 1.0, 1.0]),
                               np.array([[1e-4, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.eye(2))


def is_spd(M) -> bool:
    if not np.array_equal(M, np.swapaxes(M, -1, -2)):
        return False
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return False
    return True


# -- messages and the independent missing-data filter of the time tests ----------------------

def stamped_vector(stamp_ns: int, *values):
    """A geometry_msgs/Vector3Stamped look-alike (plain attribute access, as readers use)."""
    from types import SimpleNamespace as NS
    v = list(values) + [0.0] * (3 - len(values))
    return NS(header=NS(stamp=NS(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)),
              vector=NS(x=v[0], y=v[1], z=v[2]))


def write_rosbags_vector_bag(path, topic: str, Y, t0_ns: int, dt_ns: int = 10_000_000):
    """A rosbag2 MCAP bag written by rosbags' own writer: Vector3Stamped on ``topic``,
    message k stamped (header and log time) t0 + k dt with vector.x = Y[k]."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    V = ts.types['geometry_msgs/msg/Vector3Stamped']
    H = ts.types['std_msgs/msg/Header']
    Tm = ts.types['builtin_interfaces/msg/Time']
    V3 = ts.types['geometry_msgs/msg/Vector3']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection(topic, V.__msgtype__, typestore=ts)
        for k, y in enumerate(Y):
            stamp = t0_ns + k * dt_ns
            msg = V(header=H(stamp=Tm(sec=stamp // 10**9, nanosec=stamp % 10**9),
                             frame_id='imu'), vector=V3(x=float(y), y=0.0, z=0.0))
            w.write(c, stamp, ts.serialize_cdr(msg, V.__msgtype__))
    return path


def missing_data_filter(A, BBt, C, DDt, x0, P0, samples, theta=0.0, Q=None):
    """A plain missing-data KF/RS loop in the information form of (2.14)-(2.15), written
    apart from rs_estimator.kernels (which uses the gain and Joseph forms).

    ``samples[k]``: None (no measurement at step k) or (rows, y_rows). Returns the filtered
    x̂_k (T, N) and Σ_k (T, N, N); raises AssertionError if Theorem 1 fails.
    """
    A, BBt, C, DDt = (np.asarray(M, dtype=float) for M in (A, BBt, C, DDt))
    n = A.shape[0]
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    x = np.asarray(x0, dtype=float).copy()
    Pt = np.asarray(P0, dtype=float).copy()
    xs, Ps = [], []
    for k, sample in enumerate(samples):
        if k == 0:
            R = Pt
        else:
            x = A @ x
            R = A @ Pt @ A.T + BBt
        if sample is None:
            Sigma = R
        else:
            rows, y = sample
            idx = list(rows)
            Cr, Dr = C[idx], DDt[np.ix_(idx, idx)]
            info = np.linalg.inv(R) + Cr.T @ np.linalg.solve(Dr, Cr)
            Sigma = np.linalg.inv(info)
            x = x + Sigma @ Cr.T @ np.linalg.solve(Dr, np.asarray(y) - Cr @ x)
        xs.append(x.copy())
        Ps.append(Sigma)
        M = np.linalg.inv(Sigma) - theta * Q
        assert np.min(np.linalg.eigvalsh(0.5 * (M + M.T))) > 0, f'Theorem 1 fails at k={k}'
        Pt = np.linalg.inv(M)
    return np.array(xs), np.array(Ps)
