"""The estimator node in a real graph: simulator and estimators as separate processes, checked
from this process with plain rclpy (no code of this package on the reading side except the
documented message layouts) against the core library's batch filter."""

import math
import time

import numpy as np
import pytest
import yaml

from ros_helpers import NodeProcess, spin_until, wait_for_subscribers, wait_matched

pytestmark = pytest.mark.ros

N_STEPS = 150
THETA = 0.5

ESTIMATOR = {
    'model.dt': 0.005, 'model.A': [1.0, 0.05, 0.0, 0.95],
    'model.B': [0.05, 0.0, 0.0, 0.2],
    'model.C': [1.0, 0.0],
    'model.D': [0.4],
    'model.state_names': ['position', 'velocity'],
    'filter.Q': [1.0, 0.0, 0.0, 0.01],
    'measurements.names': ['pos'],
    'measurements.pos.topic': '/test/pos',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'],
    'measurements.pos.qos': 'reliable',
    'measurements.pos.depth': 1000,
    'output.depth': 1000,
    'diagnostics.period': 0.2,
}


class _NoAliases(yaml.SafeDumper):
    # rcl's params-file parser rejects YAML aliases, which shared lists would produce.
    def ignore_aliases(self, data):
        return True


def _dump(doc):
    return yaml.dump(doc, Dumper=_NoAliases)


def _config(tmp_path):
    doc = {
        'gauss_markov_simulator': {'ros__parameters': {
            'model.dt': 0.005, 'model.A': [1.0, 0.05, 0.0, 0.9], 'model.B': [0.05, 0.0, 0.0, 0.3],
            'model.C': [1.0, 0.0], 'model.D': [0.4],
            'simulator.seed': 7, 'simulator.rate': 200.0, 'simulator.steps': N_STEPS,
            'simulator.measurement.topic': '/test/pos',
            'simulator.measurement.type': 'geometry_msgs/msg/Vector3Stamped',
            'simulator.measurement.fields': ['vector.x'],
            'simulator.measurement.qos': 'reliable', 'simulator.measurement.depth': 1000,
            'simulator.ground_truth.topic': '/test/truth',
            'simulator.wait_for_subscribers': 3}},
        'rs_estimator': {'ros__parameters': dict(ESTIMATOR, **{'filter.mode': 'kf'})},
        'rs_est_rs': {'ros__parameters': dict(ESTIMATOR, **{'filter.mode': 'rs',
                                                            'filter.theta': THETA})},
    }
    path = tmp_path / 'graph.yaml'
    path.write_text(_dump(doc))
    return str(path)


def _model():
    from rs_estimator.model import LinearGaussianModel
    return LinearGaussianModel(A=np.reshape(ESTIMATOR['model.A'], (2, 2)),
                               B=np.reshape(ESTIMATOR['model.B'], (2, 2)),
                               C=[[1.0, 0.0]], D=[[0.4]])


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _x_P(msg):
    # The documented ~/state layout: N states then P row-major, all labelled in msg.name.
    names = list(msg.name)
    pos = np.asarray(msg.position)
    x = np.array([pos[names.index('position')], pos[names.index('velocity')]])
    P = np.array([[pos[names.index(f'P[{i},{j}]')] for j in range(2)] for i in range(2)])
    return x, P


def _diag_values(msg, node_name):
    for st in msg.status:
        if st.hardware_id == node_name:
            return {kv.key: kv.value for kv in st.values}
    return None


