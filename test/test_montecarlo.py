"""Batched Monte Carlo engine against serial filter runs, exact split/merge, and the chunks
on every executor: in process, Dask with one and two workers, a failing chunk, a killed
worker."""

import math
import os
import signal

import dask
import numpy as np
import pytest

from rs_estimator import montecarlo
from rs_estimator.executor import (DaskExecutor, InProcessExecutor, SCHEDULER_ENV,
                                   make_executor)
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.metrics import expected_cost, measured_cost, output_error
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.montecarlo import (SweepIncomplete, SweepResult, exact_sum, merge_all,
                                     run_sweep, simulate_runs, split_seeds)
from rs_estimator.plant import simulate

BASE = LinearGaussianModel(1.0, 1.0, 1.0, 1.0)
EXAMPLE1 = ModelSet([BASE.replace(A=0.8), BASE.replace(A=0.9), BASE],
                    probabilities=[0.2, 0.3, 0.5], names=['A=0.8', 'A=0.9', 'A=1.0'])
ASSUMED = LinearGaussianModel(0.9, 1.0, 1.0, 1.2)


def model6(seed=0, P=2):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((6, 6))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    return LinearGaussianModel(A, 0.4 * rng.standard_normal((6, 3)),
                               rng.standard_normal((P, 6)), 0.5 * np.eye(P))


SIM_CASES = [(BASE, None), (LinearGaussianModel(0.8, 1.3, 0.7, 1.1), (0.5, 2.0)),
             (model6(), None), (model6(1), (np.ones(6), 2 * np.eye(6)))]


def test_vectorised_seeding_draws_as_default_rng():
    """SeedSequence + PCG64 seeding re-done over many seeds at once: same streams, for
    seeds of one to four 32-bit words and the word boundaries."""
    seeds = [0, 1, 7, 2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 40 + 3, 2 ** 63 - 1, 2 ** 64,
             2 ** 96 + 11, 2 ** 127] + list(range(1000, 1040))
    for seed, g in zip(seeds, montecarlo._generators(seeds)):
        np.testing.assert_array_equal(g.standard_normal(9),
                                      np.random.default_rng(seed).standard_normal(9))
    with pytest.raises(ValueError, match='>= 0'):
        montecarlo.pcg64_states([3, -1])


@pytest.mark.parametrize('model,prior', SIM_CASES)
def test_exact_simulation_equals_plant_simulate_bit_for_bit(model, prior):
    seeds = [0, 5, 17, 2 ** 40]
    X, Y = simulate_runs(model, 120, seeds, prior=prior, exact=True)
    for i, seed in enumerate(seeds):
        sim = simulate(model, 120, seed=seed, prior=prior)
        np.testing.assert_array_equal(X[:, i], sim.x)
        np.testing.assert_array_equal(Y[:, i], sim.y)


@pytest.mark.parametrize('model,prior', SIM_CASES)
def test_fast_simulation_equals_plant_simulate(model, prior):
    """The default (one product over all runs per step): bit for bit for the scalar plant,
    to rounding for N = 6 (BLAS rounds a matrix product and a matrix-vector product apart)."""
    seeds = [0, 5, 17, 2 ** 40]
    X, Y = simulate_runs(model, 120, seeds, prior=prior)
    for i, seed in enumerate(seeds):
        sim = simulate(model, 120, seed=seed, prior=prior)
        if model.n_states == 1:
            np.testing.assert_array_equal(X[:, i], sim.x)
            np.testing.assert_array_equal(Y[:, i], sim.y)
        else:
            np.testing.assert_allclose(X[:, i], sim.x, rtol=0, atol=1e-13 * abs(sim.x).max())
            np.testing.assert_allclose(Y[:, i], sim.y, rtol=0, atol=1e-13 * abs(sim.y).max())


