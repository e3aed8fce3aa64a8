"""One validated configuration for the estimator (and the simulator), from YAML or ROS params.

The boundary speaks descriptive snake_case (``filter.theta``, ``model.A``); inside, the
paper's symbols (θ, A, B, C, D, Q, R0). Sources:

- a ``ros__parameters`` YAML file: every section that applies to the node as rcl matches
  them (``rs_estimator:``, ``/ns/rs_estimator:``, ``/**:``, ``/**/rs_estimator:``; wildcard
  sections first, the node's own over them), nested or with dotted keys. An empty file, or
  one with no section for the node, is an error listing the sections it has;
- several params files, as the node gets them (:func:`read_params_files`);
- a flat mapping of ROS parameter values (what the node reads after declaring them), so the
  node and the offline replay share one validation.

**Matrices** are flat row-major lists, because ROS parameters cannot be nested lists. The
number of states N is ``model.n_states`` or, when that is 0, inferred from ``model.A``
(N² entries). The other shapes follow: C has P·N entries (P rows), B has N·M (M columns),
D has P·L, G has N·U (empty: no known input), ``filter.Q`` and ``filter.P0`` N·N (empty:
identity), ``filter.x0`` N (empty: zeros).

**y** is the concatenation, in the order of ``measurements.names``, of each sensor's field
specs; its length must equal P, the rows of C and D. (Do not name a sensor ``y``, ``n``,
``on`` or ``off``: rcl's YAML parser reads those as booleans.)

A name that is not a parameter of the node is an error with the closest valid name ("did you
mean filter.theta?"). The node (before rclpy declares anything), ``rs-demo``,
``rs-bag replay`` and ``rs-tune`` share these loaders.

Invalid configuration raises :class:`ConfigError`, naming the parameter and its value. YAML is
read with ``yaml.safe_load``; no configuration text is ever evaluated.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import yaml

from msg_adapters import FieldSpecError, compile_reader, compile_writer
from msg_adapters.typed import FrameMap
from rs_estimator.errors import RsEstimatorError
from rs_estimator.filters import existence_bound
from rs_estimator.model import LinearGaussianModel, ModelError, check_symmetric, check_theta
from rs_estimator.plant import Schedule


class ConfigError(RsEstimatorError, ValueError):
    """A configuration value is missing, of the wrong type, or inadmissible."""


# -- the parameter table -----------------------------------------------------------------

@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: the node declares it with a descriptor built from this."""

    name: str
    kind: str                      # double, integer, bool, string, double_array, string_array
    default: Any
    description: str
    min: Optional[float] = None
    max: Optional[float] = None
    choices: Tuple[str, ...] = ()
    dynamic: bool = False          # settable at run time (validated by the pipeline)
    unit: str = ''


MODEL_PARAMS = (
    ParamSpec('model.n_states', 'integer', 0, 'number of states N; 0 infers N from model.A',
              0, 64),
    ParamSpec('model.A', 'double_array', [1.0], 'state transition A (N x N), row-major',
              dynamic=True),
    ParamSpec('model.B', 'double_array', [1.0],
              'process-noise input matrix B (N x M), row-major; BB\' is the covariance',
              dynamic=True),
    ParamSpec('model.C', 'double_array', [1.0], 'output matrix C (P x N), row-major',
              dynamic=True),
    ParamSpec('model.D', 'double_array', [1.0],
              'measurement-noise input matrix D (P x L), row-major; DD\' must be > 0',
              dynamic=True),
    ParamSpec('model.G', 'double_array', [],
              'known-input matrix G (N x U), row-major; empty: no known input', dynamic=True),
    ParamSpec('model.dt', 'double', 0.0, 'sample period Δt of the model (2.1); required by '
              'the estimator (0: not set); the simulator\'s period', 0.0, 1e6, unit='s'),
    ParamSpec('model.state_names', 'string_array', [],
              'names of the states in the outputs; empty: x0, x1, ...'),
    ParamSpec('model.state_units', 'string_array', [],
              'units of the states (labels of rs-demo\'s table and plot); empty: none'),
)

