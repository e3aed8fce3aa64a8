"""measurements -> filter step -> estimator step -> estimates: the one path online and offline.

The estimator node and the offline replay both drive one :class:`Pipeline`, so an estimate
replayed from a bag equals the one the node published. No ROS import here: messages are read
by :mod:`msg_adapters` with plain attribute access.

The pipeline is four parts, each readable alone:

- **step assembly** (:mod:`rs_estimator.steps`): sensors, stamps, value checks, the held
  input; messages become :class:`~rs_estimator.steps.Step` records (stamp, y_k, u_k-1), and
  bad input is counted by reason there. The estimator's time model goes in at that seam.
- **the consistency watch** (:mod:`rs_estimator.consistency`): the NIS gate and the windowed
  NIS test with their χ² quantiles. A gated measurement makes the step predict-only (counted
  ``gated``); a window above its bound triggers ``consistency.action`` (report only, fall
  back from RS to KF, or reset).
- **parameter changes** (:mod:`rs_estimator.tuning`): the run-time keys and their validation
  come from the configuration's ParamSpec table; :meth:`Pipeline.apply` then checks θ on the
  current state and applies all or nothing.
- **adaptation** (:class:`rs_estimator.estimation.AdaptationLoop`): filter step, estimator
  update, feedback, with the rules of :mod:`rs_estimator.estimation` -- the same object
  ``AdaptiveFilter`` runs, so the node's Â equals the library's on the same data. A gated
  step is a step without measurement update (rule 1); an adapted model that would make θ
  inadmissible is refused (rule 2, counted ``feedback_rejected``), a later failure under a
  fed-back model reverts to the user's model, and the last resort, a failure under the user's
  model itself, lowers θ below that step's bound (to 0 at a predict-only step:
  ``theta_clamped``) and goes back to the user's θ at the first measurement-updated step that
  admits it (``theta_restored``).

What is left here is the filter step itself (:meth:`Pipeline._step`), the filters' KF <-> RS
<-> MM switching, the estimates and the diagnostics.

**The multiple-model mode** (``filter.mode: mm``, the bank ``mm.*`` of
:mod:`rs_estimator.config`): the filter is a :class:`rs_estimator.multiple_model.ModelBank`,
the library's :class:`~rs_estimator.multiple_model.MultipleModelFilter` over model.* with each
bank model's own fields, stepped through the same seam as the KF and the RS filter
(predict-only steps, partial rows, late re-filtering from the stored states). ``x``/``P`` are
the probability-weighted estimate and covariance, ``probabilities`` μ_k, ``A_hat``/``C_hat``
the posterior means Σ μ_i A_i, Σ μ_i C_i, ``nis`` that of the mixture's output prediction.

**Switching at run time** (``filter.mode``, like ``filter.theta`` and the model): a change
applied after step k takes effect at step k+1, the next step formed; no late sample re-runs a
step before it (the stored states are of the old parameters: such a sample is ``too_late``).
The filter switched to starts from the running estimate x̂_k, Σ_k; the bank starts every
model's filter from it with μ = ``mm.prior`` (one estimate carries no evidence between the
models), and a filter switched to from the bank starts from the mixture x̂_k, P_k.
"""

from __future__ import annotations

import copy
from typing import Dict, List, NamedTuple, Optional

import numpy as np

from rs_estimator.config import ConfigError, EstimatorConfig
from rs_estimator.consistency import NisWatch, chi2_cdf, chi2_ppf, chi2_sf, gate_threshold
from rs_estimator.estimation import AdaptationLoop, AdaptiveEstimator
from rs_estimator.fast import FastStepper
from rs_estimator.filters import (ExistenceError, FilterState, KalmanFilter,
                                  RiskSensitiveFilter)
from rs_estimator.model import LinearGaussianModel
from rs_estimator.multiple_model import ModelBank
from rs_estimator.steps import MAX_ABS, Step, StepAssembler, StepPlan
from rs_estimator.tuning import ThetaBound, parse_changes

MODES = ('kf', 'rs', 'mm')

__all__ = ('Estimate', 'MAX_ABS', 'MODES', 'Pipeline', 'Step', 'chi2_cdf', 'chi2_ppf',
           'chi2_sf')


# -- outputs ----------------------------------------------------------------------------------

