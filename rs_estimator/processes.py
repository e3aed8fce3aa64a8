"""Child processes of the demo and of the ROS tests: started in a session of their own,
output kept in a log file, stopped by PID (SIGINT, then SIGKILL if they do not exit)."""

from __future__ import annotations

import signal
import subprocess
from typing import Optional, Sequence


class ChildProcess:
    """One process with its output in ``log_path``; ``stop`` ends only this process."""

    def __init__(self, name: str, cmd: Sequence[str], env: dict, log_path: str):
        self.name = name
        self.cmd = list(cmd)
        self.log_path = log_path
        self._log = open(log_path, 'w+')
        # Own session: a terminal Ctrl-C reaches only the parent, which stops children in order.
        self.proc = subprocess.Popen(self.cmd, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def output(self) -> str:
        if not self._log.closed:        # still running, or stopped (then read the file)
            self._log.flush()
        with open(self.log_path, encoding='utf-8', errors='replace') as f:
            return f.read()

    def tail(self, lines: int = 20) -> str:
        return ''.join(self.output().splitlines(keepends=True)[-lines:])

    def wait(self, timeout: float) -> Optional[int]:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, sig=signal.SIGINT, timeout: float = 10.0) -> int:
        """Signal this process (by PID) and wait; SIGKILL it if it does not exit in time."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self._log.close()
        return self.proc.returncode
