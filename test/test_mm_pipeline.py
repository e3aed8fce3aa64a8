"""filter.mode mm in the estimator pipeline: the bank of mm.models.* against the library's
MultipleModelFilter (bit for bit) and against a bank written here from the missing-data
filter of conftest (lost steps, partial rows, late samples); run-time switching kf <-> mm at
a stated step; the configuration errors, each named."""

import copy
import math

import numpy as np
import pytest

from rs_estimator.config import ConfigError, load_config
from rs_estimator.filters import KalmanFilter
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.multiple_model import MultipleModelFilter
from rs_estimator.pipeline import Pipeline
from rs_estimator.plant import simulate

from conftest import missing_data_filter, stamped_vector

DT_NS = 10_000_000
T0_NS = 10 ** 9
NOMINAL = LinearGaussianModel(0.6, 0.1, 1.0, 0.1)
DAMAGED = LinearGaussianModel(0.97, 0.1, 1.0, 0.1)
PRIOR = [0.7, 0.3]
PI = [0.99, 0.01, 0.02, 0.98]


def params(**extra):
    p = {'model.dt': DT_NS / 1e9, 'model.A': [0.6], 'model.B': [0.1], 'model.C': [1.0],
         'model.D': [0.1], 'filter.mode': 'mm', 'filter.theta': 0.0,
         'mm.models.names': ['nominal', 'damaged'], 'mm.models.damaged.A': [0.97],
         'mm.prior': PRIOR, 'measurements.names': ['y'], 'measurements.y.topic': '/y'}
    p.update(extra)
    return p


def library_bank(switching=None):
    return MultipleModelFilter(ModelSet([NOMINAL, DAMAGED], probabilities=PRIOR),
                               switching=None if switching is None else
                               np.reshape(switching, (2, 2)))


def feed(pipe, ys, order=None, topic='/y'):
    """One stamped message per step (order: the arrival order of the steps)."""
    out = {}
    for k in (range(len(ys)) if order is None else order):
        for est in pipe.on_measurement(topic, stamped_vector(T0_NS + k * DT_NS, ys[k]),
                                       T0_NS + k * DT_NS):
            out[est.k] = est
    return out


@pytest.mark.parametrize('switching', [None, PI], ids=['bayes', 'imm'])
def test_the_pipeline_in_mm_mode_is_the_library_bank_bit_for_bit(switching):
    y = simulate(DAMAGED, 150, seed=4).y[:, 0]
    extra = {} if switching is None else {'mm.switching': switching}
    pipe = Pipeline(load_config(params(**extra)))
    ests = feed(pipe, y)
    bank = library_bank(switching)
    for k in range(len(y)):
        bank.step([y[k]])
        e = ests[k]
        assert e.mode == 'mm'
        np.testing.assert_array_equal(e.x, bank.x)
        np.testing.assert_array_equal(e.P, bank.P)
        np.testing.assert_array_equal(e.probabilities, bank.probabilities)
        assert math.isclose(e.probabilities.sum(), 1.0, rel_tol=1e-12)
        # ~/prediction: the bank's own predict-only step (IMM: after mixing with μΠ)
        ahead = copy.copy(bank)
        ahead.step(None)
        np.testing.assert_allclose(e.x_pred, ahead.x, rtol=1e-15, atol=1e-17)
        np.testing.assert_allclose(e.P_pred, ahead.P, rtol=1e-15, atol=1e-17)
        # Â, Ĉ of ~/model: the posterior means over the bank
        np.testing.assert_allclose(e.A_hat, [[0.6 * bank.probabilities[0]
                                              + 0.97 * bank.probabilities[1]]], rtol=1e-15)
    # the data are the damaged model's (IMM keeps the nominal model reachable)
    assert ests[149].probabilities[1] > (0.99 if switching is None else 0.5)
    d = pipe.diagnostics()
    assert d['mm.probability.damaged'] == ests[149].probabilities[1]


