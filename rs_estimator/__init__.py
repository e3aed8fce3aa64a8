"""rs_estimator: risk-sensitive filtering and parameter estimation (Ford, DSTO-TR-0764).

The core modules are pure numpy and import no ROS module; the ROS layers live in
``rs_estimator.nodes`` and ``rs_estimator.bag``. The paper's equations are written once, in
``rs_estimator.kernels``; ``filter_records`` is the batch function (many records, one model),
``KalmanFilter.run`` / ``RiskSensitiveFilter.run`` the per-record one.
"""

from rs_estimator.errors import RsEstimatorError
from rs_estimator.fast import filter_records
from rs_estimator.filters import (ExistenceError, FilterRun, FilterState, KalmanFilter,
                                  RiskSensitiveFilter, existence_bound,
                                  is_admissible)
from rs_estimator.metrics import expected_cost, measured_cost, output_error
from rs_estimator.model import LinearGaussianModel, ModelError, ModelSet
from rs_estimator.plant import PlantSimulator, Schedule, Simulation, simulate

__version__ = '0.1.0'

__all__ = [
    'ExistenceError', 'FilterRun', 'FilterState', 'KalmanFilter', 'LinearGaussianModel',
    'ModelError', 'ModelSet', 'PlantSimulator', 'RiskSensitiveFilter', 'RsEstimatorError',
    'Schedule', 'Simulation', 'existence_bound', 'expected_cost', 'filter_records',
    'is_admissible', 'measured_cost', 'output_error', 'simulate',
]
