"""The contract: every implementation of the filter step gives the reference step's numbers.

The reference is the step loop, ``KalmanFilter.run_steps`` / ``RiskSensitiveFilter.run_steps``
(kernels.py's equations, one call per step). Every other path — the vectorised run, the
steady-state stepper (vector map and scalar kernel), the batch records, the batched step,
the elementwise scalar batch, the Monte Carlo cost loop, the multiple-model bank's filters
(two copies of the model: the mixture of equal filters is that filter), the replay's batch
engine and the node's pipeline, in its KF/RS modes and in the multiple-model mode over two
copies of the model (``filter.mode: mm``; KF cases) — is listed in IMPLEMENTATIONS below and
must give the same x̂, covariances, prediction and NIS on every case to TOL (relative to the
data scale), and follow the same policy for a NaN sample and for a θ that becomes
inadmissible along the path:

* NaN: refused, never filtered. A step-at-a-time path raises ValueError and keeps its state
  (so the run continues as if the sample had never come); the pipeline counts it
  ``non_finite`` and, its step having no sample, predicts through it (the reference's
  ``step(None)``); a whole-record path raises ValueError.
* Missing rows: a step without a sample (``step(None, u)``) and a partial step (only some
  rows of y_k: ``step(y[rows], u, rows=rows)``, the update with C[rows], DD'[rows][:, rows])
  give the reference step's numbers on every stepwise path (the stepper hands them to the
  reference; the pipeline forms them from lost samples and sensors that did not deliver);
  the whole-record paths take full records only and the replay's batch engine refuses such
  data with its reason (the step engine replays it).
* θ inadmissible at step k* (Theorem 1 fails along (2.15)): every library path raises
  ExistenceError at that same k*; the pipeline refuses the configuration up front with the
  path bound (it never reaches k*).

Seen failing: changing the predictor gain of fast._predictor_records by 1e-9 fails the
'run' and 'replay' rows; dropping the Joseph term K DD' K' of the scalar batch fails its row.
"""

import numpy as np
import pytest

from rs_estimator import LinearGaussianModel, existence_bound, kernels
from rs_estimator.bag.replay import batch_filter_run
from rs_estimator.config import ConfigError, load_config
from rs_estimator.estimation import _scalar_batch_filter
from rs_estimator.fast import FastStepper, filter_records, gain_sequence
from rs_estimator.filters import ExistenceError, KalmanFilter, RiskSensitiveFilter, batch_filter
from rs_estimator.model import ModelSet
from rs_estimator.montecarlo import _costs
from rs_estimator.multiple_model import batch_mm_filter
from rs_estimator.pipeline import Pipeline

from conftest import ill_conditioned_measurement_model, nearly_unobservable_model

TOL = 1e-12
TOL_ILL = 1e-10      # the two ill-conditioned models: cond(Σ) ~ 1e7, cond(BB') = 1e8
T = 160
DT_NS = 10_000_000


# -- the cases --------------------------------------------------------------------------------

