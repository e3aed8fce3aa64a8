"""Configuration: YAML sections and flat ROS parameters give one validated tree; every invalid
value raises ConfigError naming the parameter and the value."""

import glob
import os

import numpy as np
import pytest

from rs_estimator.config import (ConfigError, ESTIMATOR_PARAMS, SIMULATOR_PARAMS,
                                 load_config, load_simulator_config, read_parameters)
from rs_estimator.filters import existence_bound
from rs_estimator.model import LinearGaussianModel

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

BASE = {
    'model.dt': 0.01, 'model.A': [1.0, 0.1, 0.0, 1.0], 'model.B': [0.1, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0], 'model.D': [0.5],
    'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'],
}


def test_shipped_configs_load_for_both_nodes():
    names = ('default.yaml', 'example1.yaml', 'example2.yaml', 'damage.yaml', 'mm.yaml')
    paths = sorted(glob.glob(os.path.join(REPO, 'config', '*.yaml')))
    assert {os.path.basename(p) for p in paths} >= set(names)
    for path in (os.path.join(REPO, 'config', n) for n in names):
        cfg = load_config(path)
        sim = load_simulator_config(path)
        assert cfg.model.n_outputs == sim.model.n_outputs
        # the estimator's sensors are the simulator's (its sensors, else its measurement)
        assert [m.topic for m in cfg.measurements] == \
            ([s.topic for s in sim.sensors] or [sim.measurement.topic]), path


def test_example_configs_hold_the_papers_numbers():
    e1 = load_config(os.path.join(REPO, 'config', 'example1.yaml'))
    assert (e1.model.A[0, 0], e1.model.D[0, 0], e1.filter.theta) == (0.9, 1.2, 0.5)
    s1 = load_simulator_config(os.path.join(REPO, 'config', 'example1.yaml'))
    assert s1.model == LinearGaussianModel(A=1.0, B=1.0, C=1.0, D=1.0)
    e2 = load_config(os.path.join(REPO, 'config', 'example2.yaml'))
    assert (e2.model.A[0, 0], e2.model.C[0, 0], e2.filter.theta) == (0.6, 0.6, 35.0)
    dmg = load_simulator_config(os.path.join(REPO, 'config', 'damage.yaml'))
    assert dmg.schedule.model_at(999).A[0, 0] == 0.95 and dmg.schedule.model_at(1000).A[0, 0] \
        == 0.7


def test_yaml_sections_and_flat_parameters_give_the_same_config(tmp_path):
    path = tmp_path / 'c.yaml'
    path.write_text('''
/**:
  ros__parameters:
    filter.mode: kf
    model:
      A: [1.0, 0.1, 0.0, 1.0]
      dt: 0.01
rs_estimator:
  ros__parameters:
    model:
      B: [0.1, 0.0, 0.0, 0.1]
      C: [1.0, 0.0]
      D: [0.5]
    filter.mode: rs
    measurements:
      names: [pos]
      pos: {topic: /pos, type: geometry_msgs/msg/Vector3Stamped, fields: [vector.x]}
other_node:
  ros__parameters: {filter.mode: bogus}
''')
    from_yaml = load_config(str(path))
    from_flat = load_config(dict(BASE, **{'filter.mode': 'rs'}))
    assert from_yaml.model == from_flat.model
    assert from_yaml.filter.mode == 'rs'        # the node's own section wins over /**
    assert from_yaml.measurements == from_flat.measurements
    assert read_parameters(str(path), 'other_node')['filter.mode'] == 'bogus'


