"""Faults with real processes: a sensor (the simulator) stopping and restarting, the estimator
restarting mid-stream, a parameter change arriving during a burst, and a bag cut at an
arbitrary byte replayed by ``rs-bag replay``.

Nothing may be lost silently: with reliable QoS every measurement published after matching
reaches the estimator, and its /diagnostics counts (received, steps, rejected) close.
Estimates are checked against the core filters run in this process on the same data.
"""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from ros_helpers import NodeProcess, spin_until, wait_for_subscribers, wait_matched

BIN = os.path.dirname(sys.executable)
SEC = 1_000_000_000
THETA = 0.5

ESTIMATOR = {
    'model.dt': 1 / 300, 'model.A': [0.95], 'model.B': [0.3], 'model.C': [1.0], 'model.D': [0.4],
    'filter.mode': 'rs', 'filter.theta': THETA,
    'measurements.names': ['pos'], 'measurements.pos.topic': '/fault/y',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'],
    'measurements.pos.qos': 'reliable', 'measurements.pos.depth': 5000,
    'output.depth': 5000, 'output.prediction': False, 'output.model': False,
    'diagnostics.period': 0.1,
}
SIMULATOR = {
    'model.dt': 1 / 300, 'model.A': [0.95], 'model.B': [0.3], 'model.C': [1.0], 'model.D': [0.4],
    'simulator.seed': 3, 'simulator.rate': 300.0, 'simulator.steps': 300,
    'simulator.measurement.topic': '/fault/y',
    'simulator.measurement.type': 'geometry_msgs/msg/Vector3Stamped',
    'simulator.measurement.fields': ['vector.x'],
    'simulator.measurement.qos': 'reliable', 'simulator.measurement.depth': 1000,
    'simulator.ground_truth.topic': '/fault/truth',
    'simulator.wait_for_subscribers': 2,          # the estimator and this test
}


class _NoAliases(yaml.SafeDumper):
    def ignore_aliases(self, data):        # rcl's params parser rejects YAML aliases
        return True


def write_config(tmp_path, **sections):
    doc = {name: {'ros__parameters': params} for name, params in sections.items()}
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / 'faults.yaml'
    path.write_text(yaml.dump(doc, Dumper=_NoAliases))
    return str(path)


def model():
    from rs_estimator.model import LinearGaussianModel
    return LinearGaussianModel(A=0.95, B=0.3, C=1.0, D=0.4)


def stamp_of(msg):
    return msg.header.stamp.sec * SEC + msg.header.stamp.nanosec


def state_x_P(msg):
    pos = np.asarray(msg.position)
    return pos[0], pos[1]


class Probe:
    """This test's rclpy node: subscribes to measurements, states and /diagnostics."""

    def __init__(self, node_name='rs_estimator'):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        self.qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        self.node = rclpy.create_node('fault_probe')
        self.meas, self.states, self.diag = [], [], {}
        self.diag_messages = []
        self.meas_sub = self.node.create_subscription(Vector3Stamped, '/fault/y',
                                                      self.meas.append, self.qos)
        self.state_sub = self.node.create_subscription(
            JointState, f'/{node_name}/state', self.states.append, self.qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.pub = None

    def _on_diag(self, msg):
        for st in msg.status:
            self.diag = {kv.key: kv.value for kv in st.values}
            self.diag['_message'] = st.message
            self.diag['_level'] = st.level
            self.diag_messages.append(self.diag)

    def publisher(self):
        from geometry_msgs.msg import Vector3Stamped
        self.pub = self.node.create_publisher(Vector3Stamped, '/fault/y', self.qos)
        return self.pub

    def publish(self, stamp_ns, value):
        from geometry_msgs.msg import Vector3Stamped
        m = Vector3Stamped()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), SEC)
        m.vector.x = float(value)
        self.pub.publish(m)

    def spin_until(self, predicate, timeout, what):
        spin_until(self.node, predicate, timeout, what=what)

    def diag_int(self, key):
        return int(self.diag.get(key, -1))


@pytest.fixture
def rclpy_context(ros_domain):
    import rclpy
    rclpy.init()
    yield
    rclpy.try_shutdown()


def reference_rs(Y, theta=THETA):
    from rs_estimator.filters import RiskSensitiveFilter
    return RiskSensitiveFilter(model(), theta=theta, Q=np.eye(1)).run(np.reshape(Y, (-1, 1)))


