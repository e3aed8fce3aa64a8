"""``rs-experiment example1``: Tables 1 and 2 of the paper against a serial recomputation."""

import argparse
import json

import numpy as np
import pytest

from rs_estimator.experiments import example1
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.metrics import measured_cost
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

SEEDS, STEPS, BASE = 5, 40, 100


def _run(argv, capsys):
    parser = argparse.ArgumentParser()
    example1.add_arguments(parser)
    code = example1.run(parser.parse_args(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


@pytest.fixture(scope='module')
def serial():
    """W^m (2.7) per (filter, Â, A, seed) with the filter objects, one record at a time."""
    values = (0.8, 0.9, 1.0)
    costs = {}
    for a_true in values:
        truth = LinearGaussianModel(A=a_true, B=1, C=1, D=1)
        for seed in range(BASE, BASE + SEEDS):
            sim = simulate(truth, STEPS + 1, seed=seed, x0=[0.0])
            for a_hat in values:
                m = LinearGaussianModel(A=a_hat, B=1, C=1, D=1.2)
                kf = KalmanFilter(m, x0=[0.0], P0=[[1.0]]).filter(sim.y)
                rs = RiskSensitiveFilter(m, theta=0.5, Q=1.0, x0=[0.0], R0=[[1.0]]).filter(
                    sim.y)
                costs[('kf', a_hat, a_true, seed)] = measured_cost(sim.x, kf)
                costs[('rs', a_hat, a_true, seed)] = measured_cost(sim.x, rs)
    return costs


def _check_row(row, serial, a_hat, a_true):
    assert row['assumed'] == {'A': a_hat, 'B': 1.0, 'C': 1.0, 'D': 1.2}
    assert row['true'] == {'A': a_true, 'B': 1.0, 'C': 1.0, 'D': 1.0}
    kf = np.array([serial[('kf', a_hat, a_true, s)] for s in range(BASE, BASE + SEEDS)])
    rs = np.array([serial[('rs', a_hat, a_true, s)] for s in range(BASE, BASE + SEEDS)])
    for name, ref in (('kf', kf), ('rs', rs)):
        assert set(row[name]) >= {'mean', 'std'}
        assert row[name]['mean'] == pytest.approx(ref.mean(), rel=1e-12)
        assert row[name]['std'] == pytest.approx(ref.std(ddof=1), rel=1e-9)
    assert row['rs_better_fraction'] == np.mean(rs < kf)
    assert row['rs_minus_kf']['mean'] == pytest.approx((rs - kf).mean(), rel=1e-9)


def test_json_matches_a_serial_computation(capsys, serial):
    out = _run(['--seeds', str(SEEDS), '--steps', str(STEPS), '--seed-base', str(BASE),
                '--json'], capsys)
    result = json.loads(out)          # exactly one JSON object, nothing else on stdout
    assert isinstance(result, dict)
    assert set(result) >= {'table1', 'table2', 'expected_cost'}
    assert len(result['table1']) == 3 and len(result['table2']) == 3
    for row, a_hat in zip(result['table1'], (0.8, 0.9, 1.0)):
        _check_row(row, serial, a_hat, 1.0)
    for row, a_true in zip(result['table2'], (0.8, 0.9, 1.0)):
        _check_row(row, serial, 0.9, a_true)
    # W (2.5) with equal priors over the three true models of Table 2.
    for name in ('kf', 'rs'):
        ref = np.mean([serial[(name, 0.9, a, s)] for a in (0.8, 0.9, 1.0)
                       for s in range(BASE, BASE + SEEDS)])
        assert result['expected_cost'][name] == pytest.approx(ref, rel=1e-12)
    assert result['config']['seeds'] == SEEDS and result['config']['steps'] == STEPS
    # Common random numbers: Table 1's Â = 0.9 row is Table 2's A = 1.0 row.
    assert result['table1'][1]['kf'] == result['table2'][2]['kf']
    grid = {(r['assumed']['A'], r['true']['A']): r for r in result['grid']}
    assert len(grid) == 9
    _check_row(grid[(1.0, 0.8)], serial, 1.0, 0.8)


def test_vectorised_records_equal_the_plant_simulator():
    x, y = example1.simulate_scalar(0.9, [3, 4, 5], 40)
    for i, seed in enumerate([3, 4, 5]):
        sim = simulate(LinearGaussianModel(A=0.9, B=1, C=1, D=1), 41, seed=seed, x0=[0.0])
        np.testing.assert_array_equal(x[i], sim.x[:, 0])
        np.testing.assert_array_equal(y[i], sim.y[:, 0])


def test_theta_zero_makes_both_columns_the_kalman_filter(capsys):
    result = json.loads(_run(['--seeds', '3', '--steps', '30', '--theta', '0', '--json'],
                             capsys))
    for row in result['table1'] + result['table2']:
        assert row['kf'] == row['rs'] and row['rs_better_fraction'] == 0.0


def test_table_output_shows_ours_beside_the_papers(capsys):
    out = _run(['--seeds', '4', '--steps', '50'], capsys)
    assert 'Table 1' in out and 'Table 2' in out and 'W(φ)' in out
    for paper in ('0.002515', '0.002442', '0.004887', '0.003923', '0.003306', '0.002965'):
        assert paper in out
    lines = [ln for ln in out.splitlines() if ln.startswith(('Â = ', 'A = '))]
    assert len(lines) == 6


def test_plot_writes_a_png(tmp_path, capsys):
    pytest.importorskip('matplotlib')
    path = tmp_path / 'figure1.png'
    _run(['--seeds', '2', '--steps', '40', '--plot', str(path), '--json'], capsys)
    data = path.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10000


def test_bad_arguments_are_rejected(capsys):
    parser = argparse.ArgumentParser()
    example1.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(['--seeds', '0'])
    assert example1.run(parser.parse_args(['--theta', '-1', '--seeds', '1',
                                           '--steps', '2'])) == 2
    assert 'theta' in capsys.readouterr().err


def test_the_rs_filter_beats_the_kf_in_every_row_as_in_the_paper():
    # The paper's comparison (RS lower in both tables and in W) at a modest size; the paired
    # difference is below zero by more than two standard errors in every row.
    result = example1.compute(list(range(300)), 1000)
    rows = result['table1'] + result['table2'] + [result['expected_cost']]
    for row in rows:
        d = row['rs_minus_kf']
        assert d['mean'] + 2 * d['std_error'] < 0, row
        assert row['rs_better_fraction'] > 0.5


def test_dispatcher_runs_example1(capsys):
    try:
        from rs_estimator.experiments import main
        import rs_estimator.experiments.damage  # noqa: F401
        import rs_estimator.experiments.example2  # noqa: F401
    except ImportError as exc:
        pytest.skip(f'the dispatcher needs every sub-command module: {exc}')
    assert main(['example1', '--seeds', '2', '--steps', '20', '--json']) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result['table1']) == 3


def test_two_dask_workers_print_the_in_process_json(capsys):
    """rs-experiment example1 --workers 2: the same JSON (chunks of 1024 seeds: here one)."""
    from rs_estimator.experiments import main
    args = ['example1', '--seeds', '30', '--steps', '200', '--json']
    assert main(args) == 0
    local = json.loads(capsys.readouterr().out)
    assert main(args + ['--workers', '2']) == 0
    assert json.loads(capsys.readouterr().out) == local


def test_paper_scaling_is_sum_of_squares_over_T_squared_at_T_250_with_z_scores(capsys):
    """--paper-scaling: T = 250 and each cost Σ_k=1..T e_k² / T², against the filter objects
    run one record at a time; z = (paper - mean) / std over seeds."""
    seeds = range(7, 12)
    res = json.loads(_run(['--paper-scaling', '--seeds', '5', '--seed-base', '7', '--json'],
                          capsys))
    assert res['config']['steps'] == 250
    m = LinearGaussianModel(A=0.9, B=1, C=1, D=1.2)
    per_seed = {'kf': [], 'rs': []}
    for seed in seeds:
        sim = simulate(LinearGaussianModel(A=0.8, B=1, C=1, D=1), 251, seed=seed, x0=[0.0])
        for name, filt in (('kf', KalmanFilter(m, x0=[0.0], P0=[[1.0]])),
                           ('rs', RiskSensitiveFilter(m, theta=0.5, Q=1.0, x0=[0.0],
                                                      R0=[[1.0]]))):
            e = sim.x[1:, 0] - filt.filter(sim.y)[1:, 0]
            per_seed[name].append(np.sum(e ** 2) / 250 ** 2)
    row = res['table2'][0]                   # assumed Â = 0.9, true A = 0.8
    for name in ('kf', 'rs'):
        v = np.array(per_seed[name])
        assert row[name]['mean'] == pytest.approx(v.mean(), rel=1e-9)
        assert row[name]['std'] == pytest.approx(v.std(ddof=1), rel=1e-9)
        assert row['z'][name] == pytest.approx(
            (row['paper'][name] - v.mean()) / v.std(ddof=1), rel=1e-9)
    assert [r['true']['A'] for r in res['table1_true_0.9']] == [0.9, 0.9, 0.9]
    assert 'z' in res['expected_cost']


def test_rows_carry_the_anees_of_each_filters_own_covariance(capsys):
    """The ANEES column: e'P^-1e with the KF's P and the RS filter's Σ, averaged over
    k = 1..T and the seeds, against the filter objects; the bounds are χ²_{STN}/(ST)."""
    from scipy import stats
    res = json.loads(_run(['--seeds', str(SEEDS), '--steps', str(STEPS), '--seed-base',
                           str(BASE), '--json'], capsys))
    row = res['table2'][0]                  # assumed Â = 0.9, true A = 0.8
    m = LinearGaussianModel(A=0.9, B=1, C=1, D=1.2)
    vals = {'kf': [], 'rs': []}
    for seed in range(BASE, BASE + SEEDS):
        sim = simulate(LinearGaussianModel(A=0.8, B=1, C=1, D=1), STEPS + 1, seed=seed,
                       x0=[0.0])
        for name, f in (('kf', KalmanFilter(m, x0=[0.0], P0=[[1.0]])),
                        ('rs', RiskSensitiveFilter(m, theta=0.5, Q=1.0, x0=[0.0],
                                                   R0=[[1.0]]))):
            run = f.run_steps(sim.y)
            e = sim.x[1:, 0] - run.x[1:, 0]
            vals[name].append(np.mean(e * e / run.P[1:, 0, 0]))
    for name in ('kf', 'rs'):
        assert row['anees'][name] == pytest.approx(np.mean(vals[name]), rel=1e-10)
    dof = SEEDS * STEPS
    assert row['anees']['bounds'] == pytest.approx(
        [stats.chi2.ppf(0.025, dof) / dof, stats.chi2.ppf(0.975, dof) / dof], rel=1e-9)


def test_mm_reports_w_of_kf_rs_at_theta_star_and_the_bank(capsys):
    from rs_estimator.model import ModelSet
    from rs_estimator.multiple_model import mm_sweep
    res = json.loads(_run(['--seeds', '4', '--steps', '50', '--mm', '--json'], capsys))
    mm = res['multiple_model']
    assert set(mm) >= {'theta_star', 'kf', 'rs_theta_0.5', 'rs_theta_star', 'mm_true_set',
                       'mm_assumed_noise'}
    assert 0.0 < mm['theta_star'] <= 0.98 * mm['existence_bound']
    assert mm['rs_theta_0.5']['W'] == pytest.approx(res['expected_cost']['rs'], rel=1e-12)
    true = ModelSet([LinearGaussianModel(A=a, B=1, C=1, D=1) for a in (0.8, 0.9, 1.0)])
    direct = mm_sweep(true, true, range(4), 50, x0=np.zeros(1), filter_x0=[0.0],
                      filter_P0=np.eye(1))
    assert mm['mm_true_set']['W'] == pytest.approx(direct.expected_cost()[0], rel=1e-12)


def test_mm_on_two_dask_workers_prints_the_in_process_json(capsys):
    """--mm --workers 2: the θ* sweep and the banks run on the cluster, the same JSON."""
    args = ['--seeds', '6', '--steps', '40', '--mm', '--json']
    local = json.loads(_run(args, capsys))
    assert json.loads(_run(args + ['--workers', '2'], capsys)) == local
