"""Typed estimate outputs (Odometry, Pose/TwistWithCovarianceStamped) and covariance markers.

Against independent references: the JointState layout read by a plain rclpy client in another
process (element by element), scipy's eigendecomposition and quaternion conversion for the
ellipsoids, and the simulator's own ground-truth messages for the truth point.
"""

import numpy as np
import pytest
import yaml
from scipy.linalg import eigh
from scipy.spatial.transform import Rotation

from msg_adapters.typed import (FrameMap, axis_block, covariance6, ellipsoid, fill_odometry,
                                fill_pose_stamped, fill_twist_stamped)
from rs_estimator.config import ConfigError, load_config

DT = 0.05
# A 2-D constant-velocity model, states [px, vx, py, vy]; the first sensor sees px + 0.5 py,
# so the position block of P is correlated and its ellipsoid is tilted.
MODEL = {
    'model.dt': 0.005,
    'model.A': [1.0, DT, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, DT, 0.0, 0.0, 0.0, 1.0],
    'model.B': [0.01, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0,
                0.0, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0, 0.0],
    'model.D': [0.3, 0.0, 0.0, 0.6],
    'model.state_names': ['px', 'vx', 'py', 'vy'],
}
ESTIMATOR = dict(MODEL, **{
    'filter.mode': 'rs', 'filter.theta': 0.1,
    'filter.P0': [4.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 2.0, 0.0,
                  0.0, 0.0, 0.0, 1.0],
    'measurements.names': ['fix'],
    'measurements.fix.topic': '/typed/fix',
    'measurements.fix.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.fix.fields': ['vector.x', 'vector.y'],
    'measurements.fix.qos': 'reliable', 'measurements.fix.depth': 1000,
    'output.depth': 1000, 'output.frame_id': 'odom',
    'output.frame.position': [0, 2], 'output.frame.velocity': [1, 3],
    'output.frame.child_frame_id': 'target',
    'output.markers.enabled': True, 'output.markers.sigma': 2.0,
    'output.markers.truth_topic': '/typed/truth',
    'output.plot.enabled': True,
})
N_STEPS = 300


def _check_ellipsoid(q, scale, block, k, floor=0.0):
    """Axis i of the marker (column i of the rotation of q) is an eigenvector of the block
    with eigenvalue (scale_i / 2k)²; the eigenvalues are the block's (scipy)."""
    R = Rotation.from_quat(q).as_matrix()          # scipy: (x, y, z, w)
    assert np.linalg.det(R) == pytest.approx(1.0)
    lam_ref = eigh(block, eigvals_only=True)
    lam = (np.asarray(scale) / (2.0 * k)) ** 2
    tol = 1e-9 * max(1.0, np.abs(lam_ref).max())
    for i in range(3):
        if scale[i] > floor:
            np.testing.assert_allclose(block @ R[:, i], lam[i] * R[:, i], atol=tol)
    expected = np.maximum(2.0 * k * np.sqrt(np.clip(lam_ref, 0.0, None)), floor)
    np.testing.assert_allclose(np.sort(scale), np.sort(expected), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize('seed', range(20))
def test_ellipsoid_axes_are_the_eigenvectors_and_scaled_roots(seed):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(3, 3))
    S = M @ M.T + 1e-3 * np.eye(3)
    k = float(rng.uniform(0.5, 4.0))
    q, scale = ellipsoid(S, k)
    _check_ellipsoid(q, scale, S, k)


def test_degenerate_blocks_are_flat_but_visible():
    # one or two axes without a state: zero rows in the block, the floor keeps it visible
    flat = np.array([[2.0, 0.7, 0.0], [0.7, 1.0, 0.0], [0.0, 0.0, 0.0]])
    for S in (np.diag([2.0, 0.0, 0.0]), flat):
        q, scale = ellipsoid(S, 3.0, min_scale=0.01)
        assert np.sum(scale == 0.01) == 3 - np.linalg.matrix_rank(S)
        _check_ellipsoid(q, scale, S, 3.0, floor=0.01)


def test_axis_block_and_unknown_axes():
    x = np.array([1.0, 2.0, 3.0])
    P = np.array([[4.0, 0.1, 0.2], [0.1, 5.0, 0.3], [0.2, 0.3, 6.0]])
    mean, cov = axis_block(x, P, (2, -1, 0), unknown=1e6)
    assert mean.tolist() == [3.0, 0.0, 1.0]
    assert cov.tolist() == [[6.0, 0.0, 0.2], [0.0, 1e6, 0.0], [0.2, 0.0, 4.0]]
    C = np.reshape(covariance6(cov, 1e6), (6, 6))
    assert C[3:, 3:].tolist() == (1e6 * np.eye(3)).tolist()
    assert not C[:3, 3:].any() and not C[3:, :3].any()