# -- a sensor that stops and comes back ------------------------------------------------------

@pytest.mark.ros
def test_simulator_stops_and_restarts_estimator_resumes(tmp_path, ros_domain, rclpy_context):
    """Two simulator runs of 300 samples with a pause between: the estimator keeps running,
    takes every sample of both (stamps keep increasing: no reset), and its estimates equal
    the core RS filter over the 600 measurements as one sequence."""
    # The second run's samples continue the first's on the model's grid (300 samples of
    # round(1e9/300) ns later), so the two runs are one sequence of 600 steps; a pause of the
    # stamps themselves would be predicted through (issue 13), which test_time covers.
    paths = [write_config(tmp_path / f'run{run}', rs_estimator=ESTIMATOR,
                          gauss_markov_simulator=dict(SIMULATOR, **{
                              'simulator.start_time': 100.0 + (run - 1) * 300 * 3_333_333e-9}))
             for run in (1, 2)]
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', paths[0]])
    procs = [est]
    probe = Probe()
    try:
        wait_matched(probe.node, probe.state_sub, 1, 30.0, procs)
        for run in (1, 2):
            sim = NodeProcess('simulator_node', ros_domain, ['--params-file', paths[run - 1]])
            procs.append(sim)
            probe.spin_until(lambda: len(probe.states) >= 300 * run, 30.0,
                             f'run {run}: {300 * run} estimates')
            assert sim.wait(15.0) == 0, sim.output()
            assert est.proc.poll() is None, est.output()       # still running
            if run == 1:
                # The sensor is gone; the estimator idles without error.
                wait_for_subscribers(probe.node, '/fault/y', 2, 5.0, procs)
        probe.spin_until(lambda: probe.diag_int('received') == 600, 10.0,
                         'diagnostics counting 600')
        d = probe.diag
        assert int(d['steps']) == 600 and int(d['rejected_total']) == 0
        assert int(d['resets']) == 0
        meas = sorted(probe.meas, key=stamp_of)
        assert len(meas) == 600
        stamps = [stamp_of(m) for m in meas]
        assert [stamp_of(m) for m in probe.states] == stamps
        ref = reference_rs([m.vector.x for m in meas])
        X = np.array([state_x_P(m)[0] for m in probe.states])
        np.testing.assert_allclose(X, ref.x[:, 0], rtol=0, atol=1e-12)
    finally:
        probe.node.destroy_node()
        for p in procs:
            p.stop()


# -- the estimator restarts mid-stream ----------------------------------------------------------