def random_model(N, P, n_in, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((N, N))
    A = 0.97 * A / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((N, N)) * 0.5
    C = rng.standard_normal((P, N))
    D = np.diag(rng.uniform(0.3, 1.0, P))
    G = rng.standard_normal((N, n_in)) if n_in else None
    return LinearGaussianModel(A=A, B=B, C=C, D=D, G=G)


def cases():
    """Every kind of case the paths branch on: N = 1 (the scalar kernel, the elementwise
    batch) and N > 1, P = 1 (scalar S) and P > 1, without and with G u, KF and θ at 50 / 95 %
    of the bound. N = 2 was dropped (no path branches between N = 2 and N = 6)."""
    out = []
    for N in (1, 6):
        for P in (1, 3):
            for n_in in (0, 1):
                m = random_model(N, P, n_in, seed=100 * N + 10 * P + n_in)
                for frac in (0.0, 0.5, 0.95):
                    out.append(pytest.param(m, frac, id=f'N{N}-P{P}-u{n_in}-theta{frac:g}'))
    for label, m in (('ill-conditioned', ill_conditioned_measurement_model()),
                     ('nearly-unobservable', nearly_unobservable_model())):
        for frac in (0.0, 0.95):
            out.append(pytest.param(m, frac, id=f'{label}-theta{frac:g}',
                                    marks=pytest.mark.tolerance(TOL_ILL)))
    return out


def data(m: LinearGaussianModel, seed=7):
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((T, m.n_outputs))
    U = rng.standard_normal((T, m.n_inputs)) if m.G is not None else None
    return Y, U


def prior(m):
    n = m.n_states
    x0 = np.linspace(-0.2, 0.3, n)
    P0 = np.eye(n) * 0.8 + 0.1
    return x0, P0


def make(m, theta, Q):
    x0, P0 = prior(m)
    if theta == 0.0:
        return KalmanFilter(m, x0=x0, P0=P0)
    return RiskSensitiveFilter(m, theta=theta, Q=Q, x0=x0, R0=P0)


_CACHE = {}


def cached(fn):
    """Each case's bound, reference run and configuration once per session (they are pure)."""
    def wrapper(m, *args):
        key = (fn.__name__, id(m)) + tuple(np.asarray(a).tobytes() if a is not None else None
                                           for a in args)
        if key not in _CACHE:
            _CACHE[key] = (m, fn(m, *args))      # m kept alive: its id stays unique
        return _CACHE[key][1]
    return wrapper


@cached
def risk(m, frac):
    Q = np.eye(m.n_states) + 0.1 * np.diag(np.arange(m.n_states))
    if frac == 0.0:
        return 0.0, Q
    return frac * existence_bound(m, Q=Q, R0=prior(m)[1]), Q


@cached
def reference(m, theta, Q, Y, U):
    """The step loop; 'P_next' is the covariance carried into the next step (R_k+1)."""
    f = make(m, theta, Q)
    run = f.run_steps(Y, U)
    out = dict(x=run.x, P=run.P, x_pred=run.x_pred, P_pred=run.P_pred,
               innovation=run.innovation, nis=run.nis, prediction=run.prediction)
    out['P_next'] = np.concatenate([run.P_pred[1:], f.prediction_cov()[None]])
    return out


# -- the implementations ----------------------------------------------------------------------

def run_vectorised(m, theta, Q, Y, U):
    run = make(m, theta, Q).run(Y, U)
    return dict(x=run.x, P=run.P, x_pred=run.x_pred, P_pred=run.P_pred,
                innovation=run.innovation, nis=run.nis, prediction=run.prediction)


def filter_only(m, theta, Q, Y, U):
    return dict(x=make(m, theta, Q).filter(Y, U))


def stepper(m, theta, Q, Y, U):
    """The node's steady-state stepper (scalar kernel for N = P = 1, else the vector map)."""
    s = FastStepper(make(m, theta, Q))
    out = {k: [] for k in ('x', 'P', 'innovation', 'nis', 'prediction', 'P_next')}
    steady = False
    for k in range(T):
        s.step(Y[k], None if U is None or k == 0 else U[k - 1])
        steady |= s.steady
        out['x'].append(s.x)
        out['P'].append(s.P)
        out['innovation'].append(s.innovation)
        out['nis'].append(s.nis)
        out['prediction'].append(s.prediction(None if U is None else U[k]))
        out['P_next'].append(s.prediction_cov())
    seq = gain_sequence(m, theta, Q if theta else None, prior(m)[1], max_steps=T)
    if seq.steady and seq.n < T - 3:
        assert steady, 'the Riccati converged but the stepper never took its fixed-gain map'
    return {k: np.array(v) for k, v in out.items()}


def records(m, theta, Q, Y, U):
    x0, P0 = prior(m)
    X = filter_records(m, np.stack([Y, Y[::-1]]), theta, Q if theta else None, x0, P0,
                       None if U is None else np.stack([U, U]))
    return dict(x=X[0])


def batched_step(m, theta, Q, Y, U):
    x0, P0 = prior(m)
    X = batch_filter(m.A, m.BBt, m.C, m.DDt, Y[None], theta=theta, Q=Q, x0=x0, P0=P0, G=m.G,
                     U=None if U is None else U[None])
    return dict(x=X[0])


def scalar_batch(m, theta, Q, Y, U):
    if m.n_states != 1 or m.n_outputs != 1 or U is not None:
        pytest.skip('elementwise form: N = P = 1 without input only')
    x0, P0 = prior(m)
    X = _scalar_batch_filter(np.full(2, m.A[0, 0]), m.BBt, m.C, m.DDt,
                             np.stack([Y[:, 0], Y[:, 0]]), theta, Q, x0, P0)
    return dict(x=X[0][:, None])


def monte_carlo(m, theta, Q, Y, U):
    """The sweep's cost loop scores x̂ against a truth; compared through W^m."""
    if U is not None:
        pytest.skip('the Monte Carlo engine simulates without input')
    x0, P0 = prior(m)
    seq = gain_sequence(m, theta, Q if theta else None, P0, max_steps=T + 1)
    truth = np.cumsum(np.ones((T, 1, m.n_states)), axis=0) * 0.01
    cost, _, _ = _costs(m, Y[:, None, :], seq, x0[None, :], truth)
    return dict(wm=cost)


def mm_bank(m, theta, Q, Y, U):
    """The multiple-model bank's per-model filters (batched over runs × models): a bank of
    one model is that model's Kalman filter."""
    if theta != 0.0:
        pytest.skip('the bank is made of Kalman filters')
    x0, P0 = prior(m)
    X, P, _ = batch_mm_filter(ModelSet([m, m]), Y[None], U=None if U is None else U[None],
                              x0=x0, P0=P0)
    return dict(x=X[0], P=P[0])


def replay_batch(m, theta, Q, Y, U):
    """The replay's batch engine: its x_pred uses the input held at the step (U_step)."""
    cfg = config(m, theta, Q)
    U_step = None if U is None else np.concatenate([np.zeros((1, U.shape[1])), U[:-1]])
    x, P, x_pred, P_next, nis = batch_filter_run(cfg, Y, U_step)
    return dict(x=x, P=P, held_prediction=x_pred, P_next=P_next, nis=nis)


def _feed(pipe, Y, U, check=lambda est: None):
    """Fake messages (Float64MultiArray, receive-time stamps) through a pipeline."""
    out = {k: [] for k in ('x', 'P', 'held_prediction', 'P_next', 'nis')}
    for k in range(T):
        stamp = 10 ** 9 + k * DT_NS
        (est,) = pipe.on_measurement('/sens', Msg(Y[k]), stamp)
        if U is not None:
            pipe.on_control('/u', Msg(U[k]), stamp)
        check(est)
        out['x'].append(est.x)
        out['P'].append(est.P)
        out['held_prediction'].append(est.x_pred)
        out['P_next'].append(est.P_pred)
        out['nis'].append(est.nis)
    assert pipe.rejected_total == 0, pipe.rejected
    return {k: np.array(v) for k, v in out.items()}


def pipeline(m, theta, Q, Y, U):
    """The node's pipeline."""
    return _feed(Pipeline(config(m, theta, Q)), Y, U)


def as_mm(cfg):
    """The configuration in the multiple-model mode over two copies of its model."""
    return load_config({**cfg.params, 'filter.mode': 'mm', 'mm.models.names': ['a', 'b']})


def pipeline_mm(m, theta, Q, Y, U):
    """The pipeline's bank (filter.mode mm) over two copies of the model."""
    cfg = config(m, theta, Q)           # refuses an inadmissible θ as the pipeline does
    if theta != 0.0:
        pytest.skip('the bank is made of Kalman filters')

    def check(est):
        assert est.mode == 'mm' and np.array_equal(est.probabilities, [0.5, 0.5])
    return _feed(Pipeline(as_mm(cfg)), Y, U, check)


IMPLEMENTATIONS = {
    'run': run_vectorised,
    'filter': filter_only,
    'FastStepper': stepper,
    'fast.filter_records': records,
    'filters.batch_filter': batched_step,
    'estimation._scalar_batch_filter': scalar_batch,
    'montecarlo._costs': monte_carlo,
    'multiple_model.batch_mm_filter': mm_bank,
    'replay.batch_filter_run': replay_batch,
    'Pipeline': pipeline,
    'Pipeline(mm)': pipeline_mm,
}


class Msg:
    """A std_msgs/Float64MultiArray look-alike: plain attribute access is all a reader uses."""

    def __init__(self, values):
        self.data = [float(v) for v in np.ravel(values)]


@cached
def config(m, theta, Q):
    x0, P0 = prior(m)
    params = {
        'model.dt': DT_NS / 1e9, 'model.A': m.A.ravel().tolist(), 'model.B': m.B.ravel().tolist(),
        'model.C': m.C.ravel().tolist(), 'model.D': m.D.ravel().tolist(),
        'model.G': [] if m.G is None else m.G.ravel().tolist(),
        'filter.mode': 'rs' if theta else 'kf', 'filter.theta': float(theta),
        'filter.Q': Q.ravel().tolist(), 'filter.x0': x0.tolist(), 'filter.P0': P0.ravel().tolist(),
        'measurements.names': ['sens'], 'measurements.sens.topic': '/sens',
        'measurements.sens.type': 'std_msgs/msg/Float64MultiArray',
        'measurements.sens.fields': [f'data[0:{m.n_outputs}]'],
    }
    if m.G is not None:
        params.update({'control.topic': '/u', 'control.type': 'std_msgs/msg/Float64MultiArray',
                       'control.fields': [f'data[0:{m.n_inputs}]'], 'control.timeout': 0.0})
    return load_config(params)


def expected(ref, m, U, x0):
    """The reference's values under every name an implementation reports."""
    out = dict(ref)
    held = ref['prediction'].copy()
    if U is not None:
        # the pipeline publishes x̂_k+1|k with the input it holds at step k, u_k-1
        held += (np.concatenate([np.zeros((1, U.shape[1])), U[:-1]]) - U) @ m.G.T
    out['held_prediction'] = held
    truth = np.cumsum(np.ones((len(ref['x']), m.n_states)), axis=0) * 0.01
    out['wm'] = np.array([np.mean(np.sum((truth[1:] - ref['x'][1:]) ** 2, axis=1))])
    return out


# -- the contract -----------------------------------------------------------------------------

@pytest.mark.parametrize('name', list(IMPLEMENTATIONS))
@pytest.mark.parametrize('m,frac', cases())
def test_every_implementation_equals_the_reference_step(m, frac, name, request):
    marker = request.node.get_closest_marker('tolerance')
    tol = TOL if marker is None else marker.args[0]
    theta, Q = risk(m, frac)
    Y, U = data(m)
    ref = expected(reference(m, theta, Q, Y, U), m, U, prior(m)[0])
    got = IMPLEMENTATIONS[name](m, theta, Q, Y, U)
    for key, value in got.items():
        want = ref[key]
        scale = max(1.0, float(np.max(np.abs(want))))
        err = float(np.max(np.abs(np.asarray(value, dtype=float) - want))) / scale
        assert err <= tol, f'{name}: {key} differs from the reference step by {err:.3g}'


STEPWISE = ('FastStepper', 'Pipeline')


def nan_case():
    m = random_model(2, 1, 1, seed=5)
    theta, Q = risk(m, 0.5)
    Y, U = data(m)
    Y[40, 0] = np.nan
    return m, theta, Q, Y, U


@pytest.mark.parametrize('name', list(IMPLEMENTATIONS))
def test_a_nan_sample_is_refused_by_every_implementation(name):
    m, theta, Q, Y, U = nan_case()
    if name in ('Pipeline', 'Pipeline(mm)'):
        pytest.skip('on the grid: test_a_nan_sample_in_the_pipeline_is_a_predict_only_step')
    if name in STEPWISE:
        # refused and skipped: the run goes on as if the sample had never arrived
        keep = np.isfinite(Y[:, 0])
        Yk, Uk = Y[keep], U[keep]
        ref = expected(reference(m, theta, Q, Yk, Uk), m, Uk, prior(m)[0])
        got = _stepwise_with_refusal(name, m, theta, Q, Y, U)
        for key, value in got.items():
            np.testing.assert_allclose(value, ref[key][:len(value)], rtol=0, atol=TOL,
                                       err_msg=f'{name}: {key}')
        return
    if name == 'montecarlo._costs':
        U = None        # the engine simulates without input
    if name == 'estimation._scalar_batch_filter':
        m = random_model(1, 1, 0, seed=5)
        theta, Q = risk(m, 0.5)
        Y, U = data(m)
        Y[40, 0] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        IMPLEMENTATIONS[name](m, theta, Q, Y, U)


def _stepwise_with_refusal(name, m, theta, Q, Y, U):
    xs = []
    if name == 'FastStepper':
        s = FastStepper(make(m, theta, Q))
        u_prev = None
        for k in range(T):
            before = s.state
            try:
                xs.append(s.step(Y[k], u_prev))
            except ValueError:
                assert s.state.k == before.k and np.array_equal(s.state.x, before.x)
                continue
            u_prev = U[k]
        return dict(x=np.array(xs))
    raise AssertionError(name)


def test_a_nan_sample_in_the_pipeline_is_a_predict_only_step():
    """On the model's grid the refused sample leaves its step without a measurement: the
    pipeline's estimates after it equal the reference with ``step(None, u)`` there."""
    m, theta, Q, Y, U = nan_case()
    masks = [None if k == 40 else () for k in range(T)]
    ref = missing_reference(m, theta, Q, Y, U, masks)
    got = missing_pipeline(m, theta, Q, Y, U, masks, nan_at=40)
    keep = [k for k in range(T) if k != 40]
    np.testing.assert_allclose(got['x'], ref['x'][keep], rtol=0, atol=TOL)


# -- missing rows ----------------------------------------------------------------------------

def masks_for(m, seed=11):
    """Per step: None (no sample: predict only), () (every row) or the rows delivered."""
    rng = np.random.default_rng(seed)
    P = m.n_outputs
    out = []
    for k in range(T):
        r = rng.uniform()
        if k > 0 and r < 0.3:
            out.append(None)
        elif P > 1 and r < 0.65:
            rows = tuple(sorted(rng.choice(P, size=int(rng.integers(1, P)), replace=False)))
            out.append(tuple(int(i) for i in rows))
        else:
            out.append(())
    return out


def missing_reference(m, theta, Q, Y, U, masks):
    """The reference step with missing rows: ``step(None)`` / ``step(y[rows], rows=rows)``."""
    return _missing_steps(make(m, theta, Q), Y, U, masks)


def missing_stepper(m, theta, Q, Y, U, masks):
    return _missing_steps(FastStepper(make(m, theta, Q)), Y, U, masks)


def _missing_steps(f, Y, U, masks):
    """Step ``f`` (a filter or a FastStepper) through Y with the rows of ``masks``."""
    out = {k: [] for k in ('x', 'P', 'nis', 'P_next')}
    for k in range(T):
        u = None if U is None or k == 0 else U[k - 1]
        rows = masks[k]
        if rows is None:
            f.step(None, u)
        elif rows == ():
            f.step(Y[k], u)
        else:
            f.step(Y[k][list(rows)], u, rows=rows)
        out['x'].append(f.x)
        out['P'].append(f.P)
        out['nis'].append(np.nan if f.nis is None else f.nis)
        out['P_next'].append(f.prediction_cov())
    return {k: np.array(v) for k, v in out.items()}


@cached
def rows_config(m, theta, Q):
    """The case's configuration with one sensor per output row (topics /s0, /s1, ...)."""
    params = dict(config(m, theta, Q).params)
    names = [f's{i}' for i in range(m.n_outputs)]
    for key in [k for k in params if k.startswith('measurements.')]:
        del params[key]
    params['measurements.names'] = names
    for i, name in enumerate(names):
        params.update({f'measurements.{name}.topic': f'/{name}',
                       f'measurements.{name}.type': 'std_msgs/msg/Float64MultiArray',
                       f'measurements.{name}.fields': ['data[0:1]']})
    return load_config(params)


def missing_pipeline(m, theta, Q, Y, U, masks, nan_at=None, mm=False):
    """The pipeline fed one message per delivered row (a lost step: no message at all);
    ``mm``: in the multiple-model mode over two copies of the model."""
    cfg = rows_config(m, theta, Q) if m.n_outputs > 1 else config(m, theta, Q)
    pipe = Pipeline(as_mm(cfg) if mm else cfg)
    out = {k: [] for k in ('x', 'P', 'nis', 'P_next')}
    for k in range(T):
        stamp = 10 ** 9 + k * DT_NS
        rows = masks[k]
        ests = []
        if k == nan_at:
            assert pipe.on_measurement('/sens', Msg([np.nan] * m.n_outputs), stamp) == []
        elif rows is not None and m.n_outputs == 1:
            ests = pipe.on_measurement('/sens', Msg(Y[k]), stamp)
        elif rows is not None:
            for i in (rows or range(m.n_outputs)):
                ests = pipe.on_measurement(f'/s{i}', Msg(Y[k][i]), stamp)
        if U is not None:
            pipe.on_control('/u', Msg(U[k]), stamp)
        if rows is None or k == nan_at:
            continue
        (est,) = ests
        assert est.k == k
        out['x'].append(est.x)
        out['P'].append(est.P)
        out['nis'].append(np.nan if est.nis is None else est.nis)
        out['P_next'].append(est.P_pred)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize('name', ['FastStepper', 'Pipeline', 'Pipeline(mm)'])
@pytest.mark.parametrize('m,frac', cases())
def test_missing_rows_every_stepwise_implementation_equals_the_reference(
        m, frac, name, request):
    if name == 'Pipeline(mm)' and frac != 0.0:
        pytest.skip('the bank is made of Kalman filters')
    marker = request.node.get_closest_marker('tolerance')
    tol = TOL if marker is None else marker.args[0]
    # Predict-only and partial steps raise R_k above the full-data path: θ is halved from
    # frac x that path's bound until the masked path admits it (Theorem 1 at every step).
    theta, Q = risk(m, frac)
    Y, U = data(m)
    masks = masks_for(m)
    for _ in range(30):
        try:
            ref = missing_reference(m, theta, Q, Y, U, masks)
            break
        except ExistenceError:
            theta *= 0.5
    assert any(r is None for r in masks)
    if m.n_outputs > 1:
        assert any(r not in (None, ()) for r in masks)
    if name == 'FastStepper':
        got = missing_stepper(m, theta, Q, Y, U, masks)
    else:
        got = missing_pipeline(m, theta, Q, Y, U, masks, mm=name == 'Pipeline(mm)')
        # the pipeline reports the steps that had a sample (a lost step has no estimate)
        have = [k for k in range(T) if masks[k] is not None]
        ref = {k: v[have] for k, v in ref.items()}
    for key, value in got.items():
        want = ref[key]
        ok = np.isfinite(want)
        assert np.array_equal(ok, np.isfinite(value)), f'{name}: {key} defined elsewhere'
        scale = max(1.0, float(np.max(np.abs(want[ok]))))
        err = float(np.max(np.abs(value[ok] - want[ok]))) / scale
        assert err <= tol, f'{name}: {key} differs from the reference step by {err:.3g}'


def test_the_replay_batch_engine_refuses_lost_samples_with_its_reason():
    from rs_estimator.bag.replay import _data_eligible, batch_eligible
    m = random_model(2, 3, 0, seed=1)
    theta, Q = risk(m, 0.0)
    assert batch_eligible(rows_config(m, theta, Q)) == 'more than one sensor'
    cfg = config(random_model(2, 1, 0, seed=1), 0.0, Q)
    stamps = 10 ** 9 + DT_NS * np.arange(10, dtype=np.int64)
    Y = np.zeros((10, 1))
    assert _data_eligible(cfg, stamps, Y) is None
    lost = np.delete(stamps, 4)
    assert 'not exactly one model.dt apart' in _data_eligible(cfg, lost, Y[:9])


def late_failure():
    """θ admissible at step 0 but not along (2.15): Theorem 1 fails at a later step."""
    m = LinearGaussianModel(A=1.05, B=1.0, C=1.0, D=1.0)
    Q = np.eye(1)
    x0, P0 = prior(m)
    bound = existence_bound(m, Q=Q, R0=P0)
    theta = 1.01 * bound
    _, Sigma0, _ = kernels.posterior(P0, m.C, m.DDt)
    assert theta < kernels.max_theta_for(Sigma0, np.eye(1)), 'must pass at step 0'
    return m, theta, Q


@pytest.mark.parametrize('name', list(IMPLEMENTATIONS))
def test_theta_inadmissible_along_the_path_fails_at_the_same_step_everywhere(name):
    m, theta, Q = late_failure()
    Y, U = data(m)
    with pytest.raises(ExistenceError) as ref:
        reference(m, theta, Q, Y, U)
    k_star = ref.value.k
    assert 0 < k_star < T
    if name in ('Pipeline', 'Pipeline(mm)', 'replay.batch_filter_run'):
        # configured paths: the configuration is refused with the bound along the path
        with pytest.raises(ConfigError, match='largest admissible'):
            IMPLEMENTATIONS[name](m, theta, Q, Y, U)
        return
    with pytest.raises(ExistenceError) as got:
        IMPLEMENTATIONS[name](m, theta, Q, Y, U)
    assert got.value.k == k_star, f'{name} failed at step {got.value.k}, the step at {k_star}'


@pytest.mark.parametrize('how', ['run', 'filter'])
@pytest.mark.parametrize('m,frac', cases()[::5])
def test_the_vectorised_calls_leave_the_reference_state(m, frac, how):
    """run() and filter() end, like run_steps(), at the record's last FilterState."""
    theta, Q = risk(m, frac)
    Y, U = data(m)
    ref = make(m, theta, Q)
    ref.run_steps(Y, U)
    f = make(m, theta, Q)
    getattr(f, how)(Y, U)
    a, b = f.state, ref.state
    assert a.k == b.k and a.prediction_ok == b.prediction_ok
    for name in ('x', 'P', 'P_prop', 'z', 'x_pred', 'P_pred', 'innovation', 'S'):
        want = getattr(b, name)
        err = np.max(np.abs(getattr(a, name) - want)) / max(1.0, np.max(np.abs(want)))
        assert err <= TOL_ILL, f'{how}: state.{name} differs by {err:.3g}'