def test_messages_from_an_estimate():
    from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry

    fmap = FrameMap.build([0], [1], 2, 1e6)
    x, P = np.array([1.5, -0.25]), np.array([[0.04, 0.01], [0.01, 0.09]])
    odom = fill_odometry(Odometry(), 3_000_000_007, 'map', 'base_link', x, P, fmap)
    assert (odom.header.stamp.sec, odom.header.stamp.nanosec) == (3, 7)
    assert (odom.header.frame_id, odom.child_frame_id) == ('map', 'base_link')
    p = odom.pose.pose
    assert (p.position.x, p.position.y, p.position.z) == (1.5, 0.0, 0.0)
    assert (p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w) == (0, 0, 0, 1)
    pc = np.reshape(odom.pose.covariance, (6, 6))
    assert pc[0, 0] == 0.04 and np.diag(pc)[1:].tolist() == [1e6] * 5
    assert np.count_nonzero(pc - np.diag(np.diag(pc))) == 0
    tc = np.reshape(odom.twist.covariance, (6, 6))
    assert odom.twist.twist.linear.x == -0.25 and tc[0, 0] == 0.09
    pose = fill_pose_stamped(PoseWithCovarianceStamped(), 5, 'map', x, P, fmap)
    assert list(pose.pose.covariance) == list(odom.pose.covariance)
    twist = fill_twist_stamped(TwistWithCovarianceStamped(), 5, 'map', x, P, fmap)
    assert list(twist.twist.covariance) == list(odom.twist.covariance)


@pytest.mark.parametrize('key, value, needle', [
    ('output.frame.position', [0, 1, 2, 3], 'at most 3'),
    ('output.frame.position', [4], 'index 4 is not a state'),
    ('output.frame.position', [-2], 'index -2'),
    ('output.frame.velocity', [0], 'use a state twice'),
    ('output.frame.position', [0.5], 'must be a list of integers'),
    ('output.frame.position', 'x', 'must be a list of integers'),
])
def test_bad_frame_maps_are_errors_naming_the_parameter(key, value, needle):
    values = dict(ESTIMATOR, **{key: value})
    if key != 'output.frame.velocity':
        values['output.frame.velocity'] = []
    else:
        values['output.frame.position'] = [0]
    with pytest.raises(ConfigError, match=needle) as info:
        load_config(values)
    assert key in str(info.value)


def test_markers_need_a_position_and_no_map_means_no_typed_outputs():
    values = dict(ESTIMATOR, **{'output.frame.position': []})
    with pytest.raises(ConfigError, match='output.markers.enabled'):
        load_config(values)
    values['output.markers.enabled'] = False
    values['output.frame.velocity'] = []
    assert load_config(values).output.typed.frame is None      # ~/plot only
    values['output.plot.enabled'] = False
    assert load_config(values).output.typed is None
    cfg = load_config(ESTIMATOR).output.typed
    assert cfg.frame.position == (0, 2, -1) and cfg.frame.velocity == (1, 3, -1)


class _NoAliases(yaml.SafeDumper):
    def ignore_aliases(self, data):     # rcl's params-file parser rejects YAML aliases
        return True


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _x_P(msg, names):
    # the documented JointState layout, read by name
    pos = dict(zip(msg.name, msg.position))
    n = len(names)
    x = np.array([pos[s] for s in names])
    P = np.array([[pos[f'P[{i},{j}]'] for j in range(n)] for i in range(n)])
    return x, P


