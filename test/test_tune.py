"""rs-tune: the θ it picks equals a brute-force serial computation of W(φ) (2.5), on any
executor; a failing chunk is named and what finished is saved for --merge."""

import os
import re

import numpy as np
import pytest
import yaml

from rs_estimator.config import load_config
from rs_estimator.filters import RiskSensitiveFilter, existence_bound
from rs_estimator.metrics import expected_cost
from rs_estimator import montecarlo
from rs_estimator.model import LinearGaussianModel
from rs_estimator.montecarlo import SweepResult
from rs_estimator.tune import TuneError, load_problem, main, theta_grid, tune

SMALL = {
    'assumed': {'A': 0.9, 'B': 1.0, 'C': 1.0, 'D': 1.2},
    'models': [{'name': 'slow', 'probability': 2, 'A': 0.7, 'B': 1, 'C': 1, 'D': 1},
               {'name': 'fast', 'probability': 1, 'A': 0.99, 'B': 1, 'C': 1, 'D': 1}],
    'Q': 1.0, 'T': 60, 'seeds': 12, 'theta': {'points': 6, 'margin': 0.9},
}


def brute_force_theta(problem, thetas):
    costs = []
    for theta in thetas:
        ec = expected_cost(lambda: RiskSensitiveFilter(problem.assumed, theta=theta,
                                                       Q=problem.Q), problem.models,
                           problem.T, range(*problem.seeds), x0=problem.plant_x0)
        costs.append(ec.mean)
    return int(np.argmin(costs)), np.array(costs)


def test_tune_picks_the_brute_force_minimiser():
    problem = load_problem(SMALL)
    np.testing.assert_allclose(problem.models.probabilities, [2 / 3, 1 / 3])
    thetas = theta_grid(problem)
    bound = existence_bound(problem.assumed, problem.Q, problem.filter_P0)
    assert thetas[0] == 0.0 and thetas[-1] == pytest.approx(0.9 * bound)
    result = tune(problem)
    best, costs = brute_force_theta(problem, thetas)
    assert result.best == best
    np.testing.assert_allclose(result.W, costs, rtol=1e-12)
    assert result.W_kf == pytest.approx(costs[0], rel=1e-12)


def test_uncertain_intervals_are_sampled_inside_them():
    doc = dict(SMALL)
    del doc['models']
    doc['uncertain'] = {'base': {'A': 0.9, 'B': 1, 'C': 1, 'D': 1},
                        'A': {'low': 0.8, 'high': 1.0}, 'D': {'low': 0.5, 'high': 2.0},
                        'count': 7, 'seed': 3}
    problem = load_problem(doc)
    assert len(problem.models) == 7
    A = np.array([m.A[0, 0] for m in problem.models.models])
    D = np.array([m.D[0, 0] for m in problem.models.models])
    assert np.all((A >= 0.8) & (A <= 1.0)) and np.all((D >= 0.5) & (D <= 2.0))
    assert len(set(A)) == 7
    assert load_problem(doc).models.models[3] == problem.models.models[3]     # seeded


@pytest.mark.parametrize('change,match', [
    ({'assumed': {'A': 0.9}}, 'missing'),
    ({'seeds': -3}, 'seeds'),
    ({'theta': {'points': 1}}, 'points'),
    ({'models': []}, 'models'),
])
def test_bad_configuration_names_the_key(change, match):
    with pytest.raises(TuneError, match=match):
        load_problem({**SMALL, **change})


def test_command_writes_report_plot_and_node_yaml(tmp_path, capsys):
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    out, png = tmp_path / 'params.yaml', tmp_path / 'w.png'
    assert main([str(cfg), '-o', str(out), '--plot', str(png)]) == 0
    text = capsys.readouterr()
    assert 'best theta' in text.out and 'Kalman filter' in text.out
    assert 'rs-tune [' in text.err                            # progress bar on stderr
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    params = yaml.safe_load(out.read_text())['rs_estimator']['ros__parameters']
    problem = load_problem(SMALL)
    best, _ = brute_force_theta(problem, theta_grid(problem))
    assert params['filter.theta'] == pytest.approx(theta_grid(problem)[best])
    assert params['filter.mode'] == 'rs' and params['filter.Q'] == [1.0]
    loaded = load_config(str(out))
    assert loaded.filter.theta == pytest.approx(params['filter.theta'])
    assert loaded.model == LinearGaussianModel(0.9, 1.0, 1.0, 1.2)


