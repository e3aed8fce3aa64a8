"""Console-script entry points of the nodes (``estimator_node``, ``simulator_node``).

The stop signals (SIGINT, SIGTERM, SIGHUP) are recorded from the first moment, before
rclpy is imported (about half a second of start-up): a supervisor that stops a node while it
starts gets exit code 0 and no traceback, as at any later moment. This module imports nothing
heavy for that reason; :func:`rs_estimator.nodes.common.run` takes the same request over.
"""

from __future__ import annotations

import signal
import sys
from typing import Optional

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopRequest:
    """A signal handler that only records the first stop signal; the spin loop reads it.

    rclpy's own handler (SignalHandlerOptions.ALL) shuts the context down from its signal
    thread while a callback may be publishing: 'Failed to publish: publisher's context is
    invalid', rc 1 (issue 14). Here nothing is torn down until the loop has returned, so no
    callback runs during the teardown.
    """

    def __init__(self):
        self.signum: Optional[int] = None

    def __call__(self, signum, frame):
        if self.signum is None:
            self.signum = signum

    def install(self) -> 'StopRequest':
        for sig in STOP_SIGNALS:
            signal.signal(sig, self)
        return self

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def estimator() -> int:
    stop = StopRequest().install()
    from rs_estimator.nodes import estimator_node
    return estimator_node.main(stop=stop)


def simulator() -> int:
    stop = StopRequest().install()
    from rs_estimator.nodes import simulator_node
    return simulator_node.main(stop=stop)


if __name__ == '__main__':
    sys.exit(estimator())
