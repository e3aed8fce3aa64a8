"""Shared test fixtures: an isolated ROS environment for every test that starts processes.

Each ROS test gets a ROS_DOMAIN_ID of its own and loopback-only discovery, so parallel runs
(and a developer's own graph) never see each other's traffic. Set RS_TEST_DOMAIN_BASE to move
the block of ids a run uses (each run takes up to 20 from its base).
"""

import itertools
import os
import sys

import pytest

_DOMAIN_BASE = int(os.environ.get('RS_TEST_DOMAIN_BASE', '20'))
_domains = itertools.count()

VENV_PREFIX = os.path.dirname(os.path.dirname(sys.executable))


def ros_environment(domain_id: int) -> dict:
    """The environment for one ROS process of a test: loopback, its own domain."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('AMENT_PREFIX_PATH', VENV_PREFIX)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """A fresh ROS_DOMAIN_ID, set in this process's environment (for rclpy.init here)."""
    domain_id = _DOMAIN_BASE + next(_domains) % 20
    for key, value in ros_environment(domain_id).items():
        monkeypatch.setenv(key, value)
    return domain_id
