"""``rs-demo``: its ROS domain (ROS_DOMAIN_ID, else a free id in 0-101) and its stop: SIGINT,
SIGTERM and SIGHUP to the demo alone leave no node process behind, and neither does a
SIGKILL of the demo (its children die with it)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ros_environment

BIN = os.path.dirname(sys.executable)


def test_domain_is_ros_domain_id_when_set_else_a_free_one(ros_domain):
    """A participant of this process holds ``ros_domain``: the free-id search from there
    skips it; ROS_DOMAIN_ID wins when set; ids outside 0-232 are refused."""
    import rclpy
    from rs_estimator.config import ConfigError
    from rs_estimator.demo import choose_domain, domain_in_use, free_domain_id
    rclpy.init()
    node = rclpy.create_node('domain_holder')
    try:
        assert domain_in_use(ros_domain)
        free = free_domain_id(start=ros_domain)
        assert free != ros_domain and 0 <= free <= 101 and not domain_in_use(free)
        assert choose_domain(None, {'ROS_DOMAIN_ID': str(ros_domain)}) == ros_domain
        assert choose_domain(7, {'ROS_DOMAIN_ID': str(ros_domain)}) == 7
        assert 0 <= choose_domain(None, {}) <= 101
        with pytest.raises(ConfigError, match=r"ROS_DOMAIN_ID='x' is not an integer"):
            choose_domain(None, {'ROS_DOMAIN_ID': 'x'})
        with pytest.raises(ConfigError, match=r'--domain=250 is outside'):
            choose_domain(250, {})
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _children(pid):
    out = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/stat') as f:
                    fields = f.read().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def _alive(pid):
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def _start_demo(tmp_path, domain):
    log = open(tmp_path / 'demo.log', 'w+')
    proc = subprocess.Popen([os.path.join(BIN, 'rs-demo'), '--duration', '300'],
                            env=ros_environment(domain), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    deadline = time.monotonic() + 90.0
    # The first printed row of data: all three nodes run and data flows.
    while '   1.0 ' not in (tmp_path / 'demo.log').read_text():
        assert proc.poll() is None, (tmp_path / 'demo.log').read_text()
        assert time.monotonic() < deadline, (tmp_path / 'demo.log').read_text()
        time.sleep(0.2)
    children = _children(proc.pid)
    assert len(children) == 3, children
    return proc, log, children


def _wait_gone(pids, timeout):
    deadline = time.monotonic() + timeout
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=lambda s: s.name)
def test_a_stop_signal_to_the_demo_leaves_no_process_behind(tmp_path, ros_domain, sig):
    """The signal goes to the demo's PID only (its children are in a process group of their
    own, as under a supervisor): the demo stops them and exits 0 on ROS_DOMAIN_ID's domain.
    Before, SIGHUP ended the demo with rc 129 and left its three nodes running."""
    proc, log, children = _start_demo(tmp_path, ros_domain)
    try:
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
        text = (tmp_path / 'demo.log').read_text()
        assert code == 0, text
        assert f'rs-demo: domain {ros_domain},' in text
        assert f'rs-demo: {sig.name}, shutting down' in text
        assert 'Traceback' not in text
        assert _wait_gone(children, 10.0) == [], text
    finally:
        for p in [proc.pid] + children:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
        proc.wait(timeout=10)
        log.close()


@pytest.mark.ros
@pytest.mark.slow
def test_the_nodes_die_with_a_killed_demo(tmp_path, ros_domain):
    """SIGKILL cannot be handled: the children's parent-death signal (SIGTERM) stops them."""
    proc, log, children = _start_demo(tmp_path, ros_domain)
    try:
        proc.kill()
        proc.wait(timeout=10)
        assert _wait_gone(children, 30.0) == []
    finally:
        for p in children:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
        log.close()