@pytest.mark.parametrize('model,prior', SIM_CASES[2:])
def test_fast_simulation_of_a_run_does_not_depend_on_its_chunk(model, prior):
    seeds = list(range(11))
    X, Y = simulate_runs(model, 60, seeds, prior=prior)
    for part in ([3], [0, 1], [4, 5, 6], list(range(7, 11))):
        Xp, Yp = simulate_runs(model, 60, part, prior=prior)
        np.testing.assert_array_equal(Xp, X[:, part])
        np.testing.assert_array_equal(Yp, Y[:, part])


def test_per_run_costs_equal_serial_filters():
    thetas = [0.0, 0.3, 0.6]
    seeds = range(6)
    T = 150
    r = run_sweep([ASSUMED, ASSUMED.replace(A=0.8)], EXAMPLE1, thetas, seeds, T)
    for a, assumed in enumerate((ASSUMED, ASSUMED.replace(A=0.8))):
        for m, (_, true_model, _) in enumerate(EXAMPLE1):
            for s in seeds:
                sim = simulate(true_model, T + 1, seed=s)
                for t, theta in enumerate(thetas):
                    f = RiskSensitiveFilter(assumed, theta=theta) if theta else \
                        KalmanFilter(assumed)
                    xh = f.filter(sim.y)
                    assert r.wm[a, t, m, s] == pytest.approx(measured_cost(sim.x, xh),
                                                             rel=1e-12)
                    assert r.oe[a, t, m, s] == pytest.approx(
                        output_error(sim.y, xh, assumed.C), rel=1e-12)
                assert r.wm_kf[a, m, s] == r.wm[a, 0, m, s]
    better = (r.wm < r.wm_kf[:, None]).mean(axis=-1)
    np.testing.assert_array_equal(r.rs_better_fraction(), better)


def test_scalar_costs_are_the_step_recursion_summed_in_order_whatever_the_chunk():
    """N = P = 1: W^m, output error and NEES of each run are those of a plain float loop over
    k (x̂_k = F_k x̂_k-1 + K_k y_k from the sweep's gain sequence, squared errors added for
    k = 1..T in order), bit for bit, in chunks of 1, 2, 5 runs and all of them."""
    from rs_estimator.fast import gain_sequence
    T, seeds, thetas = 90, range(11), [0.0, 0.4]
    true = ModelSet([BASE.replace(A=0.8), LinearGaussianModel(0.95, 1.3, 0.7, 1.1)])
    kw = dict(filter_x0=0.3, filter_P0=3.0, nees=True)
    whole = run_sweep(ASSUMED, true, thetas, seeds, T, **kw)
    for c in (1, 2, 5):
        assert_same_sweep(run_sweep(ASSUMED, true, thetas, seeds, T, chunk_runs=c, **kw), whole)
    c = float(ASSUMED.C[0, 0])
    for t, theta in enumerate(thetas):
        seq = gain_sequence(ASSUMED, theta, None, 3.0, max_steps=T + 1)
        n_tv = seq.n - 1 if seq.steady else seq.n
        u = montecarlo._nees_factor(seq)[:, 0, 0].tolist()
        for m, (_, tm, _) in enumerate(true):
            nees_runs = []
            for s in seeds:
                sim = simulate(tm, T + 1, seed=s)
                xh, wm, oe, nees = 0.3, 0.0, 0.0, 0.0
                for k in range(T + 1):
                    i = k if k < n_tv else seq.n - 1
                    xh = float(seq.F[i, 0, 0]) * xh + float(seq.K[i, 0, 0]) * sim.y[k, 0]
                    if k:
                        e = sim.x[k, 0] - xh
                        z = e * u[i]
                        nees += z * z
                        wm += e * e
                        o = sim.y[k, 0] - c * xh
                        oe += o * o
                assert whole.wm[0, t, m, s] == wm / T
                assert whole.oe[0, t, m, s] == oe / T
                nees_runs.append(nees / T)
            assert whole.stats.nees1[0, t, m] == exact_sum(nees_runs)