ESTIMATOR_PARAMS = MODEL_PARAMS + (
    ParamSpec('filter.mode', 'string', 'rs', 'kf (Kalman, 2.4), rs (risk-sensitive, '
              'Theorem 1) or mm (the Bayesian multiple-model bank over mm.models); '
              'switchable at run time from the next step on, the estimate carries over',
              choices=('kf', 'rs', 'mm'), dynamic=True),
    # Open upper end: Theorem 1 bounds θ (checked on every set), and a parameter GUI maps
    # an open range by atan (rqt_reconfigure), a slider usable at θ ~ 0.1..10; a finite
    # [0, 1e12] would be 100 steps of 1e10.
    ParamSpec('filter.theta', 'double', 0.0, 'risk parameter θ >= 0 of (2.9); must satisfy '
              'the existence condition of Theorem 1', 0.0, math.inf, dynamic=True),
    ParamSpec('filter.Q', 'double_array', [],
              'risk weight Q (N x N, > 0), row-major; empty: identity', dynamic=True),
    ParamSpec('filter.x0', 'double_array', [], 'prior mean of x_0 (N); empty: zeros'),
    ParamSpec('filter.P0', 'double_array', [],
              'prior covariance of x_0 (N x N; RS: R_0), row-major; empty: identity'),
    ParamSpec('mm.models.names', 'string_array', [], 'the models of filter.mode mm: one '
              'Kalman filter per name, each model.* with the fields mm.models.<name>.* set '
              'over it; empty: no bank (mode mm refused)'),
    ParamSpec('mm.prior', 'double_array', [], 'prior model probabilities P_𝒜, one per '
              'mm.models.names entry (>= 0, summing to 1); empty: uniform'),
    ParamSpec('mm.switching', 'double_array', [], 'IMM switching matrix Π (M x M, row-major, '
              'rows summing to 1; Π_ij = P(model j at k | model i at k-1)); empty: the static '
              'Bayesian bank'),
    ParamSpec('measurements.names', 'string_array', ['sensor'],
              'sensors in the order their fields form y; each has measurements.<name>.*'),
    ParamSpec('control.topic', 'string', '', 'known-input topic (u_k via model.G); empty: none'),
    ParamSpec('control.type', 'string', 'geometry_msgs/msg/Vector3Stamped',
              'message type of the control topic'),
    ParamSpec('control.fields', 'string_array', ['vector.x'], 'field specs forming u'),
    ParamSpec('control.timeout', 'double', 0.5,
              'an input older than this counts as zero and is reported; 0: never stale',
              0.0, 1e6, unit='s'),
    ParamSpec('control.qos', 'string', 'reliable', 'QoS of the control subscription',
              choices=('sensor_data', 'reliable', 'best_effort')),
    ParamSpec('control.depth', 'integer', 10, 'queue depth of the control subscription',
              1, 100000),
    ParamSpec('adaptation.enabled', 'bool', False,
              'run the online adaptive estimator of A and C (3.3)-(3.6)'),
    ParamSpec('adaptation.driver', 'string', 'rs', 'state estimates driving it: rs (3.6, '
              'the risk-sensitive adaptive estimator) or kf (3.3)', choices=('rs', 'kf')),
    ParamSpec('adaptation.estimate', 'string', 'A', 'which parameters to estimate',
              choices=('A', 'C', 'both')),
    ParamSpec('adaptation.forgetting', 'double', 1.0,
              'exponential forgetting factor λ in (0, 1]; 1: no forgetting', 1e-6, 1.0),
    ParamSpec('adaptation.warmup', 'integer', 10, 'steps before the first estimate', 1,
              1000000000),
    ParamSpec('adaptation.statistics', 'string', 'plugin', 'plugin: x̂x̂\' (Example 2, '
              'Remark 3); covariance: x̂x̂\' + P with the one-step smoother cross term; '
              'exact: the conditional expectations of the whole sums of (3.4) [12]',
              choices=('plugin', 'covariance', 'exact')),
    ParamSpec('adaptation.feedback', 'bool', False,
              'feed Â, Ĉ back into the filter model (adaptive filtering)'),
    ParamSpec('time.use_header_stamp', 'bool', True, 'stamp steps with the message header '
              '(types that have one); else with the receive time'),
    ParamSpec('time.jump_threshold', 'double', 1.0, 'a stamp going back by more than this '
              'and the history resets filter and estimator (a looping bag)', 0.0, 1e9,
              unit='s'),
    ParamSpec('time.grid_tolerance', 'double', 0.5, 'a stamp farther than this many Δt from '
              'the step grid is off_grid (not used)', 1e-6, 0.5),
    ParamSpec('time.history', 'double', 1.0, 'a late sample up to this old is re-filtered '
              'exactly from the stored state of its step; older: too_late', 0.0, 3600.0,
              unit='s'),
    ParamSpec('time.max_future', 'double', 0.5, 'a stamp more than this ahead of the clock '
              'is rejected (future_stamp)', 0.0, 1e9, unit='s'),
    ParamSpec('time.min_stamp', 'double', 0.0, 'stamps below this (and zero) are rejected, '
              'never a reset', 0.0, 1e10, unit='s'),
    ParamSpec('time.max_gap', 'double', 10.0, 'a forward gap longer than this resets (reason '
              'time_gap) instead of predicting through it', 0.0, 1e9, unit='s'),
    ParamSpec('gating.enabled', 'bool', False,
              'reject a measurement whose NIS exceeds the chi-square quantile'),
    ParamSpec('gating.probability', 'double', 0.9999,
              'chi-square quantile of the gate (P degrees of freedom)', 0.5, 1.0 - 1e-12),
    ParamSpec('consistency.window', 'integer', 100, 'steps in the windowed NIS test', 1,
              1000000),
    ParamSpec('consistency.probability', 'double', 0.99,
              'two-sided probability of the windowed NIS bounds', 0.5, 1.0 - 1e-12),
    ParamSpec('consistency.action', 'string', 'none', 'when the windowed NIS leaves its '
              'bounds: none (report), fallback_kf, or reset',
              choices=('none', 'fallback_kf', 'reset'), dynamic=True),
    ParamSpec('output.frame_id', 'string', 'map', 'frame_id of the outputs'),
    ParamSpec('output.qos', 'string', 'reliable', 'QoS of the outputs',
              choices=('sensor_data', 'reliable', 'best_effort')),
    ParamSpec('output.depth', 'integer', 100, 'queue depth of the outputs', 1, 100000),
    ParamSpec('output.prediction', 'bool', True, 'publish ~/prediction'),
    ParamSpec('output.model', 'bool', True, 'publish ~/model'),
    ParamSpec('output.rate', 'double', 0.0, 'publish ~/state predicted to the grid time '
              'at this rate (Hz, on the node clock); 0: one estimate per update', 0.0, 1e4,
              unit='Hz'),
    ParamSpec('output.decimation', 'integer', 1, 'publish the estimate of every n-th step '
              '(steps n, 2n, ...) on ~/state and ~/prediction, and ~/model while adapting; '
              'every measurement is still filtered', 1, 1000000),
    ParamSpec('output.frame.position', 'integer_array', [], 'state indices of position x, '
              'y, z (up to 3; -1: no state on that axis) for ~/state/odometry and '
              '~/state/pose; empty, with output.frame.velocity empty: no typed outputs'),
    ParamSpec('output.frame.velocity', 'integer_array', [], 'state indices of velocity x, '
              'y, z (up to 3; -1: none) for ~/state/odometry and ~/state/twist'),
    ParamSpec('output.frame.child_frame_id', 'string', 'base_link',
              'child_frame_id of ~/state/odometry (axis-aligned with output.frame_id)'),
    ParamSpec('output.frame.unknown_variance', 'double', 1e6, 'variance on the diagonal of '
              'an axis without a state (and of the rotations) in the typed covariances',
              1e-300, 1e300),
    ParamSpec('output.markers.enabled', 'bool', False, 'publish ~/markers: the position '
              'covariance ellipsoids of the state and the prediction (needs '
              'output.frame.position)'),
    ParamSpec('output.markers.sigma', 'double', 3.0, 'k of the k-sigma ellipsoids', 0.1, 10.0),
    ParamSpec('output.markers.min_scale', 'double', 0.01, 'smallest marker axis (a flat '
              'ellipsoid stays visible)', 1e-9, 1e9, unit='m'),
    ParamSpec('output.markers.point_diameter', 'double', 0.1, 'diameter of the truth point',
              1e-9, 1e9, unit='m'),
    ParamSpec('output.markers.truth_topic', 'string', '', 'ground truth (sensor_msgs/'
              'JointState, the simulator\'s layout) drawn as a point in ~/markers; empty: none'),
    ParamSpec('output.plot.enabled', 'bool', False, 'publish ~/plot (sensor_msgs/JointState):'
              ' x̂ with its ±k-sigma band, NIS with its chi-square bounds, θ, mode, Â, as '
              'named numbers for plotting tools'),
    ParamSpec('output.plot.sigma', 'double', 3.0, 'k of the ±k-sigma bands of ~/plot', 0.1,
              10.0),
    ParamSpec('diagnostics.period', 'double', 1.0, 'period of /diagnostics', 0.01, 3600.0,
              unit='s'),
    ParamSpec('tuning.locked', 'bool', False, 'refuse every run-time parameter change (θ, '
              'mode, model, Q, consistency.action, use_sim_time) for operation; set at start '
              'only (docs/SECURITY.md)'),
)


def simulator_sensor_params(name: str) -> Tuple[ParamSpec, ...]:
    """``simulator.sensors.<name>.*``: one simulated sensor (rs_estimator.sensors)."""
    p = f'simulator.sensors.{name}.'
    return (
        ParamSpec(p + 'rows', 'integer_array', [], f'[start, stop) of y sensor {name!r} sees'),
        ParamSpec(p + 'topic', 'string', '', f'topic of sensor {name!r}'),
        ParamSpec(p + 'type', 'string', 'geometry_msgs/msg/Vector3Stamped',
                  f'message type of sensor {name!r}'),
        ParamSpec(p + 'fields', 'string_array', ['vector.x'], f'field specs of {name!r}'),
        ParamSpec(p + 'qos', 'string', 'sensor_data', f'QoS of sensor {name!r}',
                  choices=('sensor_data', 'reliable', 'best_effort')),
        ParamSpec(p + 'depth', 'integer', 10, f'queue depth of sensor {name!r}', 1, 100000),
        ParamSpec(p + 'divisor', 'integer', 1, f'sensor {name!r} samples every n-th step', 1,
                  1000000),
        ParamSpec(p + 'latency', 'double', 0.0, f'delivery delay of sensor {name!r}', 0.0,
                  1e6, unit='s'),
        ParamSpec(p + 'drop_probability', 'double', 0.0, f'probability a sample of {name!r} '
                  'is lost', 0.0, 1.0),
        ParamSpec(p + 'jitter', 'double', 0.0, f'delivery jitter U(0, jitter) of {name!r} '
                  '(reorders messages; the header stamp is the true sample time)', 0.0, 1e6,
                  unit='s'),
    )


