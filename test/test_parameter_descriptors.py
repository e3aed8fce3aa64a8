"""The parameters as rqt_reconfigure (or any parameter GUI) sees them: descriptors read back
over the parameter services of running nodes, from this process, with plain rclpy.

rqt_reconfigure (ROS 2) builds a slider from ``floating_point_range[0]`` / ``integer_range[0]``
and fails on a number without a range; a finite double range maps linearly onto 100 slider
steps, an open end maps atan(value). It has no menu for strings (rcl has no enum), so a
choice list is carried in ``additional_constraints`` and the description, and the node
rejects anything else. Arrays get no editor there (``ros2 param set`` sets them).
"""

import math

import pytest
import yaml

from rs_estimator.config import ESTIMATOR_PARAMS, SIMULATOR_PARAMS, measurement_params

pytestmark = pytest.mark.ros

LIVE = ('filter.theta', 'filter.mode', 'filter.Q', 'consistency.action')
CONFIG = {
    'model.dt': 0.01, 'model.A': [1.0, 0.01, 0.0, 1.0], 'model.B': [0.0005, 0.0, 0.0, 0.05],
    'model.C': [1.0, 0.0], 'model.D': [0.5], 'model.state_names': ['position', 'velocity'],
    'filter.theta': 2.0, 'filter.Q': [1.0, 0.0, 0.0, 0.01],
    'measurements.names': ['position'],
    'measurements.position.topic': '/desc/position',
    'output.frame.position': [0], 'output.frame.velocity': [1],
}


def slider_values(rng):
    """The values rqt_reconfigure's DoubleEditor offers on its slider for one range."""
    lo, hi = rng.from_value, rng.to_value
    if math.isfinite(lo) and math.isfinite(hi):
        func, ifunc = (lambda v: v), (lambda v: v)
    else:
        func, ifunc = math.atan, math.tan
    scale = 100.0 / (func(hi) - func(lo))
    first, last = int(round(func(lo) * scale)), int(round(func(hi) * scale))
    return [ifunc(p / scale) for p in range(first, last + 1)]


def _describe(node, target, procs):
    from rclpy.parameter_client import AsyncParameterClient
    from ros_helpers import spin_until

    client = AsyncParameterClient(node, target)
    assert client.wait_for_services(timeout_sec=30.0), [p.output() for p in procs]

    def call(future):
        spin_until(node, future.done, 15.0, what='parameter call')
        return future.result()
    names = list(call(client.list_parameters([], 0)).result.names)
    return {d.name: d for d in call(client.describe_parameters(names)).descriptors}


def _check(spec, d):
    from rcl_interfaces.msg import ParameterType

    kinds = {'double': ParameterType.PARAMETER_DOUBLE,
             'integer': ParameterType.PARAMETER_INTEGER,
             'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
             'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY,
             'integer_array': ParameterType.PARAMETER_INTEGER_ARRAY,
             'string_array': ParameterType.PARAMETER_STRING_ARRAY}
    assert d.type == kinds[spec.kind], spec.name
    assert d.read_only == (not spec.dynamic), spec.name
    assert d.description.startswith(spec.description), spec.name
    if spec.kind == 'double':
        # exactly one range (the GUI reads [0]), equal to the table's bounds
        assert len(d.floating_point_range) == 1 and not d.integer_range, spec.name
        r = d.floating_point_range[0]
        assert (r.from_value, r.to_value) == (spec.min, spec.max), spec.name
    elif spec.kind == 'integer':
        assert len(d.integer_range) == 1 and not d.floating_point_range, spec.name
        r = d.integer_range[0]
        assert (r.from_value, r.to_value) == (spec.min, spec.max), spec.name
    else:
        assert not d.floating_point_range and not d.integer_range, spec.name
    if spec.choices:
        assert d.additional_constraints == 'one of: ' + ', '.join(spec.choices), spec.name
        assert all(c in d.description for c in spec.choices), spec.name


def test_descriptors_read_back_over_the_parameter_service(ros_domain, tmp_path):
    import rclpy

    from ros_helpers import NodeProcess

    class NoAliases(yaml.SafeDumper):
        def ignore_aliases(self, data):
            return True
    path = tmp_path / 'desc.yaml'
    path.write_text(yaml.dump({
        'rs_estimator': {'ros__parameters': CONFIG},
        'gauss_markov_simulator': {'ros__parameters': {
            k: v for k, v in CONFIG.items() if k.startswith('model.')}}}, Dumper=NoAliases))
    est = NodeProcess('estimator_node', ros_domain, ['--params-file', str(path)])
    sim = NodeProcess('simulator_node', ros_domain, ['--params-file', str(path)])
    procs = [est, sim]
    rclpy.init()
    node = rclpy.create_node('descriptor_probe')
    try:
        desc = _describe(node, 'rs_estimator', procs)
        specs = list(ESTIMATOR_PARAMS) + list(measurement_params('position'))
        for spec in specs:
            _check(spec, desc[spec.name])
        assert set(desc) == {s.name for s in specs} | {'use_sim_time',
                                                       'start_type_description_service'}
        # Every live tunable is writable and has a range (a slider) or a choice list.
        for name in LIVE:
            d = desc[name]
            assert not d.read_only, name
        assert desc['filter.mode'].additional_constraints == 'one of: kf, rs, mm'
        assert desc['consistency.action'].additional_constraints == \
            'one of: none, fallback_kf, reset'
        # θ's slider is usable at the scale of real θ (the default config's bound is 3.35):
        # an open upper end gives the atan slider; [0, 1e12] would give none below 1e10.
        theta = desc['filter.theta'].floating_point_range[0]
        assert theta.from_value == 0.0 and theta.to_value == math.inf
        offered = slider_values(theta)
        assert sum(0.0 < v < 3.35 for v in offered) >= 50
        assert desc['adaptation.forgetting'].read_only      # not live: fixed at start
        # the open end is the GUI's 'Set to Maximum': the node refuses it, θ unchanged
        from rclpy.parameter import Parameter
        from rclpy.parameter_client import AsyncParameterClient
        from ros_helpers import spin_until
        client = AsyncParameterClient(node, 'rs_estimator')
        future = client.set_parameters([Parameter('filter.theta', value=math.inf)])
        spin_until(node, future.done, 15.0, what='set filter.theta')
        assert not future.result().results[0].successful
        future = client.get_parameters(['filter.theta'])
        spin_until(node, future.done, 15.0, what='get filter.theta')
        assert future.result().values[0].double_value == 2.0
        sim_desc = _describe(node, 'gauss_markov_simulator', procs)
        for spec in SIMULATOR_PARAMS:
            _check(spec, sim_desc[spec.name])
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.stop()