def test_expected_cost_equals_metrics_expected_cost():
    seeds = range(40)
    T = 100
    r = run_sweep(ASSUMED, EXAMPLE1, [0.5], seeds, T)
    W, se = r.expected_cost()
    ref = expected_cost(lambda: RiskSensitiveFilter(ASSUMED, theta=0.5), EXAMPLE1, T, seeds)
    assert W[0, 0] == pytest.approx(ref.mean, rel=1e-12)
    assert se[0, 0] == pytest.approx(ref.std_error, rel=1e-9)
    np.testing.assert_allclose(r.mean_wm()[0, 0], ref.per_model_mean, rtol=1e-12)
    np.testing.assert_allclose(r.std_wm()[0, 0], ref.per_model_std, rtol=1e-9)
    Wk, sek = r.kf_expected_cost()
    refk = expected_cost(lambda: KalmanFilter(ASSUMED), EXAMPLE1, T, seeds)
    assert Wk[0] == pytest.approx(refk.mean, rel=1e-12)
    lo, hi = r.confidence_interval()
    assert lo[0, 0] == pytest.approx(W[0, 0] - 1.959963984540054 * se[0, 0])
    assert hi[0, 0] > W[0, 0] > lo[0, 0]


def test_six_state_engine_matches_serial():
    model = model6(2, P=3)
    true = ModelSet([model, model.replace(A=0.97 * model.A)])
    r = run_sweep(model, true, [0.0, 0.01], range(4), 80, Q=np.eye(6), filter_P0=2 * np.eye(6))
    for m, (_, tm, _) in enumerate(true):
        for s in range(4):
            sim = simulate(tm, 81, seed=s)
            xh = RiskSensitiveFilter(model, theta=0.01, R0=2 * np.eye(6)).filter(sim.y)
            assert r.wm[0, 1, m, s] == pytest.approx(measured_cost(sim.x, xh), rel=1e-11)


def test_two_halves_merge_exactly_to_the_whole():
    seeds = list(range(24))
    thetas = [0.0, 0.25, 0.5]
    whole = run_sweep(ASSUMED, EXAMPLE1, thetas, seeds, 120)
    first, second = split_seeds(seeds, 2)
    halves = [run_sweep(ASSUMED, EXAMPLE1, thetas, part, 120) for part in (second, first)]
    merged = merge_all(halves)                          # order of the jobs does not matter
    assert merged.stats.equals(whole.stats)
    np.testing.assert_array_equal(merged.seeds, whole.seeds)
    np.testing.assert_array_equal(merged.wm, whole.wm)
    for a, b in zip(merged.expected_cost(), whole.expected_cost()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(merged.rs_better_fraction(), whole.rs_better_fraction())
    # chunking inside one job does not change a thing either
    chunked = run_sweep(ASSUMED, EXAMPLE1, thetas, seeds, 120, max_bytes=1)
    assert chunked.timing['chunk_runs'] == 1
    assert chunked.stats.equals(whole.stats)
    with pytest.raises(ValueError):
        whole.merge(halves[0])                          # shared seeds


def test_six_state_halves_merge_exactly(tmp_path):
    model = model6(3)
    whole = run_sweep(model, model, [0.0, 0.02], range(10), 60, Q=np.eye(6))
    parts = [run_sweep(model, model, [0.0, 0.02], s, 60, Q=np.eye(6), keep_runs=False)
             for s in split_seeds(range(10), 3)]
    for i, p in enumerate(parts):                       # jobs on other machines: via files
        p.save(str(tmp_path / f'part{i}.npz'))
    merged = merge_all([SweepResult.load(str(tmp_path / f'part{i}.npz')) for i in range(3)])
    assert merged.stats.equals(whole.stats)
    np.testing.assert_array_equal(merged.mean_wm(), whole.mean_wm())
    np.testing.assert_array_equal(merged.std_wm(), whole.std_wm())


def test_exact_sum_is_exact_and_associative():
    rng = np.random.default_rng(0)
    v = rng.standard_normal(5000) * 10.0 ** rng.integers(-30, 30, 5000)
    from fractions import Fraction
    exact = sum(Fraction(float(x)) for x in v)
    assert Fraction(exact_sum(v), 2 ** 1126) == exact
    assert exact_sum(v[:1234]) + exact_sum(v[1234:]) == exact_sum(v)


def test_inadmissible_theta_is_marked_not_raised():
    r = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.5, 50.0], range(3), 50)
    assert r.admissible.tolist() == [[True, True, False]]
    assert np.isnan(r.expected_cost()[0][0, 2])
    assert np.all(np.isnan(r.wm[0, 2]))


