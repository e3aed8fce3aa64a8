"""The simulator's sensors: who publishes what, and when (pure numpy; the node only publishes).

Each simulated sensor sees rows [start, stop) of y_k = C x_k + D v_k (2.1) and samples every
``divisor``-th step. A sample is lost with probability ``drop_probability``; the others are
delivered ``latency`` + U(0, ``jitter``) seconds after the sample time t_k, so jitter larger
than the sample period reorders messages. The header stamp is always the true sample time t_k
(the estimator's grid puts it on step k whatever the delivery order). The loss and jitter
draws come from their own generator (seed, stream 1), so the plant's noise sequence -- and
ground truth -- does not depend on the sensor settings.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np


@dataclass(frozen=True)
class SensorSpec:
    """One simulated sensor (``simulator.sensors.<name>.*``)."""

    name: str
    rows: Tuple[int, int]
    topic: str
    type: str
    fields: Tuple[str, ...]
    divisor: int = 1
    latency_ns: int = 0
    drop_probability: float = 0.0
    jitter_ns: int = 0
    qos: object = None


class SensorSchedule:
    """Which samples of which sensor are delivered when.

    :meth:`sample` takes step k (its stamp and y_k) and queues that step's deliveries;
    :meth:`due` pops every delivery at or before a time, in delivery order (ties: step, then
    sensor order), so a node publishing what is due at each tick reproduces the schedule.
    """

    def __init__(self, sensors: Sequence[SensorSpec], seed: int):
        self.sensors = tuple(sensors)
        self._rng = np.random.default_rng([int(seed), 1])
        self._queue: List[tuple] = []
        self.dropped = [0] * len(self.sensors)
        self.sampled = [0] * len(self.sensors)

    def sample(self, k: int, stamp_ns: int, y: np.ndarray):
        for i, s in enumerate(self.sensors):
            if k % s.divisor:
                continue
            # the draws are made for every due sample, dropped or not: the schedule of one
            # sensor does not depend on another's loss
            lost = self._rng.uniform() < s.drop_probability
            delay = s.latency_ns + (int(self._rng.uniform() * s.jitter_ns) if s.jitter_ns
                                    else 0)
            if lost:
                self.dropped[i] += 1
                continue
            self.sampled[i] += 1
            heapq.heappush(self._queue, (stamp_ns + delay, k, i, stamp_ns,
                                         np.array(y[s.rows[0]:s.rows[1]], dtype=float)))

    def due(self, now_ns: Optional[int]) -> List[tuple]:
        """(deliver_at_ns, k, sensor index, stamp_ns, values) due by ``now_ns`` (None: all)."""
        out = []
        q = self._queue
        while q and (now_ns is None or q[0][0] <= now_ns):
            out.append(heapq.heappop(q))
        return out

    def __len__(self) -> int:
        return len(self._queue)
