"""``rs-demo``: its ROS domain (ROS_DOMAIN_ID, else a free id in 0-101) and its stop (SIGINT,
SIGTERM and SIGHUP to the demo alone leave no node process behind, and neither does a SIGKILL
of the demo); its report (the table has units and labels, the summary's W^m and ratio are those
of the matched steps, an independent numpy computation, and ``--plot`` writes a PNG); the whole
command run as a user runs it, in a ROS domain of its own."""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ros_environment
from rs_estimator.demo_report import DemoMonitor, KF, RS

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


FIRST_ROW = re.compile(r'^ +\d+\.\d +\d+ +-?\d', re.MULTILINE)


def _start_demo(tmp_path, domain):
    log = open(tmp_path / 'demo.log', 'w+')
    proc = subprocess.Popen([os.path.join(BIN, 'rs-demo'), '--duration', '300'],
                            env=ros_environment(domain), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    deadline = time.monotonic() + 90.0
    # The first printed row of data (t [s], samples, ...): all three nodes run and data flows.
    # Its time is 1.0 s only on a quiet machine (1.2 s was seen under load).
    while not FIRST_ROW.search((tmp_path / 'demo.log').read_text()):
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


def test_monitor_matches_by_stamp_in_any_order_and_computes_w_m():
    rng = np.random.default_rng(4)
    T, n = 200, 2
    truth = rng.normal(size=(T, n))
    est = {KF: truth + rng.normal(scale=0.5, size=(T, n)),
           RS: truth + rng.normal(scale=0.3, size=(T, n))}
    mon = DemoMonitor(['position', 'velocity'], ['m', 'm/s'], record=True)
    stamps = [1_000_000_000 + 10_000_000 * k for k in range(T)]
    P = np.diag([0.04, 0.09])
    for k, s in enumerate(stamps):
        if k % 3 == 0:      # the estimate before the truth, sometimes
            mon.on_state(RS, s, est[RS][k], P)
            mon.on_truth(s, truth[k])
            mon.on_state(KF, s, est[KF][k], P)
        else:
            mon.on_truth(s, truth[k])
            mon.on_state(KF, s, est[KF][k], P)
            mon.on_state(RS, s, est[RS][k], P)
    mon.on_state(KF, 5, np.zeros(n), P)          # never gets a truth: not counted
    w = {name: float(np.mean(np.sum((e - truth) ** 2, axis=1))) for name, e in est.items()}
    assert mon.errors[KF].cost() == pytest.approx(w[KF], rel=1e-12)
    assert mon.errors[RS].cost() == pytest.approx(w[RS], rel=1e-12)
    assert mon.errors[KF].count == mon.errors[RS].count == T
    t, running = mon.running_cost(RS)
    assert running[-1] == pytest.approx(w[RS], rel=1e-12) and len(t) == T
    header = mon.header()
    assert 'position [m]' in header and 'velocity [m/s]' in header and 'RS/KF' in header
    row = mon.row(1.0)
    assert f'{w[RS] / w[KF]:7.4f}' in row
    mon.on_model(stamps[-1], [[0.9, 0.01], [0.0, 1.0]])
    text = mon.summary([[1.0, 0.01], [0.0, 1.0]])
    assert f'RS/KF {w[RS] / w[KF]:.4f}' in text
    assert 'Â = [0.9000 0.0100; 0.0000 1.0000]' in text and 'max |Â - A| 0.1' in text


def test_units_must_match_the_states():
    from rs_estimator.config import ConfigError, load_config
    with pytest.raises(ConfigError, match='model.state_units'):
        load_config({'model.dt': 0.01, 'model.A': [1.0, 0.1, 0.0, 1.0],
                     'model.B': [1.0, 0.0, 0.0, 1.0],
                     'model.C': [1.0, 0.0], 'model.D': [1.0], 'model.state_units': ['m']})


@pytest.mark.ros
def test_rs_demo_prints_a_labelled_table_a_summary_and_writes_the_plot(ros_domain, tmp_path):
    png = tmp_path / 'demo.png'
    exe = os.path.join(os.path.dirname(sys.executable), 'rs-demo')
    run = subprocess.run([exe, '--duration', '3', '--domain', str(ros_domain),
                          '--plot', str(png)], env=ros_environment(ros_domain),
                         capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stdout + run.stderr
    out = run.stdout
    assert 'position [m]' in out and 'velocity [m/s]' in out and 'W^m (2.7)' in out
    m = re.search(r'W\^m \(2\.7\) over the run: KF ([\d.e+-]+) \((\d+) steps\), RS ([\d.e+-]+) '
                  r'\((\d+) steps\), RS/KF ([\d.]+)', out)
    assert m, out
    kf, rs, ratio = float(m.group(1)), float(m.group(3)), float(m.group(5))
    assert int(m.group(2)) > 100 and int(m.group(4)) > 100
    assert ratio == pytest.approx(rs / kf, abs=1e-4)
    # Â against the simulator's true A of config/default.yaml
    assert "vs the simulator's A = [1.0000 0.0100; 0.0000 0.9950]" in out
    import matplotlib.image
    image = matplotlib.image.imread(str(png))
    assert image.shape[0] > 500 and image.shape[1] > 500
