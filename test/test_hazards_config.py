"""Hazards in the configuration: malformed YAML, wrong types, shapes, modes, definiteness,
existence at start, and configuration text that tries to be code.

Every bad configuration must stop start-up with a :class:`ConfigError` whose message names
the parameter and the offending value (checked with a regex on both). The same files given
to the real ``estimator_node`` process make it exit non-zero with that message on stderr.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from rs_estimator.config import ConfigError, load_config, load_simulator_config
from rs_estimator.filters import existence_bound
from rs_estimator.model import LinearGaussianModel
from rs_estimator.pipeline import Pipeline

from conftest import ros_environment

BIN = os.path.dirname(sys.executable)

GOOD = {
    'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.0005, 0.0, 0.0, 0.05],
    'model.C': [1.0, 0.0], 'model.D': [0.5],
    # θ = 0 keeps loading fast (no existence-bound bisection); tests of θ set it.
    'filter.mode': 'rs', 'filter.theta': 0.0, 'filter.Q': [1.0, 0.0, 0.0, 0.01],
    'measurements.names': ['position'],
    'measurements.position.topic': '/target/position',
    'measurements.position.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.position.fields': ['vector.x'],
}


def with_(**over):
    values = dict(GOOD)
    values.update({k.replace('__', '.'): v for k, v in over.items()})
    return values


def test_the_good_config_loads():
    cfg = load_config(with_(filter__theta=1.0))
    assert cfg.filter.theta == 1.0 and cfg.model.n_states == 2


# -- YAML files ------------------------------------------------------------------------------

def write(tmp_path, text, name='params.yaml'):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_malformed_yaml_names_the_file(tmp_path):
    path = write(tmp_path, 'rs_estimator:\n  ros__parameters:\n    filter.mode: [rs\n')
    with pytest.raises(ConfigError, match=r'params\.yaml is not valid YAML'):
        load_config(path)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r'cannot read config .*nope\.yaml'):
        load_config(str(tmp_path / 'nope.yaml'))


@pytest.mark.parametrize('text, pattern', [
    ('- 1\n- 2\n', r'expected a mapping of node names, got list'),
    ('other_node:\n  ros__parameters:\n    filter.mode: rs\n',
     r"no section for node '/rs_estimator'.*other_node"),
    ('rs_estimator:\n  ros__parameters: 3\n', r"section 'rs_estimator' has no ros__parameters"),
])
def test_wrong_document_structure(tmp_path, text, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(write(tmp_path, text))


def test_python_tags_are_rejected_not_constructed(tmp_path):
    """yaml.safe_load refuses !!python/* tags: nothing is imported or called."""
    marker = tmp_path / 'pwned'
    text = ('rs_estimator:\n  ros__parameters:\n'
            f'    filter.mode: !!python/object/apply:os.system ["touch {marker}"]\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_config(write(tmp_path, text))
    assert not marker.exists()
    # The protection is safe_load: the full loader would have run the command.
    import yaml
    yaml.load(text, Loader=yaml.UnsafeLoader)
    assert marker.exists()


def test_code_in_strings_is_data(tmp_path):
    marker = tmp_path / 'pwned2'
    code = f"__import__('pathlib').Path('{marker}').touch()"
    with pytest.raises(ConfigError,
                       match=r"filter\.mode must be one of kf, rs, mm, got .*__import__"):
        load_config(with_(filter__mode=code))
    # Where a free string is allowed it stays a string: a state name.
    cfg = load_config(with_(model__state_names=[code, 'velocity']))
    assert cfg.state_names[0] == code
    with pytest.raises(ConfigError, match=r'filter\.theta must be a number'):
        load_config(with_(filter__theta='1.0 + __import__("os").getpid()'))
    assert not marker.exists()


# -- types ---------------------------------------------------

@pytest.mark.parametrize('key, value, pattern', [
    ('filter.theta', 'abc', r"filter\.theta must be a number, got 'abc'"),
    ('filter.theta', True, r'filter\.theta must be a number, got True'),
    ('filter.theta', float('nan'), r'filter\.theta must be finite, got nan'),
    ('filter.theta', -0.5, r'filter\.theta=-0\.5 is below its minimum 0'),
    ('model.A', '1.0, 0.01, 0.0, 1.0', r'model\.A must be a list of numbers'),
    ('model.A', [1.0, 'x', 0.0, 1.0], r'model\.A must be a list of numbers'),
    ('model.A', [1.0, float('inf'), 0.0, 1.0], r'model\.A must be a list of finite numbers'),
    ('adaptation.warmup', 1.5, r'adaptation\.warmup must be an integer, got 1\.5'),
    ('adaptation.enabled', 'yes', r"adaptation\.enabled must be a bool, got 'yes'"),
    ('measurements.names', 'position', r"measurements\.names must be a list of strings"),
    ('adaptation.forgetting', 1.5, r'adaptation\.forgetting=1\.5 is above its maximum 1'),
    ('filter.thetta', 1.0, r"unknown estimator parameter 'filter\.thetta' \(value 1\.0\)"),
])
def test_wrong_types_name_parameter_and_value(key, value, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(with_(**{key.replace('.', '__'): value}))


# -- shapes ---------------------------------------------------

@pytest.mark.parametrize('over, pattern', [
    (dict(model__A=[1.0, 0.01, 0.0]), r'model\.A has 3 entries, not N\^2'),
    (dict(model__C=[1.0, 0.0, 0.0]), r'model\.C has 3 entries, not a multiple of 2'),
    (dict(model__C=[1.0, 0.0, 0.0, 1.0]), r'model\.D has 1 entries, not a multiple of 2'),
    (dict(filter__Q=[1.0, 0.0, 0.0]), r'filter\.Q has 3 entries, expected 2x2=4'),
    (dict(filter__P0=[1.0]), r'filter\.P0 has 1 entries, expected 2x2=4'),
    (dict(filter__x0=[0.0, 0.0, 0.0]), r'filter\.x0 has 3 entries, expected N=2'),
    (dict(model__G=[1.0, 0.0, 0.0]), r'model\.G has 3 entries, not a multiple of 2'),
    (dict(measurements__position__fields=['vector.x', 'vector.y']),
     r'give 2 entries of y .*P=1'),
    (dict(measurements__position__fields=['vector.w']),
     r"'/target/position'.*Vector3Stamped.*no field 'w'"),
    (dict(measurements__position__type='sensor_msgs/msg/Imu'),
     r"'/target/position'.*sensor_msgs/Imu.*no field 'vector'"),
    (dict(model__state_names=['a', 'a']), r'model\.state_names must hold 2 distinct names'),
    (dict(control__topic='/u'), r"control\.topic='/u' is set but model\.G is empty"),
])
def test_shape_mismatches(over, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(with_(**over))


def test_unknown_mode():
    with pytest.raises(ConfigError, match=r"filter\.mode must be one of kf, rs, mm, got 'ukf'"):
        load_config(with_(filter__mode='ukf'))
    with pytest.raises(ConfigError, match=r"consistency\.action must be one of .*got 'panic'"):
        load_config(with_(consistency__action='panic'))


# -- definiteness, stability ---------------------------------------------------

@pytest.mark.parametrize('over, pattern', [
    (dict(filter__Q=[1.0, 0.0, 0.0, -0.01]),
     r'filter\.Q must be positive definite, smallest eigenvalue -0\.01'),
    (dict(filter__Q=[1.0, 0.5, 0.0, 1.0]), r'filter\.Q must be symmetric'),
    (dict(filter__P0=[1.0, 2.0, 2.0, 1.0]), r'filter\.P0 must be positive definite'),
    (dict(filter__P0=[0.0, 0.0, 0.0, 0.0]), r'filter\.P0 must be positive definite'),
    (dict(model__D=[0.0]), r"model parameters \(model\.\*\): DD' .* must be positive definite"),
])
def test_non_positive_definite_covariances(over, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(with_(**over))


def test_run_time_change_is_validated_the_same_way():
    p = Pipeline(load_config(with_(filter__theta=1.0)))
    with pytest.raises(ConfigError, match=r'filter\.Q must be positive definite'):
        p.apply({'filter.Q': [1.0, 0.0, 0.0, -1.0]})
    with pytest.raises(ConfigError, match=r"filter\.mode must be one of kf, rs, mm, got 'ukf'"):
        p.apply({'filter.mode': 'ukf'})
    with pytest.raises(ConfigError, match=r'filter\.theta must be a number'):
        p.apply({'filter.theta': 'abc'})
    with pytest.raises(ConfigError, match=r'filter\.x0 cannot change at run time'):
        p.apply({'filter.x0': [1.0, 1.0]})
    assert p.theta == 1.0 and p.mode == 'rs'


def test_unstable_A_is_a_valid_estimator_model():
    """The filters need no stable A (the demo's position is an integrator): an unstable,
    observable plant is accepted and its KF covariance stays bounded."""
    cfg = load_config(with_(model__A=[1.05, 0.01, 0.0, 1.02], filter__mode='kf'))
    assert cfg.model.spectral_radius > 1.0
    p = Pipeline(cfg)
    from types import SimpleNamespace as NS
    for k in range(2000):
        p.on_measurement('/target/position', NS(
            header=NS(stamp=NS(sec=1 + k // 100, nanosec=(k % 100) * 10_000_000)),
            vector=NS(x=0.0)))
    assert np.all(np.isfinite(p.filter.P)) and np.max(np.abs(p.filter.P)) < 1e3


def test_simulator_rejects_an_unbounded_unstable_plant():
    with pytest.raises(ConfigError, match=r'model\.A.*spectral radius'):
        load_simulator_config({'model.A': [1.5], 'model.B': [1.0], 'model.C': [1.0],
                               'model.D': [0.5], 'simulator.steps': 0})


# -- existence at start ---------------------------------------------------

def test_theta_violating_existence_at_start_gives_the_bound():
    model = LinearGaussianModel(A=np.array([[1.0, 0.01], [0.0, 1.0]]),
                                B=np.diag([0.0005, 0.05]), C=np.array([[1.0, 0.0]]), D=[[0.5]])
    bound = existence_bound(model, Q=np.diag([1.0, 0.01]), R0=np.eye(2))
    with pytest.raises(ConfigError, match=rf'filter\.theta=10\.0 violates the existence '
                       rf'condition.*largest admissible θ is {bound:.6g}'):
        load_config(with_(filter__theta=10.0))
    with pytest.raises(ConfigError, match=r'filter\.theta=.*violates'):
        load_config(with_(filter__theta=1.0001 * bound))


# -- the node process ---------------------------------------------------

BAD_FILES = {
    'type': ('    filter.theta: abc\n',
             r"filter\.theta.*'abc'.*expecting type 'DOUBLE'"),
    'mode': ('    filter.mode: ukf\n', r"filter\.mode must be one of kf, rs, mm, got 'ukf'"),
    'shape': ('    filter.Q: [1.0, 0.0, 0.0]\n', r'filter\.Q has 3 entries, expected 2x2=4'),
    'definite': ('    filter.P0: [1.0, 2.0, 2.0, 1.0]\n', r'filter\.P0 must be positive '
                 r'definite'),
    'existence': ('    filter.theta: 10.0\n', r'filter\.theta=10\.0 violates the existence '
                  r'condition.*largest admissible θ is 3\.3'),
    'tag': ('    filter.mode: !!python/object/apply:os.system ["touch MARKER"]\n',
            r'filter\.mode'),
}

MODEL_YAML = ('rs_estimator:\n  ros__parameters:\n    model.dt: 0.01\n'
              '    model.A: [1.0, 0.01, 0.0, 1.0]\n'
              '    model.B: [0.0005, 0.0, 0.0, 0.05]\n    model.C: [1.0, 0.0]\n'
              '    model.D: [0.5]\n    filter.Q: [1.0, 0.0, 0.0, 0.01]\n')


def start_node(path, domain):
    return subprocess.Popen(
        [os.path.join(BIN, 'estimator_node'), '--ros-args', '--params-file', path],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ros_environment(domain))


@pytest.mark.ros
def test_node_exits_non_zero_on_each_bad_params_file(tmp_path, ros_domain):
    marker = tmp_path / 'MARKER'
    procs = {}
    for name, (line, _) in BAD_FILES.items():
        text = MODEL_YAML + line.replace('MARKER', str(marker))
        procs[name] = start_node(write(tmp_path, text, f'{name}.yaml'), ros_domain)
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == 2, (name, proc.returncode, err[-2000:])
            assert 'invalid configuration' in err, (name, err[-2000:])
            import re
            assert re.search(BAD_FILES[name][1], err), (name, err[-2000:])
            assert 'Traceback' not in err, (name, err[-2000:])
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not marker.exists()


@pytest.mark.ros
def test_node_exits_non_zero_on_malformed_yaml(tmp_path, ros_domain):
    path = write(tmp_path, 'rs_estimator:\n  ros__parameters:\n    filter.mode: [rs\n')
    proc = start_node(path, ros_domain)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "Couldn't parse params file" in err and 'params.yaml' in err


@pytest.mark.ros
def test_node_malformed_yaml_is_one_clear_line(tmp_path, ros_domain):
    path = write(tmp_path, 'rs_estimator:\n  ros__parameters:\n    filter.mode: [rs\n')
    proc = start_node(path, ros_domain)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert 'Traceback' not in err and 'params.yaml' in err


# -- safety-relevant parameters: only through the parameter service ---------------------------

SAFETY = ('filter.mode', 'filter.theta', 'filter.Q', 'model.A', 'model.B', 'model.C',
          'model.D', 'model.G', 'consistency.action')
READ_ONLY = ('filter.P0', 'filter.x0', 'gating.enabled', 'gating.probability',
             'consistency.window', 'consistency.probability', 'adaptation.feedback',
             'measurements.names', 'time.jump_threshold')


@pytest.mark.ros
def test_safety_parameters_only_through_the_parameter_service(tmp_path, ros_domain):
    """The node's only services are ~/reset and the standard parameter services; the
    safety-relevant parameters are declared writable (each change validated), every other
    one read-only, so a set of gating.enabled is refused by rclpy itself."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from ros_helpers import NodeProcess, spin_until
    from rs_estimator.config import ESTIMATOR_PARAMS

    path = write(tmp_path, MODEL_YAML + '    filter.theta: 1.0\n')
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    rclpy.init()
    node = rclpy.create_node('param_probe')
    try:
        client = AsyncParameterClient(node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=30.0), proc.output()

        def call(future):
            spin_until(node, future.done, 15.0, what='parameter call')
            return future.result()

        names = list(SAFETY + READ_ONLY)
        desc = {d.name: d for d in call(client.describe_parameters(names)).descriptors}
        for name in SAFETY:
            assert not desc[name].read_only, name
        for name in READ_ONLY:
            assert desc[name].read_only, name
        dynamic = {s.name for s in ESTIMATOR_PARAMS if s.dynamic}
        assert dynamic == set(SAFETY)
        res = call(client.set_parameters([Parameter('gating.enabled', value=True)]))
        assert not res.results[0].successful
        res = call(client.set_parameters([Parameter('filter.theta', value=0.5)]))
        assert res.results[0].successful, res
        res = call(client.set_parameters([Parameter('filter.theta', value='abc')]))
        assert not res.results[0].successful
        assert call(client.get_parameters(['filter.theta'])).values[0].double_value == 0.5
        services = dict(node.get_service_names_and_types_by_node('rs_estimator', '/'))
        own = {s for s in services if not s.startswith('/rs_estimator/') or not any(
            s.endswith(p) for p in ('describe_parameters', 'get_parameters',
                                    'get_parameter_types', 'list_parameters', 'set_parameters',
                                    'set_parameters_atomically', 'get_type_description'))}
        assert own == {'/rs_estimator/reset'}, services
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.stop()


# -- strict parameters: what rclpy would ignore ------------------------------------------------

DEFAULT_YAML = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            'config', 'default.yaml')
SIM_YAML = ('gauss_markov_simulator:\n  ros__parameters:\n    model.A: [0.9]\n'
            '    simulator.rat: 50.0\n')

# (executable, ros args, an extra line in the estimator section or None, stderr pattern)
STRICT_CASES = {
    'typo': ('estimator_node', [], '    filter.thetta: 2.0\n',
             r"unknown estimator parameter 'filter\.thetta' \(value 2\.0\); did you mean "
             r'filter\.theta\?'),
    'case': ('estimator_node', [], '    filter.q: [1.0, 0.0, 0.0, 1.0]\n',
             r"unknown estimator parameter 'filter\.q'.*did you mean filter\.Q\?"),
    'sensor': ('estimator_node', [], '    measurements.names: [position]\n'
               '    measurements.positon.topic: /a\n',
               r"'measurements\.positon\.topic'.*did you mean measurements\.position\.topic\?"),
    'cli_typo': ('estimator_node', ['-p', 'filter.tehta:=0.5'], '',
                 r"unknown estimator parameter 'filter\.tehta' \(value 0\.5\); did you mean "
                 r'filter\.theta\?'),
    'sim_typo': ('simulator_node', [], None,
                 r"unknown simulator parameter 'simulator\.rat' \(value 50\.0\); did you "
                 r'mean simulator\.rate\?'),
    'empty': ('estimator_node', [], 'EMPTY', r'empty\.yaml is empty'),
    'sim_empty': ('simulator_node', [], 'EMPTY', r'empty\.yaml is empty'),
    'remapped': ('estimator_node', ['-r', '__node:=other'], 'DEFAULT',
                 r"no params file has a section for node '/other' \(or /\*\*\); sections in "
                 r'.*default\.yaml: gauss_markov_simulator, rs_estimator'),
    'namespaced': ('simulator_node', ['-r', '__ns:=/robot'], 'DEFAULT',
                   r"no params file has a section for node '/robot/gauss_markov_simulator'"),
    'no_file': ('estimator_node', [], 'NONE', r'no params file .*--defaults'),
    'sim_no_file': ('simulator_node', [], 'NONE', r'no params file .*--defaults'),
}


@pytest.mark.ros
def test_unknown_names_and_missing_sections_stop_both_nodes(tmp_path, ros_domain):
    """What rclpy silently ignores (an override of an undeclared parameter, a params file
    with no section for the node's name after remapping, an empty file, no file at all) makes
    estimator_node and simulator_node exit 2 with one line naming it; before the strict
    check each of these started on built-in defaults (θ = 0, /measurement) with rc 0."""
    import re
    procs = {}
    for name, (exe, ros_args, line, _) in STRICT_CASES.items():
        if line == 'EMPTY':
            files = [write(tmp_path, '', 'empty.yaml')]
        elif line == 'DEFAULT':
            files = [DEFAULT_YAML]
        elif line == 'NONE':
            files = []
        elif line is None:
            files = [write(tmp_path, SIM_YAML, f'{name}.yaml')]
        else:
            files = [write(tmp_path, MODEL_YAML + line, f'{name}.yaml')]
        cmd = [os.path.join(BIN, exe), '--ros-args', *ros_args]
        for f in files:
            cmd += ['--params-file', f]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True, env=ros_environment(ros_domain))
    try:
        for name, proc in procs.items():
            try:
                out, err = proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
            assert proc.returncode == 2, (name, proc.returncode, out[-2000:], err[-2000:])
            assert re.search(STRICT_CASES[name][3], err), (name, err[-2000:])
            assert 'Traceback' not in err and len(err.strip().splitlines()) == 1, err
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.ros
def test_defaults_flag_and_wildcard_sections_start_the_nodes(tmp_path, ros_domain):
    """``--defaults`` runs on the built-in defaults and says so; a ``/**/rs_estimator``
    section applies in any namespace (rcl's matching) and the node starts there."""
    from ros_helpers import NodeProcess
    wild = write(tmp_path, MODEL_YAML.replace('rs_estimator:', '/**/rs_estimator:'),
                 'wild.yaml')
    # model.dt has no default (the estimator requires it): given by -p
    procs = [NodeProcess('estimator_node', ros_domain, ['-p', 'filter.theta:=0.1',
                                                        '-p', 'model.dt:=0.01'],
                         args=['--defaults']),
             NodeProcess('simulator_node', ros_domain, [], args=['--defaults']),
             NodeProcess('estimator_node', ros_domain, ['-r', '__ns:=/robot',
                                                        '--params-file', wild])]
    import time
    try:
        deadline = time.monotonic() + 60.0
        while not all(('filter, N=' in p.output() or 'plant N=' in p.output())
                      for p in procs):
            assert all(p.proc.poll() is None for p in procs), [p.output() for p in procs]
            assert time.monotonic() < deadline, [p.output() for p in procs]
            time.sleep(0.1)
    finally:
        codes = [p.stop() for p in procs]
    assert codes == [0, 0, 0], [p.output() for p in procs]
    assert 'running on the built-in defaults (--defaults) except filter.theta' in \
        procs[0].output()
    assert 'θ=0.1' in procs[0].output()
    assert 'running on the built-in defaults (--defaults)' in procs[1].output()
    assert 'N=2' in procs[2].output() and '[robot.rs_estimator]' in procs[2].output()


@pytest.mark.ros
def test_locked_tuning_refuses_every_run_time_change(tmp_path, ros_domain):
    """With tuning.locked: true, a parameter client in another process cannot change θ, the
    mode, the model, Q, the consistency action or use_sim_time, nor unlock: each set is
    refused with the reason, nothing changes, and /diagnostics counts the refusals. Without
    the lock (test above) the same set of filter.theta succeeds."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from ros_helpers import NodeProcess, spin_until

    path = write(tmp_path, MODEL_YAML + '    filter.theta: 1.0\n    tuning.locked: true\n'
                 '    diagnostics.period: 0.1\n')
    proc = NodeProcess('estimator_node', ros_domain, ['--params-file', path])
    rclpy.init()
    node = rclpy.create_node('lock_probe')
    diags = []
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.extend(
        {kv.key: kv.value for kv in st.values} for st in m.status), 10)
    try:
        client = AsyncParameterClient(node, 'rs_estimator')
        assert client.wait_for_services(timeout_sec=30.0), proc.output()

        def call(future):
            spin_until(node, future.done, 15.0, what='parameter call')
            return future.result()

        desc = call(client.describe_parameters(['tuning.locked'])).descriptors[0]
        assert desc.read_only
        attempts = [Parameter('filter.theta', value=0.5), Parameter('filter.mode', value='kf'),
                    Parameter('model.A', value=[1.0, 0.02, 0.0, 1.0]),
                    Parameter('filter.Q', value=[2.0, 0.0, 0.0, 0.02]),
                    Parameter('consistency.action', value='reset'),
                    Parameter('use_sim_time', value=True)]
        for p in attempts:
            res = call(client.set_parameters([p])).results[0]
            assert not res.successful, p.name
            assert res.reason.startswith('tuning.locked is true: run-time changes are refused '
                                         f'({p.name})'), res.reason
        both = call(client.set_parameters_atomically(attempts[:2])).result
        assert not both.successful and 'tuning.locked is true' in both.reason
        res = call(client.set_parameters([Parameter('tuning.locked', value=False)])).results[0]
        assert not res.successful and 'read-only' in res.reason
        values = call(client.get_parameters(['filter.theta', 'filter.mode', 'use_sim_time',
                                             'tuning.locked'])).values
        assert [values[0].double_value, values[1].string_value, values[2].bool_value,
                values[3].bool_value] == [1.0, 'rs', False, True]
        spin_until(node, lambda: diags and diags[-1].get('refused_locked') == '7', 15.0,
                   what='refused_locked = 7 in /diagnostics')
        assert diags[-1]['tuning_locked'] == 'true'
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        code = proc.stop()
    assert code == 0, proc.output()
    assert 'tuning.locked is true (1 refused so far)' in proc.output()