class Estimate(NamedTuple):
    """One step's outputs, stamped with the stamp of the measurement it incorporates.

    Immutable; a NamedTuple rather than a frozen dataclass because one is built per
    measurement and the frozen dataclass's __init__ costs ~2.5 µs more. The arrays are the
    filter's own (no copy per estimate): read them, never write into them (in the steady
    state they are read-only views of the state the history keeps).

    ``x``/``P``: x̂_k and its covariance (KF: P_k; RS: Σ_k). ``x_pred``/``P_pred``: the
    one-step prediction x̂_k+1|k (RS: the Banavar-Speyer predictor) with the latest input and
    the covariance carried into the next step (RS: R_k+1 of (2.15)). ``A_hat``/``C_hat``: the
    model estimates (3.3)-(3.6), or the filter model's A, C when adaptation is off.
    ``existence_margin``: smallest eigenvalue of Σ_k^-1 - θQ (RS; > 0 by Theorem 1).
    ``max_theta_step``: the one-step bound 1/λ_max(L'Σ_k L) of this Σ_k alone (RS; the bound
    along the path, which parameter sets are checked against, is :meth:`Pipeline.max_theta`).
    ``gated``: the measurement failed the NIS gate and only the prediction was used.
    ``rows``: the rows of y_k this step was updated with (``y`` and ``innovation`` hold
    those), None for all of them. ``probabilities``: μ_k of the bank's models (mode mm, in the
    order of ``mm.models.names``), else None.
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
    max_theta_step: Optional[float]
    gated: bool = False
    rows: Optional[tuple] = None
    probabilities: Optional[np.ndarray] = None


class Pipeline:
    """The estimator: KF/RS filters, the adaptation loop, step assembly and bookkeeping.

    Drive it with :meth:`on_measurement` and :meth:`on_control`; both return at once and never
    raise on bad data (it is counted in :meth:`diagnostics`). Run-time changes go through
    :meth:`apply` (or the ``set_*`` helpers), which validates first and changes nothing when
    it raises :class:`~rs_estimator.config.ConfigError`.
    """

    def __init__(self, config: EstimatorConfig):
        self.config = config
        fc = config.filter
        self._model0 = config.model       # the user's model (config or last parameter set)
        self._model = config.model        # the filters' model (differs after feedback)
        # Each filter runs its own step (the reference) until the Riccati (2.15) converges,
        # then the fixed-gain step of the same filter (rs_estimator.fast, equal to ~1e-13).
        self._kf = FastStepper(KalmanFilter(config.model, x0=fc.x0, P0=fc.P0))
        self._rs = FastStepper(RiskSensitiveFilter(config.model, theta=fc.theta, Q=fc.Q,
                                                   x0=fc.x0, R0=fc.P0))
        self._filters = {'kf': self._kf, 'rs': self._rs}
        mm = config.mm
        self._mm: Optional[ModelBank] = None
        if mm is not None:
            self._mm = ModelBank(config.model, mm.overrides, mm.prior, mm.names, x0=fc.x0,
                                 P0=fc.P0, switching=mm.switching)
            self._filters['mm'] = self._mm
        self._Q = fc.Q
        self._steps = StepAssembler(config, on_time_jump=self.reset)
        ac = config.adaptation
        self._loop: Optional[AdaptationLoop] = None
        self._adaptation_error = ''
        if ac.enabled:
            self._loop = AdaptationLoop(
                AdaptiveEstimator(config.model, estimate=ac.estimate, statistics=ac.statistics,
                                  forgetting=ac.forgetting, warmup=ac.warmup),
                feedback=ac.feedback, model0=self._model0)
        self._driver = ac.driver if self._loop is not None else None
        self._set_mode(fc.mode)
        self._p = config.model.n_outputs
        self._gate = gate_threshold(config.gating.probability, self._p) \
            if config.gating.enabled else None
        self._gates = {self._p: self._gate}       # the gate of a partial step, per dof
        self._watch = NisWatch(config.consistency.window, self._p,
                               config.consistency.probability)
        self._action = config.consistency.action
        self._counters = {'steps': 0, 'resets': 0, 'theta_clamped': 0, 'theta_restored': 0,
                          'feedback_rejected': 0, 'model_reverted': 0,
                          'consistency_actions': 0}
        # the θ the user asked for (configuration, then filter.theta): a clamped θ goes back
        # to it at the first measurement-updated step where Theorem 1 admits it again
        self._theta_user = self._rs.theta
        self._refusing = False        # the latest feedback decision was a refusal (rule 2)
        self._bound = ThetaBound()
        self.last_reset_reason = ''
        self.last_event = ''
        self._init_run()

    # -- state of one run (since start or the last reset) ------------------------------------
    def _init_run(self):
        self._steps.reset_run()
        self._last_step_ns: Optional[int] = None
        self._watch.reset()
        self._last_nis: Optional[float] = None
        self._last_estimate: Optional[Estimate] = None
        self._refusing = False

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
        filter, or in mode mm the :class:`~rs_estimator.multiple_model.ModelBank`; its
        ``state`` is the running estimate)."""
        return self._filters[self._mode]

    @property
    def bank(self) -> Optional[ModelBank]:
        """The multiple-model bank (None when ``mm.models.names`` is empty)."""
        return self._mm

    @property
    def estimator(self) -> Optional[AdaptiveEstimator]:
        return None if self._loop is None else self._loop.estimator

    @property
    def last_estimate(self) -> Optional[Estimate]:
        return self._last_estimate

    @property
    def topics(self) -> List[str]:
        return self._steps.topics

    def reader(self, topic: str):
        """How the sensor on ``topic`` reads a message: ``read(msg) -> (header stamp or
        None, values)`` (msg_adapters' attribute-access reader unless replaced)."""
        return self._steps.reader(topic)

    def set_reader(self, topic: str, read):
        """Read the sensor on ``topic`` with ``read`` from now on: the node hands in one that
        reads CDR bytes (:mod:`rs_estimator.wire`), with the same results as the one it
        replaces."""
        self._steps.set_reader(topic, read)

    def stamped(self, topic: str) -> bool:
        """Whether the sensor on ``topic`` is stamped by its header (else by receive time)."""
        return self._steps.stamped(topic)

    # -- rejection bookkeeping (step assembly's) ----------------------------------------------
    @property
    def rejected(self) -> Dict[str, int]:
        return self._steps.rejected

    @property
    def rejected_total(self) -> int:
        return self._steps.rejected_total

    @property
    def control_rejected(self) -> Dict[str, int]:
        return self._steps.control_rejected

    @property
    def control_rejected_total(self) -> int:
        return self._steps.control_rejected_total

    @property
    def last_rejection(self) -> str:
        return self._steps.last_rejection

    # -- input --------------------------------------------------------------------------------
    def on_measurement(self, topic: str, msg, stamp_ns=None) -> List[Estimate]:
        """Take one sensor message (``stamp_ns``: receive or log time in ns, or a function
        returning it, called only when the time is needed); return the estimate of the latest
        step after it (none when the message is refused)."""
        plan = self._steps.on_measurement(topic, msg, stamp_ns)
        if plan is None:
            return []
        return self._run_plan(plan)

    def _run_plan(self, plan: StepPlan) -> List[Estimate]:
        """Restore the state before ``plan.rewind`` (a late sample), then run the steps,
        storing the state before each in its record (the history a later late sample re-runs
        from; it leaves the history with the record, at no cost per message)."""
        steps = plan.steps
        if plan.rewind is not None:
            self._restore(steps[0].record.state)
        last = len(steps) - 1
        est = None
        for i, step in enumerate(steps):
            step.record.state = self._snapshot()
            est = self._step(step, i == last)
        return [] if est is None else [est]

    def predict_to(self, now_ns: int) -> Optional[Estimate]:
        """The estimate predicted from the latest step to the grid time t_k + m Δt,
        m = floor((now - t_k)/Δt), for the fixed-rate output (``output.rate``): x̂ by the model
        with the known input held, the covariance by m predict-only steps of the filter
        ((2.15) for the RS filter, with its existence check: a prediction Theorem 1 refuses
        stops at the last admissible step). Pure: the pipeline's state does not change.
        None before the first step."""
        est = self._last_estimate
        if est is None:
            return None
        dt_ns = self.config.time.dt_ns
        m = (now_ns - est.stamp_ns) // dt_ns
        m = min(m, self.config.time.max_gap_ns // dt_ns)
        if m <= 0:
            return est
        filt = copy.copy(self._filters[self._mode].reference)   # the reference step, a copy
        filt.state = self._filters[self._mode].state
        u = self._steps.input_at(now_ns, count=False)
        done = 0
        for _ in range(m):
            try:
                filt.step(None, u)
            except ExistenceError:
                break
            done += 1
        if done == 0:
            return est
        s = filt.state
        mu = filt.probabilities if self._mode == 'mm' else None
        return est._replace(stamp_ns=est.stamp_ns + done * dt_ns, k=s.k, x=s.x, P=s.P,
                            x_pred=filt.prediction(u), P_pred=filt.prediction_cov(),
                            nis=None, innovation=None, y=None, u=u, rows=None,
                            probabilities=mu)

    def _snapshot(self) -> tuple:
        """Everything a step changes: filter states of the stepped modes, mode, θ, model,
        estimator statistics, the consistency window, the counters. The filters and the
        loop keep checkpoints (restored in place), as cheap as each can make one: the
        history takes one per step."""
        return ({m: self._filters[m].checkpoint() for m in self._modes},
                self._mode, self._rs.theta, self._model, None if self._loop is None else
                self._loop.checkpoint(), self._watch.checkpoint(), dict(self._counters),
                self._refusing, self._last_nis, self._adaptation_error)

    def _restore(self, snap: tuple):
        states, mode, theta, model, loop, watch, counters, refusing, last_nis, err = snap
        if model is not self._model:
            for f in self._filters.values():
                f.set_model(model)
            self._model = model
        if theta != self._rs.theta:
            self._rs.set_risk(theta)
        self._set_mode(mode)
        for m, st in states.items():
            self._filters[m].restore(st)
        if loop is not None:
            self._loop.restore(loop)
        self._watch.restore(watch)
        self._counters = dict(counters)
        self._refusing, self._last_nis, self._adaptation_error = refusing, last_nis, err

    def on_control(self, topic: str, msg, stamp_ns=None):
        """Take one known-input message: u for the steps after its stamp (via G);
        ``stamp_ns`` as for :meth:`on_measurement`."""
        self._steps.on_control(topic, msg, stamp_ns)

    # -- the step -----------------------------------------------------------------------------
    def _set_mode(self, mode: str):
        """The active filter and ``_modes``, the filters each step steps: the active one and
        the adaptation's driver (kept, not rebuilt per step)."""
        self._mode = mode
        self._modes = (mode,) if self._driver is None or self._driver == mode else \
            (mode, self._driver)

    def _gate_for(self, dof: int) -> float:
        gate = self._gates.get(dof)
        if gate is None:
            gate = self._gates[dof] = gate_threshold(self.config.gating.probability, dof)
        return gate

    def _step(self, step: Step, final: bool = True) -> Optional[Estimate]:
        stamp_ns, y, u, _, rows, n_samples, record = step
        filt = self._filters[self._mode]
        # The state before the step, to undo a gated update or feed the estimator (a steady
        # stepper builds it from its last product only when asked, i.e. only here).
        before = {m: self._filters[m].state for m in self._modes} \
            if self._gate is not None or self._loop is not None else {}
        gated = False
        if record.refused:
            self._steps.unreject_used('gated', record.refused)     # a re-run decides again
            record.refused = 0
        for m in self._modes:
            self._filter_step(m, y, u, rows)
        nis = filt.nis if y is not None else None
        if self._gate is not None and nis is not None:
            dof = self._p if rows is None else len(rows)
            gate = self._gate_for(dof)
            if nis > gate:
                # Undo the update of every stepped filter and predict only: the time still
                # advanced.
                for m, state in before.items():
                    self._filters[m].state = state
                    self._filter_step(m, None, u)
                self._steps.reject_used('gated', f'NIS {nis:.6g} > χ²_{dof} quantile '
                                        f'{gate:.6g}', n_samples)
                record.refused = n_samples
                gated = True
        self._counters['steps'] += 1
        self._last_step_ns = stamp_ns
        if self._loop is not None:
            # Rule 1 (rs_estimator.estimation): a predict-only or gated step is skipped; a
            # partial step updates the A regression (its pair), not the C regression.
            if gated or y is None:
                self._loop.skip('gated: estimator not updated' if gated else
                                'no measurement: estimator not updated')
            else:
                self._adapt(before, y if rows is None else None)
        if nis is not None and not gated and rows is None:
            # the windowed test is over full steps (P degrees of freedom each)
            self._consistency_watch(nis)
        if not final:
            return None
        return self._estimate(stamp_ns, y, u, nis, gated, rows)

    def _filter_step(self, mode: str, y, u, rows=None):
        """One filter's step, with rule 2's recovery when Theorem 1 fails on it: redo the
        step under the user's model if the filters run another (fed back, or set on the
        filter directly); under the user's model itself, the last resort: clamp θ."""
        filt = self._filters[mode]
        try:
            filt.step(y, u, rows)
            if mode == 'rs' and y is not None and filt.theta < self._theta_user:
                self._restore_theta(filt)
            return
        except ExistenceError as exc:
            if mode != 'rs':
                raise
            error = exc
        if filt.model is not self._model0:
            for f in self._filters.values():
                f.set_model(self._model0)
            self._model = self._model0
            self._counters['model_reverted'] += 1
            self.last_event = (f'model_reverted: θ={filt.theta:.6g} violated Theorem 1 at step '
                               f'{error.k} under the fed-back model; reverted to the initial '
                               f'model')
            try:
                filt.step(y, u, rows)
                return
            except ExistenceError as exc:
                error = exc
        # The last resort: lower θ below the step's bound, say so, and redo the step (the
        # atomic step left the state unchanged). A predict-only step goes to θ = 0 at once:
        # through a run of lost samples each step would fail again, and θ at 0.9 of each
        # step's bound inflates (2.15)'s covariance 10x per step (1e16 within ~20 steps of
        # a 10 kHz grid, then a numerically singular Σ_k).
        for attempt in range(4):
            bound = error.max_theta if error.max_theta is not None else 0.0
            new_theta = 0.9 * bound if np.isfinite(bound) and y is not None and attempt < 3 \
                else 0.0
            self._counters['theta_clamped'] += 1
            self.last_event = (f'theta_clamped: θ={filt.theta:.6g} violated Theorem 1 at step '
                               f'{error.k} under the initial model'
                               f'{"" if y is not None else " (predict-only step)"}; clamped to '
                               f'{new_theta:.6g}')
            try:
                filt.set_risk(new_theta)
                filt.step(y, u, rows)
                return
            except ExistenceError as exc:
                if new_theta == 0.0:
                    raise               # θ = 0 always exists: not Theorem 1's failure
                error = exc

    def _restore_theta(self, filt):
        """After a clamp: the user's θ again once the condition of Theorem 1 holds for it on
        this step's Σ_k (``set_risk`` checks it and changes nothing when it fails), so that one
        outage does not lower θ for the rest of the run."""
        clamped = filt.theta
        try:
            filt.set_risk(self._theta_user)
        except ExistenceError:
            return
        self._counters['theta_restored'] += 1
        self.last_event = (f'theta_restored: θ={self._theta_user:.6g} admissible again at step '
                           f'{filt.state.k} (it ran at {clamped:.6g})')

    def _adapt(self, before: Dict[str, FilterState], y: Optional[np.ndarray]):
        """The adaptation loop after a measurement-updated step (y None: a partial step, the
        A pair only)."""
        loop = self._loop
        driver = self._filters[self._driver]
        try:
            loop.update(before[self._driver], driver.state, y, driver.model.A)
        except (ValueError, np.linalg.LinAlgError) as exc:
            self._adaptation_error = f'{type(exc).__name__}: {exc}'
            return
        rs = self._rs if 'rs' in self._modes else None
        new, why = loop.proposal(self._model, self._rs.theta, self._Q,
                                 None if rs is None else rs.state.P_prop)
        if new is None:
            if why:                                         # rule 2: refused
                self._counters['feedback_rejected'] += 1
                if not self._refusing:
                    self.last_event = f'feedback_rejected: {why}; θ={self._rs.theta:.6g} kept'
                self._refusing = True
            return
        self._refusing = False
        for f in self._filters.values():
            f.set_model(new)
        self._model = new

    def _estimate(self, stamp_ns, y, u, nis, gated, rows=None) -> Estimate:
        filt = self._filters[self._mode]
        u_next = self._steps.input_at(stamp_ns, count=False)
        margin = max_theta_step = None
        k, x, P, innovation, x_pred, P_next = filt.readout(u_next)
        if self._mode == 'rs':
            margin, max_theta_step = filt.margins()
        mu = None
        if self._loop is not None:
            A_hat, C_hat = self._loop.estimator.A_hat, self._loop.estimator.C_hat
        elif self._mode == 'mm':
            A_hat, C_hat = filt.mean_model()
            mu = filt.probabilities
        else:
            A_hat, C_hat = self._model.A, self._model.C
        # the stepper's readout, not its FilterState: in the steady state it reads the
        # step's product directly, and building the state would cost more than the step
        est = Estimate(stamp_ns=stamp_ns, k=k, x=x, P=P, x_pred=x_pred, P_pred=P_next,
                       A_hat=A_hat, C_hat=C_hat, mode=self._mode, theta=filt.theta,
                       nis=None if gated else nis, innovation=innovation, y=y, u=u,
                       existence_margin=margin,
                       max_theta_step=max_theta_step, gated=gated, rows=rows,
                       probabilities=mu)
        self._last_estimate = est
        self._last_nis = est.nis
        return est

    def _consistency_watch(self, nis: float):
        """The windowed NIS test and, when it fails, ``consistency.action``."""
        watch = self._watch
        if watch.add(nis) != 'high' or self._action == 'none':
            return
        self._counters['consistency_actions'] += 1
        reason = (f'consistency: windowed NIS {watch.total:.6g} > {watch.bounds[1]:.6g} '
                  f'over {len(watch)} steps')
        if self._action == 'reset':
            self.reset(reason)
        elif self._action == 'fallback_kf' and self._mode == 'rs':
            self._switch('kf')
            self.last_event = f'fallback_kf: {reason}'
            watch.clear()

    # -- run-time changes ---------------------------------------------------------------------
    def reset(self, reason: str = 'requested'):
        """Filters back to their prior, estimator to Â_0/Ĉ_0, step assembly cleared."""
        for f in self._filters.values():
            f.set_model(self._model0)
            f.reset()
        self._model = self._model0
        if self._loop is not None:
            self._loop.reset(self._model0)
        self._init_run()
        self._counters['resets'] += 1
        self.last_reset_reason = reason
        self.last_event = f'reset: {reason}'

    def _state_of(self, filt) -> FilterState:
        """A filter's state as one filter's (the bank: its mixture x̂_k, P_k)."""
        return filt.combined_state() if filt is self._mm else filt.state

    def _transfer(self, src: FastStepper, dst: FastStepper):
        """Carry x̂_k, Σ_k, k from one filter to the other; recompute what (2.15) carries.
        The bank starts every model's filter from it, μ from ``mm.prior``."""
        s = self._state_of(src)
        if dst is self._mm:
            dst.start_from(s)
            return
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
        if mode not in self._modes:
            self._transfer(self._filters[self._mode], self._filters[mode])
        self._set_mode(mode)

    def _bound_inputs(self):
        """The state θ would act on (the RS filter's while it steps, else the active one's,
        which the RS filter is seeded from on a switch): its step k, R_k and Σ_k."""
        src = self._rs if 'rs' in self._modes else self._filters[self._mode]
        if src.k < 0:
            return -1, self.config.filter.P0, None
        s = self._state_of(src)
        return s.k, s.P_pred, s.P

    @property
    def theta_bound(self) -> ThetaBound:
        """The θ bound's cache and worker (diagnostics' ``max_theta``; tools and tests can
        :meth:`~rs_estimator.tuning.ThetaBound.wait` for it)."""
        return self._bound

    def max_theta(self, model: Optional[LinearGaussianModel] = None,
                  Q: Optional[np.ndarray] = None) -> float:
        """The largest admissible θ now (:class:`~rs_estimator.tuning.ThetaBound`): what a
        parameter set is checked against and its rejection quotes."""
        k, R, Sigma = self._bound_inputs()
        return self._bound(self._model if model is None else model,
                           self._Q if Q is None else Q, R, Sigma, k)

    def _check_model_admissible(self, model: LinearGaussianModel, theta: float,
                                Q: np.ndarray):
        """Raise ConfigError unless θ is below the run-time bound of Theorem 1 from the
        current state under ``model`` and ``Q`` (the bound is in the message)."""
        if theta <= 0.0:
            return
        k, R, Sigma = self._bound_inputs()
        bound = self._bound(model, Q, R, Sigma, k)
        where = 'the prior' if k < 0 else f'the current state (k={k})'
        if theta < bound and Sigma is not None:
            # The bound caps θ at the one-step bound of Σ_k, so this holds; it is what
            # set_risk needs, checked here so that a round-off case is a ConfigError.
            trial = RiskSensitiveFilter(model, theta=0.0, Q=Q)
            s = self._state_of(self._filters[self._mode]) if 'rs' not in \
                self._modes else self._rs.state
            trial.state = FilterState(**{**s.__dict__, 'P_prop': s.P})
            try:
                trial.set_risk(theta)
            except ExistenceError:
                bound = theta
        if not theta < bound:
            raise ConfigError(
                f'parameter filter.theta={theta!r} violates the existence condition of '
                f'Theorem 1 (R_k^-1 + C\'D^-1C - θQ > 0) along (2.15) from {where}; the '
                f'largest admissible θ is {bound:.6g}')

    def apply(self, changes: Dict[str, object]):
        """Validate and apply run-time parameter changes atomically (all or nothing).

        Keys: the ``dynamic`` entries of the ParamSpec table (:data:`rs_estimator.tuning.
        RUNTIME_SPECS`: ``filter.mode``, ``filter.theta``, ``filter.Q``, ``model.A/B/C/D/G``,
        ``consistency.action``). Raises :class:`ConfigError` (nothing changed) otherwise, and
        for ``filter.mode`` mm without a bank. A change takes effect at the next step: the
        steps before it are no longer re-run by a late sample (``too_late``).
        """
        c = parse_changes(changes, mode=self._mode, theta=self._rs.theta, Q=self._Q,
                          model=self._model, action=self._action)
        if c.mode == 'mm' and self._mm is None:
            raise ConfigError("parameter filter.mode='mm' needs a bank: mm.models.names was "
                              'empty at start')
        self._check_model_admissible(c.model, c.theta, c.Q)
        # Everything validated: apply. From the next step on: no late sample re-runs a step
        # before the change from a state stored under the old parameters (or the old mode).
        # A change to the values already in force is none (replay applies the node's own
        # write-backs of an automatic change, which the node's history did not forget).
        if c.model is not self._model or c.theta != self._rs.theta or c.Q is not self._Q \
                or c.mode != self._mode or c.action != self._action:
            self._steps.forget_history()
        if c.model is not self._model:
            for f in self._filters.values():
                f.set_model(c.model)
            self._model = c.model
            self._model0 = c.model
            if self._loop is not None:
                self._loop.model0 = c.model
        if c.theta != self._rs.theta or c.Q is not self._Q:
            if 'rs' not in self._modes:
                # An idle RS filter is re-seeded from the active one when switched to (validated
                # above on that state), so its own stale state must not veto the change.
                self._rs.reset()
            self._rs.set_risk(c.theta, c.Q)
            self._Q = c.Q
        self._theta_user = c.theta
        if c.mode != self._mode:
            self._switch(c.mode)
        self._action = c.action

    def set_mode(self, mode: str):
        self.apply({'filter.mode': mode})

    def set_theta(self, theta: float):
        self.apply({'filter.theta': theta})

    def set_Q(self, Q):
        self.apply({'filter.Q': np.ravel(Q).tolist()})

    def set_model(self, **matrices):
        self.apply({f'model.{k}': np.ravel(v).tolist() for k, v in matrices.items()})

    # -- diagnostics ----------------------------------------------------------------------------
    def _time_diagnostics(self, now_ns: Optional[int]) -> Dict[str, object]:
        """The grid's drift and, per sensor, samples, rate, missed steps and age."""
        grid = self._steps.grid
        d: Dict[str, object] = {'grid_drift_ppm': grid.drift_ppm if grid.started else 0.0}
        for s in self._steps.sensors:
            p = f'sensors.{s.name}.'
            d[p + 'samples'] = s.samples
            d[p + 'rate'] = s.rate
            d[p + 'missed_steps'] = s.missed
            if now_ns is not None and s.last_ns is not None:
                d[p + 'age'] = (now_ns - s.last_ns) / 1e9
        return d

    def _health(self, now_ns: int, level: str, messages: List[str]) -> str:
        """Sensor health: a sensor silent past ``measurements.<n>.timeout`` -> WARN, every
        sensor silent -> ERROR; a stale control input (older than control.timeout) -> WARN.
        Silent means no accepted sample stamped within the timeout of ``now_ns``."""
        sensors = self._steps.sensors
        silent = []
        for s in sensors:
            if s.timeout_ns and (s.last_ns is None or now_ns - s.last_ns > s.timeout_ns):
                silent.append(s.name)
        if silent:
            every = len(silent) == len(sensors)
            level = 'ERROR' if every else ('WARN' if level == 'OK' else level)
            messages.append(f'sensor{"s" if len(silent) > 1 else ""} silent past '
                            f'{"their" if len(silent) > 1 else "its"} timeout: '
                            f'{", ".join(silent)}')
        if self._steps.control_stale_at(now_ns):
            level = 'WARN' if level == 'OK' else level
            messages.append('control input stale (older than control.timeout)')
        return level

    def diagnostics(self, now_ns: Optional[int] = None) -> Dict[str, object]:
        """Everything /diagnostics reports, as plain values; ``level`` is OK/WARN/ERROR."""
        filt = self._filters[self._mode]
        est = self._last_estimate
        d: Dict[str, object] = {
            'mode': self._mode, 'theta': float(self._rs.theta), 'k': filt.k,
        }
        if self._mode == 'mm':
            for name, p in zip(self._mm.models.names, filt.probabilities):
                d[f'mm.probability.{name}'] = float(p)
        if self._mode == 'rs' and filt.k >= 0:
            d['existence_margin'] = filt.existence_margin()
            d['max_theta_step'] = filt.max_theta_now()
        # The search costs up to ~2 s: never in this call (tuning.ThetaBound.latest).
        k, R, Sigma = self._bound_inputs()
        d['max_theta'], d['max_theta_k'] = self._bound.latest(self._model, self._Q, R, Sigma, k)
        d['nis'] = self._last_nis
        watch = self._watch
        d['nis_window_mean'] = watch.mean
        d['nis_window_bounds'] = [b / watch.window for b in watch.bounds]
        d['consistency'] = watch.status
        d.update(self._steps.counters)
        d.update(self._counters)
        # received = used + rejected_total; control_received = control_used +
        # control_rejected_total (rs_estimator.steps)
        d['rejected_total'] = self.rejected_total
        for reason, count in sorted(self.rejected.items()):
            d[f'rejected.{reason}'] = count
        d['control_rejected_total'] = self.control_rejected_total
        for reason, count in sorted(self.control_rejected.items()):
            d[f'control_rejected.{reason}'] = count
        d['last_rejection'] = self.last_rejection
        d['last_reset_reason'] = self.last_reset_reason
        d['last_event'] = self.last_event
        d['last_stamp_ns'] = self._last_step_ns
        if now_ns is not None and est is not None:
            d['estimate_age'] = (now_ns - est.stamp_ns) / 1e9     # newest sample in it
        d.update(self._time_diagnostics(now_ns))
        if now_ns is not None and self._last_step_ns is not None:
            d['time_since_last_update'] = (now_ns - self._last_step_ns) / 1e9
        if self._loop is not None:
            d['adaptation_ready'] = bool(self._loop.estimator.ready)
            d['adaptation_reason'] = self._loop.estimator.last_reason
        if self._adaptation_error:
            d['adaptation_error'] = self._adaptation_error
        if est is not None:
            d['A_hat'] = est.A_hat.ravel().tolist()
            d['C_hat'] = est.C_hat.ravel().tolist()
        level, messages = 'OK', []
        if watch.status == 'high':
            # Failed for twice the window in a row: every sample of a whole window has been
            # in failing tests twice over, so it is no burst of outliers but the filter.
            persistent = watch.high_run >= 2 * watch.window
            level = 'ERROR' if persistent else 'WARN'
            messages.append('NIS above its bound' + (f' for {watch.high_run} consecutive steps'
                            if persistent else '') + ': filter overconfident or diverging')
        if self._rs.theta < self._theta_user and level == 'OK':
            level = 'WARN'
            messages.append('theta is clamped to keep Theorem 1')
        if self._refusing:
            level = 'WARN' if level == 'OK' else level
            messages.append('feedback of the adapted model refused: θ would be inadmissible '
                            'under it')
        if self.rejected_total:
            messages.append(f'{self.rejected_total} messages rejected')
        if self.control_rejected_total:
            messages.append(f'{self.control_rejected_total} control messages rejected')
        if self._adaptation_error:
            level = 'WARN' if level == 'OK' else level
            messages.append(f'adaptation: {self._adaptation_error}')
        if now_ns is not None:
            level = self._health(now_ns, level, messages)
        if filt.k < 0:
            messages.append('waiting for measurements')
        d['level'] = level
        d['message'] = '; '.join(messages) or 'ok'
        return d
