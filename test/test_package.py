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


# -- the launch file: no `launch` package on PyPI, so a stub evaluates it -------------------------

LAUNCH_FILE = REPO / 'launch' / 'estimator.launch.py'


class _Entity:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context.launch_configurations[self.name]


def _load_launch_file(monkeypatch):
    """Import the launch file against stub modules of launch and launch_ros (their real
    API names: LaunchDescription, DeclareLaunchArgument, OpaqueFunction, LaunchConfiguration,
    launch_ros.actions.Node)."""
    import importlib.util
    import types
    stubs = {name: types.ModuleType(name) for name in (
        'launch', 'launch.actions', 'launch.substitutions', 'launch_ros',
        'launch_ros.actions')}
    stubs['launch'].LaunchDescription = lambda entities: list(entities)
    stubs['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument', (_Entity,),
                                                         {})
    stubs['launch.actions'].OpaqueFunction = type('OpaqueFunction', (_Entity,), {})
    stubs['launch.substitutions'].LaunchConfiguration = _LaunchConfiguration
    stubs['launch_ros.actions'].Node = type('Node', (_Entity,), {})
    for name, module in stubs.items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location('estimator_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _command_lines(monkeypatch, tmp_path, **arguments):
    """The launch description evaluated with ``arguments`` on top of the declared defaults,
    and each Node as the command line launch_ros runs (``--ros-args -r __node:= -r __ns:=``,
    a dict of parameters written to a params file under ``/**``, as launch_ros does)."""
    import types
    import yaml
    module = _load_launch_file(monkeypatch)
    # An install prefix as colcon makes it (the editable pip install has no share/): the
    # ament index marker and the config directory.
    prefix = tmp_path / 'prefix'
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'rs_estimator'
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text('')
    config = prefix / 'share' / 'rs_estimator' / 'config'
    if not config.exists():
        config.parent.mkdir(parents=True)
        config.symlink_to(REPO / 'config')
    monkeypatch.setenv('AMENT_PREFIX_PATH', f'{prefix}{os.pathsep}'
                       f'{os.environ.get("AMENT_PREFIX_PATH", "")}')
    entities = module.generate_launch_description()
    declared = {e.args[0]: e.kwargs['default_value'] for e in entities
                if type(e).__name__ == 'DeclareLaunchArgument'}
    assert set(arguments) <= set(declared), set(arguments) - set(declared)
    context = types.SimpleNamespace(launch_configurations={**declared, **arguments})
    nodes = [n for e in entities if type(e).__name__ == 'OpaqueFunction'
             for n in e.kwargs['function'](context)]
    lines = []
    for i, node in enumerate(nodes):
        kw = node.kwargs
        cmd = [os.path.join(os.path.dirname(sys.executable), kw['executable']),
               *kw.get('arguments', []), '--ros-args', '-r', f'__node:={kw["name"]}']
        if kw.get('namespace'):
            cmd += ['-r', f'__ns:=/{kw["namespace"].strip("/")}']
        for j, p in enumerate(kw.get('parameters', [])):
            if isinstance(p, dict):
                path = tmp_path / f'launch_params_{i}_{j}.yaml'
                path.write_text(yaml.safe_dump({'/**': {'ros__parameters': p}}))
                p = str(path)
            cmd += ['--params-file', p]
        lines.append((kw['name'], cmd))
    return declared, lines


def test_launch_arguments_and_command_lines(monkeypatch, tmp_path, ros_domain):
    declared, lines = _command_lines(monkeypatch, tmp_path)
    assert {'params_file', 'config', 'simulator', 'use_sim_time', 'lifecycle', 'autostart',
            'namespace', 'tuning_locked'} <= set(declared)
    assert declared['params_file'].endswith('share/rs_estimator/config/default.yaml')
    assert [name for name, _ in lines] == ['gauss_markov_simulator', 'rs_estimator']
    _, lines = _command_lines(monkeypatch, tmp_path, lifecycle='true', namespace='robot1',
                              use_sim_time='true', simulator='false',
                              params_file=str(REPO / 'config' / 'default.yaml'))
    (name, cmd), = lines
    assert cmd[1:3] == ['--lifecycle', '--autostart'] and '__ns:=/robot1' in cmd
    files = [cmd[i + 1] for i, a in enumerate(cmd) if a == '--params-file']
    import yaml
    assert '/**/rs_estimator' in yaml.safe_load(open(files[0]))
    assert yaml.safe_load(open(files[1]))['/**']['ros__parameters']['use_sim_time'] is True


# Every pair of values of the three arguments, in 4 graphs instead of the 8 of the full
# product: the launch file treats each argument in a branch of its own (a namespace rewrites
# the params file, use_sim_time one parameter, lifecycle the arguments), so no effect needs
# all three.
COMBINATIONS = [('false', '', 'false'), ('false', 'robot1', 'true'), ('true', '', 'true'),
                ('true', 'robot1', 'false')]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('lifecycle, namespace, use_sim_time', COMBINATIONS,
                         ids=[f'lc={a},ns={b or "-"},sim_time={c}' for a, b, c in COMBINATIONS])
def test_each_launch_combination_makes_a_working_graph(monkeypatch, tmp_path, ros_domain,
                                                       lifecycle, namespace, use_sim_time):
    """The command lines of each combination of lifecycle, namespace and use_sim_time,
    run as processes: the estimator publishes ~/state and /diagnostics (under use_sim_time
    the simulator publishes /clock, which drives the estimator's diagnostics timer; the old
    launch file gave no /clock and no /diagnostics there), and is a managed node exactly
    with lifecycle."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from conftest import ros_environment
    from ros_helpers import spin_until
    from rs_estimator.processes import ChildProcess

    _, lines = _command_lines(monkeypatch, tmp_path, lifecycle=lifecycle, namespace=namespace,
                              use_sim_time=use_sim_time,
                              params_file=str(REPO / 'config' / 'default.yaml'))
    procs = [ChildProcess(name, cmd, ros_environment(ros_domain), str(tmp_path / f'{name}.log'))
             for name, cmd in lines]
    fq = f'/{namespace}/rs_estimator' if namespace else '/rs_estimator'
    rclpy.init()
    node = rclpy.create_node('launch_probe')
    got = {'diag': [], 'state': [], 'clock': []}
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: got['diag'].extend(
        {kv.key: kv.value for kv in st.values} for st in m.status if st.hardware_id == fq), 10)
    node.create_subscription(JointState, f'{fq}/state', got['state'].append, 10)
    node.create_subscription(Clock, '/clock', got['clock'].append, 10)
    try:
        def ready():
            for p in procs:
                assert p.proc.poll() is None, p.output()
            return len(got['state']) >= 5 and len(got['diag']) >= 2
        spin_until(node, ready, 60.0, what=f'{fq}/state and /diagnostics')
        assert got['diag'][-1]['active'] == 'true'
        assert int(got['diag'][-1]['received']) > 0
        if use_sim_time == 'true':      # its subscription may match after the estimator's
            spin_until(node, lambda: got['clock'], 30.0, what='/clock')
        else:   # once the simulator is discovered here, it has no /clock publisher
            spin_until(node, lambda: node.count_publishers('/target/position') >= 1, 30.0,
                       what='the simulator discovered')
            assert node.count_publishers('/clock') == 0
        services = {n for n, _ in node.get_service_names_and_types()}
        assert (f'{fq}/change_state' in services) == (lifecycle == 'true'), services
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [p.stop() for p in procs]
    assert codes == [0, 0], [p.output() for p in procs]


# -- package.xml and requirements declare what the package imports ---------------------------

# Every third-party module the package imports -> (package.xml key, requirements.txt name).
# A ROS package comes from the ros-jazzy wheels of requirements.txt (None: importable here);
# launch and launch_ros exist only on a ROS install (None, not importable here).
DEPENDENCIES = {
    'rclpy': ('rclpy', 'ros-jazzy-rclpy'),
    'rcl_interfaces': ('rcl_interfaces', None),
    'ament_index_python': ('ament_index_python', None),
    'std_msgs': ('std_msgs', None), 'std_srvs': ('std_srvs', None),
    'geometry_msgs': ('geometry_msgs', None), 'sensor_msgs': ('sensor_msgs', None),
    'diagnostic_msgs': ('diagnostic_msgs', None), 'rosgraph_msgs': ('rosgraph_msgs', None),
    'lifecycle_msgs': ('lifecycle_msgs', None),
    'nav_msgs': ('nav_msgs', None), 'visualization_msgs': ('visualization_msgs', None),
    'launch': ('launch', None), 'launch_ros': ('launch_ros', None),
    'numpy': ('python3-numpy', 'numpy'), 'scipy': ('python3-scipy', 'scipy'),
    'yaml': ('python3-yaml', 'pyyaml'), 'mcap': ('python3-mcap', 'mcap'),
    'mcap_ros2': ('python3-mcap-ros2-support', 'mcap-ros2-support'),
    'zstandard': ('python3-zstandard', 'zstandard'), 'lz4': ('python3-lz4', 'lz4'),
    'matplotlib': ('python3-matplotlib', 'matplotlib'),
    'rosbags': ('python3-rosbags-pip', 'rosbags'),
}
ROS_ONLY = {'launch', 'launch_ros'}
# Imported only inside the functions that need them, and declared as setup.py extras.
OPTIONAL = {'distributed': 'dask', 'dask': 'dask'}


def _imported_modules():
    import ast
    found = {}
    for base in ('rs_estimator', 'msg_adapters', 'launch'):
        for path in (REPO / base).rglob('*.py'):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split('.')[0]
                    if top not in sys.stdlib_module_names and top not in (
                            'rs_estimator', 'msg_adapters'):
                        found.setdefault(top, str(path.relative_to(REPO)))
    return found


def test_package_xml_and_requirements_declare_every_import():
    """The imports of rs_estimator/, msg_adapters/ and launch/ (read with ast) against
    package.xml's <exec_depend> and requirements.txt: each is declared in both (a ROS
    package in package.xml and importable from the pinned ROS wheels), and nothing is
    declared that nothing imports besides the message packages the nodes are configured
    with. Failed before: package.xml lacked ament_index_python and rcl_interfaces; scipy,
    lz4 and zstandard were imported but in neither."""
    import importlib.util
    import re
    import xml.etree.ElementTree as ET
    imported = _imported_modules()
    setup_text = (REPO / 'setup.py').read_text()
    for module, extra in OPTIONAL.items():
        if imported.pop(module, None) is not None:
            assert f"'{extra}':" in setup_text, f'{module}: no extra {extra!r} in setup.py'
    unmapped = set(imported) - set(DEPENDENCIES)
    assert not unmapped, {m: imported[m] for m in unmapped}
    xml = ET.parse(REPO / 'package.xml').getroot()
    exec_depends = {e.text for e in xml.iter('exec_depend')}
    reqs = set()
    for line in (REPO / 'requirements.txt').read_text().splitlines():
        m = re.match(r'\s*([A-Za-z0-9_.-]+)\s*==', line)
        if m:
            reqs.add(m.group(1).lower())
    for module in imported:
        key, pip_name = DEPENDENCIES[module]
        assert key in exec_depends, f'{module} ({imported[module]}) is not in package.xml'
        if pip_name is not None:
            assert pip_name in reqs, f'{module} ({imported[module]}) not in requirements.txt'
        if module not in ROS_ONLY:
            assert importlib.util.find_spec(module) is not None, module
    configured_types = {'std_msgs', 'geometry_msgs', 'lifecycle_msgs'}
    used = {DEPENDENCIES[m][0] for m in imported} | configured_types
    assert exec_depends <= used, exec_depends - used