def simulator_specs(raw: Mapping[str, Any]) -> Tuple[ParamSpec, ...]:
    """The simulator's parameters, with those of the sensors ``raw`` names."""
    names = raw.get('simulator.sensors.names') or []
    specs = list(SIMULATOR_PARAMS)
    for n in names if isinstance(names, (list, tuple)) else []:
        specs.extend(simulator_sensor_params(str(n)))
    return tuple(specs)


MM_MODEL_FIELDS = ('A', 'B', 'C', 'D')


def mm_model_params(name: str) -> Tuple[ParamSpec, ...]:
    """``mm.models.<name>.A/B/C/D``: the fields bank model ``name`` sets over model.*."""
    p = f'mm.models.{name}.'
    return tuple(ParamSpec(p + f, 'double_array', [], f'{f} of bank model {name!r} '
                           f'(row-major, the shape of model.{f}); empty: model.{f}')
                 for f in MM_MODEL_FIELDS)


def measurement_params(name: str) -> Tuple[ParamSpec, ...]:
    p = f'measurements.{name}.'
    return (
        ParamSpec(p + 'topic', 'string', '/measurement', f'topic of sensor {name!r}'),
        ParamSpec(p + 'type', 'string', 'geometry_msgs/msg/Vector3Stamped',
                  f'message type of sensor {name!r}'),
        ParamSpec(p + 'fields', 'string_array', ['vector.x'],
                  f'field specs of sensor {name!r} (e.g. vector.x, data[0:2]), rows of y'),
        ParamSpec(p + 'qos', 'string', 'sensor_data', f'QoS of sensor {name!r}',
                  choices=('sensor_data', 'reliable', 'best_effort')),
        ParamSpec(p + 'depth', 'integer', 10, f'queue depth of sensor {name!r}', 1, 100000),
        ParamSpec(p + 'latency', 'double', 0.0, f'delay of sensor {name!r}: a message without '
                  'a header stamp is stamped receive time - latency', 0.0, 1e6, unit='s'),
        ParamSpec(p + 'timeout', 'double', 0.0, f'sensor {name!r} silent longer than this '
                  'turns the diagnostics WARN; 0: never', 0.0, 1e6, unit='s'),
        ParamSpec(p + 'divisor', 'integer', 1, f'sensor {name!r} samples every n-th step '
                  '(counts missed_steps)', 1, 1000000),
    )


DEFAULT_SIMULATOR_RATE = 100.0      # Hz, a simulator given neither model.dt nor simulator.rate

SIMULATOR_PARAMS = MODEL_PARAMS + (
    ParamSpec('simulator.seed', 'integer', 0, 'seed of the noise sequence', 0, 2 ** 62),
    ParamSpec('simulator.rate', 'double', 0.0, 'sample rate 1/Δt of the plant; 0: '
              '1/model.dt (100 Hz without model.dt)', 0.0, 1e6, unit='Hz'),
    ParamSpec('simulator.rate_factor', 'double', 1.0, 'wall-clock speed-up (10: ten times '
              'faster than real time)', 1e-3, 1e6),
    ParamSpec('simulator.steps', 'integer', 0, 'number of samples; 0: unlimited', 0,
              2 ** 62),
    ParamSpec('simulator.x0', 'double_array', [], 'initial state x_0 (N); empty: zeros'),
    ParamSpec('simulator.start_time', 'double', 0.0, 'stamp of sample 0; 0: the clock at '
              'start', 0.0, 1e10, unit='s'),
    ParamSpec('simulator.publish_clock', 'bool', False, 'publish /clock with the stamps'),
    ParamSpec('simulator.wait_for_subscribers', 'integer', 0, 'start only when this many '
              'subscribers match the measurement topic', 0, 1000),
    ParamSpec('simulator.wait_for_truth_subscribers', 'integer', 0, 'and this many on the '
              'ground-truth topic', 0, 1000),
    ParamSpec('simulator.frame_id', 'string', 'map', 'frame_id of the messages'),
    ParamSpec('simulator.measurement.topic', 'string', '/measurement', 'measurement topic'),
    ParamSpec('simulator.measurement.type', 'string', 'geometry_msgs/msg/Vector3Stamped',
              'measurement message type'),
    ParamSpec('simulator.measurement.fields', 'string_array', ['vector.x'],
              'field specs receiving y'),
    ParamSpec('simulator.measurement.qos', 'string', 'sensor_data', 'measurement QoS',
              choices=('sensor_data', 'reliable', 'best_effort')),
    ParamSpec('simulator.measurement.depth', 'integer', 10, 'measurement queue depth', 1,
              100000),
    ParamSpec('simulator.sensors.names', 'string_array', [], 'several sensors, each with '
              'simulator.sensors.<name>.*; empty: the one simulator.measurement'),
    ParamSpec('simulator.ground_truth.topic', 'string', '/ground_truth',
              'true state x_k (sensor_msgs/JointState)'),
    ParamSpec('simulator.control.topic', 'string', '', 'publishes u_k here; empty: none'),
    ParamSpec('simulator.control.type', 'string', 'geometry_msgs/msg/Vector3Stamped',
              'control message type'),
    ParamSpec('simulator.control.fields', 'string_array', ['vector.x'],
              'field specs receiving u'),
    ParamSpec('simulator.control.profile', 'string', 'none', 'the known input u_k',
              choices=('none', 'constant', 'sine', 'square')),
    ParamSpec('simulator.control.amplitude', 'double', 1.0, 'amplitude of u_k', -1e9, 1e9),
    ParamSpec('simulator.control.period', 'double', 5.0, 'period of the sine/square input',
              1e-6, 1e9, unit='s'),
    ParamSpec('simulator.damage.step', 'integer', -1, 'sample at which the plant changes to '
              'simulator.damage.A/C; -1: never', -1, 2 ** 62),
    ParamSpec('simulator.damage.A', 'double_array', [], 'A after the damage; empty: unchanged'),
    ParamSpec('simulator.damage.C', 'double_array', [], 'C after the damage; empty: unchanged'),
)

# Parameters every ROS node has; accepted and ignored by the loaders.
_ROS_STANDARD = ('use_sim_time', 'start_type_description_service')


# -- the configuration tree ------------------------------------------------------------------

@dataclass(frozen=True)
class QosConfig:
    profile: str = 'sensor_data'      # sensor_data (best effort), reliable, best_effort
    depth: int = 10


@dataclass(frozen=True)
class MeasurementConfig:
    name: str
    topic: str
    type: str
    fields: Tuple[str, ...]
    qos: QosConfig
    rows: Tuple[int, int]             # [start, stop) of this sensor's part of y
    latency_ns: int = 0
    timeout_ns: int = 0
    divisor: int = 1


@dataclass(frozen=True)
class ControlConfig:
    topic: str                        # '' : no known input
    type: str
    fields: Tuple[str, ...]
    timeout_ns: int
    qos: QosConfig

    @property
    def enabled(self) -> bool:
        return bool(self.topic)


