"""Step assembly: sensor and control messages -> the steps (k, stamp, rows, y_k, u_k-1).

Read alone, this module is the input side of :class:`rs_estimator.pipeline.Pipeline`: which
step of the model's grid a message belongs to, which steps to (re-)run with which rows, and
which messages are refused (counted by reason, the state intact). It knows nothing of the
filters.

**The step grid** (:mod:`rs_estimator.timegrid`). The model (2.1) samples every Δt =
``model.dt``. A measurement stamped t (its header stamp, or for a type without a header its
receive time minus ``measurements.<n>.latency``) belongs to step k = round((t - t_0)/Δt) of
the grid (which tracks slow drift of the sensors' clock); one farther than
``time.grid_tolerance`` × Δt from the grid is counted ``off_grid`` and not used.

**Steps.** Every step k is updated with the rows of C and D of the sensors that have a
sample for k, each sample used once (one joint update of those rows: never a held value),
and steps without any sample are predict-only steps. A sample for a step k beyond the latest
step adds the predict-only steps between and the step k; a sample for an earlier step j
within ``time.history`` re-runs steps j..latest from the state stored before step j (counted
``late_refiltered`` when j < latest; a second sensor's sample for the latest step re-runs
that step alone, with the rows of both). The step applies u_k-1, the latest control input
received when the step was first formed, or zero if it is older than ``control.timeout`` at
the step's time (counted ``control_stale``); the first step of a run has no input. A re-run
step keeps its input.

**Stamps.** Refused, counted by reason, never a reset: a sample older than the history
(``too_late``), a second sample of a sensor for a step (``duplicate``), a header stamp more
than ``time.max_future`` ahead of the receive time (``future_stamp``), a zero stamp
(``zero_stamp``) or one below ``time.min_stamp`` (``below_min_stamp``). A stamp going back
beyond both the history and ``time.jump_threshold`` -- a looping bag, a restarted clock --
calls the ``on_time_jump`` hook (the pipeline resets filter and estimator, reason
``time_jump``) and starts a new run with that message; so does a forward gap longer than
``time.max_gap`` (reason ``time_gap``), instead of running millions of predict-only steps.

**Bad input** never reaches the filter: a message that cannot be read (``malformed``), a
wrong length (``wrong_length``), NaN/inf (``non_finite``) or |y| > ``MAX_ABS``
(``out_of_range``) is counted by reason and skipped (its step, if no other sensor fills it,
is a predict-only step).

**Counters, per stream.** Measurements: ``received = used + rejected_total`` (``rejected``
by reason, the NIS gate's ``gated`` included). Control inputs, counted apart with the same
reason names: ``control_received = control_used + control_rejected_total``
(``control_rejected`` by reason). ``control_stale`` counts *steps* that applied a zero input
because the latest one had timed out; it is in neither identity. Per sensor: samples, the
achieved rate, and ``missed_steps`` (a step that left the history without that sensor's
sample while ``measurements.<n>.divisor`` said one was due).

**The time seam.** :meth:`StepAssembler._plan` is the one place steps are formed; the
filter side only sees the :class:`StepPlan` records it returns.
"""

from __future__ import annotations

from collections import deque
from itertools import islice
from dataclasses import dataclass
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from msg_adapters import compile_reader
from rs_estimator.config import EstimatorConfig
from rs_estimator.timegrid import TimeGrid

MAX_ABS = 1e12
"""Measurements larger in magnitude are rejected: no sensor reports them, and squaring them
in the Riccati products would overflow."""

# What reading a message or its stamp can raise on fakes and dynamically typed messages.
_MALFORMED = (AttributeError, TypeError, ValueError, IndexError, OverflowError)


class Step(NamedTuple):
    """One step for the filter: step ``k`` of the grid at ``stamp_ns``, after input u_k-1
    (None: no known input, or the first step of a run). ``y`` holds the values of ``rows``
    (None with y: every row), or is None for a predict-only step."""

    stamp_ns: int
    y: Optional[np.ndarray]
    u: Optional[np.ndarray]
    k: int = 0
    rows: Optional[Tuple[int, ...]] = None
    sensors: int = 1                 # samples in the step (what a gated step refuses)
    record: Optional['_Record'] = None   # where the filter side keeps its state for step k


