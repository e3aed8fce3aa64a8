"""Console-script entry points of the nodes (``estimator_node``, ``simulator_node``).

The stop signals (SIGINT, SIGTERM, SIGHUP) are recorded from the first moment, before
rclpy is imported (about half a second of start-up): a supervisor that stops a node while it
starts gets exit code 0 and no traceback, as at any later moment. This module imports nothing
heavy for that reason; :func:`rs_estimator.nodes.common.run` takes the same request over.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Optional

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopRequest:
    """A signal handler that records the first stop signal and ends the spin.

    rclpy's own handler (SignalHandlerOptions.ALL) shuts the context down from its signal
    thread while a callback may be publishing: 'Failed to publish: publisher's context is
    invalid', rc 1 (issue 14). Here nothing is torn down until the spin has returned, so no
    callback runs during the teardown. The spin is ended by completing ``future`` (the one
    :func:`rs_estimator.nodes.common.run` spins on): a flooded EventsExecutor (a timer or
    subscription always ready, the simulator at 10 kHz) never returns at its timeout, but
    it does return when its future completes. Python runs the handler in the main thread
    between bytecodes; should it land while that thread holds the future's (non-reentrant)
    lock, completing is retried 50 ms later from SIGALRM instead of deadlocking.
    """

    RETRY_S = 0.05

    def __init__(self):
        self.signum: Optional[int] = None
        self.future = None              # an rclpy Future, set once rclpy is imported
        self._busy = False

    def __call__(self, signum, frame):
        if signum != signal.SIGALRM and self.signum is None:
            self.signum = signum
        if self.signum is not None:
            self.wake()

    def wake(self):
        """Complete ``future`` (ends the spin), now or from a retry."""
        future = self.future
        if future is None or self._busy or future.done():
            return
        self._busy = True               # a second signal during this one must not re-enter
        try:
            if future._lock.acquire(blocking=False):
                future._lock.release()
                future.set_result(self.signum)
            else:
                signal.setitimer(signal.ITIMER_REAL, self.RETRY_S)
        finally:
            self._busy = False

    def install(self) -> 'StopRequest':
        for sig in STOP_SIGNALS + (signal.SIGALRM,):
            signal.signal(sig, self)
        return self

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def _leave(code: int) -> int:
    """End the process with ``code`` once the node has shut down in order.

    Everything is destroyed and the context shut down by then (``run``), so nothing is left
    for the interpreter's own finalisation to do but wait: in one CI run of the merged
    package the estimator printed 'stopped by SIGINT' (``run`` had returned) and was still
    alive 20 s later (test_faults' stop test). Leaving here makes the exit as certain as the
    teardown; the output streams are flushed first."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def estimator() -> int:
    stop = StopRequest().install()
    from rs_estimator.nodes import estimator_node
    return _leave(estimator_node.main(stop=stop))


def simulator() -> int:
    stop = StopRequest().install()
    from rs_estimator.nodes import simulator_node
    return _leave(simulator_node.main(stop=stop))


if __name__ == '__main__':
    sys.exit(estimator())
