"""``rs-experiment damage``: the command's numbers against filter objects run serially."""

import argparse
import importlib.util
import json

import numpy as np
import pytest

from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter, make_filter
from rs_estimator.executor import InProcessExecutor
from rs_estimator.experiments import damage
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.metrics import measured_cost
from rs_estimator.plant import Schedule, simulate

SEEDS, LENGTH, BASE = 3, 400, 11
ARGS = ['--seeds', str(SEEDS), '--length', str(LENGTH), '--seed-base', str(BASE)]


def _run(argv, capsys):
    parser = argparse.ArgumentParser()
    damage.add_arguments(parser)
    code = damage.run(parser.parse_args(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


@pytest.fixture(scope='module')
def result():
    out, _ = damage.compute(seeds=SEEDS, length=LENGTH, seed_base=BASE)
    return out


@pytest.fixture(scope='module')
def serial():
    kd = LENGTH // 2
    sched = Schedule(((0, damage.NOMINAL), (kd, damage.NOMINAL.replace(A=damage.A_NEW))))
    costs = {name: {'before': [], 'after': []} for name in ('kf', 'rs', 'adaptive_rs')}
    finals = []
    for seed in range(BASE, BASE + SEEDS):
        sim = simulate(sched, LENGTH, seed=seed)
        m = damage.NOMINAL
        est = {'kf': KalmanFilter(m, P0=0.01).filter(sim.y),
               'rs': RiskSensitiveFilter(m, theta=35.0, R0=0.01).filter(sim.y)}
        af = AdaptiveFilter(make_filter(m, 35.0, P0=0.01),
                            AdaptiveEstimator(m, forgetting=0.98, warmup=20), feedback=True)
        run = af.run(sim.y)
        est['adaptive_rs'] = run.x
        finals.append(run.A_hat[-1, 0, 0])
        for name, xh in est.items():
            costs[name]['before'].append(measured_cost(sim.x[:kd], xh[:kd]))
            costs[name]['after'].append(measured_cost(sim.x[kd - 1:], xh[kd - 1:]))
    return costs, finals


def test_json_structure(capsys):
    out = json.loads(_run(ARGS + ['--json'], capsys))
    assert set(out['filters']) == {'kf', 'rs', 'adaptive_kf', 'adaptive_rs', 'rs_theta_star',
                                   'mm', 'imm'}
    for f in out['filters'].values():
        assert {'Wm_before', 'Wm_after', 'Wm_after_transient'} <= set(f)
    for t in out['tracking'].values():
        assert {'first_within_median', 'first_within_never', 'settled_median'} <= set(t)
    assert out['setting']['damage_step'] == LENGTH // 2
    assert out['setting']['theta'] < out['setting']['theta_uniform_bound']


def test_state_errors_match_serial_filters(result, serial):
    costs, finals = serial
    for name, c in costs.items():
        assert result['filters'][name]['Wm_before'] == pytest.approx(np.mean(c['before']),
                                                                     rel=1e-9)
        assert result['filters'][name]['Wm_after'] == pytest.approx(np.mean(c['after']),
                                                                    rel=1e-9)
    assert result['tracking']['adaptive_rs']['A_final_mean'] == pytest.approx(
        np.mean(finals), rel=1e-9)


def test_adaptive_filters_recover_after_the_damage(result):
    """After A 0.6 -> 0.97 the nominal filters' error grows; the adaptive ones stay close to
    their pre-damage level and track the new A."""
    f = result['filters']
    for name in ('adaptive_kf', 'adaptive_rs'):
        assert f[name]['Wm_after'] < f['kf']['Wm_after']
        assert f[name]['Wm_after'] < f['rs']['Wm_after']
        assert result['tracking'][name]['first_within_never'] == 0
    assert f['kf']['Wm_after'] > 1.5 * f['kf']['Wm_before']


def test_text_and_plot(tmp_path, capsys):
    pytest.importorskip('matplotlib')
    path = tmp_path / 'damage.png'
    text = _run(ARGS + ['--plot', str(path)], capsys)
    assert 'Tracking' in text and 'adaptive_rs' in text
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_bad_damage_step_is_rejected(capsys):
    parser = argparse.ArgumentParser()
    damage.add_arguments(parser)
    assert damage.run(parser.parse_args(ARGS + ['--damage-step', str(LENGTH + 5)])) == 2
    assert 'damage step' in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec('rs_estimator.experiments.example1') is None,
                    reason='the dispatcher imports every sub-command')
def test_dispatcher_runs_damage(capsys):
    from rs_estimator.experiments import main
    assert main(['damage'] + ARGS + ['--json']) == 0
    assert 'tracking' in json.loads(capsys.readouterr().out)


def test_mm_and_imm_rows_match_the_serial_bank(result):
    from rs_estimator.model import ModelSet
    from rs_estimator.multiple_model import MultipleModelFilter
    kd = LENGTH // 2
    damaged = damage.NOMINAL.replace(A=damage.A_NEW)
    sched = Schedule(((0, damage.NOMINAL), (kd, damaged)))
    bank = ModelSet([damage.NOMINAL, damaged], probabilities=[0.99, 0.01])
    p = 1.0 / LENGTH
    for name, switching in (('mm', None), ('imm', [[1 - p, p], [p, 1 - p]])):
        after = []
        for seed in range(BASE, BASE + SEEDS):
            sim = simulate(sched, LENGTH, seed=seed)
            run = MultipleModelFilter(bank, P0=[[damage.P0]], switching=switching).filter(
                sim.y)
            after.append(np.mean((sim.x[kd:, 0] - run.x[kd:, 0]) ** 2))
        assert result['filters'][name]['Wm_after'] == pytest.approx(np.mean(after), rel=1e-9)


class _Reversed(InProcessExecutor):
    """The chunks complete last first, as they may on Dask workers."""

    def map_unordered(self, fn, items, shared=None):
        return reversed(list(super().map_unordered(fn, items, shared)))


def _without_time(out):
    out = dict(out)
    out.pop('elapsed_s')
    return out


def test_chunks_in_any_order_give_the_whole_batch_bit_for_bit():
    """Chunks of 1 and 2 seeds completed in reverse against one chunk of all: the same JSON
    (θ*, medians, percentiles and fractions taken over the seeds after the join)."""
    kw = dict(seeds=5, length=LENGTH, seed_base=BASE)
    whole, traces = damage.compute(chunk_seeds=5, **kw)
    for chunk in (1, 2):
        out, tr = damage.compute(chunk_seeds=chunk, executor=_Reversed(), **kw)
        assert json.dumps(_without_time(out)) == json.dumps(_without_time(whole))
        for name in traces['sq']:
            np.testing.assert_array_equal(tr['sq'][name], traces['sq'][name])


def test_two_dask_workers_print_the_in_process_json(capsys):
    """--workers 2 (a LocalCluster), 4 chunks of 2 seeds: the same JSON as in process."""
    args = ['--seeds', '8', '--length', '200', '--seed-base', str(BASE), '--json',
            '--chunk-seeds', '2']
    local = json.loads(_run(args, capsys))
    dask = json.loads(_run(args + ['--workers', '2'], capsys))
    assert _without_time(dask) == _without_time(local)


def test_a_failing_chunk_is_named_by_its_seeds_and_exits_1(capsys, monkeypatch):
    real = damage.per_seed

    def flaky(spec, bounds):
        if bounds == (4, 6):
            raise MemoryError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(damage, 'per_seed', flaky)
    parser = argparse.ArgumentParser()
    damage.add_arguments(parser)
    args = ['--seeds', '6', '--length', '200', '--seed-base', str(BASE), '--json',
            '--chunk-seeds', '2']
    assert damage.run(parser.parse_args(args)) == 1
    out, err = capsys.readouterr()
    assert out == ''
    assert err == (f'damage: 1 of 3 chunks failed: seeds {BASE + 4}..{BASE + 5}: '
                   'MemoryError: injected\n')
