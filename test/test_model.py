"""The plant model (2.1), its validation, covariance constructor, ModelSet (2.1.1), Schedule."""

import numpy as np
import pytest

from rs_estimator.model import LinearGaussianModel, ModelError, ModelSet
from rs_estimator.plant import Schedule


def test_paper_scalars_become_1x1():
    m = LinearGaussianModel(A=1, B=1, C=1, D=1)
    for name in 'ABCD':
        assert getattr(m, name).shape == (1, 1)
    assert (m.n_states, m.n_outputs, m.n_inputs) == (1, 1, 0)
    assert m.G is None
    assert m.BBt.shape == m.DDt.shape == (1, 1)


def test_vectors_follow_the_papers_shapes():
    # The paper writes B, D as columns and C as a row (Section 2.1).
    m = LinearGaussianModel(A=np.eye(3), B=[1.0, 2.0, 3.0], C=[1.0, 0.0, 0.0], D=0.5)
    assert m.B.shape == (3, 1)
    assert m.C.shape == (1, 3)
    assert m.D.shape == (1, 1)
    np.testing.assert_array_equal(m.BBt, np.outer([1, 2, 3], [1, 2, 3]))
    np.testing.assert_array_equal(m.DDt, [[0.25]])
    assert (m.n_states, m.n_outputs) == (3, 1)


def test_full_matrices_and_known_input():
    rng = np.random.default_rng(1)
    A, B, C, D = (rng.standard_normal(s) for s in ((3, 3), (3, 2), (2, 3), (2, 2)))
    D = D + 3 * np.eye(2)
    G = rng.standard_normal((3, 1))
    m = LinearGaussianModel(A, B, C, D, G)
    assert (m.n_states, m.n_outputs, m.n_inputs) == (3, 2, 1)
    np.testing.assert_allclose(m.BBt, B @ B.T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.DDt, D @ D.T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.input_term([2.0]), 2.0 * G[:, 0], rtol=0, atol=1e-15)
    assert m.input_term(None) is None
    with pytest.raises(ModelError, match='u has length 2'):
        m.input_term([1.0, 2.0])


@pytest.mark.parametrize('kwargs, pattern', [
    (dict(A=np.ones((2, 3)), B=1, C=1, D=1), r'A .*shape \(2, 3\)'),
    (dict(A=np.zeros((2, 2, 2)), B=1, C=1, D=1), r'A .*shape \(2, 2, 2\)'),
    (dict(A=np.eye(2), B=[1, 2, 3], C=[1, 0], D=1), r'B has shape \(3, 1\)'),
    (dict(A=np.eye(2), B=[1, 1], C=[1, 0, 0], D=1), r'C has shape \(1, 3\)'),
    (dict(A=np.eye(2), B=[1, 1], C=[1, 0], D=[1, 1]), r'D has shape \(2, 1\)'),
    (dict(A=np.eye(2), B=[1, 1], C=[1, 0], D=1, G=[1, 2, 3]), r'G has shape \(3, 1\)'),
    (dict(A=[[np.nan]], B=1, C=1, D=1), r'A has non-finite'),
    (dict(A='x', B=1, C=1, D=1), r'A must be numeric'),
    (dict(A=1, B=1, C=1, D=0), r'DD\'.*positive definite'),
])
def test_bad_models_name_the_matrix_and_its_shape(kwargs, pattern):
    with pytest.raises(ModelError, match=pattern):
        LinearGaussianModel(**kwargs)


def test_model_error_is_a_value_error():
    assert issubclass(ModelError, ValueError)


def test_model_is_immutable():
    m = LinearGaussianModel(A=np.eye(2), B=[1, 1], C=[1, 0], D=1)
    with pytest.raises(ValueError):
        m.A[0, 0] = 3.0
    with pytest.raises(AttributeError):
        m.A = np.zeros((2, 2))
    # The caller's array stays theirs: mutating it does not change the model.
    A = np.eye(2)
    m2 = LinearGaussianModel(A=A, B=[1, 1], C=[1, 0], D=1)
    A[0, 0] = 5.0
    assert m2.A[0, 0] == 1.0


def test_replace_validates_and_keeps_the_rest():
    m = LinearGaussianModel(A=0.9, B=1, C=1, D=1.2)
    m2 = m.replace(A=0.8)
    assert m2.A[0, 0] == 0.8 and m2.D[0, 0] == 1.2
    assert m.A[0, 0] == 0.9
    assert m2 != m and m.replace(A=0.9) == m
    with pytest.raises(ModelError, match=r'B has shape \(1, 1\), expected 2 rows'):
        m.replace(A=np.eye(2))


