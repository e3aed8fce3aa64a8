"""The Bayesian multiple-model bank (and IMM) against a hand-written bank of two scalar
Kalman filters; the serial and the batched forms; the Monte Carlo scoring."""

import math

import numpy as np
import pytest

from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.multiple_model import (MultipleModelError, MultipleModelFilter,
                                         batch_mm_filter, mm_sweep)
from rs_estimator.plant import simulate

M1 = LinearGaussianModel(0.6, 0.1, 1.0, 0.1)
M2 = LinearGaussianModel(0.97, 0.1, 1.0, 0.1)
BANK = ModelSet([M1, M2], probabilities=[0.7, 0.3])
PI = np.array([[0.99, 0.01], [0.02, 0.98]])


def hand_bank(y, models, prior, switching=None):
    """Scalar KFs written out, Gaussian likelihoods, Bayes / IMM mixing."""
    M = len(models)
    x = [0.0] * M
    P = [1.0] * M
    mu = list(prior)
    out_x, out_mu = [], []
    for k, yk in enumerate(y):
        if switching is not None and k > 0:
            c = [sum(switching[i][j] * mu[i] for i in range(M)) for j in range(M)]
            w = [[switching[i][j] * mu[i] / c[j] for j in range(M)] for i in range(M)]
            x0 = [sum(w[i][j] * x[i] for i in range(M)) for j in range(M)]
            P0 = [sum(w[i][j] * (P[i] + (x[i] - x0[j]) ** 2) for i in range(M))
                  for j in range(M)]
            x, P, mu = x0, P0, c
        lik = []
        for i, m in enumerate(models):
            a, bb, cc, dd = m.A.item(), m.BBt.item(), m.C.item(), m.DDt.item()
            if k > 0:
                xp, Pp = a * x[i], a * a * P[i] + bb
            else:
                xp, Pp = x[i], P[i]
            S = cc * Pp * cc + dd
            K = Pp * cc / S
            nu = yk - cc * xp
            x[i] = xp + K * nu
            P[i] = (1 - K * cc) * Pp
            lik.append(math.exp(-0.5 * nu * nu / S) / math.sqrt(2 * math.pi * S))
        mu = [m_ * l_ for m_, l_ in zip(mu, lik)]
        total = sum(mu)
        mu = [m_ / total for m_ in mu]
        out_x.append(sum(m_ * x_ for m_, x_ in zip(mu, x)))
        out_mu.append(list(mu))
    return np.array(out_x), np.array(out_mu)


@pytest.mark.parametrize('switching', [None, PI], ids=['bayes', 'imm'])
def test_bank_equals_a_hand_written_bank_of_two_scalar_kfs(switching):
    sim = simulate(M2, 120, seed=4)
    ref_x, ref_mu = hand_bank(sim.y[:, 0], BANK.models, BANK.probabilities,
                              None if switching is None else switching.tolist())
    run = MultipleModelFilter(BANK, switching=switching).filter(sim.y)
    np.testing.assert_allclose(run.x[:, 0], ref_x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(run.probabilities, ref_mu, rtol=1e-9, atol=1e-12)
    X, P, MU = batch_mm_filter(BANK, np.stack([sim.y, sim.y, sim.y]), switching=switching)
    for r in range(3):
        np.testing.assert_allclose(X[r], run.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(MU[r], run.probabilities, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(P[r], run.P, rtol=1e-12, atol=1e-14)


def test_static_bank_finds_the_true_model_and_imm_follows_a_jump():
    from rs_estimator.plant import Schedule
    sim = simulate(M2, 300, seed=2)
    assert MultipleModelFilter(BANK).filter(sim.y).probabilities[-1, 1] > 0.999
    jump = Schedule([(0, M1), (150, M2)])
    sj = simulate(jump, 400, seed=3)
    static = MultipleModelFilter(BANK).filter(sj.y).probabilities
    imm = MultipleModelFilter(BANK, switching=PI).filter(sj.y).probabilities
    assert static[100:150, 0].mean() > 0.99 and imm[100:150, 0].mean() > 0.8
    # after the jump at k = 150 the IMM moves to M2 within a few steps, the static bank
    # (whose μ of M2 had fallen to ~1e-5) takes ten times longer
    first_static = int(np.argmax(static[150:, 1] > 0.5))
    first_imm = int(np.argmax(imm[150:, 1] > 0.5))
    assert first_imm <= 5 and first_static >= 10 * max(first_imm, 1)


def test_a_bad_measurement_changes_nothing_and_bad_banks_are_refused():
    f = MultipleModelFilter(BANK, switching=PI)
    f.step([0.1])
    before = (f.x, f.probabilities, [s.state for s in f.filters])
    with pytest.raises(ValueError):
        f.step([float('nan')])
    np.testing.assert_array_equal(f.x, before[0])
    np.testing.assert_array_equal(f.probabilities, before[1])
    assert all(a is b.state for a, b in zip(before[2], f.filters))
    with pytest.raises(MultipleModelError, match='rows summing to 1'):
        MultipleModelFilter(BANK, switching=[[0.5, 0.4], [0.0, 1.0]])
    with pytest.raises(MultipleModelError, match='shape'):
        MultipleModelFilter(BANK, switching=np.eye(3))


def test_mm_sweep_scores_the_bank_on_the_engines_records():
    seeds = list(range(4))
    r = mm_sweep(BANK, BANK, seeds, 60, x0=np.zeros(1))
    for a, model in enumerate(BANK.models):
        for i, s in enumerate(seeds):
            sim = simulate(model, 61, seed=s, x0=[0.0])
            run = MultipleModelFilter(BANK).filter(sim.y)
            wm = np.mean((sim.x[1:, 0] - run.x[1:, 0]) ** 2)
            assert r.wm[a, i] == pytest.approx(wm, rel=1e-10)
    W, se = r.expected_cost()
    assert W == pytest.approx(float(np.mean(BANK.probabilities @ r.wm)), rel=1e-12)


def test_mm_sweep_is_the_same_in_any_chunks_and_on_two_dask_workers():
    from rs_estimator.executor import DaskExecutor
    two = ModelSet([LinearGaussianModel(A=[[0.9, 0.1], [0.0, 0.8]], B=np.eye(2) * 0.3,
                                        C=[[1.0, 0.0]], D=[[0.5]]),
                    LinearGaussianModel(A=[[0.5, 0.1], [0.0, 0.8]], B=np.eye(2) * 0.3,
                                        C=[[1.0, 0.0]], D=[[0.5]])])
    for bank in (BANK, two):
        whole = mm_sweep(bank, bank, range(10), 40, switching=PI, chunk_runs=10)
        cut = mm_sweep(bank, bank, range(10), 40, switching=PI, chunk_runs=3)
        np.testing.assert_array_equal(whole.wm, cut.wm)
    with DaskExecutor(workers=2, timeout=120) as ex:
        dask = mm_sweep(two, two, range(10), 40, switching=PI, chunk_runs=3, executor=ex)
    np.testing.assert_array_equal(dask.wm, cut.wm)
    np.testing.assert_array_equal(dask.anees, cut.anees)
