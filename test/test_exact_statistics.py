"""statistics='exact': the conditional expectations of the whole sums of (3.4) given y_0..k,
against a full RTS smoother with the lag-one cross covariance re-run from scratch at every
checked k (written here, from the textbook recursions, not from the library)."""

import numpy as np
import pytest

from rs_estimator.estimation import AdaptiveEstimator, AdaptiveFilter
from rs_estimator.filters import KalmanFilter, RiskSensitiveFilter
from rs_estimator.model import LinearGaussianModel
from rs_estimator.plant import simulate

ONE = LinearGaussianModel(0.9, 0.3, 1.0, 0.5)
TWO = LinearGaussianModel(A=[[0.8, 0.2], [-0.3, 0.7]], B=[[0.3, 0.0], [0.1, 0.2]],
                          C=[[1.0, 0.5]], D=[[0.4]], G=[[0.0], [0.1]])
CHECK = (0, 1, 2, 5, 17, 40, 59)
GAPS = (9, 10, 30)          # steps without measurement (rule 1)


def _kf_reference(m, Y, U, gaps, theta=0.0, Q=None):
    """Plain KF / RS forward pass: x̂_j, its propagated covariance P̃_j, x̂_j|j-1, R_j, Σ_j.
    (Information form for Σ; Q defaults to I.)"""
    n = m.n_states
    Q = np.eye(n) if Q is None else Q
    x, Pp = np.zeros(n), np.eye(n)
    out = {'x': [], 'Pp': [], 'xpred': [], 'R': [], 'S': []}
    for j, y in enumerate(Y):
        if j == 0:
            xpred, R = x, Pp
        else:
            xpred = m.A @ x + (m.G @ U[j - 1] if m.G is not None else 0.0)
            R = m.A @ Pp @ m.A.T + m.BBt
        if j in gaps:
            x, Sig = xpred, R
        else:
            Sig = np.linalg.inv(np.linalg.inv(R) + m.C.T @ np.linalg.inv(m.DDt) @ m.C)
            x = xpred + Sig @ m.C.T @ np.linalg.inv(m.DDt) @ (y - m.C @ xpred)
        Pp = np.linalg.inv(np.linalg.inv(Sig) - theta * Q)
        for key, v in zip(out, (x, Pp, xpred, R, Sig)):
            out[key].append(v)
    return {key: np.array(v) for key, v in out.items()}


def _smoother_sums(m, Y, f, k, lam, gaps):
    """Ĵ, Ô^A, T̂, Ô^C at k from an RTS smoother over 0..k (x̂_j|k, P_j|k, P_j+1,j|k)."""
    n = m.n_states
    xs, Ps = [None] * (k + 1), [None] * (k + 1)
    cross = [None] * (k + 1)                 # cross[j] = Cov(x_j, x_j-1 | y_0..k)
    xs[k], Ps[k] = f['x'][k], f['S'][k]
    for j in range(k - 1, -1, -1):
        L = f['Pp'][j] @ m.A.T @ np.linalg.inv(f['R'][j + 1])
        xs[j] = f['x'][j] + L @ (xs[j + 1] - f['xpred'][j + 1])
        Ps[j] = f['Pp'][j] + L @ (Ps[j + 1] - f['R'][j + 1]) @ L.T
        cross[j + 1] = Ps[j + 1] @ L.T
    # rule 1: no pair at a gap, none at the step after a gap
    pairs = [j for j in range(1, k + 1) if j not in gaps and (j - 1) not in gaps]
    states = [j for j in range(k + 1) if j not in gaps]
    J = np.zeros((n, n))
    OA = np.zeros((n, n))
    for i, j in enumerate(pairs):
        w = lam ** (len(pairs) - 1 - i)
        J += w * (np.outer(xs[j], xs[j - 1]) + cross[j])
        OA += w * (np.outer(xs[j - 1], xs[j - 1]) + Ps[j - 1])
    T = np.zeros((m.n_outputs, n))
    OC = np.zeros((n, n))
    for i, j in enumerate(states):
        w = lam ** (len(states) - 1 - i)
        T += w * np.outer(Y[j], xs[j])
        OC += w * (np.outer(xs[j], xs[j]) + Ps[j])
    return {'J': J, 'O_A': OA, 'T': T, 'O_C': OC}