@dataclass(frozen=True)
class FilterConfig:
    mode: str
    theta: float
    Q: np.ndarray
    x0: np.ndarray
    P0: np.ndarray


@dataclass(frozen=True)
class MultipleModelConfig:
    """``mm.*``: the bank of filter.mode mm (rs_estimator.multiple_model.ModelBank)."""

    names: Tuple[str, ...]
    overrides: Tuple[Mapping[str, np.ndarray], ...]   # per model: the fields it sets
    models: Tuple[LinearGaussianModel, ...]           # model.* with the overrides
    prior: np.ndarray                                 # P_𝒜
    switching: Optional[np.ndarray] = None            # Π (IMM); None: the static bank


@dataclass(frozen=True)
class AdaptationConfig:
    enabled: bool
    driver: str
    estimate: str
    forgetting: float
    warmup: int
    statistics: str
    feedback: bool


@dataclass(frozen=True)
class TimeConfig:
    use_header_stamp: bool
    jump_threshold_ns: int
    dt: float = 0.01                  # model.dt (s)
    grid_tolerance: float = 0.5
    history_ns: int = 10 ** 9
    max_future_ns: int = 5 * 10 ** 8
    min_stamp_ns: int = 0
    max_gap_ns: int = 10 ** 10

    @property
    def dt_ns(self) -> int:
        return int(round(self.dt * 1e9))


@dataclass(frozen=True)
class GatingConfig:
    enabled: bool
    probability: float


@dataclass(frozen=True)
class ConsistencyConfig:
    window: int
    probability: float
    action: str


@dataclass(frozen=True)
class OutputConfig:
    frame_id: str
    qos: QosConfig
    prediction: bool
    model: bool
    diagnostics_period_ns: int
    decimation: int = 1
    rate: float = 0.0                 # output.rate (Hz); 0: one estimate per update
    typed: Optional['TypedOutputConfig'] = None     # None: no typed outputs, no markers


@dataclass(frozen=True)
class TypedOutputConfig:
    """``output.frame.*`` and ``output.markers.*``: the Odometry / Pose / Twist outputs and
    the covariance markers (msg_adapters.typed, rs_estimator.nodes.typed_outputs)."""

    frame: Any                        # msg_adapters.typed.FrameMap, None: no axes mapped
    child_frame_id: str
    markers: bool
    sigma: float
    min_scale: float
    point_diameter: float
    truth_topic: str
    plot: bool = False
    plot_sigma: float = 3.0


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything the pipeline needs; ``params`` keeps the flat boundary values."""

    model: LinearGaussianModel
    state_names: Tuple[str, ...]
    filter: FilterConfig
    measurements: Tuple[MeasurementConfig, ...]
    control: ControlConfig
    adaptation: AdaptationConfig
    time: TimeConfig
    gating: GatingConfig
    consistency: ConsistencyConfig
    output: OutputConfig
    params: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)
    state_units: Tuple[str, ...] = ()
    mm: Optional[MultipleModelConfig] = None          # None: no bank configured


@dataclass(frozen=True)
class SimulatorConfig:
    schedule: Schedule
    state_names: Tuple[str, ...]
    seed: int
    rate: float
    rate_factor: float
    steps: int
    x0: np.ndarray
    start_time_ns: int
    publish_clock: bool
    wait_for_subscribers: int
    wait_for_truth_subscribers: int
    frame_id: str
    measurement: MeasurementConfig
    ground_truth_topic: str
    control_topic: str
    control_type: str
    control_fields: Tuple[str, ...]
    control_profile: str
    control_amplitude: float
    control_period: float
    params: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)
    sensors: Tuple[Any, ...] = ()     # rs_estimator.sensors.SensorSpec; () : measurement only

    @property
    def model(self) -> LinearGaussianModel:
        return self.schedule.model_at(0)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate

    def control_at(self, k: int) -> Optional[np.ndarray]:
        """u_k of the configured profile (the same on every input channel)."""
        m = self.model
        if self.control_profile == 'none' or m.G is None:
            return None
        t = k / self.rate
        phase = math.sin(2.0 * math.pi * t / self.control_period)
        value = {'constant': 1.0, 'sine': phase,
                 'square': 1.0 if phase >= 0.0 else -1.0}[self.control_profile]
        return np.full(m.n_inputs, self.control_amplitude * value)


# -- reading sources -------------------------------------------------------------------------

def _flatten(mapping: Mapping, prefix: str = '') -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in mapping.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def _fully_qualified(node_name: str) -> str:
    return node_name if node_name.startswith('/') else '/' + node_name


def section_matches(key: str, node_name: str) -> bool:
    """Whether the params-file section ``key`` applies to the node ``node_name`` ('name' or
    '/ns/name'), as rcl matches them: a key without a leading '/' is absolute ('/key'),
    ``*`` stands for one name token and ``**`` for any number of them."""
    fq = _fully_qualified(node_name)
    pattern = _fully_qualified(str(key))
    regex = ''
    i = 0
    while i < len(pattern):
        if pattern.startswith('/**', i):
            regex += '(/[^/]+)*'
            i += 3
        elif pattern[i] == '*':
            regex += '[^/]*'
            i += 1
        else:
            regex += re.escape(pattern[i])
            i += 1
    return re.fullmatch(regex, fq) is not None


def _section(doc: Mapping, node_name: str, source: str, required: bool = True
             ) -> Optional[Dict[str, Any]]:
    """The node's ``ros__parameters``: every section that applies to it (rcl's matching,
    :func:`section_matches`), wildcard sections first, then the node's own.

    No section for the node is an error listing the sections there are, unless ``required``
    is false (one of several params files), when it returns None.
    """
    if not isinstance(doc, Mapping):
        raise ConfigError(f'{source}: expected a mapping of node names, got '
                          f'{type(doc).__name__}')
    if not doc:
        raise ConfigError(f'{source} is empty: expected a section for node {node_name!r} '
                          f'(or /**) with ros__parameters')
    if not any(isinstance(v, Mapping) and 'ros__parameters' in v for v in doc.values()):
        return _flatten(doc)       # already a flat (or nested) parameter mapping
    keys = [k for k in doc if section_matches(k, node_name)]
    keys.sort(key=lambda k: '*' not in str(k))          # stable: wildcards, then the node's
    merged: Dict[str, Any] = {}
    for key in keys:
        section = doc[key]
        if not isinstance(section, Mapping) or not isinstance(
                section.get('ros__parameters'), Mapping):
            raise ConfigError(f'{source}: section {key!r} has no ros__parameters mapping')
        merged.update(_flatten(section['ros__parameters']))
    if not keys:
        if not required:
            return None
        raise ConfigError(f'{source}: no section for node {_fully_qualified(node_name)!r} '
                          f'(or /**); sections: {", ".join(map(str, doc))}')
    return merged


class _TagsAsData(yaml.SafeLoader):
    """safe_load, with an unknown tag read as the plain value it tags, as rcl's parser does
    (``!!python/object/apply:os.system [...]`` is a list of strings, never constructed)."""


def _untagged(loader, suffix, node):
    if isinstance(node, yaml.ScalarNode):
        return loader.construct_scalar(node)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_mapping(node, deep=True)


_TagsAsData.add_multi_constructor('', _untagged)


def _load_yaml(source: str, loader=yaml.SafeLoader):
    try:
        with open(source, encoding='utf-8') as f:
            return yaml.load(f, Loader=loader)   # noqa: S506 (a SafeLoader)
    except OSError as exc:
        raise ConfigError(f'cannot read config {source}: {exc}') from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f'config {source} is not valid YAML: '
                          f'{" ".join(str(exc).split())}') from exc


def read_parameters(path_or_mapping, node_name: str) -> Dict[str, Any]:
    """Flat parameter values of ``node_name`` from a YAML path or a mapping.

    A file must hold a section that applies to the node (or be a flat parameter mapping);
    an empty file is an error. A flat mapping given in code is taken as the values.
    """
    if isinstance(path_or_mapping, (str, os.PathLike)):
        source = os.fspath(path_or_mapping)
        doc = _load_yaml(source)
        if doc is None:
            doc = {}
    elif isinstance(path_or_mapping, Mapping):
        source, doc = 'config mapping', path_or_mapping
        if not doc:
            return {}
    else:
        raise ConfigError(f'config must be a path or a mapping, got '
                          f'{type(path_or_mapping).__name__}')
    return _section(doc, node_name, source)


def read_params_files(paths: Sequence[str], node_name: str) -> Dict[str, Any]:
    """The node's values from several params files (later files override earlier ones),
    as rcl reads ``--params-file`` arguments (tags are data, as there). Each file must be
    valid and non-empty; at least one must have a section for the node (else the error lists
    every file's)."""
    merged: Dict[str, Any] = {}
    found = False
    seen = []
    for path in paths:
        doc = _load_yaml(path, _TagsAsData)
        if doc is None:
            doc = {}
        section = _section(doc, node_name, path, required=False)
        if section is not None:
            found = True
            merged.update(section)
        seen.append(f'{path}: {", ".join(map(str, doc)) or "none"}')
    if not found:
        raise ConfigError(f'no params file has a section for node '
                          f'{_fully_qualified(node_name)!r} (or /**); sections in '
                          + '; '.join(seen))
    return merged


def check_names(raw: Mapping[str, Any], specs: Iterable[ParamSpec], what: str) -> None:
    """Raise :class:`ConfigError` for the first name in ``raw`` that is not a parameter of
    ``specs`` (nor a standard ROS one), with the closest valid name."""
    known = {s.name: s for s in specs}
    for key in raw:
        if key in known or key in _ROS_STANDARD or key.startswith('qos_overrides.'):
            continue
        raise ConfigError(f'unknown {what} parameter {key!r} (value {raw[key]!r})'
                          + _suggestion(key, known))


def _suggestion(key: str, names: Iterable[str]) -> str:
    """'; did you mean filter.theta?' for the closest name (case first: filter.q)."""
    names = list(names)
    by_case = [n for n in names if n.lower() == key.lower()]
    close = by_case or difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    return f'; did you mean {close[0]}?' if close else ''


# -- validation -------------------------------------------------------------------------------

def _check_kind(spec: ParamSpec, value):
    name, kind = spec.name, spec.kind

    def bad(expected):
        return ConfigError(f'parameter {name} must be {expected}, got {value!r}')

    if kind == 'bool':
        if not isinstance(value, bool):
            raise bad('a bool')
        return value
    if kind == 'integer':
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise bad('an integer')
        value = int(value)
    elif kind == 'double':
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
            raise bad('a number')
        value = float(value)
        if not math.isfinite(value):
            raise bad('finite')
    elif kind == 'string':
        if not isinstance(value, str):
            raise bad('a string')
        if spec.choices and value not in spec.choices:
            raise ConfigError(f'parameter {name} must be one of {", ".join(spec.choices)}, '
                              f'got {value!r}')
        return value
    elif kind == 'double_array':
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise bad('a list of numbers')
        value = list(value)
        if any(isinstance(v, bool) or not isinstance(v, (int, float, np.number))
               for v in value):
            raise bad('a list of numbers')
        value = [float(v) for v in value]
        if not all(math.isfinite(v) for v in value):
            raise bad('a list of finite numbers')
        return value
    elif kind == 'integer_array':
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise bad('a list of integers')
        value = list(value)
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in value):
            raise bad('a list of integers')
        return [int(v) for v in value]
    elif kind == 'string_array':
        if isinstance(value, str) or not isinstance(value, Iterable):
            raise bad('a list of strings')
        value = list(value)
        if not all(isinstance(v, str) for v in value):
            raise bad('a list of strings')
        return value
    if spec.min is not None and value < spec.min:
        raise ConfigError(f'parameter {name}={value!r} is below its minimum {spec.min}')
    if spec.max is not None and value > spec.max:
        raise ConfigError(f'parameter {name}={value!r} is above its maximum {spec.max}')
    return value