class StepPlan(NamedTuple):
    """What a message asks of the filter: restore the state stored before step ``rewind``
    (None: go on from the latest step; else the first of ``steps``, whose record holds it),
    then run ``steps`` in order."""

    rewind: Optional[int]
    steps: List[Step]


class _Record:
    """Step ``k`` of the history: its grid time, its input u_k-1 and its samples (sensor
    index -> values). The filter side keeps what it needs to re-run the step here, opaque to
    this module: ``state``, its state before the step, and ``refused``, the samples it
    refused after they were counted used (the NIS gate), so that both leave the history with
    the step. One per step, so a slotted class (a dataclass with a default factory cost ~1 µs
    more of each message)."""

    __slots__ = ('k', 'stamp_ns', 'u', 'samples', 'state', 'refused')

    def __init__(self, k: int, stamp_ns: int, u: Optional[np.ndarray]):
        self.k, self.stamp_ns, self.u = k, stamp_ns, u
        self.samples: Dict[int, np.ndarray] = {}
        self.state = None
        self.refused = 0


@dataclass
class _Sensor:
    index: int
    name: str
    topic: str
    read: object
    start: int
    stop: int
    stamped: bool
    latency_ns: int = 0
    timeout_ns: int = 0
    divisor: int = 1
    received: int = 0
    samples: int = 0
    first_k: Optional[int] = None
    first_ns: Optional[int] = None
    last_ns: Optional[int] = None     # newest sample stamp
    missed: int = 0

    @property
    def rate(self) -> Optional[float]:
        """Achieved sample rate (Hz) over the samples of this run."""
        if self.samples < 2 or self.last_ns == self.first_ns:
            return None
        return (self.samples - 1) / ((self.last_ns - self.first_ns) / 1e9)


