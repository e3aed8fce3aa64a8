"""``rs-experiment joint`` and the configuration rule it decides: joint estimation of A and
C with plug-in statistics and feedback is refused."""

import argparse
import json

import pytest

from rs_estimator.config import ConfigError, load_config
from rs_estimator.executor import InProcessExecutor
from rs_estimator.experiments import joint

BASE = {'model.dt': 0.01, 'model.A': [0.6], 'model.B': [0.1], 'model.C': [0.8], 'model.D': [0.1],
        'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
        'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
        'measurements.pos.fields': ['vector.x'], 'adaptation.enabled': True,
        'adaptation.estimate': 'both', 'adaptation.feedback': True}


def test_plugin_joint_estimation_with_feedback_is_refused_naming_the_parameters():
    with pytest.raises(ConfigError, match=r"adaptation.statistics='plugin' with "
                       r"adaptation.estimate='both' and adaptation.feedback=true"):
        load_config(dict(BASE, **{'adaptation.statistics': 'plugin'}))
    for stats in ('covariance', 'exact'):
        assert load_config(dict(BASE, **{'adaptation.statistics': stats})).adaptation.\
            statistics == stats
    for change in ({'adaptation.feedback': False}, {'adaptation.estimate': 'A'},
                   {'adaptation.enabled': False}):
        load_config(dict(BASE, **{'adaptation.statistics': 'plugin'}, **change))


def test_the_measurement_behind_the_rule(capsys):
    """Fed back, the plug-in Ĉ runs away from C = 1; with covariance or exact statistics the
    KF-driven Ĉ stays near it (3 seeds x 400 steps: plug-in C_5 1.99 / 5.16 against 1.5,
    covariance and exact medians within 0.16 of 1 against 0.25; at 800 steps 2.10 / 5.60
    and 0.14)."""
    parser = argparse.ArgumentParser()
    joint.add_arguments(parser)
    assert joint.run(parser.parse_args(['--seeds', '3', '--steps', '400', '--json'])) == 0
    rows = json.loads(capsys.readouterr().out)['rows']
    by = {(r['DDt'], r['statistics'], r['driver']): r for r in rows}
    for ddt in (0.01, 0.05):
        assert by[(ddt, 'plugin', 'kf')]['C_5'] > 1.5
        for stats in ('covariance', 'exact'):
            assert abs(by[(ddt, stats, 'kf')]['C_median'] - 1.0) < 0.25


class _Reversed(InProcessExecutor):
    """The chunks complete last first, as they may on Dask workers."""

    def map_unordered(self, fn, items, shared=None):
        return reversed(list(super().map_unordered(fn, items, shared)))


def test_chunks_in_any_order_equal_run_case_and_a_failing_chunk_is_named(capsys,
                                                                         monkeypatch):
    """Chunks of one seed completed in reverse against run_case on all seeds at once (its
    own loop); then a raising chunk: one line naming its seeds, exit 1."""
    seeds, steps = 3, 60
    out = joint.compute(seeds, steps, executor=_Reversed(), chunk_seeds=1)
    ref = []
    for ddt, theta in joint.NOISES:
        for stats in joint.STATS:
            for driver, r in joint.run_case(ddt, theta, stats, seeds, steps).items():
                ref.append(dict(r, DDt=ddt, theta=theta if driver == 'rs' else 0.0,
                                statistics=stats, driver=driver))
    assert json.dumps(out['rows']) == json.dumps(ref)
    real = joint.per_seed

    def flaky(spec, bounds):
        if bounds == (1, 2):
            raise ArithmeticError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(joint, 'per_seed', flaky)
    parser = argparse.ArgumentParser()
    joint.add_arguments(parser)
    assert joint.run(parser.parse_args(['--seeds', '3', '--steps', '30', '--json',
                                        '--chunk-seeds', '1'])) == 1
    captured = capsys.readouterr()
    assert captured.out == '' and captured.err == (
        'rs-experiment joint: 1 of 3 chunks failed: seeds 1..1: ArithmeticError: injected\n')