def _resolve(raw: Mapping[str, Any], specs: Iterable[ParamSpec], what: str,
             extra_prefixes: Tuple[str, ...] = ()) -> Dict[str, Any]:
    """Typed values for every spec (defaults filled in); unknown names are errors."""
    specs = list(specs)
    check_names({k: v for k, v in raw.items()
                 if not any(k.startswith(p) for p in extra_prefixes)}, specs, what)
    return {s.name: _check_kind(s, raw[s.name]) if s.name in raw else s.default
            for s in specs}


def _matrix(name: str, flat, rows: Optional[int] = None, cols: Optional[int] = None,
            default: Optional[np.ndarray] = None) -> np.ndarray:
    """A row-major flat list as a (rows, cols) matrix; one of rows/cols may be inferred."""
    values = np.asarray(flat, dtype=float).reshape(-1)
    if values.size == 0 and default is not None:
        return default
    if values.size == 0:
        raise ConfigError(f'parameter {name} is empty')
    if rows is None and cols is None:
        raise AssertionError('give rows or cols')
    if rows is not None and cols is not None:
        if values.size != rows * cols:
            raise ConfigError(f'parameter {name} has {values.size} entries, expected '
                              f'{rows}x{cols}={rows * cols} (row-major): {values.tolist()}')
        return values.reshape(rows, cols)
    known = rows if rows is not None else cols
    if values.size % known:
        raise ConfigError(f'parameter {name} has {values.size} entries, not a multiple of '
                          f'{known} (row-major, {"rows" if rows is not None else "cols"} = '
                          f'{known}): {values.tolist()}')
    other = values.size // known
    return values.reshape((rows, other) if rows is not None else (other, cols))


def build_model(values: Mapping[str, Any], prefix: str = 'model.',
                overrides: Optional[Mapping[str, Any]] = None) -> LinearGaussianModel:
    """The LinearGaussianModel (2.1) from flat ``model.*`` values (see the module doc)."""
    v = dict(values)
    if overrides:
        v.update(overrides)
    A_flat = np.asarray(v[prefix + 'A'], dtype=float).reshape(-1)
    n = int(v.get(prefix + 'n_states', 0) or 0)
    if n == 0:
        n = int(round(math.sqrt(A_flat.size)))
        if n * n != A_flat.size or n == 0:
            raise ConfigError(f'parameter {prefix}A has {A_flat.size} entries, not N^2 for '
                              f'any N (set {prefix}n_states): {A_flat.tolist()}')
    A = _matrix(prefix + 'A', A_flat, n, n)
    C = _matrix(prefix + 'C', v[prefix + 'C'], cols=n)
    B = _matrix(prefix + 'B', v[prefix + 'B'], rows=n)
    D = _matrix(prefix + 'D', v[prefix + 'D'], rows=C.shape[0])
    G_flat = v.get(prefix + 'G', [])
    G = None if len(G_flat) == 0 else _matrix(prefix + 'G', G_flat, rows=n)
    try:
        return LinearGaussianModel(A=A, B=B, C=C, D=D, G=G)
    except ModelError as exc:
        raise ConfigError(f'model parameters ({prefix}*): {exc}') from exc