@pytest.mark.parametrize('model', [ONE, TWO], ids=['N1', 'N2_input'])
@pytest.mark.parametrize('lam', [1.0, 0.97])
@pytest.mark.parametrize('theta', [0.0, 0.4])
@pytest.mark.parametrize('gaps', [(), GAPS], ids=['no_gaps', 'gaps'])
def test_exact_statistics_equal_the_rts_smoother_sums_at_every_checked_k(
        model, lam, theta, gaps):
    T = max(CHECK) + 1
    U = np.sin(0.3 * np.arange(T))[:, None] if model.G is not None else None
    sim = simulate(model, T, seed=11, U=U)
    Y = sim.y
    f = _kf_reference(model, Y, U, gaps, theta)
    filt = KalmanFilter(model) if theta == 0.0 else RiskSensitiveFilter(model, theta=theta)
    af = AdaptiveFilter(filt, AdaptiveEstimator(model, estimate='both', statistics='exact',
                                                forgetting=lam, warmup=1))
    checked = 0
    for k in range(T):
        u = None if U is None or k == 0 else U[k - 1]
        af.step(None if k in gaps else Y[k], u)
        np.testing.assert_allclose(af.filter.x, f['x'][k], rtol=1e-10, atol=1e-12)
        if k in CHECK and k not in gaps:
            ref = _smoother_sums(model, Y, f, k, lam, gaps)
            got = af.estimator.statistics_arrays
            for key in ref:
                scale = max(1.0, float(np.max(np.abs(ref[key]))))
                np.testing.assert_allclose(got[key], ref[key], rtol=1e-10, atol=1e-10 * scale,
                                           err_msg=f'{key} at k={k}')
            checked += 1
    assert checked == len([k for k in CHECK if k not in gaps])


def test_exact_statistics_revise_past_terms_unlike_the_one_step_moments():
    """The point of (3.4): a later y changes the expectation of an earlier term. The
    'covariance' statistics freeze each term when it is added, 'exact' ones do not."""
    sim = simulate(ONE, 31, seed=2)
    kinds = {}
    for stats in ('covariance', 'exact'):
        af = AdaptiveFilter(KalmanFilter(ONE), AdaptiveEstimator(ONE, estimate='A',
                                                                 statistics=stats, warmup=1))
        for y in sim.y:
            af.step(y)
        kinds[stats] = af.estimator.statistics_arrays['J'].item()
    f = _kf_reference(ONE, sim.y, None, ())
    ref = _smoother_sums(ONE, sim.y, f, 30, 1.0, ())['J'].item()
    assert kinds['exact'] == pytest.approx(ref, rel=1e-12)
    assert abs(kinds['covariance'] - ref) > 1e-3 * abs(ref)


def test_exact_statistics_need_the_link_after_the_first_step():
    est = AdaptiveEstimator(ONE, estimate='A', statistics='exact')
    est.update(None, [0.1], [0.2], P=[[0.5]])
    with pytest.raises(ValueError, match='needs x_prev'):
        est.update(None, [0.1], [0.2], P=[[0.5]])
    with pytest.raises(ValueError, match='needs P'):
        AdaptiveEstimator(ONE, statistics='exact').update(None, [0.1], [0.2])


def test_kf_exact_statistics_estimate_A_and_C_consistently_with_the_true_model():
    """Ĵ Ô^-1 and T̂ Ô^-1 of the exact statistics with the true model: close to A and C over
    a long record (the plug-in Ĉ is biased by DD'K/E[x̂²], test_estimation)."""
    m = LinearGaussianModel(0.9, 0.3, 1.0, 0.3)
    est = [], []
    for seed in range(4):
        sim = simulate(m, 4000, seed=seed)
        af = AdaptiveFilter(KalmanFilter(m), AdaptiveEstimator(m, estimate='both',
                                                               statistics='exact'))
        for y in sim.y:
            af.step(y)
        est[0].append(af.estimator.A_hat.item())
        est[1].append(af.estimator.C_hat.item())
    assert np.mean(est[0]) == pytest.approx(0.9, abs=0.01)
    assert np.mean(est[1]) == pytest.approx(1.0, abs=0.02)