@pytest.mark.parametrize('seed', range(5))
def test_from_covariances_round_trip(seed):
    rng = np.random.default_rng(seed)
    n, p = 3, 2
    F = rng.standard_normal((n, n))
    Qc = F @ F.T + 0.1 * np.eye(n)
    E = rng.standard_normal((p, p))
    Rc = E @ E.T + 0.1 * np.eye(p)
    A = rng.standard_normal((n, n))
    C = rng.standard_normal((p, n))
    m = LinearGaussianModel.from_covariances(A, Qc, C, Rc)
    np.testing.assert_allclose(m.BBt, Qc, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.DDt, Rc, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(m.A, A)


def test_from_covariances_accepts_singular_process_noise_and_rejects_bad_ones():
    qc = np.array([[1.0, 0.0], [0.0, 0.0]])
    m = LinearGaussianModel.from_covariances(np.eye(2), qc, [1.0, 0.0], 0.5)
    np.testing.assert_allclose(m.BBt, qc, atol=1e-15)
    np.testing.assert_allclose(m.DDt, [[0.5]], atol=1e-15)
    with pytest.raises(ModelError, match='process_cov'):
        LinearGaussianModel.from_covariances(np.eye(2), [[1.0, 2.0], [0.0, 1.0]], [1, 0], 1)
    with pytest.raises(ModelError, match='process_cov'):
        LinearGaussianModel.from_covariances(np.eye(2), [[1.0, 0.0], [0.0, -1.0]], [1, 0], 1)
    with pytest.raises(ModelError, match='measurement'):
        LinearGaussianModel.from_covariances(1.0, 1.0, 1.0, 0.0)


def _scalar(a):
    return LinearGaussianModel(A=a, B=1, C=1, D=1.2)


def test_model_set_defaults_to_equal_priors_and_iterates():
    ms = ModelSet([_scalar(0.8), _scalar(0.9), _scalar(1.0)])
    assert len(ms) == 3
    np.testing.assert_allclose(ms.probabilities, [1 / 3] * 3)
    rows = list(ms)
    assert [r[0] for r in rows] == ['model0', 'model1', 'model2']
    assert [float(r[1].A[0, 0]) for r in rows] == [0.8, 0.9, 1.0]
    ms2 = ModelSet([_scalar(0.8), _scalar(1.0)], [0.25, 0.75], names=['a', 'b'])
    assert [(n, p) for n, _, p in ms2] == [('a', 0.25), ('b', 0.75)]


@pytest.mark.parametrize('models, probs, names, pattern', [
    ([], None, None, 'at least one'),
    (['x'], None, None, r'models\[0\]'),
    ([_scalar(1.0)], [0.5, 0.5], None, '2 entries for 1 models'),
    ([_scalar(1.0), _scalar(0.9)], [0.5, 0.6], None, 'sum to 1'),
    ([_scalar(1.0), _scalar(0.9)], [1.5, -0.5], None, 'non-negative'),
    ([_scalar(1.0), _scalar(0.9)], [np.nan, 1.0], None, 'non-negative'),
    ([_scalar(1.0), _scalar(0.9)], None, ['a'], 'names has 1'),
])
def test_model_set_checks(models, probs, names, pattern):
    with pytest.raises(ModelError, match=pattern):
        ModelSet(models, probs, names)


def test_model_set_rejects_mixed_dimensions():
    two = LinearGaussianModel(A=np.eye(2), B=[1, 1], C=[1, 0], D=1)
    with pytest.raises(ModelError, match=r'models\[1\] has N=2'):
        ModelSet([_scalar(1.0), two])


def test_schedule_selects_the_model_in_force():
    m0, m1, m2 = _scalar(1.0), _scalar(0.5), _scalar(0.2)
    s = Schedule(((0, m0), (10, m1), (25, m2)))
    assert s.model_at(0) is m0 and s.model_at(9) is m0
    assert s.model_at(10) is m1 and s.model_at(24) is m1
    assert s.model_at(25) is m2 and s.model_at(10 ** 6) is m2
    assert Schedule.constant(m1).model_at(7) is m1


@pytest.mark.parametrize('segments, pattern', [
    ((), 'start with a model at step 0'),
    (((3, _scalar(1.0)),), 'start with a model at step 0'),
    (((0, _scalar(1.0)), (5, _scalar(0.5)), (5, _scalar(0.2))), 'strictly increasing'),
    (((0, _scalar(1.0)), (9, _scalar(0.5)), (4, _scalar(0.2))), 'strictly increasing'),
    (((0, _scalar(1.0)), (4, LinearGaussianModel(np.eye(2), [1, 1], [1, 0], 1))),
     'step 4 has dimensions'),
])
def test_schedule_checks(segments, pattern):
    with pytest.raises(ModelError, match=pattern):
        Schedule(segments)
