"""Helpers for tests that start ROS processes: spawn, wait with a deadline, stop by PID.

Every wait is bounded; nothing sleeps a fixed time to let discovery happen.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, List, Optional, Sequence

from conftest import ros_environment

from rs_estimator.processes import ChildProcess

BIN = os.path.dirname(sys.executable)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_DIR = os.path.join(REPO, 'config')


class NodeProcess(ChildProcess):
    """A node started as its own process in a test's ROS domain; output kept in a file."""

    def __init__(self, executable: str, domain_id: int, ros_args: Sequence[str] = (),
                 args: Sequence[str] = (), log_dir: Optional[str] = None):
        cmd = [os.path.join(BIN, executable), *args]
        if ros_args:
            cmd += ['--ros-args', *ros_args]
        log_dir = log_dir or os.environ.get('TMPDIR', '/tmp')
        super().__init__(executable, cmd, ros_environment(domain_id),
                         os.path.join(log_dir, f'{executable}-{os.getpid()}-{id(self)}.log'))


def spin_until(node, predicate: Callable[[], bool], timeout: float, executor=None,
               what: str = 'condition') -> None:
    """Spin ``node`` until ``predicate()`` holds; AssertionError after ``timeout`` seconds."""
    import rclpy
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout:g} s waiting for {what}')
        if executor is not None:
            executor.spin_once(timeout_sec=0.05)
        else:
            rclpy.spin_once(node, timeout_sec=0.05)


def wait_for_publishers(node, topic: str, count: int, timeout: float, procs=()):
    _wait_count(node, lambda: node.count_publishers(topic), count, timeout,
                f'{count} publisher(s) on {topic}', procs)


def wait_for_subscribers(node, topic: str, count: int, timeout: float, procs=()):
    _wait_count(node, lambda: node.count_subscribers(topic), count, timeout,
                f'{count} subscriber(s) on {topic}', procs)


def wait_matched(node, entity, count: int, timeout: float, procs=()):
    """Wait until a publisher (or subscription) of ``node`` has matched ``count`` peers."""
    getter = getattr(entity, 'get_subscription_count', None) or entity.get_publisher_count
    _wait_count(node, getter, count, timeout, f'{count} matched peer(s) on {entity.topic_name}',
                procs)


def _wait_count(node, getter, count, timeout, what, procs: List[NodeProcess]):
    import rclpy
    deadline = time.monotonic() + timeout
    while getter() < count:
        for p in procs:
            if p.proc.poll() not in (None, 0):
                raise AssertionError(f'{p.name} exited with {p.proc.returncode} while waiting '
                                     f'for {what}:\n{p.output()}')
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout:g} s waiting for {what}')
        rclpy.spin_once(node, timeout_sec=0.05)