def test_skips_without_states_are_carried_at_the_next_update_exactly_for_the_kf():
    """The pipeline's gate calls skip() without the states: two consecutive skipped steps are
    carried at once (A², the predicted covariance) -- exact for the Kalman filter."""
    from rs_estimator.estimation import AdaptationLoop
    T = 41
    sim = simulate(TWO, T, seed=5, U=np.cos(0.2 * np.arange(T))[:, None])
    U = np.cos(0.2 * np.arange(T))[:, None]
    f = _kf_reference(TWO, sim.y, U, GAPS)
    filt = KalmanFilter(TWO)
    loop = AdaptationLoop(AdaptiveEstimator(TWO, estimate='both', statistics='exact',
                                            warmup=1))
    for k in range(T):
        prev = filt.state
        u = None if k == 0 else U[k - 1]
        if k in GAPS:
            filt.step(None, u)
            loop.skip('gated')
        else:
            filt.step(sim.y[k], u)
            loop.update(prev, filt.state, sim.y[k], TWO.A)
    ref = _smoother_sums(TWO, sim.y, f, T - 1, 1.0, GAPS)
    for key, value in loop.estimator.statistics_arrays.items():
        np.testing.assert_allclose(value, ref[key], rtol=1e-10, atol=1e-10)


def test_config_accepts_exact_and_the_pipeline_runs_the_librarys_loop():
    """adaptation.statistics: exact reaches the node's and replay's pipeline: its Â, Ĉ equal
    AdaptiveFilter's on the same data (RS-driven, fed back)."""
    from types import SimpleNamespace as NS
    from rs_estimator.config import ConfigError, load_config
    from rs_estimator.pipeline import Pipeline
    params = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [0.3], 'model.C': [1.0],
              'model.D': [0.5],
              'measurements.names': ['pos'], 'measurements.pos.topic': '/pos',
              'measurements.pos.type': 'geometry_msgs/msg/Vector3Stamped',
              'measurements.pos.fields': ['vector.x'], 'filter.mode': 'rs',
              'filter.theta': 0.5, 'adaptation.enabled': True, 'adaptation.driver': 'rs',
              'adaptation.estimate': 'A', 'adaptation.statistics': 'exact',
              'adaptation.warmup': 5, 'adaptation.feedback': True}
    cfg = load_config(params)
    assert cfg.adaptation.statistics == 'exact'
    pipe = Pipeline(cfg)
    sim = simulate(cfg.model.replace(A=0.7), 120, seed=8)
    ref = AdaptiveFilter(RiskSensitiveFilter(cfg.model, theta=0.5),
                         AdaptiveEstimator(cfg.model, estimate='A', statistics='exact',
                                           warmup=5), feedback=True)
    for k, y in enumerate(sim.y):
        t = 10 ** 9 + k * 10 ** 7
        msg = NS(header=NS(stamp=NS(sec=t // 10 ** 9, nanosec=t % 10 ** 9)),
                 vector=NS(x=float(y[0]), y=0.0, z=0.0))
        pipe.on_measurement('/pos', msg)
        ref.step(y)
        np.testing.assert_allclose(pipe.estimator.A_hat, ref.estimator.A_hat, rtol=1e-9)
    assert abs(ref.estimator.A_hat.item() - 0.9) > 0.05          # it moved off the prior
    with pytest.raises(ConfigError, match='adaptation.statistics'):
        load_config(dict(params, **{'adaptation.statistics': 'smoothed'}))


@pytest.mark.parametrize('statistics', ['covariance', 'exact'])
@pytest.mark.parametrize('theta', [0.0, 35.0])
def test_batched_pass_statistics_equal_the_online_estimator_at_the_records_end(statistics,
                                                                               theta):
    """The multi-pass estimator's (3.4)-style statistics (batched over seeds) are what the
    online estimator holds after the last step of each record."""
    from rs_estimator.estimation import pass_statistics
    true = LinearGaussianModel(A=0.9, B=0.1, C=1.0, D=0.1)
    m = true.replace(A=0.6, C=0.6)
    Y = np.stack([simulate(true, 150, seed=s).y for s in range(3)])
    _, J, Og = pass_statistics(np.full((3, 1, 1), 0.6), m, Y, theta, P0=np.array([[0.01]]),
                               statistics=statistics)
    for s in range(3):
        f = KalmanFilter(m, P0=[[0.01]]) if theta == 0.0 else RiskSensitiveFilter(
            m, theta=theta, R0=[[0.01]])
        af = AdaptiveFilter(f, AdaptiveEstimator(m, estimate='A', statistics=statistics,
                                                 warmup=1))
        for y in Y[s]:
            af.step(y)
        got = af.estimator.statistics_arrays
        np.testing.assert_allclose(J[s], got['J'], rtol=1e-11)
        np.testing.assert_allclose(Og[s], got['O_A'], rtol=1e-11)
