"""measurements -> filter step -> estimator step -> estimates: the one path online and offline.

The estimator node and the offline replay both drive one :class:`Pipeline`, so an estimate
replayed from a bag equals the one the node published. No ROS import here: messages are read
by :mod:`msg_adapters` with plain attribute access.

**How asynchronous sensors form a step** (``step.mode: primary``). Every message of the
primary sensor closes a step k: y_k is the primary's fields together with the *latest* value
of every other sensor (a zero-order hold), stamped with the primary's stamp. Until every
sensor has delivered once, a primary message is skipped (counted ``incomplete_step``). The
step applies u_k-1, the latest control input received, or zero if it is older than
``control.timeout`` at the step's stamp (counted ``control_stale``).

**Stamps.** A message type with a header is stamped by its header (``time.use_header_stamp``),
other types by the receive (or log) time passed in as ``stamp_ns``. Per sensor, stamps must
increase: a repeated or older stamp is rejected (``stale_stamp``), unless it is older by more
than ``time.jump_threshold`` -- a looping bag or a restarted clock -- which resets the filter
and the estimator (reason ``time_jump``) and starts a new run with that message.

**Bad input** never reaches the filter: a message that cannot be read (``malformed``), a
wrong length (``wrong_length``), NaN/inf (``non_finite``), |y| > ``MAX_ABS`` (``out_of_range``)
or a zero header stamp (``zero_stamp``) is counted by reason and skipped; the state is intact.

**Consistency** (issue 7 hooks). NIS ν'S^-1ν is χ²_P for a consistent filter. An optional
gate skips the update of a measurement whose NIS exceeds the χ²_P quantile ``gating.
probability`` (the step becomes predict-only, counted ``gated``). The windowed test compares
the sum of the last W NIS values with the two-sided χ²_{W·P} bounds of probability
``consistency.probability``: above means the filter is overconfident or diverging, and
``consistency.action`` then reports only, falls back from RS to KF, or resets.

**Risk parameter.** θ, Q and the model can change at run time: each change is checked against
the existence condition of Theorem 1 on the current state (and along (2.15) from it) and
rejected with the largest admissible θ; on rejection nothing changes. Should the condition
fail during a step anyway (an adapted model), θ is clamped below the bound of that step and
the change reported (``theta_clamped``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional

import numpy as np

from msg_adapters import compile_reader
from rs_estimator.config import ConfigError, EstimatorConfig, build_model, check_risk
from rs_estimator.fast import FastStepper
from rs_estimator.filters import (ExistenceError, FilterState, KalmanFilter,
                                  RiskSensitiveFilter, max_theta_for, posterior)
from rs_estimator.model import LinearGaussianModel, ModelError, check_symmetric

from rs_estimator.estimation import AdaptiveEstimator, filter_step_terms

MAX_ABS = 1e12
"""Measurements larger in magnitude are rejected: no sensor reports them, and squaring them
in the Riccati products would overflow."""

MODES = ('kf', 'rs')

# What reading a message or its stamp can raise on fakes and dynamically typed messages.
_MALFORMED = (AttributeError, TypeError, ValueError, IndexError, OverflowError)


# -- chi-square quantiles without scipy (runtime dependencies stay numpy + pyyaml) ------------

def _gamma_pq(a: float, x: float):
    """Regularised incomplete gammas (P(a, x), Q(a, x)) = (lower, upper), each accurate in
    its own tail: the series below a + 1 gives P, Lentz's continued fraction above gives Q."""
    if x <= 0.0:
        return 0.0, 1.0
    log_pre = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(100000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-17:
                break
        p = min(1.0, total * math.exp(log_pre))
        return p, 1.0 - p
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-17:
            break
    q = min(1.0, math.exp(log_pre) * h)
    return 1.0 - q, q


def chi2_cdf(x: float, dof: float) -> float:
    return _gamma_pq(0.5 * dof, 0.5 * x)[0]


def chi2_sf(x: float, dof: float) -> float:
    """1 - CDF, computed in the upper tail directly (no cancellation near 1)."""
    return _gamma_pq(0.5 * dof, 0.5 * x)[1]


def chi2_ppf(p: float, dof: float) -> float:
    """The χ² quantile by bisection (to ~1e-14 relative): on the CDF below the median, on
    the survival function above it, so quantiles like 1 - 1e-9 keep their precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f'probability must be in (0, 1), got {p!r}')
    upper = p > 0.5
    target = 1.0 - p if upper else p

    def below(x):      # True while x is below the quantile
        return chi2_sf(x, dof) > target if upper else chi2_cdf(x, dof) < target

    lo, hi = 0.0, dof + 10.0 * math.sqrt(2.0 * dof) + 50.0
    while below(hi):
        hi *= 2.0
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if below(mid):
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


# -- outputs ----------------------------------------------------------------------------------

class Estimate(NamedTuple):
    """One step's outputs, stamped with the stamp of the measurement it incorporates.

    Immutable; a NamedTuple rather than a frozen dataclass because one is built per
    measurement and the frozen dataclass's __init__ costs ~2.5 µs more.

    ``x``/``P``: x̂_k and its covariance (KF: P_k; RS: Σ_k). ``x_pred``/``P_pred``: the
    one-step prediction x̂_k+1|k (RS: the Banavar-Speyer predictor) with the latest input and
    the covariance carried into the next step (RS: R_k+1 of (2.15)). ``A_hat``/``C_hat``: the
    model estimates (3.3)-(3.6), or the filter model's A, C when adaptation is off.
    ``existence_margin``: smallest eigenvalue of Σ_k^-1 - θQ (RS; > 0 by Theorem 1).
    ``gated``: the measurement failed the NIS gate and only the prediction was used.
    """

    stamp_ns: int
    k: int
    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    A_hat: np.ndarray
    C_hat: np.ndarray
    mode: str
    theta: float
    nis: Optional[float]
    innovation: Optional[np.ndarray]
    y: np.ndarray
    u: Optional[np.ndarray]
    existence_margin: Optional[float]
    max_theta: Optional[float]
    gated: bool = False


@dataclass
class _Sensor:
    name: str
    topic: str
    read: object
    start: int
    stop: int
    stamped: bool
    last_stamp_ns: Optional[int] = None
    received: int = 0


def _matrix_like(name: str, value, n: int, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.size != n * m:
        raise ConfigError(f'parameter {name} has {arr.size} entries, expected {n}x{m}={n * m} '
                          f'(row-major): {np.ravel(arr).tolist()}')
    return arr.reshape(n, m)


class Pipeline:
    """The estimator: KF/RS filters, the adaptive estimator, step assembly and bookkeeping.

    Drive it with :meth:`on_measurement` and :meth:`on_control`; both return at once and never
    raise on bad data (it is counted in :meth:`diagnostics`). Run-time changes go through
    :meth:`apply` (or the ``set_*`` helpers), which validates first and changes nothing when
    it raises :class:`~rs_estimator.config.ConfigError`.
    """

    def __init__(self, config: EstimatorConfig):
        self.config = config
        fc = config.filter
        self._model0 = config.model
        self._model = config.model
        # Each filter runs its own step (the reference) until the Riccati (2.15) converges,
        # then the fixed-gain step of the same filter (rs_estimator.fast, equal to ~1e-13).
        self._kf = FastStepper(KalmanFilter(config.model, x0=fc.x0, P0=fc.P0))
        self._rs = FastStepper(RiskSensitiveFilter(config.model, theta=fc.theta, Q=fc.Q,
                                                   x0=fc.x0, R0=fc.P0))
        self._filters = {'kf': self._kf, 'rs': self._rs}
        self._mode = fc.mode
        self._Q = fc.Q
        self._sensors: Dict[str, _Sensor] = {}
        for mc in config.measurements:
            reader = compile_reader(mc.type, mc.fields, mc.topic)
            self._sensors[mc.topic] = _Sensor(mc.name, mc.topic, reader.read, mc.rows[0],
                                              mc.rows[1], reader.stamped)
        self._primary = config.primary.topic
        self._others = [s for t, s in self._sensors.items() if t != self._primary]
        self._control_read = None
        self._control_size = config.model.n_inputs
        if config.control.enabled:
            self._control_read = compile_reader(config.control.type, config.control.fields,
                                                config.control.topic).read
        self._use_header = config.time.use_header_stamp
        self._jump_ns = config.time.jump_threshold_ns
        ac = config.adaptation
        self._estimator = None
        self._adaptation_error = ''
        if ac.enabled:
            self._estimator = AdaptiveEstimator(
                config.model, estimate=ac.estimate, statistics=ac.statistics,
                forgetting=ac.forgetting, warmup=ac.warmup)
        self._driver = ac.driver if self._estimator is not None else None
        self._p = config.model.n_outputs
        self._gate = chi2_ppf(config.gating.probability, self._p) \
            if config.gating.enabled else None
        self._window = config.consistency.window
        dof = self._window * self._p
        alpha = 1.0 - config.consistency.probability
        self._nis_bounds = (chi2_ppf(alpha / 2.0, dof), chi2_ppf(1.0 - alpha / 2.0, dof))
        self._action = config.consistency.action
        # Every measurement is received, then used or rejected with a reason: received = used
        # + rejected (less control_*); control_received = control_used + rejected control_*.
        self._counters = {'received': 0, 'used': 0, 'steps': 0, 'control_received': 0,
                          'control_used': 0, 'control_stale': 0,
                          'resets': 0, 'theta_clamped': 0, 'feedback_rejected': 0,
                          'consistency_actions': 0}
        self.rejected: Dict[str, int] = {}
        self.last_rejection = ''
        self.last_reset_reason = ''
        self.last_event = ''
        self._init_run()

    # -- state of one run (since start or the last reset) ------------------------------------
    def _init_run(self):
        self._y = np.zeros(self._p)
        self._have = {t: False for t in self._sensors}
        for s in self._sensors.values():
            s.last_stamp_ns = None
        self._control = None          # (stamp_ns, u)
        self._control_last_stamp = None
        self._last_step_ns: Optional[int] = None
        self._nis_window = deque(maxlen=self._window)
        self._nis_sum = 0.0
        self._nis_count = 0
        self._high_run = 0           # consecutive windowed tests above the upper bound
        self._consistency = 'filling'
        self._last_nis: Optional[float] = None
        self._last_estimate: Optional[Estimate] = None

    # -- properties ------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self._mode

    @property
    def theta(self) -> float:
        return self._rs.theta

    @property
    def Q(self) -> np.ndarray:
        return self._Q

    @property
    def model(self) -> LinearGaussianModel:
        return self._model

    @property
    def filter(self) -> FastStepper:
        """The active filter (a :class:`~rs_estimator.fast.FastStepper` over the KF or RS
        filter; its ``state`` is the running estimate)."""
        return self._filters[self._mode]

    @property
    def estimator(self):
        return self._estimator

    @property
    def last_estimate(self) -> Optional[Estimate]:
        return self._last_estimate

    @property
    def topics(self) -> List[str]:
        return list(self._sensors)

    def reader(self, topic: str):
        """How the sensor on ``topic`` reads a message: ``read(msg) -> (header stamp or
        None, values)`` (msg_adapters' attribute-access reader unless replaced)."""
        return self._sensors[topic].read

    def set_reader(self, topic: str, read):
        """Read the sensor on ``topic`` with ``read`` from now on: the node hands in one that
        reads CDR bytes (:mod:`rs_estimator.wire`), with the same results as the one it
        replaces."""
        self._sensors[topic].read = read

    def stamped(self, topic: str) -> bool:
        """Whether the sensor on ``topic`` is stamped by its header (else by receive time)."""
        return self._use_header and self._sensors[topic].stamped

    # -- rejection bookkeeping ---------------------------------------------------------------
    def _reject(self, reason: str, detail: str):
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_rejection = f'{reason}: {detail}'

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    # -- input --------------------------------------------------------------------------------
    def _check_values(self, where: str, values: np.ndarray, size: int) -> Optional[str]:
        if values.shape[0] != size:
            self._reject('wrong_length', f'{where}: {values.shape[0]} values, expected {size}')
            return 'wrong_length'
        if np.abs(values).max() <= MAX_ABS:     # one reduction; False for NaN and inf too
            return None
        if not np.all(np.isfinite(values)):
            self._reject('non_finite', f'{where}: {values.tolist()}')
            return 'non_finite'
        if np.any(np.abs(values) > MAX_ABS):
            self._reject('out_of_range', f'{where}: {values.tolist()} (|y| > {MAX_ABS:g})')
            return 'out_of_range'
        return None

    def _stamp(self, where: str, header_stamp, stamped: bool, stamp_ns: int) -> Optional[int]:
        if stamped and self._use_header:
            if header_stamp <= 0:
                self._reject('zero_stamp', f'{where}: header stamp {header_stamp}')
                return None
            return int(header_stamp)
        if stamp_ns is None:
            self._reject('no_stamp', f'{where}: no header and no receive time')
            return None
        if stamp_ns <= 0:
            # use_sim_time before the first /clock message: the clock reads zero.
            self._reject('zero_stamp', f'{where}: receive time {stamp_ns} (no clock yet?)')
            return None
        return int(stamp_ns)

    def on_measurement(self, topic: str, msg, stamp_ns: Optional[int] = None) -> List[Estimate]:
        """Take one sensor message (``stamp_ns``: receive or log time); return new estimates."""
        self._counters['received'] += 1
        sensor = self._sensors.get(topic)
        if sensor is None:
            self._reject('unknown_topic', f'{topic!r} is not a configured sensor')
            return []
        sensor.received += 1
        try:
            header_stamp, values = sensor.read(msg)
            stamp = self._stamp(topic, header_stamp, sensor.stamped, stamp_ns)
        except _MALFORMED as exc:
            self._reject('malformed', f'{topic}: {type(exc).__name__}: {exc}')
            return []
        if stamp is None:
            return []
        if self._check_values(topic, values, sensor.stop - sensor.start) is not None:
            return []
        last = sensor.last_stamp_ns
        if last is not None and stamp <= last:
            if last - stamp > self._jump_ns:
                self.reset(f'time_jump: {topic} stamp went back {(last - stamp) / 1e9:.6g} s '
                           f'(threshold {self._jump_ns / 1e9:.6g} s)')
            elif sensor.stamped and self._use_header:
                self._reject('stale_stamp', f'{topic}: stamp {stamp} <= previous {last}')
                return []
            else:
                # Stamped by its receive time: a new message that arrived before the clock
                # moved on (under use_sim_time, before the next /clock message) is still new.
                stamp = last + 1
        sensor.last_stamp_ns = stamp
        self._y[sensor.start:sensor.stop] = values
        self._have[topic] = True
        if topic != self._primary:
            self._counters['used'] += 1       # held for the next step of the primary
            return []
        for other in self._others:
            if not self._have[other.topic]:
                self._reject('incomplete_step', f'{topic}: no value yet from {other.name!r}')
                return []
        self._counters['used'] += 1
        return [self._step(stamp)]

    def on_control(self, topic: str, msg, stamp_ns: Optional[int] = None):
        """Take one known-input message: u for the steps after its stamp (via G)."""
        self._counters['control_received'] += 1
        if self._control_read is None or topic != self.config.control.topic:
            self._reject('unknown_topic', f'{topic!r} is not the control topic')
            return
        try:
            header_stamp, u = self._control_read(msg)
            stamp = self._stamp(topic, header_stamp, header_stamp is not None, stamp_ns)
        except _MALFORMED as exc:
            self._reject('control_malformed', f'{topic}: {type(exc).__name__}: {exc}')
            return
        if stamp is None:
            return
        if self._check_values(topic, u, self._control_size) is not None:
            return
        if self._control_last_stamp is not None and stamp < self._control_last_stamp:
            if self._control_last_stamp - stamp <= self._jump_ns:
                self._reject('control_stale_stamp', f'{topic}: stamp {stamp} < previous '
                             f'{self._control_last_stamp}')
                return
        self._control_last_stamp = stamp
        self._control = (stamp, u)
        self._counters['control_used'] += 1

    def _input_at(self, stamp_ns: int, count: bool = True) -> Optional[np.ndarray]:
        """The latest input, or zero (counted) if older than control.timeout."""
        if self._control_read is None:
            return None
        if self._control is None:
            return np.zeros(self._control_size)
        c_stamp, u = self._control
        timeout = self.config.control.timeout_ns
        if timeout and stamp_ns - c_stamp > timeout:
            if count:
                self._counters['control_stale'] += 1
            return np.zeros(self._control_size)
        return u

    # -- the step -----------------------------------------------------------------------------
    def _stepped_modes(self):
        if self._driver is None or self._driver == self._mode:
            return (self._mode,)
        return (self._mode, self._driver)

    def _step(self, stamp_ns: int) -> Estimate:
        y = self._y.copy()
        filt = self._filters[self._mode]
        u = self._input_at(stamp_ns) if filt.k >= 0 else None
        # The state before the step, to undo a gated update or feed the estimator (a steady
        # stepper builds it from its last product only when asked, i.e. only here).
        before = {m: self._filters[m].state for m in self._stepped_modes()} \
            if self._gate is not None or self._estimator is not None else {}
        gated = False
        for m in self._stepped_modes():
            self._filter_step(m, y, u)
        nis = filt.nis
        if self._gate is not None and nis is not None and nis > self._gate:
            # Undo the update of every stepped filter and predict only: the time still advanced.
            for m, state in before.items():
                self._filters[m].state = state
                self._filter_step(m, None, u)
            self._reject('gated', f'NIS {nis:.6g} > χ²_{self._p} quantile {self._gate:.6g}')
            self._counters['used'] -= 1        # counted as rejected instead
            gated = True
        self._counters['steps'] += 1
        self._last_step_ns = stamp_ns
        if not gated:
            self._adapt(before, y)
        est = self._estimate(stamp_ns, y, u, nis, gated)
        if nis is not None and not gated:
            self._watch(nis)
        return est

    def _filter_step(self, mode: str, y, u):
        filt = self._filters[mode]
        try:
            filt.step(y, u)
            return
        except ExistenceError as exc:
            if mode != 'rs':
                raise
            error = exc
        # Theorem 1 failed on this step (the model changed under θ): clamp θ below the step's
        # bound, say so, and redo the step; the atomic step left the state unchanged.
        for _ in range(3):
            bound = error.max_theta if error.max_theta is not None else 0.0
            new_theta = 0.9 * bound if np.isfinite(bound) else 0.0
            self._counters['theta_clamped'] += 1
            self.last_event = (f'theta_clamped: θ={filt.theta:.6g} violated Theorem 1 at step '
                               f'{error.k}; clamped to {new_theta:.6g}')
            try:
                filt.set_risk(new_theta)
                filt.step(y, u)
                return
            except ExistenceError as exc:
                error = exc
        filt.set_risk(0.0)
        filt.step(y, u)

    def _adapt(self, before: Dict[str, FilterState], y: np.ndarray):
        est = self._estimator
        if est is None:
            return
        driver = self._filters[self._driver]
        prev = before[self._driver]
        s = driver.state
        x_prev = prev.x if prev.k >= 0 else None
        terms = {}
        if x_prev is not None and est.statistics == 'covariance':
            # The exact cross term of Ĵ needs this step's x̂_k|k-1 (with its input) and
            # smoother gain under the A the driver used, which feedback may have changed.
            x_pred, L = filter_step_terms(prev, s, driver.model.A)
            terms = {'x_pred': x_pred, 'smoother_gain': L}
        try:
            est.update(x_prev, s.x, y, P_prev=prev.P if prev.k >= 0 else None, P=s.P, **terms)
        except (ValueError, np.linalg.LinAlgError) as exc:
            self._adaptation_error = f'{type(exc).__name__}: {exc}'
            return
        if self.config.adaptation.feedback and est.ready:
            try:
                model = est.model_with_estimates(self._model)
            except ModelError as exc:
                self._counters['feedback_rejected'] += 1
                self.last_event = f'feedback_rejected: {exc}'
                return
            self._keep_theta_admissible(model)
            for f in self._filters.values():
                f.set_model(model)
            self._model = model

    def _keep_theta_admissible(self, model: LinearGaussianModel):
        """Before an adapted model goes into the filters: if θ would violate Theorem 1 at the
        next step under it, clamp θ below that step's bound and say so (issue 7, item 3).

        One step's check, O(N³): the next a-priori R_k+1 = Â P̃_k Â' + BB' under the new model
        and its Σ_k+1 give the bound 1/λ_max(L'Σ_k+1 L) (Q = LL') directly, no bisection.
        """
        rs = self._rs
        if rs.theta <= 0.0 or rs.k < 0 or 'rs' not in self._stepped_modes():
            return
        s = rs.state
        R_next = 0.5 * (model.A @ s.P_prop @ model.A.T + model.BBt)
        R_next = R_next + R_next.T
        _, Sigma_next, _ = posterior(R_next, model.C, model.DDt)
        bound = max_theta_for(Sigma_next, np.linalg.cholesky(self._Q))
        if rs.theta < 0.95 * bound:
            return
        old_theta, new_theta = rs.theta, 0.9 * bound
        try:
            rs.set_risk(new_theta)
        except ExistenceError:
            rs.set_risk(0.0)
            new_theta = 0.0
        self._counters['theta_clamped'] += 1
        self.last_event = (f'theta_clamped: under the adapted model the largest admissible θ '
                           f'at step {s.k + 1} is {bound:.6g}; θ {old_theta:.6g} clamped to '
                           f'{new_theta:.6g}')

    def _estimate(self, stamp_ns, y, u, nis, gated) -> Estimate:
        filt = self._filters[self._mode]
        u_next = self._input_at(stamp_ns, count=False)
        margin = max_theta = None
        P_next = filt.prediction_cov()
        if self._mode == 'rs':
            margin = filt.existence_margin()
            max_theta = filt.max_theta_now()
        if self._estimator is not None:
            A_hat, C_hat = self._estimator.A_hat, self._estimator.C_hat
        else:
            A_hat, C_hat = self._model.A, self._model.C
        # the stepper's accessors, not its FilterState: in the steady state they read the
        # step's product directly, and building the state would cost more than the step
        est = Estimate(stamp_ns=stamp_ns, k=filt.k, x=filt.x, P=filt.P,
                       x_pred=filt.prediction(u_next), P_pred=P_next, A_hat=A_hat,
                       C_hat=C_hat, mode=self._mode, theta=filt.theta,
                       nis=None if gated else nis, innovation=filt.innovation, y=y, u=u,
                       existence_margin=margin,
                       max_theta=max_theta, gated=gated)
        self._last_estimate = est
        self._last_nis = est.nis
        return est

    def _watch(self, nis: float):
        """The windowed NIS test: Σ NIS over W steps against χ²_{W·P} bounds."""
        win = self._nis_window
        if len(win) == win.maxlen:
            self._nis_sum -= win[0]
        win.append(nis)
        self._nis_sum += nis
        if len(win) < win.maxlen:
            self._consistency = 'filling'
            return
        lo, hi = self._nis_bounds
        self._nis_count += 1
        if self._nis_count % win.maxlen == 0:
            self._nis_sum = math.fsum(win)     # an exact re-sum bounds the running drift
        total = self._nis_sum
        self._consistency = 'high' if total > hi else ('low' if total < lo else 'ok')
        self._high_run = self._high_run + 1 if self._consistency == 'high' else 0
        if self._consistency != 'high' or self._action == 'none':
            return
        self._counters['consistency_actions'] += 1
        reason = (f'consistency: windowed NIS {total:.6g} > {hi:.6g} over {len(win)} steps')
        if self._action == 'reset':
            self.reset(reason)
        elif self._action == 'fallback_kf' and self._mode == 'rs':
            self._switch('kf')
            self.last_event = f'fallback_kf: {reason}'
            win.clear()
            self._nis_sum = 0.0

    # -- run-time changes ---------------------------------------------------------------------
    def reset(self, reason: str = 'requested'):
        """Filters back to their prior, estimator to Â_0/Ĉ_0, step assembly cleared."""
        for f in self._filters.values():
            f.set_model(self._model0)
            f.reset()
        self._model = self._model0
        if self._estimator is not None:
            self._estimator.reset()
        self._init_run()
        self._counters['resets'] += 1
        self.last_reset_reason = reason
        self.last_event = f'reset: {reason}'

    def _transfer(self, src: FastStepper, dst: FastStepper):
        """Carry x̂_k, Σ_k, k from one filter to the other; recompute what (2.15) carries."""
        s = src.state
        if s.k < 0:
            dst.reset()
            return
        if dst is self._rs:
            dst.state = FilterState(**{**s.__dict__, 'P_prop': s.P})
            dst.set_risk(dst.theta)        # P_prop = (Σ^-1 - θQ)^-1; raises if inadmissible
        else:
            dst.state = FilterState(**{**s.__dict__, 'P_prop': s.P,
                                       'z': dst.model.A @ s.x})

    def _switch(self, mode: str):
        if mode == self._mode:
            return
        if mode not in self._stepped_modes():
            self._transfer(self._filters[self._mode], self._filters[mode])
        self._mode = mode

    def _check_model_admissible(self, model: LinearGaussianModel, theta=None, Q=None):
        """Raise ConfigError unless θ keeps Theorem 1 along (2.15) from the current state."""
        theta = self._rs.theta if theta is None else theta
        Q = self._Q if Q is None else Q
        if theta <= 0.0:
            return
        src = self._filters[self._mode]
        s = src.state
        if s.k < 0:
            check_risk(model, theta, Q, self.config.filter.P0)
            return
        Q_chol = np.linalg.cholesky(Q)
        step_bound = max_theta_for(s.P, Q_chol)
        if not theta < step_bound:
            raise ConfigError(
                f'parameter filter.theta={theta!r} violates the existence condition of '
                f'Theorem 1 at the current step k={s.k}; the largest admissible θ is '
                f'{step_bound:.6g}')
        trial = RiskSensitiveFilter(model, theta=theta, Q=Q)
        trial.state = FilterState(**{**s.__dict__, 'P_prop': s.P})
        try:
            trial.set_risk(theta)
        except ExistenceError as exc:
            raise ConfigError(f'parameter filter.theta={theta!r}: {exc}') from exc
        try:
            check_risk(model, theta, Q, trial.prediction_cov())
        except ConfigError as exc:
            raise ConfigError(f'{exc} (from the current state, k={s.k})') from exc

    def apply(self, changes: Dict[str, object]):
        """Validate and apply run-time parameter changes atomically (all or nothing).

        Keys: ``filter.mode``, ``filter.theta``, ``filter.Q``, ``model.A/B/C/D/G``,
        ``consistency.action``. Raises :class:`ConfigError` (nothing changed) otherwise.
        """
        allowed = {'filter.mode', 'filter.theta', 'filter.Q', 'model.A', 'model.B', 'model.C',
                   'model.D', 'model.G', 'consistency.action'}
        unknown = sorted(set(changes) - allowed)
        if unknown:
            raise ConfigError(f'parameter {unknown[0]} cannot change at run time')
        n = self._model.n_states
        mode = changes.get('filter.mode', self._mode)
        if mode not in MODES:
            raise ConfigError(f'parameter filter.mode must be kf or rs, got {mode!r}')
        action = changes.get('consistency.action', self._action)
        if action not in ('none', 'fallback_kf', 'reset'):
            raise ConfigError(f'parameter consistency.action must be none, fallback_kf or '
                              f'reset, got {action!r}')
        theta = changes.get('filter.theta', self._rs.theta)
        try:
            theta = float(theta)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f'parameter filter.theta must be a number, got {theta!r}') \
                from exc
        if not math.isfinite(theta) or theta < 0.0:
            raise ConfigError(f'parameter filter.theta must be finite and >= 0, got {theta!r}')
        Q = self._Q
        if 'filter.Q' in changes:
            flat = np.asarray(changes['filter.Q'], dtype=float).reshape(-1)
            Q = np.eye(n) if flat.size == 0 else _matrix_like('filter.Q', flat, n, n)
            try:
                check_symmetric('filter.Q', Q, definite=True)
            except ModelError as exc:
                raise ConfigError(f'parameter {exc}') from exc
        model = self._model
        model_keys = [k for k in changes if k.startswith('model.')]
        if model_keys:
            current = {'model.n_states': n, 'model.A': model.A.ravel().tolist(),
                       'model.B': model.B.ravel().tolist(), 'model.C': model.C.ravel().tolist(),
                       'model.D': model.D.ravel().tolist(),
                       'model.G': [] if model.G is None else model.G.ravel().tolist()}
            model = build_model(current, overrides={k: changes[k] for k in model_keys})
            if (model.n_states, model.n_outputs, model.n_inputs) != \
                    (self._model.n_states, self._model.n_outputs, self._model.n_inputs):
                raise ConfigError(
                    f'parameters {", ".join(model_keys)} change the dimensions (N, P, U) from '
                    f'{(self._model.n_states, self._model.n_outputs, self._model.n_inputs)} to '
                    f'{(model.n_states, model.n_outputs, model.n_inputs)}')
        self._check_model_admissible(model, theta, Q)
        # Everything validated: apply.
        if model is not self._model:
            for f in self._filters.values():
                f.set_model(model)
            self._model = model
            self._model0 = model
        if theta != self._rs.theta or Q is not self._Q:
            if 'rs' not in self._stepped_modes():
                # An idle RS filter is re-seeded from the active one when switched to (validated
                # above on that state), so its own stale state must not veto the change.
                self._rs.reset()
            self._rs.set_risk(theta, Q)
            self._Q = Q
        if mode != self._mode:
            self._switch(mode)
        self._action = action

    def set_mode(self, mode: str):
        self.apply({'filter.mode': mode})

    def set_theta(self, theta: float):
        self.apply({'filter.theta': theta})

    def set_Q(self, Q):
        self.apply({'filter.Q': np.ravel(Q).tolist()})

    def set_model(self, **matrices):
        self.apply({f'model.{k}': np.ravel(v).tolist() for k, v in matrices.items()})

    # -- diagnostics ----------------------------------------------------------------------------
    def diagnostics(self, now_ns: Optional[int] = None) -> Dict[str, object]:
        """Everything /diagnostics reports, as plain values; ``level`` is OK/WARN/ERROR."""
        filt = self._filters[self._mode]
        est = self._last_estimate
        d: Dict[str, object] = {
            'mode': self._mode, 'theta': float(self._rs.theta), 'k': filt.k,
        }
        if self._mode == 'rs' and filt.k >= 0:
            d['existence_margin'] = filt.existence_margin()
            d['max_theta'] = filt.max_theta_now()
        d['nis'] = self._last_nis
        win = self._nis_window
        d['nis_window_mean'] = (math.fsum(win) / len(win)) if win else None
        d['nis_window_bounds'] = [b / self._window for b in self._nis_bounds]
        d['consistency'] = self._consistency
        d.update(self._counters)
        d['rejected_total'] = self.rejected_total
        for reason, count in sorted(self.rejected.items()):
            d[f'rejected.{reason}'] = count
        d['last_rejection'] = self.last_rejection
        d['last_reset_reason'] = self.last_reset_reason
        d['last_event'] = self.last_event
        d['last_stamp_ns'] = self._last_step_ns
        if now_ns is not None and self._last_step_ns is not None:
            d['time_since_last_update'] = (now_ns - self._last_step_ns) / 1e9
        if self._estimator is not None:
            d['adaptation_ready'] = bool(self._estimator.ready)
            d['adaptation_reason'] = self._estimator.last_reason
        if self._adaptation_error:
            d['adaptation_error'] = self._adaptation_error
        if est is not None:
            d['A_hat'] = est.A_hat.ravel().tolist()
            d['C_hat'] = est.C_hat.ravel().tolist()
        level, messages = 'OK', []
        if self._consistency == 'high':
            # Failed for twice the window in a row: every sample of a whole window has been
            # in failing tests twice over, so it is no burst of outliers but the filter.
            persistent = self._high_run >= 2 * self._window
            level = 'ERROR' if persistent else 'WARN'
            messages.append('NIS above its bound' + (f' for {self._high_run} consecutive steps'
                            if persistent else '') + ': filter overconfident or diverging')
        if self._counters['theta_clamped'] and level == 'OK':
            level = 'WARN'
            messages.append('theta was clamped to keep Theorem 1')
        if self.rejected_total:
            messages.append(f'{self.rejected_total} messages rejected')
        if self._adaptation_error:
            level = 'WARN' if level == 'OK' else level
            messages.append(f'adaptation: {self._adaptation_error}')
        if filt.k < 0:
            messages.append('waiting for measurements')
        d['level'] = level
        d['message'] = '; '.join(messages) or 'ok'
        return d
