"""rs-bag replay in the multiple-model mode on a bag written by rosbags' own writer: the step
engine's estimates and probabilities are the library's IMM bank on the same values, bit for
bit; the batch engine refuses the mode with its reason."""


import numpy as np
import pytest

from conftest import write_rosbags_vector_bag
from rs_estimator.bag.replay import replay, variants
from rs_estimator.model import LinearGaussianModel, ModelSet
from rs_estimator.multiple_model import MultipleModelFilter
from rs_estimator.plant import Schedule, simulate

CONFIG = {'model.dt': 0.01, 'model.A': [0.95], 'model.B': [0.3], 'model.C': [1.0],
          'model.D': [0.2], 'filter.mode': 'mm', 'mm.models.names': ['nominal', 'damaged'],
          'mm.models.damaged.A': [0.7], 'mm.prior': [0.9, 0.1],
          'mm.switching': [0.995, 0.005, 0.0, 1.0], 'measurements.names': ['imu'],
          'measurements.imu.topic': '/imu'}
NOMINAL = LinearGaussianModel(0.95, 0.3, 1.0, 0.2)
DAMAGED = NOMINAL.replace(A=np.array([[0.7]]))


def test_replay_in_mm_mode_is_the_imm_bank_bit_for_bit(tmp_path):
    # the damage scenario: A drops from 0.95 to 0.7 at step 150
    sim = simulate(Schedule(((0, NOMINAL), (150, DAMAGED))), 300, seed=3)
    Y = sim.y[:, 0]
    write_rosbags_vector_bag(tmp_path / 'bag', '/imu', Y, 2_000_000_000)
    res = replay(str(tmp_path / 'bag'), variants(CONFIG), progress=False)
    assert res.engine == 'step'
    (r,) = res.results
    bank = MultipleModelFilter(ModelSet([NOMINAL, DAMAGED], probabilities=[0.9, 0.1]),
                               switching=np.array([[0.995, 0.005], [0.0, 1.0]]))
    for k, y in enumerate(Y):
        bank.step([y])
        assert np.array_equal(r.x[k], bank.x) and np.array_equal(r.P[k], bank.P), k
        assert np.array_equal(r.probabilities[k], bank.probabilities), k
    assert r.probabilities[140, 0] > 0.9 and r.probabilities[-1, 1] > 0.9
    with pytest.raises(ValueError, match='filter.mode is mm'):
        replay(str(tmp_path / 'bag'), variants(CONFIG), engine='batch', progress=False)