def hand_bank(models, prior, samples):
    """The static bank from independent per-model missing-data filters (conftest): μ by
    Bayes' rule on each model's innovation likelihood of the rows delivered, none on a
    lost step; x̂ = Σ μ_i x̂_i, P = Σ μ_i (Σ_i + d_i d_i')."""
    runs = [missing_data_filter(m.A, m.BBt, m.C, m.DDt, np.zeros(m.n_states),
                                np.eye(m.n_states), samples) for m in models]
    mu = np.array(prior, dtype=float)
    X, P, MU = [], [], []
    for k, sample in enumerate(samples):
        if sample is not None:
            rows, yr = sample
            lik = []
            for m, (xs, Ss) in zip(models, runs):
                x_prev, S_prev = (np.zeros(m.n_states), np.eye(m.n_states)) if k == 0 else \
                    (m.A @ xs[k - 1], m.A @ Ss[k - 1] @ m.A.T + m.BBt)
                Cr = m.C[list(rows)]
                S = Cr @ S_prev @ Cr.T + m.DDt[np.ix_(rows, rows)]
                nu = np.asarray(yr) - Cr @ x_prev
                lik.append(math.exp(-0.5 * nu @ np.linalg.solve(S, nu))
                           / math.sqrt(np.linalg.det(2 * math.pi * S)))
            mu = mu * np.array(lik)
            mu = mu / mu.sum()
        xk = sum(w * r[0][k] for w, r in zip(mu, runs))
        Pk = sum(w * (r[1][k] + np.outer(r[0][k] - xk, r[0][k] - xk)) for w, r in zip(mu, runs))
        X.append(xk)
        P.append(Pk)
        MU.append(mu.copy())
    return np.array(X), np.array(P), np.array(MU)


