"""``rs-experiment example2``: the command's numbers against a serial recomputation."""

import argparse
import importlib.util
import json

import numpy as np
import pytest

from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter, make_filter, multi_pass
from rs_estimator.executor import InProcessExecutor
from rs_estimator.experiments import example2
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

SEEDS, LENGTH, PASSES, BASE = 3, 120, 3, 7
ARGS = ['--seeds', str(SEEDS), '--length', str(LENGTH), '--passes', str(PASSES),
        '--seed-base', str(BASE)]


def _run(argv, capsys):
    parser = argparse.ArgumentParser()
    example2.add_arguments(parser)
    code = example2.run(parser.parse_args(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


@pytest.fixture(scope='module')
def result():
    out, _ = example2.compute(seeds=SEEDS, length=LENGTH, passes=PASSES, seed_base=BASE)
    return out


def test_json_has_the_documented_keys(capsys):
    out = json.loads(_run(ARGS + ['--json'], capsys))
    for key in ('kf', 'rs'):
        assert {'A_mean', 'A_std', 'output_error_mean'} <= set(out[key])
        assert all(np.isfinite(out[key][k]) for k in ('A_mean', 'A_std', 'output_error_mean'))
    for key in ('rs_closer_fraction', 'rs_lower_output_error_fraction'):
        assert 0.0 <= out[key] <= 1.0
    assert out['setting']['seeds'] == SEEDS and out['theta'] == 35.0
    assert [o['C_bar'] for o in out['other_settings']] == [0.8, 0.8, 0.9, 0.9]
    for o in out['other_settings']:
        assert o['theta'] < o['theta_uniform_bound']
    assert {'kf', 'rs'} <= set(out['online'])
    assert {'kf', 'rs'} <= set(out['online_covariance'])
    assert {'kf', 'rs'} <= set(out['convergence'])
    assert out['paper']['rs_A'] == 0.9049


def test_multi_pass_numbers_match_a_serial_recomputation(result):
    """Filter objects one record at a time (not the batched engine the command uses)."""
    A_kf, A_rs, oe_kf, oe_rs = [], [], [], []
    assumed = LinearGaussianModel(A=0.6, B=0.1, C=0.6, D=0.1)
    truth = LinearGaussianModel(A=0.9, B=0.1, C=1.0, D=0.1)
    for seed in range(BASE, BASE + SEEDS):
        y = simulate(truth, LENGTH, seed=seed).y
        kf = multi_pass(assumed, y, A0=0.6, passes=PASSES, theta=0.0, P0=0.01)
        rs = multi_pass(assumed, y, A0=0.6, passes=PASSES, theta=35.0, P0=0.01)
        A_kf.append(kf.A_final[0, 0])
        A_rs.append(rs.A_final[0, 0])
        oe_kf.append(kf.output_error[-1])
        oe_rs.append(rs.output_error[-1])
    A_kf, A_rs = np.array(A_kf), np.array(A_rs)
    assert result['kf']['A_mean'] == pytest.approx(A_kf.mean(), rel=1e-10)
    assert result['rs']['A_mean'] == pytest.approx(A_rs.mean(), rel=1e-10)
    assert result['kf']['A_std'] == pytest.approx(A_kf.std(ddof=1), rel=1e-8)
    assert result['kf']['output_error_mean'] == pytest.approx(np.mean(oe_kf), rel=1e-10)
    assert result['rs']['output_error_mean'] == pytest.approx(np.mean(oe_rs), rel=1e-10)
    closer = np.mean(np.abs(A_rs - 0.9) < np.abs(A_kf - 0.9))
    assert result['rs_closer_fraction'] == pytest.approx(closer)
    assert result['rs_lower_output_error_fraction'] == pytest.approx(
        np.mean(np.array(oe_rs) < np.array(oe_kf)))


def test_online_numbers_match_a_serial_adaptive_filter(result):
    assumed = LinearGaussianModel(A=0.6, B=0.1, C=0.6, D=0.1)
    truth = LinearGaussianModel(A=0.9, B=0.1, C=1.0, D=0.1)
    finals = {'kf': [], 'rs': []}
    for seed in range(BASE, BASE + SEEDS):
        y = simulate(truth, LENGTH, seed=seed).y
        for name, theta in (('kf', 0.0), ('rs', 35.0)):
            af = AdaptiveFilter(make_filter(assumed, theta, P0=0.01),
                                AdaptiveEstimator(assumed, warmup=20), feedback=True)
            finals[name].append(af.run(y).A_hat[-1, 0, 0])
    for name in ('kf', 'rs'):
        assert result['online'][name]['A_mean'] == pytest.approx(np.mean(finals[name]),
                                                                 rel=1e-9)


def test_text_output_and_plot(tmp_path, capsys):
    pytest.importorskip('matplotlib')
    path = tmp_path / 'example2.png'
    text = _run(ARGS + ['--plot', str(path)], capsys)
    assert '0.9474' in text and '0.9049' in text and 'Convergence from' in text
    assert f'plot written to {path}' in text
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_bad_sizes_are_rejected(capsys):
    parser = argparse.ArgumentParser()
    example2.add_arguments(parser)
    assert example2.run(parser.parse_args(['--seeds', '1'])) == 2
    assert 'need' in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec('rs_estimator.experiments.example1') is None,
                    reason='the dispatcher imports every sub-command')
def test_dispatcher_runs_example2(capsys):
    from rs_estimator.experiments import main
    assert main(['example2'] + ARGS + ['--json']) == 0
    assert 'rs_closer_fraction' in json.loads(capsys.readouterr().out)


def _em_pass(model, y, theta):
    """One pass with the exact statistics of (3.4) over the record, written here: the filter
    object's run, then an RTS smoother with the lag-one cross term (scalar model)."""
    from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
    f = KalmanFilter(model, P0=[[0.01]]) if theta == 0.0 else RiskSensitiveFilter(
        model, theta=theta, Q=1.0, R0=[[0.01]])
    run = f.run_steps(y)
    x, sig = run.x[:, 0], run.P[:, 0, 0]
    xp, R = run.x_pred[:, 0], run.P_pred[:, 0, 0]
    pp = 1.0 / (1.0 / sig - theta)                      # (Σ^-1 - θQ)^-1
    a = model.A.item()
    xs, ps, J, O_ = x[-1], sig[-1], 0.0, 0.0
    for j in range(len(x) - 2, -1, -1):
        L = pp[j] * a / R[j + 1]
        xj = x[j] + L * (xs - xp[j + 1])
        pj = pp[j] + L * (ps - R[j + 1]) * L
        J += xs * xj + ps * L
        O_ += xj * xj + pj
        xs, ps = xj, pj
    return J / O_, x


def test_exact_statistics_multi_pass_is_em_with_a_smoother_written_here():
    out, _ = example2.compute(seeds=SEEDS, length=LENGTH, passes=PASSES, seed_base=BASE,
                              statistics='exact')
    assert out['setting']['statistics'] == 'exact'
    truth = LinearGaussianModel(A=0.9, B=0.1, C=1.0, D=0.1)
    finals = {0.0: [], 35.0: []}
    common = {0.0: [], 35.0: []}
    for seed in range(BASE, BASE + SEEDS):
        y = simulate(truth, LENGTH, seed=seed).y
        for theta in finals:
            a = 0.6
            for _ in range(PASSES):
                a, _x = _em_pass(LinearGaussianModel(A=a, B=0.1, C=0.6, D=0.1), y, theta)
            finals[theta].append(a)
            _, xk = _em_pass(LinearGaussianModel(A=a, B=0.1, C=0.6, D=0.1), y, 0.0)
            common[theta].append(np.mean((y[1:, 0] - 0.6 * xk[1:]) ** 2))
    assert out['kf']['A_mean'] == pytest.approx(np.mean(finals[0.0]), rel=1e-9)
    assert out['rs']['A_mean'] == pytest.approx(np.mean(finals[35.0]), rel=1e-9)
    cf = out['common_filter']
    assert cf['kf_output_error_mean'] == pytest.approx(np.mean(common[0.0]), rel=1e-9)
    assert cf['rs_output_error_mean'] == pytest.approx(np.mean(common[35.0]), rel=1e-9)


class _Reversed(InProcessExecutor):
    """The chunks complete last first, as they may on Dask workers."""

    def map_unordered(self, fn, items, shared=None):
        done = list(super().map_unordered(fn, items, shared))
        return reversed(done)


def _without_time(out):
    out = dict(out)
    out.pop('elapsed_s')
    return out


@pytest.mark.parametrize('statistics', ['plugin', 'exact'])
def test_chunks_in_any_order_give_the_whole_batch_bit_for_bit(statistics):
    """5 seeds in chunks of 2, 2 and 1 (chunks of several seeds and of one), completed in
    reverse, against one chunk of all seeds: every number of the JSON equal (per-seed values
    joined in seed order, reduced after)."""
    kw = dict(seeds=5, length=LENGTH, passes=PASSES, seed_base=BASE, statistics=statistics)
    whole, traces = example2.compute(chunk_seeds=5, **kw)
    out, tr = example2.compute(chunk_seeds=2, executor=_Reversed(), **kw)
    assert json.dumps(_without_time(out)) == json.dumps(_without_time(whole))
    for key in traces:
        np.testing.assert_array_equal(tr[key], traces[key])


def test_two_dask_workers_print_the_in_process_json(capsys):
    """--workers 2 (a LocalCluster), 4 chunks of 2 seeds: the same JSON as in process."""
    args = ARGS[:1] + ['8'] + ARGS[2:] + ['--json', '--chunk-seeds', '2']
    local = json.loads(_run(args, capsys))
    dask = json.loads(_run(args + ['--workers', '2'], capsys))
    assert _without_time(dask) == _without_time(local)


def test_a_failing_chunk_is_named_by_its_seeds_and_exits_1(capsys, monkeypatch):
    real = example2.per_seed

    def flaky(spec, bounds):
        if bounds == (2, 4):
            raise FloatingPointError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(example2, 'per_seed', flaky)
    parser = argparse.ArgumentParser()
    example2.add_arguments(parser)
    args = ARGS[:1] + ['6'] + ARGS[2:] + ['--json', '--chunk-seeds', '2']
    assert example2.run(parser.parse_args(args)) == 1
    out, err = capsys.readouterr()
    assert out == ''
    assert err == (f'example2: 1 of 3 chunks failed: seeds {BASE + 2}..{BASE + 3}: '
                   'FloatingPointError: injected\n')
