"""Hazard: the carried covariances lose symmetry or definiteness on ill-conditioned models.

The plain update Σ = (I - KC)R subtracts two nearly equal matrices when a measurement is much
more precise than the prior in some direction; the Joseph form used by ``filters.posterior``
adds two positive semi-definite terms instead, and every carried covariance is symmetrised.
The long run is ``bench/numerics_soak.py`` (10^6 steps); here 2*10^5 steps.
"""

import numpy as np
import pytest

from rs_estimator import LinearGaussianModel, existence_bound, RiskSensitiveFilter
from rs_estimator.filters import posterior, risk_sensitive_cov, _sym

DELTA = 1e-4


def ill_conditioned_measurement_model() -> LinearGaussianModel:
    """Two measurements that differ by DELTA in one column (Grewal & Andrews' example), with
    DD' = DELTA² I: the posterior covariance has condition number ~1e7."""
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    A = U @ np.diag([0.9999, 0.999, 0.99]) @ U.T
    C = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0 + DELTA]])
    return LinearGaussianModel(A, 1e-2 * np.eye(3), C, DELTA * np.eye(2))


def nearly_unobservable_model() -> LinearGaussianModel:
    """A slow mode (0.99999) seen through a 1e-4 coefficient; cond(BB') = 1e8."""
    return LinearGaussianModel(np.diag([0.99999, 0.9, 0.5]), np.diag([1e-4, 1.0, 1.0]),
                               np.array([[1e-4, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.eye(2))


def plain_update(R, C, DDt):
    """The textbook form Σ = (I - KC)R without symmetrisation: the hazard."""
    K = R @ C.T @ np.linalg.inv(C @ R @ C.T + DDt)
    return (np.eye(R.shape[0]) - K @ C) @ R


def is_spd(M) -> bool:
    if not np.array_equal(M, np.swapaxes(M, -1, -2)):
        return False
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return False
    return True


def test_plain_form_fails_where_joseph_form_holds():
    m = ill_conditioned_measurement_model()
    R = np.eye(3)
    Sigma_plain = plain_update(R, m.C, m.DDt)
    eig = np.linalg.eigvals(Sigma_plain)
    assert np.min(eig.real) < 0 or np.any(eig.imag != 0), 'the hazard must be real here'
    for k in range(20000):
        _, Sigma, _ = posterior(R, m.C, m.DDt)
        assert is_spd(Sigma), f'Joseph form lost definiteness at step {k}'
        R = _sym(m.A @ Sigma @ m.A.T + m.BBt)
    assert np.linalg.cond(Sigma) > 1e6


@pytest.mark.slow
def test_carried_covariances_stay_spd_over_a_long_run():
    """KF and RS (θ at 98 % of the existence bound) on both ill-conditioned models, stacked."""
    ma, mb = ill_conditioned_measurement_model(), nearly_unobservable_model()
    bounds = [existence_bound(m, R0=np.eye(3)) for m in (ma, mb)]
    models = [ma, mb, ma, mb]
    theta = np.array([0.0, 0.0, 0.98 * bounds[0], 0.98 * bounds[1]])
    A = np.stack([m.A for m in models])
    At = np.swapaxes(A, -1, -2)
    BBt = np.stack([m.BBt for m in models])
    C = np.stack([m.C for m in models])
    DDt = np.stack([m.DDt for m in models])
    Q_chol = np.eye(3)
    R = np.broadcast_to(np.eye(3), (4, 3, 3))
    worst_cond = np.zeros(4)
    for k in range(200_000):
        _, Sigma, _ = posterior(R, C, DDt)
        P_prop = risk_sensitive_cov(Sigma, theta, Q_chol, k)
        R = _sym(A @ P_prop @ At + BBt)
        if k % 5000 == 0 or k == 199_999:
            for name, M in (('Σ', Sigma), ('R', R), ('P̃', P_prop)):
                assert is_spd(M), f'{name} not SPD at step {k}'
            eig = np.linalg.eigvalsh(Sigma)
            worst_cond = np.maximum(worst_cond, eig[:, -1] / eig[:, 0])
    assert np.all(np.isfinite(R))
    assert worst_cond.max() > 1e6, 'the models must really be ill-conditioned'


def test_filter_object_keeps_exact_symmetry_near_the_bound():
    m = nearly_unobservable_model()
    theta = 0.98 * existence_bound(m, R0=np.eye(3))
    rs = RiskSensitiveFilter(m, theta=theta, R0=np.eye(3))
    rng = np.random.default_rng(1)
    for _ in range(2000):
        rs.step(rng.standard_normal(2))
        assert is_spd(rs.P) and is_spd(rs.R)
    assert rs.existence_margin() > 0.0