@pytest.mark.ros
def test_typed_outputs_equal_the_joint_state_layout_across_processes(ros_domain, tmp_path):
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import Vector3Stamped
    from scipy.stats import chi2
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    from ros_helpers import NodeProcess, spin_until, wait_matched

    sim = dict(MODEL, **{
        'simulator.seed': 3, 'simulator.rate': 200.0, 'simulator.steps': N_STEPS,
        'simulator.measurement.topic': '/typed/fix',
        'simulator.measurement.type': 'geometry_msgs/msg/Vector3Stamped',
        'simulator.measurement.fields': ['vector.x', 'vector.y'],
        'simulator.measurement.qos': 'reliable', 'simulator.measurement.depth': 1000,
        'simulator.ground_truth.topic': '/typed/truth',
        'simulator.wait_for_subscribers': 2, 'simulator.wait_for_truth_subscribers': 2})
    path = tmp_path / 'typed.yaml'
    path.write_text(yaml.dump({'rs_estimator': {'ros__parameters': ESTIMATOR},
                               'gauss_markov_simulator': {'ros__parameters': sim}},
                              Dumper=_NoAliases))
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])
    procs = [est]
    rclpy.init()
    node = rclpy.create_node('typed_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        got = {k: {} for k in ('state', 'prediction', 'odometry', 'pose', 'twist', 'markers',
                               'truth', 'plot', 'fix')}

        def keep(key):
            return lambda msg: got[key].__setitem__(_stamp(msg), msg)

        def keep_markers(msg):
            ns = {m.ns: m for m in msg.markers}
            got['markers'][_stamp(ns['state'])] = ns
        subs = [node.create_subscription(JointState, '/rs_estimator/state', keep('state'), qos),
                node.create_subscription(JointState, '/rs_estimator/prediction',
                                         keep('prediction'), qos),
                node.create_subscription(Odometry, '/rs_estimator/state/odometry',
                                         keep('odometry'), qos),
                node.create_subscription(PoseWithCovarianceStamped, '/rs_estimator/state/pose',
                                         keep('pose'), qos),
                node.create_subscription(TwistWithCovarianceStamped,
                                         '/rs_estimator/state/twist', keep('twist'), qos),
                node.create_subscription(MarkerArray, '/rs_estimator/markers', keep_markers,
                                         qos),
                node.create_subscription(JointState, '/rs_estimator/plot', keep('plot'), qos),
                node.create_subscription(Vector3Stamped, '/typed/fix', keep('fix'), qos),
                node.create_subscription(JointState, '/typed/truth', keep('truth'),
                                         QoSProfile(depth=1000))]
        for s in subs[:-2]:
            wait_matched(node, s, 1, 30.0, procs)
        procs.append(NodeProcess('simulator_node', ros_domain, ['--params-file', str(path)]))
        spin_until(node, lambda: len(got['truth']) >= N_STEPS and all(
            len(got[k]) >= N_STEPS - 50 for k in got), 60.0, what='the outputs')
        assert procs[1].wait(15.0) == 0, procs[1].output()

        names = ESTIMATOR['model.state_names']
        common = set(got['state'])
        for k in ('prediction', 'odometry', 'pose', 'twist', 'markers', 'plot'):
            common &= set(got[k])
        assert len(common) >= N_STEPS - 50    # the node's side of a match may lag ours
        pos, vel = [0, 2], [1, 3]
        k_sigma = ESTIMATOR['output.markers.sigma']
        truth_points = 0
        for stamp in sorted(common):
            x, P = _x_P(got['state'][stamp], names)
            xp, Pp = _x_P(got['prediction'][stamp], names)
            odom, pose, twist = got['odometry'][stamp], got['pose'][stamp], got['twist'][stamp]
            assert odom.header.frame_id == 'odom' and odom.child_frame_id == 'target'
            for pwc in (odom.pose, pose.pose):
                p = pwc.pose.position
                assert [p.x, p.y, p.z] == [x[0], x[2], 0.0]
                C = np.reshape(pwc.covariance, (6, 6))
                assert C[:2, :2].tolist() == P[np.ix_(pos, pos)].tolist()
                assert C[2, 2] == 1e6 and not C[2, :2].any() and not C[:2, 2].any()
            for twc in (odom.twist, twist.twist):
                v = twc.twist.linear
                assert [v.x, v.y, v.z] == [x[1], x[3], 0.0]
                C = np.reshape(twc.covariance, (6, 6))
                assert C[:2, :2].tolist() == P[np.ix_(vel, vel)].tolist()
            markers = got['markers'][stamp]
            for ns, (m, S) in {'state': (x, P), 'prediction': (xp, Pp)}.items():
                mk = markers[ns]
                assert mk.header.frame_id == 'odom' and mk.type == 2        # SPHERE
                c = mk.pose.position
                assert [c.x, c.y, c.z] == [m[0], m[2], 0.0]
                block = np.zeros((3, 3))
                block[:2, :2] = S[np.ix_(pos, pos)]
                o = mk.pose.orientation
                _check_ellipsoid([o.x, o.y, o.z, o.w], [mk.scale.x, mk.scale.y, mk.scale.z],
                                 block, k_sigma, floor=0.01)
            if 'truth' in markers:
                t = markers['truth']
                truth = np.asarray(got['truth'][_stamp(t)].position)
                assert [t.pose.position.x, t.pose.position.y] == [truth[0], truth[2]]
                truth_points += 1
        # the truth reaches the estimator through its own subscription, so under load a few
        # markers go out before their truth arrives: every drawn truth must be right, and most
        # markers must have one
        assert truth_points >= 0.8 * len(common), (truth_points, len(common))

        # ~/plot: the bands from ~/state; the NIS from the measurement, the previous state
        # and the covariance ~/prediction carried (ν = y - C A x̂_k-1, S = C R_k C' + DD'; the
        # filtered RS estimate's prior is A x̂_k-1, not the Banavar-Speyer predictor); the
        # bounds from scipy
        A = np.reshape(MODEL['model.A'], (4, 4))
        C = np.reshape(MODEL['model.C'], (2, 4))
        DD = np.diag(np.square([0.3, 0.6]))
        lo, hi = chi2.ppf([0.005, 0.995], 2)
        stamps = sorted(common)
        checked_nis = 0
        for prev, stamp in zip(stamps, stamps[1:]):
            ch = dict(zip(got['plot'][stamp].name, got['plot'][stamp].position))
            x, P = _x_P(got['state'][stamp], names)
            for i, s in enumerate(names):
                half = 3.0 * np.sqrt(P[i, i])
                assert ch[s] == x[i]
                assert ch[f'{s}.lower'] == pytest.approx(x[i] - half, rel=1e-14, abs=1e-14)
                assert ch[f'{s}.upper'] == pytest.approx(x[i] + half, rel=1e-14, abs=1e-14)
            assert (ch['theta'], ch['mode']) == (0.1, 1.0)
            assert ch['existence_margin'] > 0.0
            assert [ch[f'A[{i},{j}]'] for i in range(4) for j in range(4)] == MODEL['model.A']
            assert ch['nis.lower'] == pytest.approx(lo, rel=1e-10)
            assert ch['nis.upper'] == pytest.approx(hi, rel=1e-10)
            x_prev, _ = _x_P(got['state'][prev], names)
            _, Pp = _x_P(got['prediction'][prev], names)
            fix = got['fix'].get(stamp)
            if fix is not None and stamp - prev == 5_000_000:     # consecutive steps
                nu = np.array([fix.vector.x, fix.vector.y]) - C @ A @ x_prev
                nis = nu @ np.linalg.solve(C @ Pp @ C.T + DD, nu)
                assert ch['nis'] == pytest.approx(nis, rel=1e-9)
                checked_nis += 1
        assert checked_nis >= 0.8 * len(stamps), (checked_nis, len(stamps))   # losses under load
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in reversed(procs):
            p.stop()