@pytest.mark.ros
def test_estimator_restart_reinitialises_from_config(tmp_path, ros_domain, rclpy_context):
    """Kill the estimator after 100 steps, start it again: it comes back at k = 0 from the
    configured prior (its estimates equal a fresh core filter on the messages after the
    restart), says so in its log and /diagnostics, and counts only its own messages."""
    path = write_config(tmp_path, rs_estimator=dict(ESTIMATOR, **{'model.dt': 0.005}))
    rng = np.random.default_rng(5)
    Y = rng.normal(size=200)
    t0 = 50 * SEC
    probe = Probe()
    probe.publisher()
    first = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    procs = [first]
    try:
        wait_matched(probe.node, probe.pub, 2, 30.0, procs)   # the estimator + our own
        wait_matched(probe.node, probe.state_sub, 1, 30.0, procs)
        for k in range(100):
            probe.publish(t0 + k * 5_000_000, Y[k])
        probe.spin_until(lambda: len(probe.states) >= 100, 20.0, '100 estimates')
        old = endpoint_gids(probe)
        first.stop(sig=9)                        # a crash, not a clean shutdown
        assert first.proc.returncode != 0
        # DDS keeps the dead endpoints until their lease expires: wait for new ones.
        second = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
        procs.append(second)
        probe.spin_until(lambda: all(g - o for g, o in zip(endpoint_gids(probe), old)), 30.0,
                         'the restarted estimator to be discovered')
        for k in range(100, 200):
            probe.publish(t0 + k * 5_000_000, Y[k])
        probe.spin_until(lambda: len(probe.states) >= 200, 20.0, '200 estimates')
        probe.spin_until(lambda: probe.diag_int('received') == 100, 10.0,
                         'diagnostics of the new process')
        assert int(probe.diag['k']) == 99 and int(probe.diag['steps']) == 100
        before, after = probe.states[:100], probe.states[100:]
        np.testing.assert_allclose([state_x_P(m)[0] for m in before],
                                   reference_rs(Y[:100]).x[:, 0], rtol=0, atol=1e-12)
        ref = reference_rs(Y[100:])               # a fresh filter from the configured prior
        np.testing.assert_allclose([state_x_P(m)[0] for m in after], ref.x[:, 0],
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose([state_x_P(m)[1] for m in after], ref.P[:, 0, 0],
                                   rtol=0, atol=1e-12)
        # It says so: the start-up line gives the configuration it re-initialised from.
        log = second.output()
        assert re.search(r'rs filter, N=1, P=1, θ=0\.5; sensors: pos on /fault/y', log), log
        assert 'waiting for measurements' not in probe.diag['_message']
    finally:
        probe.node.destroy_node()
        for p in procs:
            p.stop()


def endpoint_gids(probe):
    """(gids of the subscriptions on /fault/y, gids of the publishers of the states)"""
    node = probe.node
    return ({bytes(i.endpoint_gid) for i in node.get_subscriptions_info_by_topic('/fault/y')
             if i.node_name == 'rs_estimator'},
            {bytes(i.endpoint_gid) for i in node.get_publishers_info_by_topic(
                '/rs_estimator/state')})


# -- a parameter change during a burst ------------------------------------------------------

@pytest.mark.ros
def test_parameter_change_during_a_burst_is_atomic(tmp_path, ros_domain, rclpy_context):
    """2000 measurements published back to back; filter.theta 0.5 -> 1.0 set through the
    parameter service in the middle (then 200 more). Every measurement gives one estimate,
    and the change falls between two steps: the estimates equal the core filter at θ = 0.5
    up to some k*, then the same filter with set_risk(1.0) applied before step k*."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rs_estimator.filters import RiskSensitiveFilter
    path = write_config(tmp_path, rs_estimator=dict(ESTIMATOR, **{'model.dt': 0.001}))
    n_burst, n_after = 2000, 200
    n = n_burst + n_after
    Y = np.random.default_rng(8).normal(size=n)
    t0 = 70 * SEC
    probe = Probe()
    probe.publisher()
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    procs = [est]
    try:
        wait_matched(probe.node, probe.pub, 2, 30.0, procs)   # the estimator + our own
        wait_matched(probe.node, probe.state_sub, 1, 30.0, procs)
        client = AsyncParameterClient(probe.node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=15.0)
        for k in range(n_burst // 2):
            probe.publish(t0 + k * 1_000_000, Y[k])
        future = client.set_parameters([Parameter('filter.theta', value=1.0)])
        for k in range(n_burst // 2, n_burst):
            probe.publish(t0 + k * 1_000_000, Y[k])
        probe.spin_until(future.done, 20.0, 'the parameter call')
        assert future.result().results[0].successful, future.result()
        # The service may be served after the burst's last step: a few more measurements
        # then show where the change fell.
        for k in range(n_burst, n):
            probe.publish(t0 + k * 1_000_000, Y[k])
        probe.spin_until(lambda: len(probe.states) >= n, 30.0, f'{n} estimates')
        probe.spin_until(lambda: probe.diag_int('received') == n, 10.0, 'diagnostics')
        assert int(probe.diag['steps']) == n and int(probe.diag['rejected_total']) == 0
        assert float(probe.diag['theta']) == 1.0
        assert [stamp_of(m) for m in probe.states] == [t0 + k * 1_000_000 for k in range(n)]
        P = np.array([state_x_P(m)[1] for m in probe.states])
        X = np.array([state_x_P(m)[0] for m in probe.states])
        before = reference_rs(Y, THETA)
        # The node's fixed steady gain agrees with the reference to ~1e-13; θ 0.5 -> 1.0
        # moves Σ by far more than that.
        changed = np.nonzero(np.abs(P - before.P[:, 0, 0]) > 1e-9)[0]
        assert changed.size, 'the θ change never took effect'
        k_star = int(changed[0])
        print(f"θ change applied between steps {k_star - 1} and {k_star} "
              f"({'inside' if k_star < n_burst else 'after'} the burst of {n_burst})")
        assert 0 < k_star < n
        rs = RiskSensitiveFilter(model(), theta=THETA, Q=np.eye(1))
        ref_x, ref_P = [], []
        for k in range(n):
            if k == k_star:
                rs.set_risk(1.0)
            rs.step(Y[k])
            ref_x.append(rs.x[0])
            ref_P.append(rs.P[0, 0])
        np.testing.assert_allclose(X, ref_x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P, ref_P, rtol=0, atol=1e-12)
    finally:
        probe.node.destroy_node()
        for p in procs:
            p.stop()


# -- a sensor going bad: the divergence watch on /diagnostics -----------------------------

@pytest.mark.ros
def test_sensor_gone_noisy_is_reported_and_falls_back(tmp_path, ros_domain, rclpy_context):
    """The sensor's noise grows 10x: the estimator with consistency.action = none reports
    WARN on /diagnostics with the reason; one with fallback_kf switches RS -> KF and says so;
    both keep every message. After the fallback the parameter filter.mode reads kf, with a
    parameter event (it read rs, disagreeing with /diagnostics, before)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter_client import AsyncParameterClient
    watch = {**ESTIMATOR, 'consistency.window': 50, 'model.dt': 0.005}
    path = write_config(tmp_path, rs_estimator=watch,
                        rs_est_fb={**watch, 'consistency.action': 'fallback_kf'})
    procs = [NodeProcess('estimator_node', ros_domain, ['--params-file', path]),
             NodeProcess('estimator_node', ros_domain,
                         ['-r', '__node:=rs_est_fb', '--params-file', path])]
    probe = Probe()
    probe.publisher()
    diags = {}

    def on_diag(msg):
        for st in msg.status:
            diags[st.hardware_id] = dict({kv.key: kv.value for kv in st.values},
                                         _level=st.level, _message=st.message)
    from diagnostic_msgs.msg import DiagnosticArray
    probe.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    events = []
    probe.node.create_subscription(ParameterEvent, '/parameter_events', events.append,
                                   probe.qos)
    try:
        wait_matched(probe.node, probe.pub, 3, 30.0, procs)      # two estimators + our own
        wait_for_subscribers(probe.node, '/parameter_events', 1, 30.0, procs)
        Y = 10.0 * np.random.default_rng(3).normal(size=120)
        for k, y in enumerate(Y):
            probe.publish(90 * SEC + k * 5_000_000, y)
        probe.spin_until(lambda: all(int(diags.get(n, {}).get('received', -1)) == 120
                                     for n in ('/rs_estimator', '/rs_est_fb')), 20.0,
                         'both estimators counting 120')
        warn = diags['/rs_estimator']
        assert warn['_level'] == DiagnosticStatus.WARN, warn
        assert warn['consistency'] == 'high' and 'NIS above its bound' in warn['_message']
        assert warn['mode'] == 'rs'
        fb = diags['/rs_est_fb']
        assert fb['mode'] == 'kf' and fb['last_event'].startswith('fallback_kf'), fb
        assert int(fb['consistency_actions']) >= 1 and int(fb['steps']) == 120

        def mode_of(name):
            client = AsyncParameterClient(probe.node, name)
            assert client.wait_for_services(timeout_sec=30.0)
            fut = client.get_parameters(['filter.mode'])
            probe.spin_until(fut.done, 15.0, f'{name} filter.mode')
            return fut.result().values[0].string_value
        assert mode_of('rs_est_fb') == 'kf' and mode_of('rs_estimator') == 'rs'

        def mode_events():
            return [(e.node, p.value.string_value) for e in events for p in e.changed_parameters
                    if p.name == 'filter.mode']
        probe.spin_until(lambda: mode_events(), 15.0, 'the parameter event of filter.mode')
        assert mode_events() == [('/rs_est_fb', 'kf')]
    finally:
        probe.node.destroy_node()
        for p in procs:
            p.stop()


@pytest.mark.ros
def test_last_resort_theta_clamp_shows_in_the_parameter(tmp_path, ros_domain, rclpy_context):
    """θ fails Theorem 1 under the user's own model (an adapted model whose bound falls below
    θ): the node clamps θ to 0.9 of that step's bound (the library's AdaptiveFilter raises
    there instead, naming the bound), and restores the user's θ at the next step that admits
    it. The parameter filter.theta reads each, with a parameter event; before, it kept
    reading the θ the user had set while a clamped θ ran."""
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter_client import AsyncParameterClient
    from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter
    from rs_estimator.filters import ExistenceError, RiskSensitiveFilter, existence_bound
    from rs_estimator.model import LinearGaussianModel
    from rs_estimator.plant import simulate
    assumed = LinearGaussianModel(0.5, 1.0, 1.0, 0.5)
    true = LinearGaussianModel(0.99, 1.0, 1.0, 0.5)
    theta = 0.5 * (existence_bound(assumed, Q=np.eye(1), R0=np.eye(1)) +
                   existence_bound(true, Q=np.eye(1), R0=np.eye(1)))
    Y = simulate(true, 40, seed=1).y[:, 0]
    af = AdaptiveFilter(RiskSensitiveFilter(assumed, theta=theta, R0=np.eye(1)),
                        AdaptiveEstimator(assumed, estimate='A', forgetting=0.99, warmup=5),
                        feedback=True)
    for k, y in enumerate(Y):
        try:
            af.step(np.array([y]))
        except ExistenceError as exc:
            clamped = 0.9 * exc.max_theta
            break
    else:
        pytest.fail('θ never failed Theorem 1 on this data: the test needs that step')
    cfg = {**ESTIMATOR, 'model.A': [0.5], 'model.B': [1.0], 'model.D': [0.5],
           'filter.theta': float(theta), 'adaptation.enabled': True,
           'adaptation.feedback': True, 'adaptation.warmup': 5, 'adaptation.forgetting': 0.99}
    path = write_config(tmp_path, rs_estimator=cfg)
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    probe = Probe()
    probe.publisher()
    events = []
    probe.node.create_subscription(ParameterEvent, '/parameter_events', events.append,
                                   probe.qos)
    try:
        wait_matched(probe.node, probe.pub, 2, 30.0, [proc])
        wait_for_subscribers(probe.node, '/parameter_events', 1, 30.0, [proc])
        for k, y in enumerate(Y):
            probe.publish(90 * SEC + k * 3_333_333, y)
        probe.spin_until(lambda: len(probe.states) >= len(Y), 20.0, f'{len(Y)} states')

        def theta_events():
            return [p.value.double_value for e in events for p in e.changed_parameters
                    if p.name == 'filter.theta' and e.node == '/rs_estimator']
        probe.spin_until(lambda: len(theta_events()) >= 2, 15.0,
                         'the parameter events of filter.theta')
        # clamped at the failing step, the user's θ again at the next step that admits it
        got = theta_events()
        assert got[0] == pytest.approx(clamped, rel=1e-9) and got[1] == theta, got
        assert all(e <= theta for e in got)
        client = AsyncParameterClient(probe.node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=30.0)
        fut = client.get_parameters(['filter.theta'])
        probe.spin_until(fut.done, 15.0, 'filter.theta')
        now = fut.result().values[0].double_value
        # the write-back of the last step may still be on its way: wait for its event
        probe.spin_until(lambda: theta_events()[-1] == now, 10.0, 'the last θ event')
    finally:
        probe.node.destroy_node()
        proc.stop()


@pytest.mark.ros
def test_a_rejected_control_input_is_logged_with_its_reason(tmp_path, ros_domain,
                                                            rclpy_context):
    """A NaN control input is counted (control_rejected.non_finite) and the node says so in
    its log, naming the reason and the value; before, only the counter knew."""
    from geometry_msgs.msg import Vector3Stamped
    cfg = {**ESTIMATOR, 'model.G': [1.0], 'control.topic': '/fault/u',
           'control.type': 'geometry_msgs/msg/Vector3Stamped', 'control.fields': ['vector.x'],
           'control.qos': 'reliable'}
    path = write_config(tmp_path, rs_estimator=cfg)
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    probe = Probe()
    pub = probe.node.create_publisher(Vector3Stamped, '/fault/u', probe.qos)
    try:
        wait_matched(probe.node, pub, 1, 30.0, [proc])
        m = Vector3Stamped()
        m.header.stamp.sec = 90
        m.vector.x = float('nan')
        pub.publish(m)
        probe.spin_until(lambda: 'control input rejected' in proc.output(), 15.0,
                         'the log line of the rejected control input')
        line = [ln for ln in proc.output().splitlines() if 'control input rejected' in ln][0]
        assert '(1 so far): control non_finite: /fault/u: [nan]' in line, line
    finally:
        probe.node.destroy_node()
        proc.stop()


# -- a bag cut at an arbitrary byte ---------------------------------------------------------

def run_cli(*args, timeout=120):
    return subprocess.run([os.path.join(BIN, 'rs-bag'), *args], capture_output=True, text=True,
                          timeout=timeout)


def steps_in_report(stdout, label_prefix=''):
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) >= 7 and parts[1] in ('kf', 'rs') and parts[0].startswith(label_prefix):
            return int(parts[3])
    raise AssertionError(f'no result line in:\n{stdout}')


