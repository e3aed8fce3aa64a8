"""ament_python package rs_estimator: builds with colcon on a ROS install, pip elsewhere."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'rs_estimator'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=['rs_estimator', 'rs_estimator.*', 'msg_adapters',
                                    'msg_adapters.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
        ('share/' + package_name + '/layouts', glob('layouts/*')),
    ],
    install_requires=['setuptools', 'numpy', 'pyyaml'],
    extras_require={'plot': ['matplotlib'], 'bag': ['mcap', 'mcap-ros2-support'],
                    'dask': ['dask[distributed]>=2024.1']},
    zip_safe=True,
    maintainer='rs_estimator developers',
    maintainer_email='rs-estimator@example.com',
    description='Risk-sensitive filtering and parameter estimation for ROS 2 (DSTO-TR-0764).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'rs-experiment = rs_estimator.experiments:main',
            'rs-tune = rs_estimator.tune:main',
            'rs-bag = rs_estimator.bag.cli:main',
            # nodes.entry records stop signals before rclpy is imported (clean early stops)
            'estimator_node = rs_estimator.nodes.entry:estimator',
            'simulator_node = rs_estimator.nodes.entry:simulator',
            'rs-demo = rs_estimator.demo:main',
        ],
    },
)