class StepAssembler:
    """Sensors, stamps, the step grid and the history of recent steps for one configuration.

    :meth:`on_measurement` returns the :class:`StepPlan` a message asks for (None when it is
    refused), :meth:`on_control` holds the input; both count what they receive, use and
    reject in :attr:`counters` and, by reason, :attr:`rejected` / :attr:`control_rejected`
    (the identities of the module docstring). :meth:`reset_run` starts a new run.
    """

    def __init__(self, config: EstimatorConfig,
                 on_time_jump: Callable[[str], None] = lambda reason: None):
        self.config = config
        self._on_time_jump = on_time_jump
        self._sensors: Dict[str, _Sensor] = {}
        for i, mc in enumerate(config.measurements):
            reader = compile_reader(mc.type, mc.fields, mc.topic)
            self._sensors[mc.topic] = _Sensor(i, mc.name, mc.topic, reader.read, mc.rows[0],
                                              mc.rows[1], reader.stamped, mc.latency_ns,
                                              mc.timeout_ns, mc.divisor)
        self._by_index = list(self._sensors.values())
        self._control_read = None
        self._control_size = config.model.n_inputs
        if config.control.enabled:
            self._control_read = compile_reader(config.control.type, config.control.fields,
                                                config.control.topic).read
        tc = config.time
        self._use_header = tc.use_header_stamp
        self._jump_ns = tc.jump_threshold_ns
        self._history_ns = tc.history_ns
        self._hist_steps = int(tc.history_ns // max(tc.dt_ns, 1))
        self._max_future_ns = tc.max_future_ns
        self._min_stamp_ns = tc.min_stamp_ns
        self._max_gap_ns = tc.max_gap_ns
        self.grid = TimeGrid(tc.dt, tc.grid_tolerance)
        self._p = config.model.n_outputs
        # Every message is received, then used or rejected with a reason, per stream:
        # received = used + rejected_total, control_received = control_used +
        # control_rejected_total.
        self.counters = {'received': 0, 'used': 0, 'control_received': 0, 'control_used': 0,
                         'control_stale': 0, 'late_refiltered': 0}
        self.rejected: Dict[str, int] = {}
        self.control_rejected: Dict[str, int] = {}
        self.last_rejection = ''
        self.reset_run()

    def reset_run(self):
        """Forget the grid, the history of steps and the input: the next step starts a run."""
        self.grid.reset()
        self._records: deque = deque()
        self._latest: Optional[int] = None
        self._floor: Optional[int] = None    # no re-filtering before this step (apply())
        # The latest clock reading of this run: samples are judged future against it, so a
        # clock that has just jumped back (a looping bag's /clock overtaking its last
        # measurement) does not make the samples still in flight on the old time line future.
        self._clock_high: Optional[int] = None
        for s in self._sensors.values():
            s.first_k = s.first_ns = s.last_ns = None
            s.samples = 0
        self._control = None          # (stamp_ns, u) of the latest input
        self._controls = deque(maxlen=max(64, 4 * self._hist_steps + 8))   # (stamp_ns, u)
        self._control_last_stamp = None
        self._in_run = False          # a step has been formed in this run

    def forget_history(self):
        """No re-filtering before the next step (a parameter change: the stored states are
        of the old parameters); older samples are ``too_late``."""
        if self._latest is not None:
            self._floor = self._latest + 1

    # -- sensors --------------------------------------------------------------------------
    @property
    def topics(self) -> List[str]:
        return list(self._sensors)

    @property
    def sensors(self) -> List[_Sensor]:
        return list(self._by_index)

    @property
    def latest_k(self) -> Optional[int]:
        return self._latest

    @property
    def oldest_k(self) -> Optional[int]:
        """The oldest step a late sample can still re-run (None: no history)."""
        return self._records[0].k if self._records else None

    def reader(self, topic: str):
        return self._sensors[topic].read

    def set_reader(self, topic: str, read):
        self._sensors[topic].read = read

    def stamped(self, topic: str) -> bool:
        return self._use_header and self._sensors[topic].stamped

    # -- rejection bookkeeping ---------------------------------------------------------------
    def reject(self, reason: str, detail: str, control: bool = False):
        counts = self.control_rejected if control else self.rejected
        counts[reason] = counts.get(reason, 0) + 1
        self.last_rejection = f'{"control " if control else ""}{reason}: {detail}'

    def reject_used(self, reason: str, detail: str, count: int = 1):
        """Measurements counted used are refused after all (the NIS gate)."""
        for _ in range(count):
            self.reject(reason, detail)
        self.counters['used'] -= count

    def unreject_used(self, reason: str, count: int = 1):
        """Undo :meth:`reject_used` (the step is re-run and decided again)."""
        self.rejected[reason] -= count
        if not self.rejected[reason]:
            del self.rejected[reason]
        self.counters['used'] += count

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    @property
    def control_rejected_total(self) -> int:
        return sum(self.control_rejected.values())

    # -- input --------------------------------------------------------------------------------
    def _check_values(self, where: str, values: np.ndarray, size: int,
                      control: bool = False) -> Optional[str]:
        if values.shape[0] != size:
            self.reject('wrong_length', f'{where}: {values.shape[0]} values, expected {size}',
                        control)
            return 'wrong_length'
        # False for NaN and inf too; on a few floats a Python loop costs a fifth of numpy's
        # reductions
        if all(-MAX_ABS <= v <= MAX_ABS for v in values.tolist()):
            return None
        if not np.all(np.isfinite(values)):
            self.reject('non_finite', f'{where}: {values.tolist()}', control)
            return 'non_finite'
        if np.any(np.abs(values) > MAX_ABS):
            self.reject('out_of_range', f'{where}: {values.tolist()} (|y| > {MAX_ABS:g})',
                        control)
            return 'out_of_range'
        return None

    def _stamp(self, where: str, header_stamp, stamped: bool, stamp_ns,
               control: bool = False, latency_ns: int = 0) -> Optional[int]:
        if stamped and self._use_header:
            if header_stamp <= 0:
                self.reject('zero_stamp', f'{where}: header stamp {header_stamp}', control)
                return None
            stamp = int(header_stamp)
            high = self._clock_high
            # The clock only raises the reading the stamp is judged against: a stamp within
            # max_future of it is not future whatever the clock reads now, so the clock is
            # read (a callable stamp_ns: ~2.5 µs for rclpy's) only when that does not hold.
            if high is None or stamp - high > self._max_future_ns:
                now = stamp_ns() if callable(stamp_ns) else stamp_ns
                if now is not None and now > 0:
                    if high is None or now > high:
                        self._clock_high = high = now
                    if stamp - high > self._max_future_ns:
                        self.reject('future_stamp', f'{where}: header stamp {stamp} is '
                                    f'{(stamp - high) / 1e9:.6g} s ahead of the clock '
                                    f'(max {self._max_future_ns / 1e9:.6g} s)', control)
                        return None
        else:
            if callable(stamp_ns):
                stamp_ns = stamp_ns()
            if stamp_ns is None:
                self.reject('no_stamp', f'{where}: no header and no receive time', control)
                return None
            if stamp_ns <= 0:
                # use_sim_time before the first /clock message: the clock reads zero.
                self.reject('zero_stamp', f'{where}: receive time {stamp_ns} (no clock yet?)',
                            control)
                return None
            stamp = int(stamp_ns) - latency_ns
        if stamp < self._min_stamp_ns or stamp <= 0:
            self.reject('below_min_stamp', f'{where}: stamp {stamp} < time.min_stamp '
                        f'{self._min_stamp_ns}', control)
            return None
        return stamp

    def on_measurement(self, topic: str, msg, stamp_ns=None) -> Optional[StepPlan]:
        """Take one sensor message (``stamp_ns``: receive or log time in ns, or a function
        returning it, called only when the time is needed); return the steps it asks for, or
        None (refused, counted)."""
        self.counters['received'] += 1
        sensor = self._sensors.get(topic)
        if sensor is None:
            self.reject('unknown_topic', f'{topic!r} is not a configured sensor')
            return None
        sensor.received += 1
        try:
            header_stamp, values = sensor.read(msg)
            stamp = self._stamp(topic, header_stamp, sensor.stamped, stamp_ns,
                                latency_ns=sensor.latency_ns)
        except _MALFORMED as exc:
            self.reject('malformed', f'{topic}: {type(exc).__name__}: {exc}')
            return None
        if stamp is None:
            return None
        if self._check_values(topic, values, sensor.stop - sensor.start) is not None:
            return None
        return self._plan(sensor, stamp, values)

    def _plan(self, sensor: _Sensor, stamp: int, values: np.ndarray) -> Optional[StepPlan]:
        """The time seam: the step of ``stamp`` and what the filter runs for it."""
        grid = self.grid
        if self._latest is not None:
            k, residual = grid.locate(stamp)
            latest_ns = grid.time_of(self._latest)
            if k > self._latest and stamp - latest_ns > self._max_gap_ns:
                self._on_time_jump(f'time_gap: {sensor.topic} stamp {stamp} is '
                                   f'{(stamp - latest_ns) / 1e9:.6g} s after the latest step '
                                   f'(time.max_gap {self._max_gap_ns / 1e9:.6g} s)')
                self.reset_run()
            elif k <= self._latest and latest_ns - stamp > max(self._jump_ns, self._history_ns):
                self._on_time_jump(f'time_jump: {sensor.topic} stamp went back '
                                   f'{(latest_ns - stamp) / 1e9:.6g} s (threshold '
                                   f'{self._jump_ns / 1e9:.6g} s, history '
                                   f'{self._history_ns / 1e9:.6g} s)')
                self.reset_run()
        if self._latest is None:
            grid.start(stamp)
            k, residual = 0, 0.0
        if not grid.on_grid(residual):
            self.reject('off_grid', f'{sensor.topic}: stamp {stamp} is {residual / 1e9:.6g} s '
                        f'from step {k} (tolerance {grid.tolerance:g} Δt)')
            return None
        if self._latest is not None and k <= self._latest:
            oldest = self._records[0].k if self._records else self._latest + 1
            if self._floor is not None:
                oldest = max(oldest, self._floor)
            if k < oldest:
                self.reject('too_late', f'{sensor.topic}: step {k} is {self._latest - k} steps '
                            f'behind the latest; the history keeps {self._latest - oldest}')
                return None
            rec = self._records[k - self._records[0].k]
            if sensor.index in rec.samples:
                self.reject('duplicate', f'{sensor.topic}: a second sample for step {k}')
                return None
            self._accept(sensor, rec, k, stamp, values)
            if k < self._latest:
                self.counters['late_refiltered'] += 1
            return StepPlan(k, [self._step_of(r) for r in
                                islice(self._records, k - self._records[0].k, None)])
        # a new latest step: predict-only steps between, then step k
        first = 0 if self._latest is None else self._latest + 1
        control = self._control_read is not None
        new = []
        for j in range(first, k + 1):
            t_j = grid.time_of(j)
            new.append(_Record(j, t_j, self.input_at(t_j) if control and self._in_run
                               else None))
            self._in_run = True
        grid.accept(k, stamp)
        self._records.extend(new)
        self._latest = k
        self._accept(sensor, new[-1], k, stamp, values)
        if self._latest - self._records[0].k > self._hist_steps:
            self._prune()
        return StepPlan(None, [self._step_of(r) for r in new])

    def _accept(self, sensor: _Sensor, rec: _Record, k: int, stamp: int, values: np.ndarray):
        rec.samples[sensor.index] = values
        self.counters['used'] += 1
        sensor.samples += 1
        if sensor.first_k is None:
            sensor.first_k, sensor.first_ns = k, stamp
        if sensor.last_ns is None or stamp > sensor.last_ns:
            sensor.last_ns = stamp

    def _prune(self):
        """Steps older than the history leave it: count the samples that were due."""
        records = self._records
        while records and self._latest - records[0].k > self._hist_steps:
            rec = records.popleft()
            for s in self._by_index:
                if s.first_k is not None and rec.k > s.first_k and s.index not in rec.samples \
                        and (rec.k - s.first_k) % s.divisor == 0:
                    s.missed += 1

    def _step_of(self, rec: _Record) -> Step:
        samples = rec.samples
        if not samples:
            return Step(rec.stamp_ns, None, rec.u, rec.k, None, 0, rec)
        if len(self._by_index) == 1:
            # one sensor: its sample is y_k (the reader's own array, never written)
            return Step(rec.stamp_ns, samples[0], rec.u, rec.k, None, 1, rec)
        if len(samples) == len(self._by_index):
            y = np.empty(self._p)
            for i, v in samples.items():
                s = self._by_index[i]
                y[s.start:s.stop] = v
            return Step(rec.stamp_ns, y, rec.u, rec.k, None, len(samples), rec)
        order = sorted(samples)
        rows: Tuple[int, ...] = ()
        for i in order:
            s = self._by_index[i]
            rows += tuple(range(s.start, s.stop))
        y = np.concatenate([samples[i] for i in order])
        return Step(rec.stamp_ns, y, rec.u, rec.k, rows, len(samples), rec)

    def on_control(self, topic: str, msg, stamp_ns=None):
        """Take one known-input message: u for the steps after its stamp (via G);
        ``stamp_ns`` as for :meth:`on_measurement`."""
        self.counters['control_received'] += 1
        if self._control_read is None or topic != self.config.control.topic:
            self.reject('unknown_topic', f'{topic!r} is not the control topic', True)
            return
        try:
            header_stamp, u = self._control_read(msg)
            stamp = self._stamp(topic, header_stamp, header_stamp is not None, stamp_ns, True)
        except _MALFORMED as exc:
            self.reject('malformed', f'{topic}: {type(exc).__name__}: {exc}', True)
            return
        if stamp is None:
            return
        if self._check_values(topic, u, self._control_size, True) is not None:
            return
        if self._control_last_stamp is not None and stamp < self._control_last_stamp:
            if self._control_last_stamp - stamp <= self._jump_ns:
                self.reject('stale_stamp', f'{topic}: stamp {stamp} < previous '
                            f'{self._control_last_stamp}', True)
                return
        self._control_last_stamp = stamp
        self._control = (stamp, u)
        self._controls.append((stamp, u))
        self.counters['control_used'] += 1

    def control_stale_at(self, now_ns: int) -> bool:
        """Whether a configured control stream has gone stale: its latest input is older
        than control.timeout at ``now_ns`` (after the first one; before it: not yet)."""
        timeout = self.config.control.timeout_ns
        if self._control_read is None or not timeout or self._control is None:
            return False
        return now_ns - self._control[0] > timeout

    def input_at(self, stamp_ns: int, count: bool = True) -> Optional[np.ndarray]:
        """u_k-1 of the step at ``stamp_ns``: the latest input stamped before it, or zero
        (counted) if that is older than control.timeout. (By stamp, not arrival: a step
        formed late, after a lost sample, gets the input its time had.)"""
        if self._control_read is None:
            return None
        held = None
        for c in reversed(self._controls):
            if c[0] < stamp_ns:
                held = c
                break
        if held is None:
            return np.zeros(self._control_size)
        c_stamp, u = held
        timeout = self.config.control.timeout_ns
        if timeout and stamp_ns - c_stamp > timeout:
            if count:
                self.counters['control_stale'] += 1
            return np.zeros(self._control_size)
        return u