def test_output_error_can_be_skipped_without_changing_wm():
    a = run_sweep(ASSUMED, EXAMPLE1, [0.5], range(5), 80)
    b = run_sweep(ASSUMED, EXAMPLE1, [0.5], range(5), 80, output_error=False)
    np.testing.assert_array_equal(a.wm, b.wm)
    assert np.all(np.isnan(b.oe)) and not np.any(np.isnan(a.oe))


# -- chunks, executors, faults ---------------------------------------------------------------

def assert_same_sweep(a, b):
    """Bit-identical: exact statistics, per-run costs, W, its CI and the seeds."""
    assert a.stats.equals(b.stats)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    for name in ('wm', 'oe', 'wm_kf'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for x, y in zip(a.expected_cost() + a.confidence_interval(),
                    b.expected_cost() + b.confidence_interval()):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize('P,exact', [(2, False), (1, False), (1, True)])
def test_six_state_sweep_does_not_depend_on_the_chunks(P, exact):
    """Chunks of 1, 2, 3 and all runs: a lone run is padded (one-row products round apart);
    with one output, c x is summed term by term (a (1, N) product's BLAS kernel rounds a
    run by its place in the chunk)."""
    model = model6(4, P=P)
    true = ModelSet([model, model.replace(A=0.97 * model.A)])
    args = (model, true, [0.0, 0.01], range(7), 40)
    whole = run_sweep(*args, Q=np.eye(6), exact_simulation=exact)
    assert whole.timing['chunks'] == 1
    for c in (1, 2, 3):
        part = run_sweep(*args, Q=np.eye(6), chunk_runs=c, exact_simulation=exact)
        assert part.timing['chunks'] == -(-7 // c)
        assert_same_sweep(part, whole)


def test_a_failing_chunk_names_its_seeds_and_keeps_the_finished(monkeypatch):
    seeds = list(range(20, 44))
    whole = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.5], seeds, 80, chunk_runs=5)
    real = montecarlo._run_chunk

    def flaky(spec, bounds):
        if bounds[:2] == (10, 15):
            raise FloatingPointError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(montecarlo, '_run_chunk', flaky)
    seen = []
    with pytest.raises(SweepIncomplete, match=r'1 of 5 chunks failed: seeds 30\.\.34: '
                                              r'FloatingPointError: injected') as info:
        run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.5], seeds, 80, chunk_runs=5,
                  progress=lambda d, t: seen.append((d, t)))
    assert seen == [(d, 5) for d in range(1, 6)]             # every chunk was tried
    partial = info.value.partial
    assert partial.seeds.tolist() == seeds[:10] + seeds[15:]
    monkeypatch.setattr(montecarlo, '_run_chunk', real)
    rest = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.5], seeds[10:15], 80)
    assert_same_sweep(partial.merge(rest), whole)