def test_cut_bag_replays_every_complete_message_then_errors(tmp_path):
    """Record 3000 samples, cut the .mcap at three arbitrary bytes, replay each with the CLI:
    exit 1, a clear error naming the damage, and the estimates written before it are exactly
    the intact bag's first ones; a later cut never yields fewer (no silent short read).
    (The bag helper's tests cover the reader at every 5th byte; this is the CLI end to end.)"""
    cfg = write_config(tmp_path, rs_estimator={
        k: v for k, v in ESTIMATOR.items() if not k.startswith(('output.', 'diagnostics'))},
        gauss_markov_simulator={**SIMULATOR, 'simulator.steps': 3000,
                                'simulator.wait_for_subscribers': 0})
    bag = tmp_path / 'full'
    r = run_cli('record', 'sim', str(bag), '--config', cfg, '--steps', '3000')
    assert r.returncode == 0, r.stderr
    mcaps = [f for f in os.listdir(bag) if f.endswith('.mcap')]
    assert len(mcaps) == 1
    data = (bag / mcaps[0]).read_bytes()
    full = run_cli('replay', str(bag), '--config', cfg, '--quiet', '--engine', 'step',
                   '--output', str(tmp_path / 'full_out'))
    assert full.returncode == 0, full.stderr
    assert steps_in_report(full.stdout) == 3000
    s_full = states_in_bag(str(tmp_path / 'full_out'))
    assert s_full and all(len(v) == 3000 for v in s_full.values())

    counts = []
    for fraction in (0.11, 0.23, 0.31):
        cut = tmp_path / f'cut{fraction}.mcap'
        cut.write_bytes(data[:int(len(data) * fraction) + 7])     # an arbitrary byte
        out = tmp_path / f'cut_out{fraction}'
        damaged = run_cli('replay', str(cut), '--config', cfg, '--quiet', '--engine', 'step',
                          '--output', str(out))
        assert damaged.returncode == 1, (damaged.stdout, damaged.stderr)
        text = damaged.stdout + damaged.stderr
        assert re.search(r'ERROR: .*(truncat|damag|corrupt|incomplete|end of file)', text,
                         re.IGNORECASE), text
        got = steps_in_report(damaged.stdout)
        assert 0 < got < 3000
        s_cut = states_in_bag(str(out))
        assert s_cut.keys() == s_full.keys()
        for topic, msgs in s_cut.items():
            assert len(msgs) == got
            assert msgs == s_full[topic][:got]
        counts.append(got)
    print(f'cut replay: {counts} of 3000 steps at 11/23/31% of the bytes')
    assert counts == sorted(counts) and len(set(counts)) == 3