def test_split_sweeps_merge_to_the_same_choice(tmp_path, capsys):
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    parts = []
    for i, rng in enumerate(('0:5', '5:12')):
        parts.append(str(tmp_path / f'p{i}.npz'))
        assert main([str(cfg), '--seeds', rng, '--save-sweep', parts[-1], '--quiet',
                     '--plot', '', '-o', '']) == 0
    capsys.readouterr()
    assert main([str(cfg), '--merge', *parts, '--plot', '', '-o', str(tmp_path / 'm.yaml')]) == 0
    merged = yaml.safe_load((tmp_path / 'm.yaml').read_text())
    whole = tune(load_problem(SMALL))
    assert merged['rs_estimator']['ros__parameters']['filter.theta'] == whole.theta


EXAMPLE1_SET = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            'config', 'tune_example1.yaml')


def _report_numbers(text):
    """θ*, W and its CI, and W(KF) as rs-tune prints them."""
    best = re.search(r'best theta = (\S+): W = (\S+) \(95% CI (\S+) \.\. (\S+)\)', text)
    kf = re.search(r'Kalman filter: W = (\S+)', text)
    return best.groups() + kf.groups()


def test_example1_set_on_two_dask_workers_gives_the_in_process_choice(tmp_path, capsys):
    """Same θ*, W and CI with --workers 2 (a LocalCluster) as in process, and the same
    node YAML; small chunks so both workers get several."""
    common = [EXAMPLE1_SET, '--seeds', '0:64', '--T', '300', '--points', '7', '--plot', '',
              '--chunk-runs', '8', '--quiet']
    assert main(common + ['-o', str(tmp_path / 'local.yaml')]) == 0
    local = capsys.readouterr().out
    assert main(common + ['-o', str(tmp_path / 'dask.yaml'), '--workers', '2',
                          '--models-per-chunk', '2']) == 0
    dask = capsys.readouterr().out
    assert _report_numbers(dask) == _report_numbers(local)
    assert dask.splitlines()[:8] == local.splitlines()[:8]          # the whole θ table
    assert (tmp_path / 'dask.yaml').read_text() == (tmp_path / 'local.yaml').read_text()


def test_a_failing_chunk_exits_1_names_its_seeds_and_saves_the_rest(tmp_path, capsys,
                                                                    monkeypatch):
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    real = montecarlo._run_chunk

    def flaky(spec, bounds):
        if bounds[0] == 4:
            raise MemoryError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(montecarlo, '_run_chunk', flaky)
    part = tmp_path / 'part.npz'
    rc = main([str(cfg), '--chunk-runs', '4', '--save-sweep', str(part), '--quiet',
               '--plot', '', '-o', ''])
    err = capsys.readouterr().err
    assert rc == 1
    assert '1 of 3 chunks failed: seeds 4..7: MemoryError: injected' in err
    assert 'resume with --seeds 4:8' in err and 'Traceback' not in err
    assert SweepResult.load(str(part)).seeds.tolist() == [0, 1, 2, 3, 8, 9, 10, 11]
    monkeypatch.setattr(montecarlo, '_run_chunk', real)
    rest = tmp_path / 'rest.npz'
    assert main([str(cfg), '--seeds', '4:8', '--save-sweep', str(rest), '--quiet',
                 '--plot', '', '-o', '']) == 0
    assert main([str(cfg), '--merge', str(part), str(rest), '--plot', '',
                 '-o', str(tmp_path / 'm.yaml')]) == 0
    merged = yaml.safe_load((tmp_path / 'm.yaml').read_text())
    whole = tune(load_problem(SMALL))
    assert merged['rs_estimator']['ros__parameters']['filter.theta'] == whole.theta


