"""The core imports no ROS module: importing every core module loads no rclpy or rosidl.

Core means every module of ``rs_estimator`` outside ``nodes/`` and ``bag/`` (found on disk,
so new modules are covered as they appear); ``msg_adapters`` must not load rclpy either.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROS_LAYERS = ('nodes', 'bag')


def _modules(package, skip=()):
    base = os.path.join(ROOT, package)
    found = []
    for dirpath, dirnames, filenames in os.walk(base):
        rel = os.path.relpath(dirpath, base)
        parts = [] if rel == '.' else rel.split(os.sep)
        if parts and parts[0] in skip:
            continue
        dirnames[:] = [d for d in dirnames if d != '__pycache__']
        if '__init__.py' not in filenames:
            continue
        for name in sorted(filenames):
            if not name.endswith('.py') or name == '__main__.py':   # runs a command on import
                continue
            mod = [package] + parts + ([] if name == '__init__.py' else [name[:-3]])
            found.append('.'.join(mod))
    return sorted(found)


CORE = _modules('rs_estimator', skip=ROS_LAYERS)
ADAPTERS = _modules('msg_adapters') if os.path.isdir(os.path.join(ROOT, 'msg_adapters')) else []

_PROBE = r'''
import importlib, json, sys
mods = json.loads(sys.argv[1])
for m in mods:
    importlib.import_module(m)
loaded = sorted(k for k in sys.modules
                if k.split('.')[0] in ('rclpy', 'rosidl_runtime_py', 'rosidl_parser')
                or k.startswith('rosidl') or k.startswith('rclpy'))
print(json.dumps(loaded))
'''


def _loaded_after_import(modules):
    env = dict(os.environ)
    env['PYTHONPATH'] = ROOT + os.pathsep + env.get('PYTHONPATH', '')
    out = subprocess.run([sys.executable, '-c', _PROBE, json.dumps(modules)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_core_module_list_is_complete():
    for name in ('rs_estimator', 'rs_estimator.model', 'rs_estimator.filters',
                 'rs_estimator.plant', 'rs_estimator.metrics'):
        assert name in CORE
    assert not any(m.split('.')[1:2] and m.split('.')[1] in ROS_LAYERS for m in CORE)


def test_core_imports_no_ros_module():
    assert _loaded_after_import(CORE) == []


@pytest.mark.skipif(not ADAPTERS, reason='msg_adapters not present yet')
def test_msg_adapters_import_no_rclpy():
    loaded = _loaded_after_import(ADAPTERS)
    assert [m for m in loaded if m.split('.')[0] == 'rclpy'] == []


def test_the_probe_sees_ros_when_it_is_imported():
    # The probe itself can fail: importing rclpy is reported.
    pytest.importorskip('rclpy')
    assert 'rclpy' in _loaded_after_import(['rclpy'])
