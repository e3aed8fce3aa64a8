"""``rs-experiment convergence``: the sign test against scipy, the settling steps against a
serial AdaptiveFilter loop, the JSON keys."""

import argparse
import json

import numpy as np
import pytest
from scipy import stats

from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter, make_filter
from rs_estimator.executor import InProcessExecutor
from rs_estimator.experiments import convergence
from rs_estimator.plant import simulate


@pytest.mark.parametrize('faster,slower', [(0, 0), (3, 0), (12, 5), (68, 12), (40, 41),
                                           (0, 17), (250, 200)])
def test_sign_test_equals_scipy_binomtest(faster, slower):
    n = faster + slower
    ref = 1.0 if n == 0 else stats.binomtest(faster, n, 0.5).pvalue
    assert convergence.sign_test(faster, slower) == pytest.approx(ref, rel=1e-12)


def test_settling_steps_equal_a_serial_adaptive_filter_loop():
    model, A0, theta, seeds, steps = convergence.SCALAR, np.array([[0.3]]), 35.0, 4, 300
    res, _ = convergence.run_case(model, A0, theta, seeds, steps)
    settle = {'kf': [], 'rs': []}
    for s in range(seeds):
        y = simulate(model, steps, seed=s).y
        for driver, th in (('kf', 0.0), ('rs', theta)):
            start = model.replace(A=A0)
            af = AdaptiveFilter(make_filter(start, th),
                                AdaptiveEstimator(start, estimate='A', warmup=10, A0=A0),
                                feedback=True)
            last_out = -1
            for k in range(steps):
                af.step(y[k])
                if abs(af.estimator.A_hat.item() - 0.9) >= convergence.TOL:
                    last_out = k
            settle[driver].append(last_out + 1)
    sk, sr = np.array(settle['kf']), np.array(settle['rs'])
    assert res['median_settling'] == {'kf': float(np.median(sk)), 'rs': float(np.median(sr))}
    assert res['rs_faster_fraction'] == np.mean(sr < sk)
    assert res['rs_slower_fraction'] == np.mean(sr > sk)
    assert res['p_value'] == convergence.sign_test(int(np.sum(sr < sk)), int(np.sum(sr > sk)))


def test_json_has_the_documented_keys(capsys, tmp_path):
    parser = argparse.ArgumentParser()
    convergence.add_arguments(parser)
    png = tmp_path / 'conv.png'
    assert convergence.run(parser.parse_args(['--seeds', '3', '--steps', '60', '--json',
                                              '--plot', str(png)])) == 0
    out = json.loads(capsys.readouterr().out.splitlines()[0])
    plants = {c['plant'] for c in out['cases']}
    assert plants == {'scalar', 'oscillator', 'slow_osc'}
    for c in out['cases']:
        assert {'rs_faster_fraction', 'rs_slower_fraction', 'median_settling',
                'p_value'} <= set(c)
        assert set(c['median_settling']) == {'kf', 'rs'}
        assert np.max(np.abs(c['A0'])) > 0.0               # never the Â₀ = 0 start
    assert png.stat().st_size > 1000


class _Reversed(InProcessExecutor):
    """The chunks complete last first, as they may on Dask workers."""

    def map_unordered(self, fn, items, shared=None):
        return reversed(list(super().map_unordered(fn, items, shared)))


def test_chunks_in_any_order_give_run_case_on_all_seeds():
    """compute in chunks of 1 and 2 seeds, completed in reverse, against run_case on one
    batch of all the seeds (a separate code path), bit for bit."""
    seeds, steps = 5, 80
    ref = []
    for name, model, guesses, thetas in convergence.CASES:
        for A0 in guesses:
            for theta in thetas:
                res, err = convergence.run_case(model, A0, theta, seeds, steps)
                ref.append((dict(res, plant=name), err))
    for chunk in (1, 2):
        out, traces = convergence.compute(seeds, steps, executor=_Reversed(),
                                          chunk_seeds=chunk)
        assert json.dumps(out['cases']) == json.dumps([r for r, _ in ref])
        for (_, _, _, err), (_, ref_err) in zip(traces, ref):
            for d in ('kf', 'rs'):
                np.testing.assert_array_equal(err[d], ref_err[d])


def test_two_dask_workers_and_a_failing_chunk(capsys, monkeypatch):
    parser = argparse.ArgumentParser()
    convergence.add_arguments(parser)
    args = ['--seeds', '4', '--steps', '40', '--json', '--chunk-seeds', '2']
    assert convergence.run(parser.parse_args(args)) == 0
    local = json.loads(capsys.readouterr().out)
    assert convergence.run(parser.parse_args(args + ['--workers', '2'])) == 0
    assert json.loads(capsys.readouterr().out) == local
    real = convergence.per_seed

    def flaky(spec, bounds):
        if bounds == (2, 4):
            raise FloatingPointError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(convergence, 'per_seed', flaky)
    assert convergence.run(parser.parse_args(args)) == 1
    out, err = capsys.readouterr()
    assert out == '' and err == ('rs-experiment convergence: 1 of 2 chunks failed: seeds '
                                 '2..3: FloatingPointError: injected\n')