def test_bad_executor_options_are_one_line_errors(tmp_path, capsys):
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    with pytest.raises(SystemExit) as exit_info:
        main([str(cfg), '--workers', '0'])
    assert exit_info.value.code == 2
    assert '--workers must be an integer >= 1' in capsys.readouterr().err
    assert main([str(cfg), '--quiet', '--plot', '', '-o', '', '--workers', '2',
                 '--scheduler', 'tcp://127.0.0.1:9']) == 2
    err = capsys.readouterr().err
    assert err.startswith('rs-tune: give --workers or a scheduler, not both')
    assert len(err.splitlines()) == 1


def test_mm_compares_the_multiple_model_bank_on_the_same_seeds(tmp_path, capsys):
    """--mm: W(φ) of the bank of KFs over the ModelSet, against the serial bank."""
    from rs_estimator.multiple_model import MultipleModelFilter
    from rs_estimator.plant import simulate
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    assert main([str(cfg), '--mm', '--quiet', '--plot', '', '-o', str(tmp_path / 'p.yaml')]) == 0
    line = [s for s in capsys.readouterr().out.splitlines() if s.startswith('multiple-model')]
    W = float(re.search(r'W = ([0-9.eE+-]+)', line[0]).group(1))
    problem = load_problem(str(cfg))
    per_seed = []
    for seed in range(*problem.seeds):
        w = 0.0
        for _, model, p in problem.models:
            sim = simulate(model, problem.T + 1, seed=seed, x0=problem.plant_x0)
            run = MultipleModelFilter(problem.models, x0=problem.filter_x0,
                                      P0=problem.filter_P0).filter(sim.y)
            w += p * np.mean(np.sum((sim.x[1:] - run.x[1:]) ** 2, axis=1))
        per_seed.append(w)
    assert W == pytest.approx(np.mean(per_seed), rel=1e-5)      # printed to 6 digits


def _mm_line(text):
    return [s for s in text.splitlines() if s.startswith('multiple-model')]


def test_mm_bank_on_two_dask_workers_gives_the_in_process_bank(tmp_path, capsys):
    """--mm on the executor: through --scheduler (a 2-worker LocalCluster) the same printed
    bank line, and mm_sweep's per-run W^m, μ_T and ANEES bit for bit, as in process."""
    from distributed import get_task_stream
    from rs_estimator.executor import DaskExecutor
    from rs_estimator.tune import mm_expected_cost
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    common = [str(cfg), '--mm', '--quiet', '--plot', '', '-o', '']
    assert main(common) == 0
    local = capsys.readouterr().out
    problem = load_problem(str(cfg))
    ref = mm_expected_cost(problem)
    with DaskExecutor(workers=2, timeout=120) as ex:
        ex.client.wait_for_workers(2, timeout=120)
        with get_task_stream(ex.client) as stream:
            assert main(common + ['--scheduler', ex.client.scheduler.address]) == 0
        dask = capsys.readouterr().out
        chunks = [t for t in stream.data if t['key'].startswith('_call_shared')]
        assert len(chunks) == 1 + 2          # the sweep's one chunk, the bank's two (models)
        got = mm_expected_cost(problem, executor=ex)
    assert len(_mm_line(local)) == 1 and _mm_line(dask) == _mm_line(local)
    for name in ('wm', 'final_mu', 'anees'):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))


def test_a_failing_bank_chunk_exits_1_naming_its_seeds_and_model(tmp_path, capsys,
                                                                 monkeypatch):
    from rs_estimator import multiple_model
    cfg = tmp_path / 'tune.yaml'
    cfg.write_text(yaml.safe_dump(SMALL))
    real = multiple_model._mm_chunk

    def flaky(spec, item):
        if item[0] == 1:
            raise FloatingPointError('injected')
        return real(spec, item)
    monkeypatch.setattr(multiple_model, '_mm_chunk', flaky)
    assert main([str(cfg), '--mm', '--quiet', '--plot', '', '-o', '']) == 1
    captured = capsys.readouterr()
    assert 'best theta' in captured.out                 # the sweep itself is reported
    assert captured.err == ('rs-tune: 1 of 2 mm_sweep chunks failed: seeds 0..11 of true '
                            'model 1: FloatingPointError: injected\n')