def _qos(name: str, profile: str, depth: int) -> QosConfig:
    return QosConfig(profile=profile, depth=int(depth))


def _state_names(values, n: int, key: str = 'model.state_names') -> Tuple[str, ...]:
    names = list(values.get(key) or [])
    if not names:
        return tuple(f'x{i}' for i in range(n))
    if len(names) != n or len(set(names)) != n:
        raise ConfigError(f'parameter {key} must hold {n} distinct names, got {names!r}')
    return tuple(names)


def _state_units(values, n: int) -> Tuple[str, ...]:
    units = list(values.get('model.state_units') or [])
    if units and len(units) != n:
        raise ConfigError(f'parameter model.state_units must hold {n} units (one per state), '
                          f'got {units!r}')
    return tuple(units) if units else ('',) * n


def check_risk(model: LinearGaussianModel, theta: float, Q: np.ndarray, R0: np.ndarray,
               name: str = 'filter.theta') -> float:
    """Raise :class:`ConfigError` unless θ keeps Theorem 1's condition along (2.15) from R0.

    Returns the largest admissible θ (:func:`rs_estimator.filters.existence_bound`), or inf
    without computing it when θ = 0.
    """
    try:
        theta = check_theta(theta, f'parameter {name}')
    except ModelError as exc:
        raise ConfigError(str(exc)) from exc
    if theta == 0.0:
        return math.inf
    bound = existence_bound(model, Q=Q, R0=R0)
    if not theta < bound:
        raise ConfigError(
            f'parameter {name}={theta!r} violates the existence condition of Theorem 1 '
            f'(R_k^-1 + C\'D^-1C - θQ > 0) for this model and prior; the largest admissible '
            f'θ is {bound:.6g}')
    return bound


def measurement_names(raw: Mapping[str, Any]) -> List[str]:
    """The sensor names: ``measurements.names``, or every ``measurements.<name>.*`` key."""
    if 'measurements.names' in raw:
        names = raw['measurements.names']
    else:
        names = []
        for key in raw:
            parts = key.split('.')
            if len(parts) == 3 and parts[0] == 'measurements' and parts[1] not in names:
                names.append(parts[1])
        names = names or ['sensor']
    return _name_list('measurements.names', names, 'measurement', empty=False)


def _name_list(key: str, names, noun: str, empty: bool) -> List[str]:
    """``names`` (the value of parameter ``key``) as a list of distinct alphanumeric (and _)
    names, non-empty unless ``empty``; else ConfigError naming the parameter and value."""
    if isinstance(names, str) or not isinstance(names, (list, tuple)) or not all(
            isinstance(n, str) for n in names):
        raise ConfigError(f'parameter {key} must be a list of strings, got {names!r}')
    names = list(names)
    if len(set(names)) != len(names) or not (names or empty):
        raise ConfigError(f'parameter {key} must be distinct{"" if empty else " and non-empty"}'
                          f', got {names!r}')
    for n in names:
        if not n.replace('_', '').isalnum():
            raise ConfigError(f'parameter {key}: {noun} name {n!r} must be alphanumeric '
                              f'(and _)')
    return names


def mm_model_names(raw: Mapping[str, Any]) -> List[str]:
    """``mm.models.names`` (empty: no bank); distinct alphanumeric names."""
    return _name_list('mm.models.names', raw.get('mm.models.names', []), 'model', empty=True)


def estimator_specs(names: Iterable[str], mm_names: Iterable[str] = ()
                    ) -> Tuple[ParamSpec, ...]:
    specs = list(ESTIMATOR_PARAMS)
    for n in names:
        specs.extend(measurement_params(n))
    for n in mm_names:
        specs.extend(mm_model_params(n))
    return tuple(specs)


def mm_config(values: Mapping[str, Any], model: LinearGaussianModel
              ) -> Optional[MultipleModelConfig]:
    """The validated bank of ``mm.*`` over ``model`` (None when mm.models.names is empty)."""
    names = list(values['mm.models.names'])
    prior_flat, pi_flat = values['mm.prior'], values['mm.switching']
    if not names:
        for key, v in (('mm.prior', prior_flat), ('mm.switching', pi_flat)):
            if v:
                raise ConfigError(f'parameter {key}={v!r} is set but mm.models.names is empty')
        return None
    M = len(names)
    dims = {'A': (model.n_states, model.n_states), 'B': (model.n_states, None),
            'C': (model.n_outputs, model.n_states), 'D': (model.n_outputs, None)}
    overrides, models = [], []
    for name in names:
        o = {}
        for f in MM_MODEL_FIELDS:
            key = f'mm.models.{name}.{f}'
            if values[key]:
                rows, cols = dims[f]
                o[f] = _matrix(key, values[key], rows, cols)
        try:
            models.append(model.replace(**o) if o else model)
        except ModelError as exc:
            raise ConfigError(f'bank model {name!r} (mm.models.{name}.*): {exc}') from exc
        overrides.append(o)
    if prior_flat:
        prior = np.asarray(prior_flat, dtype=float)
        if prior.size != M:
            raise ConfigError(f'parameter mm.prior={prior_flat!r} has {prior.size} entries, '
                              f'mm.models.names has {M} models')
        if np.any(prior < 0) or abs(prior.sum() - 1.0) > 1e-9:
            raise ConfigError(f'parameter mm.prior={prior_flat!r} must be non-negative and sum '
                              f'to 1 (sum {prior.sum():.12g})')
    else:
        prior = np.full(M, 1.0 / M)
    switching = None
    if pi_flat:
        switching = _matrix('mm.switching', pi_flat, M, M)
        bad = np.abs(switching.sum(axis=1) - 1.0) > 1e-9
        if np.any(switching < 0) or np.any(bad):
            raise ConfigError(f'parameter mm.switching={pi_flat!r} is not row-stochastic: '
                              f'entries must be >= 0 and every row sum to 1 (row sums '
                              f'{switching.sum(axis=1).tolist()})')
    prior.setflags(write=False)
    return MultipleModelConfig(names=tuple(names), overrides=tuple(overrides),
                               models=tuple(models), prior=prior, switching=switching)


