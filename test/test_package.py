"""The package builds the ROS way: colcon build of an ament_python package, executables where
``ros2 run`` looks for them, the ament index marker, config and launch files installed."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name('colcon')
EXECUTABLES = ['estimator_node', 'simulator_node', 'rs-experiment', 'rs-bag', 'rs-tune',
               'rs-demo']


def tracked_files():
    out = subprocess.run(['git', 'ls-files'], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split()
    return [f for f in out if (REPO / f).is_file()]


@pytest.mark.slow
@pytest.mark.skipif(not COLCON.exists(), reason='colcon is not installed in this venv')
def test_colcon_build_installs_a_runnable_package(tmp_path):
    src = tmp_path / 'ws' / 'src' / 'rs_estimator'
    for rel in tracked_files():
        if rel.startswith(('bags/', 'docs/')):
            continue                      # data, not part of the build
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, src / rel)
    ws = tmp_path / 'ws'
    env = dict(os.environ, PATH=f'{COLCON.parent}{os.pathsep}{os.environ["PATH"]}')
    build = subprocess.run([str(COLCON), 'build', '--event-handlers', 'console_direct-'],
                           cwd=ws, env=env, capture_output=True, text=True, timeout=240)
    assert build.returncode == 0, build.stdout + build.stderr
    prefix = ws / 'install' / 'rs_estimator'
    lib = prefix / 'lib' / 'rs_estimator'
    for name in EXECUTABLES:
        assert (lib / name).is_file(), f'{name} not installed in {lib}'
    share = prefix / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'rs_estimator').is_file()
    assert (share / 'rs_estimator' / 'package.xml').is_file()
    assert (share / 'rs_estimator' / 'config' / 'default.yaml').is_file()
    assert list((share / 'rs_estimator' / 'launch').glob('*.launch.py'))
    for layout in ('rs_demo.foxglove.json', 'rs_demo.plotjuggler.xml'):
        assert (share / 'rs_estimator' / 'layouts' / layout).is_file(), layout
    site = next(prefix.glob('lib/python3*/site-packages'))
    run_env = dict(os.environ, PYTHONPATH=str(site))
    # The installed copy, not the editable checkout, must be the one that runs.
    probe = subprocess.run(
        [sys.executable, '-c', 'import rs_estimator; print(rs_estimator.__file__)'],
        env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.startswith(str(site)), probe.stdout
    help_run = subprocess.run([sys.executable, str(lib / 'rs-experiment'), '--help'],
                              env=run_env, cwd=tmp_path, capture_output=True, text=True,
                              timeout=60)
    assert help_run.returncode == 0 and 'example1' in help_run.stdout, help_run.stderr
