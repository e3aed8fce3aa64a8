"""The runtime imports only runtime requirements: the shipped bags replay, and every core
module imports, with the test-only packages made unimportable.

requirements.txt is what an install of the package brings; requirements-dev.txt adds the test
references and peers (scipy, pykalman, filterpy, hypothesis, ...). A runtime import of one of
those would work in the test venv and fail for a user, so the child process below refuses to
import them: a meta-path finder raises ModuleNotFoundError for their top-level names.
"""

import os
import re
import subprocess
import sys
from importlib import metadata

import pytest

from ros_helpers import REPO

SEEN_FAILING = 'fast.py imported scipy.signal at run time (lfilter): the N = 1 replay failed'


def _names(path):
    out = set()
    with open(path) as f:
        for line in f:
            line = line.split('#')[0].strip()
            if not line or line.startswith('-'):
                continue
            out.add(re.split(r'[<>=!~\[; ]', line, maxsplit=1)[0].lower().replace('_', '-'))
    return out


def _closure(names):
    """The distributions ``names`` need, transitively (as installed in this venv)."""
    seen, todo = set(), list(names)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue
        for req in requires:
            if 'extra ==' in req:
                continue
            todo.append(re.split(r'[<>=!~\[; (]', req, maxsplit=1)[0].lower().replace('_', '-'))
    return seen


def dev_only_imports():
    """Top-level import names of the distributions only the tests and benchmarks need."""
    runtime = _closure(_names(os.path.join(REPO, 'requirements.txt')))
    dev_only = _names(os.path.join(REPO, 'requirements-dev.txt')) - runtime
    blocked = set()
    for top, dists in metadata.packages_distributions().items():
        if {d.lower().replace('_', '-') for d in dists} & dev_only:
            blocked.add(top)
    return dev_only, blocked


BLOCKER = '''
import importlib.abc, sys
BLOCKED = set(sys.argv[1].split(','))
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED:
            raise ModuleNotFoundError(f'{name} is test-only (blocked)', name=name)
        return None
sys.meta_path.insert(0, Blocker())
'''


def run_blocked(code: str, blocked, cwd):
    return subprocess.run([sys.executable, '-c', BLOCKER + code, ','.join(sorted(blocked))],
                          capture_output=True, text=True, timeout=240, cwd=cwd)


def test_the_blocker_really_blocks(tmp_path):
    dev_only, blocked = dev_only_imports()
    assert {'scipy', 'pykalman', 'filterpy', 'hypothesis'} <= dev_only
    assert {'scipy', 'pykalman', 'filterpy', 'hypothesis'} <= blocked
    out = run_blocked('import scipy.signal', blocked, tmp_path)
    assert out.returncode != 0 and 'test-only (blocked)' in out.stderr


@pytest.mark.parametrize('bag', ['example1', 'example2', 'damage'])
def test_shipped_bags_replay_with_runtime_requirements_only(bag, tmp_path):
    _, blocked = dev_only_imports()
    code = ('import sys\nfrom rs_estimator.bag.cli import main\n'
            f'sys.exit(main(["replay", {os.path.join(REPO, "bags", bag)!r}, "--config", '
            f'{os.path.join(REPO, "bags", bag + ".yaml")!r}, "--compare", "kf,rs"]))')
    out = run_blocked(code, blocked, tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'W^m' in out.stdout, out.stdout


def test_every_runtime_module_imports_with_runtime_requirements_only(tmp_path):
    _, blocked = dev_only_imports()
    modules = []
    for root, _, files in os.walk(os.path.join(REPO, 'rs_estimator')):
        for f in files:
            if f.endswith('.py') and f != '__main__.py':     # that one runs a command
                rel = os.path.relpath(os.path.join(root, f), REPO)[:-3].replace(os.sep, '.')
                modules.append(rel[:-len('.__init__')] if rel.endswith('__init__') else rel)
    code = 'import importlib\n' + ''.join(f'importlib.import_module({m!r})\n'
                                          for m in sorted(modules))
    code += 'import rs_estimator\nrs_estimator.filter_records\n'
    out = run_blocked(code, blocked, tmp_path)
    assert out.returncode == 0, out.stderr
