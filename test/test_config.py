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
    'model.A': [1.0, 0.1, 0.0, 1.0], 'model.B': [0.1, 0.0, 0.0, 0.1],
    'model.C': [1.0, 0.0], 'model.D': [0.5],
    'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
    'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
    'measurements.pos.fields': ['vector.x'],
}


def test_shipped_configs_load_for_both_nodes():
    names = ('default.yaml', 'example1.yaml', 'example2.yaml', 'damage.yaml')
    paths = sorted(glob.glob(os.path.join(REPO, 'config', '*.yaml')))
    assert {os.path.basename(p) for p in paths} >= set(names)
    for path in (os.path.join(REPO, 'config', n) for n in names):
        cfg = load_config(path)
        sim = load_simulator_config(path)
        assert cfg.model.n_outputs == sim.model.n_outputs
        assert cfg.primary.topic == sim.measurement.topic, path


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
    assert cfg.state_names == ('x0', 'x1') and cfg.step.primary == 'pos'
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
    ({'filter.mode': 'ukf'}, "filter.mode must be one of kf, rs, got 'ukf'"),
    ({'filter.theta': -1.0}, 'filter.theta=-1.0 is below its minimum'),
    ({'filter.theta': 'big'}, "filter.theta must be a number, got 'big'"),
    ({'filter.theta': True}, 'filter.theta must be a number'),
    ({'filter.Q': [1.0, 0.0, 0.0, -1.0]}, 'filter.Q must be positive definite'),
    ({'filter.x0': [1.0]}, 'filter.x0 has 1 entries'),
    ({'measurements.pos.fields': ['vector.w']}, "has no field 'w'"),
    ({'measurements.pos.fields': ['vector.x', 'vector.y']}, 'P=1'),
    ({'measurements.pos.type': 'geometry_msgs/msg/PointStamped'}, "no field 'vector'"),
    ({'step.primary': 'imu'}, "step.primary='imu'"),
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
    with pytest.raises(ConfigError, match="no section for node 'rs_estimator'"):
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