def states_in_bag(path):
    """Raw CDR bytes of every ~/state message in a bag, per topic, up to any damage."""
    from rs_estimator.bag.bag import BagReader
    from rs_estimator.bag.mcap_io import BagError
    out = {}
    try:
        for names, _types, blk in BagReader(path).blocks():
            for i, cid in enumerate(blk.channel.tolist()):
                if names[cid].endswith('/state'):
                    a, b = int(blk.offset[i]), int(blk.offset[i] + blk.length[i])
                    out.setdefault(names[cid], []).append(bytes(blk.buf[a:b]))
    except BagError:
        pass
    return out


# -- stops at any moment ------------------------------------------------------------------------

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
STOPS_PER_RATE = int(os.environ.get('RS_SHUTDOWN_STOPS', '3'))   # each signal once; 20: stress


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('rate_factor', [1.0, 30.0, 100.0], ids=['100Hz', '3kHz', '10kHz'])
def test_stop_signals_while_data_flows_end_both_nodes_cleanly(tmp_path, ros_domain,
                                                              rclpy_context, rate_factor):
    """SIGINT, SIGTERM and SIGHUP, in turn, reach the estimator and the simulator while
    measurements flow (100 Hz, then 3 kHz) and the estimator publishes states and /diagnostics
    every 10 ms: every stop ends both with rc 0 and no traceback. Without the ordered teardown
    of nodes/common.py, rclpy's signal handler shut the context under a running callback:
    'Failed to publish: publisher's context is invalid', rc 1 (SIGHUP: rc -1, no handler)."""
    est_params = dict(ESTIMATOR, **{'diagnostics.period': 0.01, 'model.dt': 0.01})
    sim_params = dict(SIMULATOR, **{'simulator.steps': 0, 'simulator.rate': 100.0,
                                    'model.dt': 0.01,
                                    'simulator.rate_factor': rate_factor,
                                    'simulator.wait_for_subscribers': 1})
    probe = Probe()
    rng = np.random.default_rng(14)
    outcomes = []
    try:
        for i in range(STOPS_PER_RATE):
            # Each run's stamps start at a time of their own: the probe's queue may still hold
            # the previous run's samples.
            t_start = (i + 1) * 10 ** 6 * SEC
            path = write_config(tmp_path, rs_estimator=est_params, gauss_markov_simulator=dict(
                sim_params, **{'simulator.start_time': float(t_start // SEC)}))
            probe.meas.clear()
            probe.states.clear()
            est = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
            sim = NodeProcess('simulator_node', ros_domain, ['--params-file', path])
            procs = [est, sim]
            try:
                def flowing():
                    return sum(stamp_of(m) >= t_start for m in probe.meas[-20:]) >= 20 and \
                        sum(stamp_of(m) >= t_start for m in probe.states[-20:]) >= 20
                probe.spin_until(flowing, 60.0, f'stop {i}: measurements and estimates flowing')
                # A moment anywhere inside a publishing period.
                time.sleep(float(rng.uniform(0.0, 0.05)))
                sig = STOP_SIGNALS[i % len(STOP_SIGNALS)]
                order = procs if rng.random() < 0.5 else procs[::-1]
                for p in order:
                    p.proc.send_signal(sig)
                for p in order:
                    code = p.wait(20.0)
                    text = p.output()
                    outcomes.append((p.name, sig.name, code))
                    assert code == 0, f'stop {i}: {p.name} on {sig.name}: rc {code}\n{text}'
                    assert 'Traceback' not in text and 'Failed to publish' not in text, text
            finally:
                for p in procs:
                    p.stop()
    finally:
        probe.node.destroy_node()
    assert len(outcomes) == 2 * STOPS_PER_RATE


def test_a_stop_during_the_imports_ends_the_node_before_it_starts(capsys):
    """nodes/entry.py records a stop signal before rclpy is imported; run() then returns 0
    without creating anything (the signal handler is the real one, the signal is raised in
    this process while it is installed)."""
    from rs_estimator.nodes.common import run
    from rs_estimator.nodes.entry import StopRequest
    previous = {s: signal.getsignal(s)
                for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGALRM)}
    stop = StopRequest().install()
    try:
        signal.raise_signal(signal.SIGTERM)
        assert stop.signum == signal.SIGTERM

        def never():
            raise AssertionError('the node must not be created')
        assert run(never, ['estimator_node', '--defaults'], 'estimator_node', '',
                   stop=stop) == 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    assert 'estimator_node: stopped by SIGTERM while starting' in capsys.readouterr().err


def test_a_stop_signal_completes_the_spin_future_even_while_its_lock_is_held():
    """The handler completes the future the spin waits on (a flooded EventsExecutor returns
    only then: the 10 kHz case above hung 20 s without it); if the signal lands while the
    main thread holds the future's lock, it retries from SIGALRM instead of deadlocking."""
    from rclpy.task import Future
    from rs_estimator.nodes.entry import StopRequest
    previous = {s: signal.getsignal(s)
                for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGALRM)}
    stop = StopRequest().install()
    try:
        stop.future = Future()
        with stop.future._lock:
            signal.raise_signal(signal.SIGHUP)
            assert stop.signum == signal.SIGHUP and not stop.future.done()
        deadline = time.monotonic() + 10.0
        while not stop.future.done():
            assert time.monotonic() < deadline, 'the SIGALRM retry did not complete it'
            time.sleep(0.01)
        assert stop.future.result() == signal.SIGHUP
        signal.raise_signal(signal.SIGTERM)           # later signals change nothing
        assert stop.signum == signal.SIGHUP
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        for s, h in previous.items():
            signal.signal(s, h)