def test_node_estimates_parameters_nan_and_reset(ros_domain, tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter, batch_filter

    config = _config(tmp_path)
    est_kf = NodeProcess('estimator_node', ros_domain, ['--params-file', config])
    est_rs = NodeProcess('estimator_node', ros_domain,
                         ['-r', '__node:=rs_est_rs', '--params-file', config])
    procs = [est_kf, est_rs]
    rclpy.init()
    node = rclpy.create_node('test_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        meas, states, preds, diags = [], {'rs_estimator': [], 'rs_est_rs': []}, [], {}
        node.create_subscription(Vector3Stamped, '/test/pos', meas.append, qos)
        subs = [node.create_subscription(JointState, f'/{name}/state', lst.append, qos)
                for name, lst in states.items()]
        subs.append(node.create_subscription(JointState, '/rs_est_rs/prediction',
                                             preds.append, qos))

        def on_diag(msg):
            for name in states:
                values = _diag_values(msg, '/' + name)
                if values is not None:
                    diags[name] = values
        node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
        for s in subs:
            wait_matched(node, s, 1, 30.0, procs)
        wait_for_subscribers(node, '/test/pos', 3, 30.0, procs)   # 2 estimators + us
        sim = NodeProcess('simulator_node', ros_domain, ['--params-file', config])
        procs.append(sim)
        spin_until(node, lambda: len(meas) >= N_STEPS and all(
            len(v) >= N_STEPS for v in states.values()) and len(preds) >= N_STEPS, 30.0,
            what=f'{N_STEPS} measurements and estimates')
        assert sim.wait(15.0) == 0, sim.output()

        # Estimates carry the stamps of the measurements, one per measurement.
        meas.sort(key=_stamp)
        stamps = [_stamp(m) for m in meas]
        assert len(set(stamps)) == N_STEPS
        Y = np.array([[m.vector.x] for m in meas])
        model = _model()
        Q = np.diag([1.0, 0.01])
        for name, theta in (('rs_estimator', 0.0), ('rs_est_rs', THETA)):
            got = {_stamp(m): _x_P(m) for m in states[name]}
            assert sorted(got) == stamps, name
            X = np.array([got[s][0] for s in stamps])
            P = np.array([got[s][1] for s in stamps])
            ref = batch_filter(model.A, model.BBt, model.C, model.DDt, Y, theta=theta, Q=Q,
                               x0=np.zeros(2), P0=np.eye(2))
            np.testing.assert_allclose(X, ref, rtol=0, atol=1e-12)
            run = (RiskSensitiveFilter(model, theta=theta, Q=Q) if theta else
                   KalmanFilter(model)).run(Y)
            np.testing.assert_allclose(P, run.P, rtol=0, atol=1e-12)
        pred = {_stamp(m): np.asarray(m.position)[:2] for m in preds}
        run = RiskSensitiveFilter(model, theta=THETA, Q=Q).run(Y)
        np.testing.assert_allclose(np.array([pred[s] for s in stamps]), run.prediction,
                                   rtol=0, atol=1e-12)

        # Parameters through a real parameter client: switch kf -> rs and set θ.
        client = AsyncParameterClient(node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=15.0)

        def call(future, what):
            spin_until(node, future.done, 15.0, what=what)
            return future.result()

        res = call(client.set_parameters([Parameter('filter.mode', value='rs'),
                                          Parameter('filter.theta', value=THETA)]), 'set')
        assert [r.successful for r in res.results] == [True, True], res
        res = call(client.set_parameters([Parameter('filter.theta', value=1e6)]), 'set θ')
        assert not res.results[0].successful
        reason = res.results[0].reason
        assert 'largest admissible' in reason and 'filter.theta' in reason, reason
        bound = float(reason.split('largest admissible θ is ')[1].split()[0])
        assert 0.5 < bound < 1e6
        res = call(client.get_parameters(['filter.theta', 'filter.mode']), 'get')
        assert res.values[0].double_value == THETA and res.values[1].string_value == 'rs'
        res = call(client.set_parameters([Parameter('simulator.seed', value=3)]), 'unknown')
        assert not res.results[0].successful

        # The rejected θ changed nothing: the next measurement is filtered exactly as the
        # RS filter that continues from the KF state of the last step with θ = 0.5 would.
        pub = node.create_publisher(Vector3Stamped, '/test/pos', qos)
        wait_matched(node, pub, 2, 15.0, procs)

        def publish(value, stamp_ns):
            m = Vector3Stamped()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            m.vector.x = value
            pub.publish(m)

        kf = KalmanFilter(model)
        kf.run(Y)
        rs = RiskSensitiveFilter(model, theta=THETA, Q=Q)
        from rs_estimator.filters import FilterState
        s = kf.state
        rs.state = FilterState(**{**s.__dict__, 'P_prop': s.P})
        rs.set_risk(THETA)
        t_next = stamps[-1] + 5_000_000
        n_before = len(states['rs_estimator'])
        publish(0.25, t_next)
        spin_until(node, lambda: len(states['rs_estimator']) > n_before, 10.0,
                   what='estimate after the parameter change')
        x_new, _ = _x_P(states['rs_estimator'][-1])
        assert _stamp(states['rs_estimator'][-1]) == t_next
        np.testing.assert_allclose(x_new, rs.step([0.25]), rtol=0, atol=1e-12)

        # A NaN measurement is counted in /diagnostics and skipped; the filter goes on.
        publish(math.nan, t_next + 5_000_000)
        spin_until(node, lambda: diags.get('rs_estimator', {}).get('rejected.non_finite')
                   == '1', 10.0, what='the NaN counted in /diagnostics')
        assert diags['rs_estimator']['theta'] == '0.5'
        assert diags['rs_estimator']['mode'] == 'rs'
        n_before = len(states['rs_estimator'])
        publish(0.5, t_next + 10_000_000)
        spin_until(node, lambda: len(states['rs_estimator']) > n_before, 10.0,
                   what='estimate after the NaN')
        x_new, _ = _x_P(states['rs_estimator'][-1])
        rs.step(None)           # the NaN's step: on the model's grid, a predict-only step
        np.testing.assert_allclose(x_new, rs.step([0.5], None), rtol=0, atol=1e-12)

        # The reset service: back to the prior, so the next estimate is a first step.
        cli = node.create_client(Trigger, '/rs_estimator/reset')
        assert cli.wait_for_service(timeout_sec=15.0)
        resp = call(cli.call_async(Trigger.Request()), 'reset')
        assert resp.success
        n_before = len(states['rs_estimator'])
        publish(1.5, t_next + 15_000_000)
        spin_until(node, lambda: len(states['rs_estimator']) > n_before, 10.0,
                   what='estimate after the reset')
        fresh = RiskSensitiveFilter(model, theta=THETA, Q=Q)
        x_new, P_new = _x_P(states['rs_estimator'][-1])
        np.testing.assert_allclose(x_new, fresh.step([1.5]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(P_new, fresh.P, rtol=0, atol=1e-12)
        spin_until(node, lambda: diags.get('rs_estimator', {}).get('resets') == '1', 10.0,
                   what='the reset in /diagnostics')
        assert diags['rs_estimator']['last_reset_reason'] == 'reset service'
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [p.stop() for p in procs]
    assert codes[:2] == [0, 0], [p.output() for p in procs]


def test_invalid_config_stops_node_with_message(ros_domain, tmp_path):
    doc = {'rs_estimator': {'ros__parameters': dict(ESTIMATOR, **{
        'filter.mode': 'rs', 'filter.theta': 1e6})}}
    path = tmp_path / 'bad.yaml'
    path.write_text(_dump(doc))
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])
    code = proc.wait(30.0)
    out = proc.output()
    proc.stop()
    assert code == 2, out
    assert 'filter.theta' in out and 'largest admissible' in out, out


def test_shipped_configs_start_both_nodes(ros_domain):
    # rcl parses the params files itself (libyaml, YAML 1.1): a value pyyaml accepts can still
    # fail there (e.g. a sensor named y is a boolean to rcl), so start the real nodes.
    import time
    from ros_helpers import CONFIG_DIR
    procs = []
    for name in ('default', 'example1', 'example2', 'damage', 'mm'):
        path = f'{CONFIG_DIR}/{name}.yaml'
        procs.append((NodeProcess('estimator_node', ros_domain, ['--params-file', path]),
                      'filter, N='))
        procs.append((NodeProcess('simulator_node', ros_domain, ['--params-file', path,
                                                                 '-p', 'simulator.steps:=1']),
                      'plant N='))
    try:
        deadline = time.monotonic() + 60.0
        pending = list(procs)
        while pending and time.monotonic() < deadline:
            pending = [(p, marker) for p, marker in pending if marker not in p.output()]
            for p, _ in pending:
                assert p.proc.poll() in (None, 0), p.output()
            time.sleep(0.2)
        assert not pending, [p.output() for p, _ in pending]
    finally:
        codes = [p.stop() for p, _ in procs]
    assert all(c == 0 for c in codes), codes


def test_sim_time_from_clock_and_a_jump_back_resets(ros_domain, tmp_path):
    """use_sim_time: an unstamped sensor (std_msgs/Float64) is stamped with the /clock time;
    a simulator restarting at the same start time (a looping bag) resets the estimator."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    sim = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0],
           'model.D': [1.0],
           'simulator.rate': 100.0, 'simulator.steps': 60, 'simulator.start_time': 1000.0,
           'simulator.publish_clock': True, 'simulator.measurement.topic': '/st/y',
           'simulator.measurement.type': 'std_msgs/msg/Float64',
           'simulator.measurement.fields': ['data'], 'simulator.measurement.qos': 'reliable',
           'simulator.wait_for_subscribers': 1}
    est = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0],
           'model.D': [1.0],
           'filter.mode': 'kf', 'measurements.names': ['sensor'],
           'measurements.sensor.topic': '/st/y',
           'measurements.sensor.type': 'std_msgs/msg/Float64',
           'measurements.sensor.fields': ['data'], 'measurements.sensor.qos': 'reliable',
           'measurements.sensor.depth': 1000, 'use_sim_time': True,
           'diagnostics.period': 0.2, 'time.jump_threshold': 0.1, 'time.history': 0.05}
    path = tmp_path / 'simtime.yaml'
    path.write_text(_dump({'gauss_markov_simulator': {'ros__parameters': sim},
                           'rs_estimator': {'ros__parameters': est}}))
    node_proc = NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])
    procs = [node_proc]
    rclpy.init()
    node = rclpy.create_node('simtime_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        states, diags = [], []
        sub = node.create_subscription(JointState, '/rs_estimator/state', states.append, qos)
        node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.append(
            _diag_values(m, '/rs_estimator')), 10)
        wait_matched(node, sub, 1, 30.0, procs)
        for run in range(2):
            sim_proc = NodeProcess('simulator_node', ros_domain, ['--params-file', str(path)])
            procs.append(sim_proc)
            # (two samples received within one /clock tick fall on one step: duplicates)
            spin_until(node, lambda: len(states) >= 20 * (run + 1), 30.0,
                       what=f'estimates of run {run} (have {len(states)}; diagnostics '
                       f'{diags[-1:]})')
            assert sim_proc.wait(20.0) == 0, sim_proc.output()
        stamps = [_stamp(m) for m in states]
        # Receive times on the simulated clock: 1000 s + k / 100, never the wall clock.
        assert all(10 ** 12 <= s <= 10 ** 12 + 10 ** 9 for s in stamps), stamps[:5]
        spin_until(node, lambda: diags and diags[-1] and diags[-1].get('resets') == '1',
                   10.0, what='the time-jump reset in /diagnostics')
        assert diags[-1]['last_reset_reason'].startswith('time_jump: /st/y stamp went back')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [p.stop() for p in procs]
    assert codes[0] == 0, node_proc.output()


def test_lifecycle_mode_configures_and_activates(ros_domain, tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    config = _config(tmp_path)
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', config],
                       args=['--lifecycle'])
    rclpy.init()
    node = rclpy.create_node('lifecycle_probe')
    try:
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        change = node.create_client(ChangeState, '/rs_estimator/change_state')
        get = node.create_client(GetState, '/rs_estimator/get_state')
        assert change.wait_for_service(timeout_sec=30.0), proc.output()

        def transition(tid):
            fut = change.call_async(ChangeState.Request(transition=Transition(id=tid)))
            spin_until(node, fut.done, 15.0, what=f'transition {tid}')
            return fut.result().success

        def state():
            fut = get.call_async(GetState.Request())
            spin_until(node, fut.done, 15.0, what='get_state')
            return fut.result().current_state.label

        assert state() == 'unconfigured'
        assert transition(Transition.TRANSITION_CONFIGURE) and state() == 'inactive'
        states = []
        sub = node.create_subscription(JointState, '/rs_estimator/state', states.append, qos)
        pub = node.create_publisher(Vector3Stamped, '/test/pos', qos)
        wait_matched(node, sub, 1, 30.0, [proc])
        wait_matched(node, pub, 1, 30.0, [proc])

        def publish(stamp_ns):
            m = Vector3Stamped()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 10 ** 9)
            m.vector.x = 1.0
            pub.publish(m)

        diags = []
        node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.append(
            _diag_values(m, '/rs_estimator')), 10)
        publish(10 ** 9)                    # inactive: dropped, and counted
        spin_until(node, lambda: diags and diags[-1] and diags[-1]['dropped_inactive'] == '1',
                   15.0, what='the inactive drop in /diagnostics')
        assert diags[-1]['active'] == 'false'
        assert transition(Transition.TRANSITION_ACTIVATE) and state() == 'active'
        publish(2 * 10 ** 9)
        spin_until(node, lambda: len(states) >= 1, 10.0, what='an estimate once active')
        assert [_stamp(m) for m in states] == [2 * 10 ** 9]
        assert transition(Transition.TRANSITION_DEACTIVATE) and state() == 'inactive'
        assert transition(Transition.TRANSITION_CLEANUP) and state() == 'unconfigured'
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = proc.stop()
    assert code == 0, proc.output()


def _rs_estimator(tmp_path, ros_domain, **params):
    """An RS estimator_node (θ = THETA) on the test parameters, with ``params`` on top."""
    values = dict(ESTIMATOR, **{'filter.mode': 'rs', 'filter.theta': THETA}, **params)
    path = tmp_path / 'rs_estimator.yaml'
    path.write_text(_dump({'rs_estimator': {'ros__parameters': values}}))
    return NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])


def test_late_subscribers_get_every_prediction_and_the_model(ros_domain, tmp_path):
    """Outputs are published only while subscribed (lazy): a subscriber that joins mid-run
    gets every prediction from its first one on, and ~/model (no adaptation, so it changes
    only with a parameter set) is sent at the next step, not only with the diagnostics."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    est = _rs_estimator(tmp_path, ros_domain, **{'diagnostics.period': 3600.0, 'model.dt': 0.01})
    rclpy.init()
    node = rclpy.create_node('test_late_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Vector3Stamped, '/test/pos', qos)
        states, preds, models = [], [], []
        state_sub = node.create_subscription(JointState, '/rs_estimator/state', states.append,
                                             qos)
        wait_matched(node, pub, 1, 30.0, [est])
        wait_matched(node, state_sub, 1, 30.0, [est])
        msg = Vector3Stamped()
        k = [0]

        def publish():
            t = 5_000_000_000 + k[0] * 10_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 1_000_000_000)
            msg.vector.x = math.sin(0.1 * k[0])
            pub.publish(msg)
            k[0] += 1

        for _ in range(20):
            publish()
        spin_until(node, lambda: len(states) >= 20, 20.0, what='20 states')
        subs = [node.create_subscription(JointState, '/rs_estimator/prediction',
                                         preds.append, qos),
                node.create_subscription(JointState, '/rs_estimator/model', models.append,
                                         qos)]
        for s in subs:
            wait_matched(node, s, 1, 30.0, [est])
        # The node's side of the match may lag ours: step until both outputs arrive.
        deadline = time.monotonic() + 20.0
        while not (preds and models):
            assert time.monotonic() < deadline, 'no prediction or model after subscribing'
            publish()
            spin_until(node, lambda: len(states) >= k[0], 10.0, what='the state')
        first = _stamp(preds[0])
        for _ in range(30):
            publish()
        spin_until(node, lambda: len(states) >= k[0], 20.0, what=f'{k[0]} states')
        spin_until(node, lambda: _stamp(preds[-1]) == _stamp(states[-1]), 10.0,
                   what='the last prediction')
        state_stamps = [_stamp(m) for m in states]
        assert state_stamps == [5_000_000_000 + i * 10_000_000 for i in range(k[0])]
        # every step from the first prediction on has its prediction, none skipped
        assert [_stamp(m) for m in preds] == [s for s in state_stamps if s >= first]
        model = dict(zip(models[0].name, models[0].position))
        A = np.reshape(ESTIMATOR['model.A'], (2, 2))
        assert [model[f'A[{i},{j}]'] for i in range(2) for j in range(2)] == A.ravel().tolist()
        assert model['C[0,0]'] == 1.0 and model['C[0,1]'] == 0.0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        est.stop()


def test_decimated_outputs_filter_every_measurement(ros_domain, tmp_path):
    """output.decimation = 4: ~/state and ~/prediction carry the estimates of steps 4, 8, ...
    and each equals the core filter run over every measurement before it."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from rs_estimator.filters import RiskSensitiveFilter

    est = _rs_estimator(tmp_path, ros_domain, **{'output.decimation': 4, 'model.dt': 0.01})
    rclpy.init()
    node = rclpy.create_node('test_decimation_probe')
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Vector3Stamped, '/test/pos', qos)
        states, preds, diags = [], [], []
        subs = [node.create_subscription(JointState, '/rs_estimator/state', states.append,
                                         qos),
                node.create_subscription(JointState, '/rs_estimator/prediction',
                                         preds.append, qos)]
        node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        wait_matched(node, pub, 1, 30.0, [est])
        for sub in subs:
            wait_matched(node, sub, 1, 30.0, [est])
        # the node's side of the match may lag ours: it counts subscribers from its event
        spin_until(node, lambda: diags, 20.0, what='the diagnostics')
        n = 22
        ys = [math.sin(0.3 * k) for k in range(n)]
        stamps = [5_000_000_000 + k * 10_000_000 for k in range(n)]
        msg = Vector3Stamped()
        for t, y in zip(stamps, ys):
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 1_000_000_000)
            msg.vector.x = y
            pub.publish(msg)
        spin_until(node, lambda: len(states) >= 5 and len(preds) >= 5, 20.0,
                   what='5 decimated states')
        spin_until(node, lambda: (_diag_values(diags[-1], '/rs_estimator') or {}).get(
            'steps') == str(n), 20.0, what=f'{n} steps in the diagnostics')
        settle = time.monotonic() + 0.3         # room for an estimate that should not come
        while time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
        assert [_stamp(m) for m in states] == stamps[3::4]
        assert [_stamp(m) for m in preds] == stamps[3::4]
        ref = RiskSensitiveFilter(_model(), theta=THETA, Q=np.reshape(ESTIMATOR['filter.Q'],
                                                                      (2, 2)))
        X = np.array([ref.step([y]) for y in ys])
        for m, k in zip(states, range(3, n, 4)):
            np.testing.assert_allclose(_x_P(m)[0], X[k], rtol=1e-9, atol=1e-12)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        est.stop()


def _in_process_node(monkeypatch=None, **params):
    from rclpy.parameter import Parameter
    from rs_estimator.nodes.estimator_node import EstimatorNode
    values = dict(ESTIMATOR, **{'measurements.pos.type': 'std_msgs/msg/Float64MultiArray',
                                'measurements.pos.fields': ['data[1]']}, **params)
    return EstimatorNode(parameter_overrides=[Parameter(k, value=v) for k, v in
                                              values.items()])


def test_bytes_the_reader_cannot_lay_out_go_through_rclpy(ros_domain):
    """The node reads sensor bytes itself; a Float64MultiArray with a non-empty layout.dim
    goes to rclpy's deserialiser and gives the same step; garbage is counted malformed."""
    import rclpy
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from rs_estimator.filters import KalmanFilter

    rclpy.init()
    try:
        node = _in_process_node(**{'filter.mode': 'kf'})
        callback = node._subs[0].callback
        plain = Float64MultiArray(data=[9.0, 0.25])
        dims = Float64MultiArray(data=[9.0, -0.5, 3.0])
        dims.layout.dim = [MultiArrayDimension(label='x', size=3, stride=3)]
        # receive-time stamps one model.dt apart (the node clock driven by hand): two
        # messages within one Δt would fall on one step (a duplicate)
        from rclpy.time import Time
        clock = node.get_clock()
        clock._set_ros_time_is_active(True)
        for i, msg in enumerate((plain, dims)):
            clock.set_ros_time_override(Time(nanoseconds=10 ** 9 + i * 5_000_000))
            callback(serialize_message(msg))
        callback(b'\x00\x01\x00\x00\xff\xff')
        d = node.pipeline.diagnostics()
        assert d['steps'] == 2 and d['rejected.malformed'] == 1, d
        # unstamped type: stamped by receive time; the values are what a KF makes of them
        kf = KalmanFilter(_model())
        kf.step([0.25])
        np.testing.assert_allclose(node.pipeline.last_estimate.x, kf.step([-0.5]), rtol=1e-12)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_outputs_as_messages_when_the_byte_writer_is_unavailable(ros_domain, monkeypatch):
    """Without the .msg definitions the node fills JointState messages instead: the same
    layout and numbers as the bytes it publishes otherwise."""
    import rclpy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from rs_estimator.nodes import estimator_node
    from rs_estimator.wire import Unsupported

    rclpy.init()
    try:
        got = {}
        for label in ('bytes', 'messages'):
            if label == 'messages':
                def unavailable(*args, **kwargs):
                    raise Unsupported('no JointState.msg here')
                monkeypatch.setattr(estimator_node, 'RawVectorWriter', unavailable)
            node = _in_process_node()
            out = []
            sub = node.create_subscription(JointState, '/rs_estimator/state', out.append, 10)
            # the node learns of the subscriber from the matched event, which needs a spin
            spin_until(node, lambda: node._state_subs.n >= 1, 20.0,
                       what='the in-process subscriber')
            assert (node._state_wire is None) == (label == 'messages')
            node._subs[0].callback(serialize_message(Float64MultiArray(data=[0.0, 0.7])))
            spin_until(node, lambda: out, 10.0, what='the state')
            got[label] = out[0]
            node.destroy_subscription(sub)
            node.destroy_node()
        a, b = got['bytes'], got['messages']
        assert list(a.name) == list(b.name) and a.header.frame_id == b.header.frame_id
        np.testing.assert_allclose(a.position, b.position, rtol=1e-12)
    finally:
        rclpy.try_shutdown()


class _LifecycleClient:
    """A plain lifecycle_msgs client of ``/<name>`` (this process; the node is another)."""

    def __init__(self, node, name, proc):
        from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
        self.node, self.proc = node, proc
        self.change = node.create_client(ChangeState, f'/{name}/change_state')
        self.get = node.create_client(GetState, f'/{name}/get_state')
        self.available = node.create_client(GetAvailableTransitions,
                                            f'/{name}/get_available_transitions')
        for c in (self.change, self.get, self.available):
            assert c.wait_for_service(timeout_sec=30.0), proc.output()

    def _call(self, client, request, what):
        fut = client.call_async(request)
        spin_until(self.node, lambda: fut.done() or self.proc.proc.poll() is not None, 15.0,
                   what=what)
        assert self.proc.proc.poll() is None, f'the node exited on {what}:\n{self.proc.output()}'
        return fut.result()

    def transition(self, tid=0, label=''):
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        return self._call(self.change, ChangeState.Request(
            transition=Transition(id=tid, label=label)), f'transition {tid} {label!r}').success

    def state(self):
        from lifecycle_msgs.srv import GetState
        return self._call(self.get, GetState.Request(), 'get_state').current_state.label

    def available_ids(self):
        from lifecycle_msgs.srv import GetAvailableTransitions
        r = self._call(self.available, GetAvailableTransitions.Request(), 'available')
        return {t.transition.id for t in r.available_transitions}


def test_lifecycle_every_transition_and_every_invalid_request(ros_domain, tmp_path):
    """Three managed estimators driven by a lifecycle_msgs client in this process: every
    transition of the graph, shutdown from each primary state, a configure that fails (an
    inadmissible θ set while unconfigured) and recovers, and from each state (finalized
    included) every transition id the node does not offer, by id and by label: each is
    answered success=False, the state is unchanged, the node stays up and logs the refusal.
    Without nodes.common.guard_transitions the first invalid request ended the process
    (rc 1, 'Transition is not registered', ros2/rclpy#1209)."""
    import rclpy
    from lifecycle_msgs.msg import Transition as T
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    values = dict(ESTIMATOR, **{'filter.mode': 'rs', 'filter.theta': THETA})
    doc = {'/**': {'ros__parameters': values}}
    path = tmp_path / 'lifecycle.yaml'
    path.write_text(_dump(doc))
    names = ('lc_path', 'lc_unconfigured', 'lc_inactive')
    procs = [NodeProcess('estimator_node', ros_domain,
                         ['-r', f'__node:={n}', '--params-file', str(path)], args=['--lifecycle'])
             for n in names]
    all_ids = {T.TRANSITION_CONFIGURE, T.TRANSITION_CLEANUP, T.TRANSITION_ACTIVATE,
               T.TRANSITION_DEACTIVATE, T.TRANSITION_UNCONFIGURED_SHUTDOWN,
               T.TRANSITION_INACTIVE_SHUTDOWN, T.TRANSITION_ACTIVE_SHUTDOWN}
    offered = {  # the lifecycle graph of the ROS 2 design (managed nodes)
        'unconfigured': {T.TRANSITION_CONFIGURE, T.TRANSITION_UNCONFIGURED_SHUTDOWN},
        'inactive': {T.TRANSITION_CLEANUP, T.TRANSITION_ACTIVATE,
                     T.TRANSITION_INACTIVE_SHUTDOWN},
        'active': {T.TRANSITION_DEACTIVATE, T.TRANSITION_ACTIVE_SHUTDOWN},
        'finalized': set(),
    }
    labels = {T.TRANSITION_CONFIGURE: 'configure', T.TRANSITION_CLEANUP: 'cleanup',
              T.TRANSITION_ACTIVATE: 'activate', T.TRANSITION_DEACTIVATE: 'deactivate'}
    rclpy.init()
    node = rclpy.create_node('lifecycle_client')
    refused = 0

    def refuses_the_rest(lc):
        nonlocal refused
        state = lc.state()
        assert lc.available_ids() == offered[state]
        for tid in sorted(all_ids - offered[state]) + [99]:
            assert lc.transition(tid) is False, (state, tid)
            assert lc.state() == state
            refused += 1
        for tid, label in labels.items():
            if tid not in offered[state]:
                assert lc.transition(label=label) is False, (state, label)
                assert lc.state() == state
                refused += 1
        assert lc.transition(label='bogus') is False and lc.state() == state
        refused += 1

    try:
        lc = _LifecycleClient(node, 'lc_path', procs[0])
        assert lc.state() == 'unconfigured'
        refuses_the_rest(lc)
        # A configure that fails: θ far above Theorem 1's bound, accepted while unconfigured
        # (validated at configure), refused by configure, which leaves the node unconfigured.
        params = AsyncParameterClient(node, 'lc_path')
        assert params.wait_for_services(timeout_sec=30.0)
        fut = params.set_parameters([Parameter('filter.theta', value=1e6)])
        spin_until(node, fut.done, 15.0, what='set filter.theta')
        assert fut.result().results[0].successful
        assert lc.transition(T.TRANSITION_CONFIGURE) is False
        assert lc.state() == 'unconfigured'
        fut = params.set_parameters([Parameter('filter.theta', value=THETA)])
        spin_until(node, fut.done, 15.0, what='restore filter.theta')
        assert lc.transition(T.TRANSITION_CONFIGURE) and lc.state() == 'inactive'
        refuses_the_rest(lc)
        assert lc.transition(T.TRANSITION_ACTIVATE) and lc.state() == 'active'
        refuses_the_rest(lc)
        assert lc.transition(T.TRANSITION_DEACTIVATE) and lc.state() == 'inactive'
        assert lc.transition(T.TRANSITION_CLEANUP) and lc.state() == 'unconfigured'
        assert lc.transition(label='configure') and lc.state() == 'inactive'
        assert lc.transition(label='activate') and lc.state() == 'active'
        assert lc.transition(T.TRANSITION_ACTIVE_SHUTDOWN) and lc.state() == 'finalized'
        refuses_the_rest(lc)

        lc = _LifecycleClient(node, 'lc_unconfigured', procs[1])
        assert lc.transition(T.TRANSITION_UNCONFIGURED_SHUTDOWN) and lc.state() == 'finalized'
        refuses_the_rest(lc)
        lc = _LifecycleClient(node, 'lc_inactive', procs[2])
        assert lc.transition(T.TRANSITION_CONFIGURE) and lc.state() == 'inactive'
        assert lc.transition(T.TRANSITION_INACTIVE_SHUTDOWN) and lc.state() == 'finalized'
        refuses_the_rest(lc)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [p.stop() for p in procs]
    assert codes == [0, 0, 0], [p.output() for p in procs]
    logs = ''.join(p.output() for p in procs)
    assert logs.count('refused: not available in state') == refused
    assert 'configure failed: parameter filter.theta=1000000.0 violates' in procs[0].output()