def test_lost_and_late_samples_in_mm_mode_equal_the_hand_bank():
    """Lost samples are predict-only steps of every filter (μ unchanged), a late sample
    re-runs the bank from the state stored before its step: the estimates equal the
    hand-written bank's on the same samples, and the in-order run's."""
    y = simulate(DAMAGED, 80, seed=9).y[:, 0]
    lost = {5, 6, 30, 31, 32, 60}
    have = [k for k in range(80) if k not in lost]
    order = list(have)
    late = order.pop(order.index(41))
    order.insert(order.index(45), late)         # step 41 arrives after step 44
    pipe = Pipeline(load_config(params()))
    ests = feed(pipe, y, order)
    assert pipe.diagnostics()['late_refiltered'] == 1
    samples = [None if k in lost else ((0,), [y[k]]) for k in range(80)]
    X, P, MU = hand_bank([NOMINAL, DAMAGED], PRIOR, samples)
    # step 44's estimate is the one the late sample returned (41..44 re-run)
    for k in [k for k in have if k < 41 or k >= 44]:
        np.testing.assert_allclose(ests[k].x, X[k], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ests[k].P, P[k], rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(ests[k].probabilities, MU[k], rtol=1e-9, atol=1e-14)
    inorder = feed(Pipeline(load_config(params())), y, have)
    for k in range(45, 80):
        if k in inorder:
            np.testing.assert_array_equal(ests[k].x, inorder[k].x)
            np.testing.assert_array_equal(ests[k].probabilities, inorder[k].probabilities)


def test_partial_rows_in_mm_mode_equal_the_hand_bank():
    """Two sensors, one output each; a step with one sensor's sample updates every filter
    with that row, and μ with that row's likelihood."""
    A = [0.9, 0.1, 0.0, 0.8]
    m0 = LinearGaussianModel(np.reshape(A, (2, 2)), 0.3 * np.eye(2),
                             np.array([[1.0, 0.0], [0.5, 1.0]]), 0.2 * np.eye(2))
    m1 = m0.replace(A=np.array([[0.5, 0.0], [0.2, 0.99]]))
    p = params(**{'model.A': A, 'model.B': [0.3, 0, 0, 0.3], 'model.C': [1, 0, 0.5, 1],
                  'model.D': [0.2, 0, 0, 0.2], 'mm.models.damaged.A': [0.5, 0, 0.2, 0.99],
                  'measurements.names': ['a', 'b'], 'measurements.a.topic': '/a',
                  'measurements.b.topic': '/b'})
    del p['measurements.y.topic']
    pipe = Pipeline(load_config(p))
    Y = simulate(m1, 60, seed=2).y
    rng = np.random.default_rng(3)
    samples, ests = [], {}
    for k in range(60):
        rows = [r for r in (0, 1) if rng.uniform() < 0.7] or [0]
        stamp = T0_NS + k * DT_NS
        for r in rows:
            for e in pipe.on_measurement(('/a', '/b')[r], stamped_vector(stamp, Y[k, r]),
                                         stamp):
                ests[e.k] = e
        samples.append((tuple(rows), Y[k, rows]))
    X, P, MU = hand_bank([m0, m1], PRIOR, samples)
    for k in range(60):
        np.testing.assert_allclose(ests[k].x, X[k], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ests[k].probabilities, MU[k], rtol=1e-9, atol=1e-14)


def test_switching_kf_to_mm_and_back_takes_effect_at_the_next_step():
    """filter.mode set after step 39: step 40 is the bank's, started from the KF's x̂_39,
    Σ_39 with μ = mm.prior; set back after step 79: step 80 is the KF's, started from the
    bank's mixture. A late sample for a step before a switch is too_late."""
    y = simulate(DAMAGED, 120, seed=5).y[:, 0]
    pipe = Pipeline(load_config(params(**{'filter.mode': 'kf'})))
    ests = feed(pipe, y, range(40))
    kf_39 = pipe.filter.state
    pipe.apply({'filter.mode': 'mm'})
    ests.update(feed(pipe, y, range(40, 80)))
    assert pipe.on_measurement('/y', stamped_vector(T0_NS + 39 * DT_NS, 0.0),
                               T0_NS + 80 * DT_NS) == []
    assert pipe.rejected == {'too_late': 1}
    mixture_79 = pipe.bank.combined_state()
    pipe.set_mode('kf')
    ests.update(feed(pipe, y, range(80, 120)))
    kf = KalmanFilter(NOMINAL)
    for k in range(40):
        kf.step([y[k]])
        # the pipeline's KF is the steady-state stepper (rs_estimator.fast, ~1e-16 here)
        np.testing.assert_allclose(ests[k].x, kf.x, rtol=1e-13, atol=1e-15)
        assert ests[k].mode == 'kf' and ests[k].probabilities is None
    bank = library_bank()
    bank.start_from(kf_39)
    np.testing.assert_array_equal(bank.probabilities, PRIOR)
    for k in range(40, 80):
        bank.step([y[k]])
        assert ests[k].mode == 'mm'
        np.testing.assert_array_equal(ests[k].x, bank.x)
        np.testing.assert_array_equal(ests[k].probabilities, bank.probabilities)
    np.testing.assert_array_equal(mixture_79.x, bank.x)
    kf.state = mixture_79.__class__(**{**mixture_79.__dict__, 'z': NOMINAL.A @ bank.x})
    for k in range(80, 120):
        kf.step([y[k]])
        np.testing.assert_allclose(ests[k].x, kf.x, rtol=1e-14, atol=1e-15)
        assert ests[k].mode == 'kf'


def test_the_fixed_rate_prediction_in_mm_mode_is_the_bank_predicting():
    y = simulate(DAMAGED, 30, seed=1).y[:, 0]
    pipe = Pipeline(load_config(params(**{'mm.switching': PI})))
    feed(pipe, y)
    est = pipe.predict_to(T0_NS + 32 * DT_NS)
    assert pipe.bank.k == 29                    # pure: the pipeline's bank did not move
    bank = library_bank(PI)
    for v in y:
        bank.step([v])
    for _ in range(3):
        bank.step(None)
    assert est.k == 32
    np.testing.assert_array_equal(est.x, bank.x)
    np.testing.assert_array_equal(est.probabilities, bank.probabilities)


@pytest.mark.parametrize('change,match', [
    ({'mm.models.names': []}, r"filter.mode='mm' needs a bank"),
    ({'mm.prior': [0.5, 0.6]}, r'mm.prior=\[0.5, 0.6\] must be non-negative and sum to 1'),
    ({'mm.prior': [1.0]}, r'mm.prior=\[1.0\] has 1 entries, mm.models.names has 2'),
    ({'mm.switching': [0.9, 0.2, 0.0, 1.0]},
     r'mm.switching=\[0.9, 0.2, 0.0, 1.0\] is not row-stochastic'),
    ({'mm.switching': [1.0, 0.0]}, r'mm.switching has 2 entries, expected 2x2'),
    ({'mm.models.damaged.A': [0.9, 0.1]}, r'mm.models.damaged.A has 2 entries, expected 1x1'),
    ({'mm.models.damaged.Q': [1.0]}, r"unknown estimator parameter 'mm.models.damaged.Q'"),
    ({'mm.models.other.A': [0.5]}, r"unknown estimator parameter 'mm.models.other.A'"),
    ({'mm.models.names': ['a', 'a']}, r"mm.models.names must be distinct"),
    ({'mm.models.names': 'nominal'}, r'mm.models.names must be a list of strings'),
    ({'mm.models.damaged.D': [0.0]}, r"bank model 'damaged' \(mm.models.damaged.\*\)"),
    ({'adaptation.enabled': True}, r'adaptation.enabled=True together are not supported'),
])
def test_mm_configuration_errors_name_the_parameter_and_value(change, match):
    p = params(**change)
    if change.get('mm.models.names') == []:
        del p['mm.models.damaged.A'], p['mm.prior']
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_mode_mm_at_run_time_without_a_bank_is_refused_and_nothing_changes():
    p = params(**{'filter.mode': 'kf'})
    for key in ('mm.models.names', 'mm.models.damaged.A', 'mm.prior'):
        del p[key]
    pipe = Pipeline(load_config(p))
    with pytest.raises(ConfigError, match=r"filter.mode='mm' needs a bank"):
        pipe.apply({'filter.mode': 'mm'})
    assert pipe.mode == 'kf'


def test_switching_mm_to_rs_starts_the_rs_filter_from_the_mixture():
    """θ is checked against the bound from the bank's mixture (x̂_k, P_k), and the RS filter
    switched to continues from it: (Σ_k^-1 - θQ)^-1 recomputed, as from the KF."""
    from rs_estimator.filters import FilterState, RiskSensitiveFilter
    y = simulate(DAMAGED, 60, seed=8).y[:, 0]
    pipe = Pipeline(load_config(params(**{'filter.theta': 2.0})))
    ests = feed(pipe, y, range(30))
    d = pipe.diagnostics()
    assert d['mode'] == 'mm' and d['mm.probability.nominal'] == ests[29].probabilities[0]
    mixture = pipe.bank.combined_state()
    with pytest.raises(ConfigError, match='largest admissible'):
        pipe.apply({'filter.mode': 'rs', 'filter.theta': 1e6})
    assert pipe.mode == 'mm'
    pipe.set_mode('rs')
    ests.update(feed(pipe, y, range(30, 60)))
    rs = RiskSensitiveFilter(NOMINAL, theta=2.0, Q=np.eye(1))
    rs.state = FilterState(**{**mixture.__dict__, 'P_prop': mixture.P})
    rs.set_risk(2.0)
    for k in range(30, 60):
        rs.step([y[k]])
        assert ests[k].mode == 'rs' and ests[k].probabilities is None
        np.testing.assert_allclose(ests[k].x, rs.x, rtol=1e-13, atol=1e-15)


def test_a_prior_or_switching_matrix_without_a_bank_is_refused():
    p = params(**{'filter.mode': 'kf', 'mm.models.names': []})
    del p['mm.models.damaged.A']
    with pytest.raises(ConfigError, match=r'mm.prior=\[0.7, 0.3\] is set but mm.models.names '
                                          r'is empty'):
        load_config(p)


def test_the_model_layout_with_probabilities_reads_back_by_name():
    """~/model filled as a message (where the CDR writer is not used): A, C, then
    probability[<name>]; decode_indexed still finds A and C, decode_probabilities μ."""
    from types import SimpleNamespace as NS

    from msg_adapters import ModelLayout, decode_indexed, decode_probabilities
    layout = ModelLayout(2, 1, 'map', ('nominal', 'damaged'))
    msg = NS(header=NS(stamp=NS(sec=0, nanosec=0), frame_id=''), name=[], position=[])
    A, C = np.array([[0.9, 0.1], [0.0, 0.8]]), np.array([[1.0, 0.5]])
    layout.fill(msg, 3 * 10 ** 9 + 5, A, C, np.array([0.25, 0.75]))
    assert msg.name == ['A[0,0]', 'A[0,1]', 'A[1,0]', 'A[1,1]', 'C[0,0]', 'C[0,1]',
                        'probability[nominal]', 'probability[damaged]']
    assert decode_probabilities(msg) == {'nominal': 0.25, 'damaged': 0.75}
    got = decode_indexed(msg)
    assert np.array_equal(got['A'], A) and np.array_equal(got['C'], C)
    layout.fill(msg, 3 * 10 ** 9 + 5, A, C)
    assert decode_probabilities(msg) == {} and len(msg.name) == 6


def test_the_nis_gate_in_mm_mode_predicts_through_an_outlier():
    """The gate tests the mixture's NIS (ν̄'S̄⁻¹ν̄, the weights before the update): an outlier
    is refused (counted gated) and its step is the bank's predict-only step."""
    y = simulate(DAMAGED, 60, seed=6).y[:, 0].copy()
    y[30] = 50.0
    pipe = Pipeline(load_config(params(**{'gating.enabled': True,
                                          'gating.probability': 0.999})))
    ests = feed(pipe, y)
    assert pipe.rejected == {'gated': 1} and ests[30].gated and ests[30].nis is None
    bank = library_bank()
    for k in range(60):
        if k == 30:
            ahead = copy.copy(bank)
            ahead.step([y[k]])
            assert ahead.nis > 10.83                 # χ²_1 at 0.999: the mixture's NIS
            bank.step(None)
        else:
            w = bank.probabilities                   # the weights before the update
            bank.step([y[k]])
            assert ests[k].nis == bank.nis
            nu = [f.innovation[0] for f in bank.filters]
            S = [f.state.S[0, 0] for f in bank.filters]
            nu_bar = w @ nu
            S_bar = sum(wi * (Si + (ni - nu_bar) ** 2) for wi, Si, ni in zip(w, S, nu))
            assert math.isclose(ests[k].nis, nu_bar ** 2 / S_bar, rel_tol=1e-12)
        np.testing.assert_array_equal(ests[k].x, bank.x)
        np.testing.assert_array_equal(ests[k].probabilities, bank.probabilities)
