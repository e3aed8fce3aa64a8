"""Launch the simulator and the estimator on a config (ROS 2 installs with launch_ros).

    ros2 launch rs_estimator estimator.launch.py                       # the default demo
    ros2 launch rs_estimator estimator.launch.py params_file:=/path/to.yaml simulator:=false
    ros2 launch rs_estimator estimator.launch.py use_sim_time:=true    # the simulator's /clock
    ros2 launch rs_estimator estimator.launch.py lifecycle:=true namespace:=robot1

Arguments: ``params_file`` (``config`` is an alias kept for old command lines), ``simulator``,
``use_sim_time`` (the estimator follows /clock; the simulator, when started, publishes it),
``lifecycle`` (the estimator as a managed node, configured and activated at start by
``--autostart`` unless ``autostart:=false``), ``namespace`` (both nodes; the params file's
sections are rewritten to ``/**/<node>`` so that rcl still applies them in the namespace),
``tuning_locked`` (docs/SECURITY.md). Every combination makes a graph in which the estimator
publishes ~/state and /diagnostics (test/test_package.py runs each one's command lines).
"""

import os
import tempfile

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

SIMULATOR = 'gauss_markov_simulator'
ESTIMATOR = 'rs_estimator'
ARGUMENTS = (
    ('params_file', None, 'ros__parameters YAML for both nodes (default: config/default.yaml)'),
    ('config', '', 'alias of params_file'),
    ('simulator', 'true', 'also start the Gauss-Markov simulator'),
    ('use_sim_time', 'false', 'the estimator follows /clock; the simulator publishes it'),
    ('lifecycle', 'false', 'start the estimator as a managed (lifecycle) node'),
    ('autostart', 'true', 'with lifecycle: configure and activate at start'),
    ('namespace', '', 'namespace of both nodes'),
    ('tuning_locked', 'false', 'refuse run-time parameter changes (tuning.locked)'),
)


def _true(text: str) -> bool:
    value = str(text).strip().lower()
    if value not in ('true', 'false', '1', '0', 'yes', 'no'):
        raise ValueError(f'expected true or false, got {text!r}')
    return value in ('true', '1', 'yes')


def namespaced_params_file(path: str, out_dir: str) -> str:
    """A copy of ``path`` whose root-relative sections (``rs_estimator:``, which rcl reads as
    ``/rs_estimator``) apply in any namespace (``/**/rs_estimator:``)."""
    with open(path, encoding='utf-8') as f:
        doc = yaml.safe_load(f) or {}
    out = {(k if str(k).startswith('/') else f'/**/{k}'): v for k, v in doc.items()}
    target = os.path.join(out_dir, 'namespaced_' + os.path.basename(path))
    with open(target, 'w', encoding='utf-8') as f:
        yaml.safe_dump(out, f)
    return target


def node_actions(values: dict) -> list:
    """The Node actions for resolved launch argument values (strings, as launch gives them)."""
    params_file = values.get('config') or values['params_file']
    namespace = values['namespace'].strip('/')
    if namespace:
        params_file = namespaced_params_file(params_file, tempfile.mkdtemp(prefix='rs-launch-'))
    sim_time = _true(values['use_sim_time'])
    lifecycle = _true(values['lifecycle'])
    actions = []
    if _true(values['simulator']):
        actions.append(Node(
            package='rs_estimator', executable='simulator_node', name=SIMULATOR,
            namespace=namespace, output='screen',
            parameters=[params_file, {'simulator.publish_clock': sim_time}]))
    arguments = (['--lifecycle'] + (['--autostart'] if _true(values['autostart']) else [])
                 if lifecycle else [])
    actions.append(Node(
        package='rs_estimator', executable='estimator_node', name=ESTIMATOR,
        namespace=namespace, output='screen', arguments=arguments,
        parameters=[params_file, {'use_sim_time': sim_time,
                                  'tuning.locked': _true(values['tuning_locked'])}]))
    return actions


def _resolve(context):
    return node_actions({name: LaunchConfiguration(name).perform(context)
                         for name, _, _ in ARGUMENTS})


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory('rs_estimator'), 'config',
                                  'default.yaml')
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default_config if default is None
                               else default, description=text)
         for name, default, text in ARGUMENTS]
        + [OpaqueFunction(function=_resolve)])