def test_chunks_of_true_models_give_the_same_sweep(monkeypatch):
    """models_per_chunk cuts the ModelSet too; a failed group drops its whole seed range."""
    args = (ASSUMED, EXAMPLE1, [0.0, 0.5], range(12), 60)
    whole = run_sweep(*args)
    for g in (1, 2):
        part = run_sweep(*args, chunk_runs=4, models_per_chunk=g)
        assert part.timing['chunks'] == 3 * -(-3 // g)
        assert_same_sweep(part, whole)
    real = montecarlo._run_chunk

    def flaky(spec, bounds):
        if bounds == (4, 8, 2, 3):
            raise ArithmeticError('injected')
        return real(spec, bounds)
    monkeypatch.setattr(montecarlo, '_run_chunk', flaky)
    with pytest.raises(SweepIncomplete, match=r'seeds 4\.\.7 \(true models 2\.\.2\)') as info:
        run_sweep(*args, chunk_runs=4, models_per_chunk=1)
    assert info.value.partial.seeds.tolist() == [0, 1, 2, 3, 8, 9, 10, 11]
    assert info.value.partial.stats.n[0, 0].tolist() == [8, 8, 8]


def test_in_process_executor_reports_each_failure():
    got = sorted(InProcessExecutor().map_unordered(math.sqrt, [4.0, -1.0, 9.0]),
                 key=lambda r: r[0])
    assert [g[1] for g in got] == [2.0, None, 3.0]
    assert isinstance(got[1][2], ValueError)


@pytest.fixture(scope='module')
def dask_client():
    """One 2-worker LocalCluster for this module (the CI machine has 2 cores)."""
    ex = DaskExecutor(workers=2, timeout=120)
    yield ex.client
    ex.close()


def _wait_two(client):
    client.wait_for_workers(2, timeout=120)


def test_dask_one_and_two_workers_give_the_in_process_sweep(dask_client, monkeypatch):
    _wait_two(dask_client)
    seeds = range(3, 40)
    local = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.3, 0.6], seeds, 150, chunk_runs=37)
    two = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.3, 0.6], seeds, 150, chunk_runs=5,
                    executor=DaskExecutor(client=dask_client))
    assert two.timing['chunks'] == 8 and two.timing['workers'] == 2
    assert_same_sweep(two, local)
    # the scheduler named by DASK_SCHEDULER_ADDRESS, with the work pinned to one worker
    monkeypatch.setenv(SCHEDULER_ENV, dask_client.scheduler.address)
    with make_executor() as ex:
        assert isinstance(ex, DaskExecutor)
        one_worker = sorted(dask_client.scheduler_info()['workers'])[:1]
        with dask.annotate(workers=one_worker, allow_other_workers=False):
            one = run_sweep(ASSUMED, EXAMPLE1, [0.0, 0.3, 0.6], seeds, 150, chunk_runs=4,
                            executor=ex)
    assert_same_sweep(one, local)
    model = model6(5, P=1)                        # and N = 6 through the workers
    local6 = run_sweep(model, model, [0.0, 0.01], range(9), 50, Q=np.eye(6), chunk_runs=2)
    dask6 = run_sweep(model, model, [0.0, 0.01], range(9), 50, Q=np.eye(6), chunk_runs=2,
                      executor=DaskExecutor(client=dask_client))
    assert_same_sweep(dask6, local6)
    got = sorted(DaskExecutor(client=dask_client).map_unordered(math.sqrt, [4.0, -1.0]),
                 key=lambda r: r[0])
    assert got[0][1] == 2.0 and isinstance(got[1][2], ValueError)


def _dead(pid):
    """The process is gone or a zombie (SIGKILLed, not yet reaped by its nanny)."""
    try:
        with open(f'/proc/{pid}/stat') as fh:
            return fh.read().rsplit(')', 1)[1].split()[0] == 'Z'
    except FileNotFoundError:
        return True


def test_a_worker_killed_mid_sweep_changes_nothing(dask_client):
    _wait_two(dask_client)
    args = (ASSUMED, EXAMPLE1, [0.0, 0.5], range(48), 1500)
    local = run_sweep(*args)
    pids = dask_client.run(os.getpid)
    killed = []

    def progress(done, total):
        if not killed:              # a worker that holds a chunk now: it must be re-run
            busy = [w for w, keys in dask_client.processing().items() if keys and w in pids]
            victim = pids[(busy or sorted(pids))[0]]
            os.kill(victim, signal.SIGKILL)
            killed.append((victim, done < total))
    r = run_sweep(*args, chunk_runs=3, executor=DaskExecutor(client=dask_client),
                  progress=progress)
    assert len(killed) == 1 and killed[0][1]
    assert _dead(killed[0][0])
    assert_same_sweep(r, local)