def test_defaults_shapes_and_rows():
    cfg = load_config(dict(BASE, **{
        'measurements.names': ['pos', 'imu'],
        'measurements.imu.topic': '/imu', 'measurements.imu.type': 'sensor_msgs/msg/Imu',
        'measurements.imu.fields': ['linear_acceleration.x'],
        'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.0, 0.0, 0.2]}))
    assert [m.rows for m in cfg.measurements] == [(0, 1), (1, 2)]
    np.testing.assert_array_equal(cfg.filter.Q, np.eye(2))
    np.testing.assert_array_equal(cfg.filter.P0, np.eye(2))
    np.testing.assert_array_equal(cfg.filter.x0, np.zeros(2))
    assert cfg.state_names == ('x0', 'x1') and cfg.time.dt == 0.01
    assert cfg.model.G is None and not cfg.control.enabled
    # n_states given explicitly, B with one noise input (N x 1), an unbounded array sensor.
    cfg = load_config(dict(BASE, **{
        'model.n_states': 2, 'model.B': [0.005, 0.1], 'model.C': [1.0, 0.0, 0.0, 1.0],
        'model.D': [0.5, 0.0, 0.0, 0.5], 'measurements.pos.type': 'std_msgs/Float64MultiArray',
        'measurements.pos.fields': ['data']}))
    assert cfg.model.B.shape == (2, 1) and cfg.measurements[0].rows == (0, 2)


@pytest.mark.parametrize('change, fragment', [
    ({'model.A': [1.0, 0.1, 0.0]}, 'model.A has 3 entries'),
    ({'model.C': [1.0, 0.0, 0.0]}, 'model.C has 3 entries'),
    ({'model.C': [1.0, 0.0, 0.0, 1.0], 'model.D': [0.5, 0.1, 0.2]},
     'model.D has 3 entries, not a multiple of 2'),
    ({'model.D': [0.0]}, 'positive definite'),
    ({'filter.mode': 'ukf'}, "filter.mode must be one of kf, rs, mm, got 'ukf'"),
    ({'filter.theta': -1.0}, 'filter.theta=-1.0 is below its minimum'),
    ({'filter.theta': 'big'}, "filter.theta must be a number, got 'big'"),
    ({'filter.theta': True}, 'filter.theta must be a number'),
    ({'filter.Q': [1.0, 0.0, 0.0, -1.0]}, 'filter.Q must be positive definite'),
    ({'filter.x0': [1.0]}, 'filter.x0 has 1 entries'),
    ({'measurements.pos.fields': ['vector.w']}, "has no field 'w'"),
    ({'measurements.pos.fields': ['vector.x', 'vector.y']}, 'P=1'),
    ({'measurements.pos.type': 'geometry_msgs/msg/PointStamped'}, "no field 'vector'"),
    ({'step.primary': 'imu'}, "unknown estimator parameter 'step.primary'"),
    ({'model.dt': -0.01}, 'model.dt=-0.01 is below its minimum'),
    ({'control.topic': '/u'}, 'model.G is empty'),
    ({'filtr.mode': 'kf'}, "unknown estimator parameter 'filtr.mode'"),
    ({'adaptation.forgetting': 0.0}, 'adaptation.forgetting=0.0 is below its minimum'),
])
def test_invalid_values_name_the_parameter(change, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(dict(BASE, **change))
    assert fragment in str(info.value)


def test_theta_violating_existence_is_rejected_with_the_bound():
    model = load_config(BASE).model
    bound = existence_bound(model, np.eye(2), np.eye(2))
    assert 0 < bound < np.inf
    cfg = load_config(dict(BASE, **{'filter.theta': 0.9 * bound}))
    assert cfg.filter.theta == 0.9 * bound
    with pytest.raises(ConfigError) as info:
        load_config(dict(BASE, **{'filter.theta': 1.1 * bound}))
    text = str(info.value)
    assert 'filter.theta' in text and f'{bound:.6g}' in text and 'Theorem 1' in text


def test_yaml_is_never_evaluated(tmp_path):
    path = tmp_path / 'evil.yaml'
    path.write_text('rs_estimator:\n  ros__parameters:\n    filter.mode: !!python/object/apply:'
                    'os.system ["echo pwned"]\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_config(str(path))


def test_missing_section_and_file():
    with pytest.raises(ConfigError, match="no section for node '/rs_estimator'"):
        load_config({'someone_else': {'ros__parameters': {}}})
    with pytest.raises(ConfigError, match='cannot read config'):
        load_config('/nonexistent/config.yaml')


def test_simulator_config_schedule_control_and_errors():
    params = {'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.0],
              'model.G': [1.0], 'simulator.control.profile': 'square',
              'simulator.control.amplitude': 2.0, 'simulator.control.period': 1.0,
              'simulator.rate': 10.0, 'simulator.damage.step': 5,
              'simulator.damage.A': [0.5]}
    cfg = load_simulator_config(params)
    assert [cfg.schedule.model_at(k).A[0, 0] for k in (4, 5)] == [0.9, 0.5]
    assert [float(cfg.control_at(k)[0]) for k in (0, 2, 6, 9)] == [2.0, 2.0, -2.0, -2.0]
    with pytest.raises(ConfigError, match='simulator.damage.step=5'):
        load_simulator_config(dict(params, **{'simulator.damage.A': []}))
    with pytest.raises(ConfigError, match='P=1 outputs'):
        load_simulator_config(dict(params, **{'simulator.measurement.fields':
                                              ['vector.x', 'vector.y']}))


def test_parameter_tables_are_well_formed():
    for spec in ESTIMATOR_PARAMS + SIMULATOR_PARAMS:
        assert spec.description and spec.kind in (
            'double', 'integer', 'bool', 'string', 'double_array', 'integer_array',
            'string_array')
        if spec.choices:
            assert spec.default in spec.choices, spec.name
        if spec.min is not None and spec.kind in ('double', 'integer'):
            assert spec.min <= spec.default <= spec.max, spec.name


# -- strictness: sections as rcl matches them, unknown names, one loader for every tool -------

SECTION_KEYS = ('rs_estimator', '/rs_estimator', '/**', '/**/rs_estimator', '/robot/*',
                '/robot/rs_estimator', '/*/rs_estimator', 'other', '/robot/**')
NODE_NAMES = (('rs_estimator', '/'), ('rs_estimator', '/robot'), ('other', '/'),
              ('rs_estimator', '/a/b'))


@pytest.mark.ros
@pytest.mark.parametrize('key', SECTION_KEYS)
def test_section_matching_is_rcls(tmp_path, key, ros_domain):
    """config.section_matches against rcl itself: a node created with the params file,
    automatically declaring its overrides, has the section's value exactly when it
    matches."""
    import rclpy
    from rclpy.context import Context
    from rs_estimator.config import section_matches
    path = tmp_path / 'sections.yaml'
    path.write_text(f'"{key}":\n  ros__parameters:\n    marker: 1\n')
    for name, ns in NODE_NAMES:
        context = Context()
        rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context)
        try:
            node = rclpy.create_node(name, namespace=ns, context=context,
                                     automatically_declare_parameters_from_overrides=True)
            applied = node.has_parameter('marker')
            node.destroy_node()
        finally:
            rclpy.shutdown(context=context)
        fq = ns.rstrip('/') + '/' + name
        assert section_matches(key, fq) == applied, (key, fq, applied)


def test_unknown_names_get_the_closest_valid_one():
    cases = {'filter.thetta': 'filter.theta', 'filter.q': 'filter.Q',
             'adaptation.forgeting': 'adaptation.forgetting',
             'measurements.pos.topik': 'measurements.pos.topic'}
    for key, hint in cases.items():
        with pytest.raises(ConfigError, match=rf"unknown estimator parameter '{key}' "
                                              rf'\(value 1\); did you mean {hint}\?'):
            load_config(dict(BASE, **{key: 1}))
    with pytest.raises(ConfigError, match=r"'simulator\.rat' .*did you mean simulator\.rate\?"):
        load_simulator_config({'model.A': [0.9], 'simulator.rat': 1})
    with pytest.raises(ConfigError, match=r"unknown estimator parameter 'zzz' \(value 1\)$"):
        load_config(dict(BASE, zzz=1))


def test_empty_file_and_files_without_the_nodes_section(tmp_path):
    from rs_estimator.config import read_params_files
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    with pytest.raises(ConfigError, match=r'empty\.yaml is empty'):
        load_config(str(empty))
    sim_only = tmp_path / 'sim.yaml'
    sim_only.write_text('gauss_markov_simulator:\n  ros__parameters:\n    simulator.rate: 5.0\n'
                        'rs_est_b:\n  ros__parameters:\n    filter.theta: 0.1\n')
    with pytest.raises(ConfigError, match=r"no section for node '/rs_estimator' \(or /\*\*\); "
                                          r'sections: gauss_markov_simulator, rs_est_b$'):
        load_config(str(sim_only))
    est = tmp_path / 'est.yaml'
    est.write_text('rs_estimator:\n  ros__parameters:\n    filter.theta: 0.2\n'
                   '/**:\n  ros__parameters:\n    filter.mode: kf\n    filter.theta: 0.3\n')
    # Several files as the node gets them: one may be for other nodes; later files win; the
    # node's own section wins over /** in a file.
    assert read_params_files([str(sim_only), str(est)], '/rs_estimator') == {
        'filter.mode': 'kf', 'filter.theta': 0.2}
    root = tmp_path / 'root.yaml'
    root.write_text('rs_estimator:\n  ros__parameters:\n    filter.theta: 0.2\n')
    # A section without a leading '/' is /rs_estimator for rcl: not the namespaced node's.
    with pytest.raises(ConfigError, match=r"no params file has a section for node "
                                          r"'/robot/rs_estimator'.*sim\.yaml: "
                                          r'gauss_markov_simulator, rs_est_b; .*root\.yaml: '
                                          r'rs_estimator$'):
        read_params_files([str(sim_only), str(root)], '/robot/rs_estimator')


def test_one_loader_rejects_the_same_file_in_every_tool(tmp_path):
    """rs-demo, rs-bag replay and rs-tune (its output) reject a typo as the node does."""
    import subprocess
    import sys
    import yaml
    from rs_estimator import tune
    typo = tmp_path / 'typo.yaml'
    text = open(os.path.join(REPO, 'config', 'default.yaml')).read()
    doc = yaml.safe_load(text)
    doc['rs_estimator']['ros__parameters']['filter.thetta'] = 2.0
    typo.write_text(yaml.safe_dump(doc))
    bindir = os.path.dirname(sys.executable)
    bag = os.path.join(REPO, 'bags', 'example1')
    for cmd in ([os.path.join(bindir, 'rs-demo'), '--config', str(typo), '--duration', '1'],
                [os.path.join(bindir, 'rs-bag'), 'replay', bag, '--config', str(typo)]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (cmd, r.stdout, r.stderr)
        assert "unknown estimator parameter 'filter.thetta' (value 2.0); did you mean " \
            'filter.theta?' in r.stderr, r.stderr
        assert 'Traceback' not in r.stderr
    params = tune.node_parameters(tune.load_problem(os.path.join(
        REPO, 'config', 'tune_example1.yaml')), 0.5)
    assert load_config(params).filter.theta == 0.5
