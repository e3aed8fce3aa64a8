"""Every error class the package defines derives from RsEstimatorError (one ``except`` catches
them all), and those that were ValueErrors stay ValueErrors."""

import importlib
import inspect
import os

from ros_helpers import REPO
from rs_estimator import RsEstimatorError

SKIP = {'rs_estimator.nodes.estimator_node', 'rs_estimator.nodes.simulator_node'}


def _modules():
    for base in ('rs_estimator', 'msg_adapters'):
        for root, _, files in os.walk(os.path.join(REPO, base)):
            for f in sorted(files):
                if f.endswith('.py') and f != '__main__.py':
                    rel = os.path.relpath(os.path.join(root, f), REPO)[:-3].replace(os.sep, '.')
                    yield rel[:-len('.__init__')] if rel.endswith('__init__') else rel


def test_every_public_error_derives_from_the_base_class():
    found = {}
    for name in _modules():
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and \
                    obj.__module__ == name and not attr.startswith('_'):
                found[f'{name}.{attr}'] = obj
    assert len(found) >= 12, sorted(found)
    outside = sorted(k for k, c in found.items() if not issubclass(c, RsEstimatorError))
    assert not outside, outside


def test_value_errors_stay_value_errors():
    from msg_adapters import FieldSpecError
    from rs_estimator.config import ConfigError
    from rs_estimator.filters import ExistenceError
    from rs_estimator.model import ModelError, ThetaError
    for cls in (FieldSpecError, ConfigError, ExistenceError, ModelError, ThetaError):
        assert issubclass(cls, ValueError) and issubclass(cls, RsEstimatorError), cls
