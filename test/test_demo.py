"""rs-demo's report: the table has units and labels, the summary's W^m and ratio are those of
the matched steps (an independent numpy computation), and ``--plot`` writes a PNG; the whole
command run as a user runs it, in a ROS domain of its own."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from rs_estimator.demo_report import DemoMonitor, KF, RS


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
        load_config({'model.A': [1.0, 0.1, 0.0, 1.0], 'model.B': [1.0, 0.0, 0.0, 1.0],
                     'model.C': [1.0, 0.0], 'model.D': [1.0], 'model.state_units': ['m']})


@pytest.mark.ros
def test_rs_demo_prints_a_labelled_table_a_summary_and_writes_the_plot(ros_domain, tmp_path):
    from conftest import ros_environment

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
