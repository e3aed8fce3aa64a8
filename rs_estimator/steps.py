"""Step assembly: sensor and control messages -> the steps (stamp, y_k, u_k-1) of the filter.

Read alone, this module is the input side of :class:`rs_estimator.pipeline.Pipeline`: which
message closes a step, with which stamp and values, and which messages are refused (counted
by reason, the state intact). It knows nothing of the filters.

**How asynchronous sensors form a step** (``step.mode: primary``). Every message of the
primary sensor closes a step k: y_k is the primary's fields together with the *latest* value
of every other sensor (a zero-order hold), stamped with the primary's stamp. Until every
sensor has delivered once, a primary message is skipped (counted ``incomplete_step``). The
step applies u_k-1, the latest control input received, or zero if it is older than
``control.timeout`` at the step's stamp (counted ``control_stale``); the first step of a run
has no input.

**Stamps.** A message type with a header is stamped by its header (``time.use_header_stamp``),
other types by the receive (or log) time passed in as ``stamp_ns``. Per sensor, stamps must
increase: a repeated or older stamp is rejected (``stale_stamp``), unless it is older by more
than ``time.jump_threshold`` -- a looping bag or a restarted clock -- which calls the
``on_time_jump`` hook (the pipeline resets filter and estimator, reason ``time_jump``) and
starts a new run with that message.

**Bad input** never reaches the filter: a message that cannot be read (``malformed``), a
wrong length (``wrong_length``), NaN/inf (``non_finite``), |y| > ``MAX_ABS`` (``out_of_range``)
or a zero header stamp (``zero_stamp``) is counted by reason and skipped.

**Counters, per stream.** Measurements: ``received = used + rejected_total`` (``rejected``
by reason, the NIS gate's ``gated`` included). Control inputs, counted apart with the same
reason names: ``control_received = control_used + control_rejected_total``
(``control_rejected`` by reason). ``control_stale`` counts *steps* that applied a zero input
because the latest one had timed out; it is in neither identity.

**The time seam.** :meth:`StepAssembler._close` is the one place a step is formed from the
held values; a time model (the step's Δt from the stamps, missing steps between two
stamps) belongs there, and the filter side only sees the :class:`Step` records it returns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, NamedTuple, Optional

import numpy as np

from msg_adapters import compile_reader
from rs_estimator.config import EstimatorConfig

MAX_ABS = 1e12
"""Measurements larger in magnitude are rejected: no sensor reports them, and squaring them
in the Riccati products would overflow."""

# What reading a message or its stamp can raise on fakes and dynamically typed messages.
_MALFORMED = (AttributeError, TypeError, ValueError, IndexError, OverflowError)


class Step(NamedTuple):
    """One step for the filter: y_k (a fresh array) stamped ``stamp_ns``, after input u_k-1
    (None: no known input, or the first step of a run)."""

    stamp_ns: int
    y: np.ndarray
    u: Optional[np.ndarray]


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


class StepAssembler:
    """Sensors, stamps and value checks for one estimator configuration.

    :meth:`on_measurement` returns the steps a message closes (none or one), :meth:`on_control`
    holds the input; both count what they receive, use and reject in :attr:`counters` and, by
    reason, :attr:`rejected` / :attr:`control_rejected` (the identities of the module
    docstring). :meth:`reset_run` starts a new run.
    """

    def __init__(self, config: EstimatorConfig,
                 on_time_jump: Callable[[str], None] = lambda reason: None):
        self.config = config
        self._on_time_jump = on_time_jump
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
        self._p = config.model.n_outputs
        # Every message is received, then used or rejected with a reason, per stream:
        # received = used + rejected_total, control_received = control_used +
        # control_rejected_total.
        self.counters = {'received': 0, 'used': 0, 'control_received': 0, 'control_used': 0,
                         'control_stale': 0}
        self.rejected: Dict[str, int] = {}
        self.control_rejected: Dict[str, int] = {}
        self.last_rejection = ''
        self.reset_run()

    def reset_run(self):
        """Forget the held values, stamps and input: the next step starts a run."""
        self._y = np.zeros(self._p)
        self._have = {t: False for t in self._sensors}
        for s in self._sensors.values():
            s.last_stamp_ns = None
        self._control = None          # (stamp_ns, u)
        self._control_last_stamp = None
        self._in_run = False          # a step has been closed in this run

    # -- sensors --------------------------------------------------------------------------
    @property
    def topics(self) -> List[str]:
        return list(self._sensors)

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

    def reject_used(self, reason: str, detail: str):
        """A measurement counted used is refused after all (the NIS gate)."""
        self.reject(reason, detail)
        self.counters['used'] -= 1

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
        if np.abs(values).max() <= MAX_ABS:     # one reduction; False for NaN and inf too
            return None
        if not np.all(np.isfinite(values)):
            self.reject('non_finite', f'{where}: {values.tolist()}', control)
            return 'non_finite'
        if np.any(np.abs(values) > MAX_ABS):
            self.reject('out_of_range', f'{where}: {values.tolist()} (|y| > {MAX_ABS:g})',
                        control)
            return 'out_of_range'
        return None

    def _stamp(self, where: str, header_stamp, stamped: bool, stamp_ns: int,
               control: bool = False) -> Optional[int]:
        if stamped and self._use_header:
            if header_stamp <= 0:
                self.reject('zero_stamp', f'{where}: header stamp {header_stamp}', control)
                return None
            return int(header_stamp)
        if stamp_ns is None:
            self.reject('no_stamp', f'{where}: no header and no receive time', control)
            return None
        if stamp_ns <= 0:
            # use_sim_time before the first /clock message: the clock reads zero.
            self.reject('zero_stamp', f'{where}: receive time {stamp_ns} (no clock yet?)',
                        control)
            return None
        return int(stamp_ns)

    def on_measurement(self, topic: str, msg, stamp_ns: Optional[int] = None) -> List[Step]:
        """Take one sensor message (``stamp_ns``: receive or log time); return the steps it
        closes."""
        self.counters['received'] += 1
        sensor = self._sensors.get(topic)
        if sensor is None:
            self.reject('unknown_topic', f'{topic!r} is not a configured sensor')
            return []
        sensor.received += 1
        try:
            header_stamp, values = sensor.read(msg)
            stamp = self._stamp(topic, header_stamp, sensor.stamped, stamp_ns)
        except _MALFORMED as exc:
            self.reject('malformed', f'{topic}: {type(exc).__name__}: {exc}')
            return []
        if stamp is None:
            return []
        if self._check_values(topic, values, sensor.stop - sensor.start) is not None:
            return []
        last = sensor.last_stamp_ns
        if last is not None and stamp <= last:
            if last - stamp > self._jump_ns:
                self._on_time_jump(f'time_jump: {topic} stamp went back '
                                   f'{(last - stamp) / 1e9:.6g} s (threshold '
                                   f'{self._jump_ns / 1e9:.6g} s)')
            elif sensor.stamped and self._use_header:
                self.reject('stale_stamp', f'{topic}: stamp {stamp} <= previous {last}')
                return []
            else:
                # Stamped by its receive time: a new message that arrived before the clock
                # moved on (under use_sim_time, before the next /clock message) is still new.
                stamp = last + 1
        sensor.last_stamp_ns = stamp
        self._y[sensor.start:sensor.stop] = values
        self._have[topic] = True
        if topic != self._primary:
            self.counters['used'] += 1       # held for the next step of the primary
            return []
        for other in self._others:
            if not self._have[other.topic]:
                self.reject('incomplete_step', f'{topic}: no value yet from {other.name!r}')
                return []
        self.counters['used'] += 1
        return [self._close(stamp)]

    def _close(self, stamp_ns: int) -> Step:
        """The step the primary's message at ``stamp_ns`` closes (the time seam)."""
        u = self.input_at(stamp_ns) if self._in_run else None
        self._in_run = True
        return Step(stamp_ns, self._y.copy(), u)

    def on_control(self, topic: str, msg, stamp_ns: Optional[int] = None):
        """Take one known-input message: u for the steps after its stamp (via G)."""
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
        self.counters['control_used'] += 1

    def input_at(self, stamp_ns: int, count: bool = True) -> Optional[np.ndarray]:
        """The latest input, or zero (counted) if older than control.timeout."""
        if self._control_read is None:
            return None
        if self._control is None:
            return np.zeros(self._control_size)
        c_stamp, u = self._control
        timeout = self.config.control.timeout_ns
        if timeout and stamp_ns - c_stamp > timeout:
            if count:
                self.counters['control_stale'] += 1
            return np.zeros(self._control_size)
        return u
