"""Launch the simulator and the estimator on a config (ROS 2 installs with launch_ros).

    ros2 launch rs_estimator estimator.launch.py                       # the default demo
    ros2 launch rs_estimator estimator.launch.py config:=/path/to.yaml simulator:=false
    ros2 launch rs_estimator estimator.launch.py use_sim_time:=true    # bag replay with /clock
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory('rs_estimator'), 'config',
                                  'default.yaml')
    config = LaunchConfiguration('config')
    use_sim_time = LaunchConfiguration('use_sim_time')
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value=default_config,
                              description='ros__parameters YAML for both nodes'),
        DeclareLaunchArgument('simulator', default_value='true',
                              description='also start the Gauss-Markov simulator'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (bag replay)'),
        Node(package='rs_estimator', executable='simulator_node',
             name='gauss_markov_simulator', output='screen',
             parameters=[config], condition=IfCondition(LaunchConfiguration('simulator'))),
        Node(package='rs_estimator', executable='estimator_node', name='rs_estimator',
             output='screen', parameters=[config, {'use_sim_time': use_sim_time}]),
    ])
