"""Hazard: the carried covariances lose symmetry or definiteness on ill-conditioned models.

The plain update Σ = (I - KC)R subtracts two nearly equal matrices when a measurement is much
more precise than the prior in some direction; the Joseph form used by ``filters.posterior``
adds two positive semi-definite terms instead, and every carried covariance is symmetrised.
The long run is ``bench/numerics_soak.py`` (10^6 steps); here 2*10^5 steps.
"""

import numpy as np
import pytest

from rs_estimator import existence_bound, RiskSensitiveFilter
from rs_estimator.filters import posterior, risk_sensitive_cov, _sym

from conftest import ill_conditioned_measurement_model, is_spd, nearly_unobservable_model


def plain_update(R, C, DDt):
    """The textbook form Σ = (I - KC)R without symmetrisation: the hazard."""
    K = R @ C.T @ np.linalg.inv(C @ R @ C.T + DDt)
    return (np.eye(R.shape[0]) - K @ C) @ R


def test_plain_form_fails_where_joseph_form_holds():
    m = ill_conditioned_measurement_model()
    R = np.eye(3)
    Sigma_plain = plain_update(R, m.C, m.DDt)
    assert np.min(np.linalg.eigvalsh(_sym(Sigma_plain))) < 0, 'the hazard must be real here'
    for k in range(20000):
        _, Sigma, _ = posterior(R, m.C, m.DDt)
        assert is_spd(Sigma), f'Joseph form lost definiteness at step {k}'
        R = _sym(m.A @ Sigma @ m.A.T + m.BBt)
    assert np.linalg.cond(Sigma) > 1e6


def soak_cases():
    """(labels, θ per case, stacked model matrices): KF and RS at 98 % of the existence bound
    on both ill-conditioned models."""
    ma, mb = ill_conditioned_measurement_model(), nearly_unobservable_model()
    bounds = [existence_bound(m, R0=np.eye(3)) for m in (ma, mb)]
    labels = ['KF ill-cond. measurement', 'KF nearly unobservable',
              f'RS θ=0.98·{bounds[0]:.4g} ill-cond.', f'RS θ=0.98·{bounds[1]:.4g} unobs.']
    models = [ma, mb, ma, mb]
    theta = np.array([0.0, 0.0, 0.98 * bounds[0], 0.98 * bounds[1]])
    stacked = {name: np.stack([getattr(m, name) for m in models])
               for name in ('A', 'BBt', 'C', 'DDt')}
    return labels, theta, stacked


def soak(steps: int, every: int):
    """Run the Riccati half of the step (the part that can lose definiteness) stacked over the
    soak cases; yield (k, Σ, R, P̃) every ``every`` steps and at the last one."""
    _, theta, M = soak_cases()
    At = np.swapaxes(M['A'], -1, -2)
    R = np.broadcast_to(np.eye(3), (len(theta), 3, 3))
    for k in range(steps):
        _, Sigma, _ = posterior(R, M['C'], M['DDt'])
        P_prop = risk_sensitive_cov(Sigma, theta, np.eye(3), k)
        R = _sym(M['A'] @ P_prop @ At + M['BBt'])
        if k % every == 0 or k == steps - 1:
            yield k, Sigma, R, P_prop


@pytest.mark.slow
def test_carried_covariances_stay_spd_over_a_long_run():
    """KF and RS (θ at 98 % of the existence bound) on both ill-conditioned models, stacked."""
    worst_cond = np.zeros(4)
    for k, Sigma, R, P_prop in soak(200_000, 5000):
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