def load_config(path_or_mapping, node_name: str = 'rs_estimator') -> EstimatorConfig:
    """The validated :class:`EstimatorConfig` from a YAML file or a flat/nested mapping."""
    raw = read_parameters(path_or_mapping, node_name)
    names = measurement_names(raw)
    mm_names = mm_model_names(raw)
    values = _resolve(raw, estimator_specs(names, mm_names), 'estimator')
    values['measurements.names'] = names
    model = build_model(values)
    n, p = model.n_states, model.n_outputs
    mm = mm_config(values, model)

    mode = values['filter.mode']
    theta = values['filter.theta']
    if mode == 'mm' and mm is None:
        raise ConfigError("parameter filter.mode='mm' needs a bank: mm.models.names is empty")
    if mm is not None and values['adaptation.enabled']:
        raise ConfigError(f'parameters mm.models.names={list(mm.names)!r} and '
                          f'adaptation.enabled=True together are not supported: the bank '
                          f'weighs fixed models; estimate A, C with the kf or rs filter, '
                          f'without a bank')
    Q = _matrix('filter.Q', values['filter.Q'], n, n, default=np.eye(n))
    P0 = _matrix('filter.P0', values['filter.P0'], n, n, default=np.eye(n))
    x0 = np.asarray(values['filter.x0'], dtype=float).reshape(-1)
    if x0.size == 0:
        x0 = np.zeros(n)
    if x0.size != n:
        raise ConfigError(f'parameter filter.x0 has {x0.size} entries, expected N={n}: '
                          f'{x0.tolist()}')
    for pname, M in (('filter.Q', Q), ('filter.P0', P0)):
        try:
            check_symmetric(pname, M, definite=True)
        except ModelError as exc:
            raise ConfigError(f'parameter {exc}') from exc
    check_risk(model, theta, Q, P0)

    measurements = []
    sizes = []
    readers = []
    for name in names:
        p_ = f'measurements.{name}.'
        try:
            reader = compile_reader(values[p_ + 'type'], values[p_ + 'fields'],
                                    values[p_ + 'topic'])
        except FieldSpecError as exc:
            raise ConfigError(f'measurements.{name}: {exc}') from exc
        if not values[p_ + 'topic']:
            raise ConfigError(f'parameter {p_}topic is empty')
        readers.append(reader)
        sizes.append(reader.size)
    unknown = [i for i, s in enumerate(sizes) if s is None]
    known_total = sum(s for s in sizes if s is not None)
    if len(unknown) > 1:
        raise ConfigError('at most one sensor may use a whole unbounded array (its length is '
                          f'inferred from P); these do: {[names[i] for i in unknown]}')
    if unknown:
        sizes[unknown[0]] = p - known_total
        if sizes[unknown[0]] <= 0:
            raise ConfigError(f'measurements.{names[unknown[0]]}: no rows of y left for it '
                              f'(P={p}, the other sensors give {known_total})')
    if sum(sizes) != p:
        raise ConfigError(f'the measurement fields give {sum(sizes)} entries of y '
                          f'({", ".join(f"{nm}: {s}" for nm, s in zip(names, sizes))}) but '
                          f'model.C and model.D have P={p} rows')
    start = 0
    topics = set()
    for name, size in zip(names, sizes):
        p_ = f'measurements.{name}.'
        topic = values[p_ + 'topic']
        if topic in topics:
            raise ConfigError(f'parameter {p_}topic={topic!r} is used by two sensors')
        topics.add(topic)
        measurements.append(MeasurementConfig(
            name=name, topic=topic, type=values[p_ + 'type'], fields=tuple(values[p_ + 'fields']),
            qos=_qos(p_ + 'qos', values[p_ + 'qos'], values[p_ + 'depth']),
            rows=(start, start + size),
            latency_ns=int(round(values[p_ + 'latency'] * 1e9)),
            timeout_ns=int(round(values[p_ + 'timeout'] * 1e9)),
            divisor=values[p_ + 'divisor']))
        start += size

    control = ControlConfig(
        topic=values['control.topic'], type=values['control.type'],
        fields=tuple(values['control.fields']),
        timeout_ns=int(round(values['control.timeout'] * 1e9)),
        qos=_qos('control.qos', values['control.qos'], values['control.depth']))
    if control.enabled:
        if model.G is None:
            raise ConfigError(f'parameter control.topic={control.topic!r} is set but model.G '
                              f'is empty: the input has nowhere to enter')
        try:
            creader = compile_reader(control.type, control.fields, control.topic)
        except FieldSpecError as exc:
            raise ConfigError(f'control: {exc}') from exc
        if creader.size is not None and creader.size != model.n_inputs:
            raise ConfigError(f'parameter control.fields={list(control.fields)!r} gives '
                              f'{creader.size} inputs, model.G has {model.n_inputs} columns')
        if control.topic in topics:
            raise ConfigError(f'parameter control.topic={control.topic!r} is also a sensor')

    if (values['adaptation.enabled'] and values['adaptation.feedback']
            and values['adaptation.estimate'] == 'both'
            and values['adaptation.statistics'] == 'plugin'):
        # Measured (rs-experiment joint, README): the plug-in Ĉ is biased by +DD'K/E[x̂²],
        # and fed back it drives Ĉ to 2.1 (DD' = 0.01) or 5.2 (DD' = 0.05) from a true C of 1.
        raise ConfigError(
            "parameter adaptation.statistics='plugin' with adaptation.estimate='both' and "
            'adaptation.feedback=true is refused: fed back, the plug-in Ĉ diverges from C '
            "(rs-experiment joint); use adaptation.statistics 'covariance' or 'exact'")
    dt = values['model.dt']
    if not dt > 0.0:
        raise ConfigError(f'parameter model.dt={dt!r} is required: the sample period Δt (s, '
                          f'> 0) of the model (2.1), which places every measurement on a step')
    return EstimatorConfig(
        model=model, state_names=_state_names(values, n), state_units=_state_units(values, n),
        filter=FilterConfig(mode=mode, theta=theta, Q=Q, x0=x0, P0=P0),
        measurements=tuple(measurements), control=control,
        adaptation=AdaptationConfig(
            enabled=values['adaptation.enabled'], driver=values['adaptation.driver'],
            estimate=values['adaptation.estimate'],
            forgetting=values['adaptation.forgetting'], warmup=values['adaptation.warmup'],
            statistics=values['adaptation.statistics'],
            feedback=values['adaptation.feedback']),
        time=TimeConfig(use_header_stamp=values['time.use_header_stamp'],
                        jump_threshold_ns=int(round(values['time.jump_threshold'] * 1e9)),
                        dt=dt, grid_tolerance=values['time.grid_tolerance'],
                        history_ns=int(round(values['time.history'] * 1e9)),
                        max_future_ns=int(round(values['time.max_future'] * 1e9)),
                        min_stamp_ns=int(round(values['time.min_stamp'] * 1e9)),
                        max_gap_ns=int(round(values['time.max_gap'] * 1e9))),
        gating=GatingConfig(enabled=values['gating.enabled'],
                            probability=values['gating.probability']),
        consistency=ConsistencyConfig(window=values['consistency.window'],
                                      probability=values['consistency.probability'],
                                      action=values['consistency.action']),
        output=OutputConfig(
            frame_id=values['output.frame_id'],
            qos=_qos('output.qos', values['output.qos'], values['output.depth']),
            prediction=values['output.prediction'], model=values['output.model'],
            diagnostics_period_ns=int(round(values['diagnostics.period'] * 1e9)),
            decimation=values['output.decimation'], rate=values['output.rate'],
            typed=typed_output_config(values, n)),
        params=values, mm=mm)


def typed_output_config(values: Mapping[str, Any], n: int) -> Optional[TypedOutputConfig]:
    """The typed outputs' configuration, or None when no axis is mapped and no ~/plot."""
    try:
        frame = FrameMap.build(values['output.frame.position'], values['output.frame.velocity'],
                               n, values['output.frame.unknown_variance'])
    except ValueError as exc:
        raise ConfigError(f'parameter {exc}') from exc
    markers = values['output.markers.enabled']
    if markers and not frame.has_position:
        raise ConfigError('parameter output.markers.enabled=True needs output.frame.position '
                          f'(got {values["output.frame.position"]!r})')
    plot = values['output.plot.enabled']
    if not frame.enabled and not plot:
        return None
    return TypedOutputConfig(
        frame=frame if frame.enabled else None, plot=plot,
        plot_sigma=values['output.plot.sigma'],
        child_frame_id=values['output.frame.child_frame_id'], markers=markers,
        sigma=values['output.markers.sigma'], min_scale=values['output.markers.min_scale'],
        point_diameter=values['output.markers.point_diameter'],
        truth_topic=values['output.markers.truth_topic'])