@pytest.mark.ros
def test_ground_truth_of_the_wrong_length_is_counted_and_not_drawn(ros_domain):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from rs_estimator.nodes.typed_outputs import TypedOutputs
    from rs_estimator.pipeline import Pipeline

    cfg = load_config(ESTIMATOR)
    rclpy.init()
    node = rclpy.create_node('typed_truth_probe')
    try:
        typed = TypedOutputs(node, cfg)
        pipe = Pipeline(cfg)
        est = None
        msg = Vector3Stamped()
        msg.header.stamp.sec = 1
        msg.vector.x, msg.vector.y = 0.3, -0.2
        for est in pipe.on_measurement('/typed/fix', msg, None):
            pass
        assert est is not None
        on_truth = typed._truth_sub.callback
        short, nan, good = JointState(), JointState(), JointState()
        short.position = [1.0, 2.0]                         # N = 4
        nan.position = [1.0, float('nan'), 2.0, 3.0]
        good.position = [1.0, 2.0, 3.0, 4.0]
        good.header.stamp.sec = 1
        on_truth(short)
        on_truth(nan)
        assert typed.truth_rejected == 2
        assert [m.ns for m in typed.markers(est).markers] == ['state', 'prediction']
        on_truth(good)
        markers = {m.ns: m for m in typed.markers(est).markers}
        p = markers['truth'].pose.position
        assert [p.x, p.y, p.z] == [1.0, 3.0, 0.0]           # position states 0 and 2
        typed.destroy()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