def load_simulator_config(path_or_mapping,
                          node_name: str = 'gauss_markov_simulator') -> SimulatorConfig:
    """The validated :class:`SimulatorConfig` (the true plant and its publishing)."""
    raw = read_parameters(path_or_mapping, node_name)
    values = _resolve(raw, simulator_specs(raw), 'simulator')
    model = build_model(values)
    n = model.n_states
    _state_units(values, n)
    segments = [(0, model)]
    k_damage = values['simulator.damage.step']
    if k_damage >= 0:
        changes = {}
        if values['simulator.damage.A']:
            changes['A'] = _matrix('simulator.damage.A', values['simulator.damage.A'], n, n)
        if values['simulator.damage.C']:
            changes['C'] = _matrix('simulator.damage.C', values['simulator.damage.C'],
                                   model.n_outputs, n)
        if not changes:
            raise ConfigError(f'parameter simulator.damage.step={k_damage} is set but neither '
                              f'simulator.damage.A nor simulator.damage.C is')
        try:
            damaged = model.replace(**changes)
        except ModelError as exc:
            raise ConfigError(f'damage model: {exc}') from exc
        if k_damage == 0:
            segments = [(0, damaged)]
        else:
            segments.append((k_damage, damaged))
    if values['simulator.steps'] == 0:
        # An unstable plant run without end overflows to inf; a bounded run is an experiment.
        for k, m in segments:
            if m.spectral_radius > 1.0:
                raise ConfigError(
                    f'parameter model.A (from step {k}) has spectral radius '
                    f'{m.spectral_radius:.6g} > 1 and simulator.steps = 0 (unlimited): x_k '
                    f'would overflow; set simulator.steps to bound the run')
    x0 = np.asarray(values['simulator.x0'], dtype=float).reshape(-1)
    if x0.size == 0:
        x0 = np.zeros(n)
    if x0.size != n:
        raise ConfigError(f'parameter simulator.x0 has {x0.size} entries, expected N={n}')
    topic = values['simulator.measurement.topic']
    try:
        writer = compile_writer(values['simulator.measurement.type'],
                                values['simulator.measurement.fields'], topic)
    except FieldSpecError as exc:
        raise ConfigError(f'simulator.measurement: {exc}') from exc
    size = sum(s.size for s in writer.specs if s.size is not None)
    if all(s.size is not None for s in writer.specs) and size != model.n_outputs and \
            not values['simulator.sensors.names']:
        raise ConfigError(f'parameter simulator.measurement.fields='
                          f'{values["simulator.measurement.fields"]!r} holds {size} entries, '
                          f'the model has P={model.n_outputs} outputs')
    if values['simulator.control.profile'] != 'none':
        if model.G is None:
            raise ConfigError('parameter simulator.control.profile is set but model.G is empty')
        try:
            compile_writer(values['simulator.control.type'],
                           values['simulator.control.fields'],
                           values['simulator.control.topic'])
        except FieldSpecError as exc:
            raise ConfigError(f'simulator.control: {exc}') from exc
    sensors = _simulator_sensors(values, model.n_outputs)
    rate = values['simulator.rate']
    dt = values['model.dt']
    if dt <= 0.0 and rate <= 0.0:
        rate = DEFAULT_SIMULATOR_RATE           # neither given (--defaults): as before
    if dt > 0.0:
        # the node declares every parameter, so the rate is in ``raw`` with its default 0
        if rate > 0.0 and abs(rate * dt - 1.0) > 1e-9:
            raise ConfigError(f'parameter simulator.rate={rate!r} disagrees with model.dt={dt!r} '
                              f'(the rate must be 1/model.dt = {1.0 / dt:.12g})')
        rate = 1.0 / dt
    return SimulatorConfig(
        schedule=Schedule(tuple(segments)), state_names=_state_names(values, n),
        seed=values['simulator.seed'], rate=rate,
        rate_factor=values['simulator.rate_factor'], steps=values['simulator.steps'],
        x0=x0, start_time_ns=int(round(values['simulator.start_time'] * 1e9)),
        publish_clock=values['simulator.publish_clock'],
        wait_for_subscribers=values['simulator.wait_for_subscribers'],
        wait_for_truth_subscribers=values['simulator.wait_for_truth_subscribers'],
        frame_id=values['simulator.frame_id'],
        measurement=MeasurementConfig(
            name='y', topic=topic, type=values['simulator.measurement.type'],
            fields=tuple(values['simulator.measurement.fields']),
            qos=_qos('simulator.measurement.qos', values['simulator.measurement.qos'],
                     values['simulator.measurement.depth']),
            rows=(0, model.n_outputs)),
        ground_truth_topic=values['simulator.ground_truth.topic'],
        control_topic=values['simulator.control.topic'],
        control_type=values['simulator.control.type'],
        control_fields=tuple(values['simulator.control.fields']),
        control_profile=values['simulator.control.profile'],
        control_amplitude=values['simulator.control.amplitude'],
        control_period=values['simulator.control.period'],
        params=values, sensors=sensors)


def _simulator_sensors(values: Mapping[str, Any], p: int) -> tuple:
    from rs_estimator.sensors import SensorSpec
    names = list(values['simulator.sensors.names'])
    if len(set(names)) != len(names) or any(not n for n in names):
        raise ConfigError(f'parameter simulator.sensors.names must be distinct and non-empty, '
                          f'got {names!r}')
    out = []
    for name in names:
        p_ = f'simulator.sensors.{name}.'
        rows = list(values[p_ + 'rows'])
        if len(rows) != 2 or not 0 <= rows[0] < rows[1] <= p:
            raise ConfigError(f'parameter {p_}rows={rows!r} must be [start, stop) with '
                              f'0 <= start < stop <= P={p}')
        if not values[p_ + 'topic']:
            raise ConfigError(f'parameter {p_}topic is empty')
        try:
            writer = compile_writer(values[p_ + 'type'], values[p_ + 'fields'],
                                    values[p_ + 'topic'])
        except FieldSpecError as exc:
            raise ConfigError(f'simulator.sensors.{name}: {exc}') from exc
        size = sum(s.size for s in writer.specs if s.size is not None)
        if all(s.size is not None for s in writer.specs) and size != rows[1] - rows[0]:
            raise ConfigError(f'parameter {p_}fields={values[p_ + "fields"]!r} holds {size} '
                              f'entries, rows {rows!r} are {rows[1] - rows[0]}')
        out.append(SensorSpec(
            name=name, rows=(rows[0], rows[1]), topic=values[p_ + 'topic'],
            type=values[p_ + 'type'], fields=tuple(values[p_ + 'fields']),
            divisor=values[p_ + 'divisor'],
            latency_ns=int(round(values[p_ + 'latency'] * 1e9)),
            drop_probability=values[p_ + 'drop_probability'],
            jitter_ns=int(round(values[p_ + 'jitter'] * 1e9)),
            qos=_qos(p_ + 'qos', values[p_ + 'qos'], values[p_ + 'depth'])))
    return tuple(out)
