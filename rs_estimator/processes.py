"""Child processes of the demo and of the ROS tests: started in a session of their own (or
in one process group shared by the demo's children), output kept in a log file, stopped by
PID (SIGINT, then SIGKILL if they do not exit). A child of the demo also dies with its parent
(Linux PR_SET_PDEATHSIG), so not even a SIGKILL of the demo leaves a node behind."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
from typing import Optional, Sequence

_PR_SET_PDEATHSIG = 1


def _die_with_parent():
    """In the child, before exec: SIGTERM when the parent thread that started it ends."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):    # not Linux: the demo's own stop still applies
        pass


def kill_group(pgid: int, sig=signal.SIGKILL) -> bool:
    """Signal every process left in group ``pgid``; False when there is none."""
    try:
        os.killpg(pgid, sig)
        return True
    except (ProcessLookupError, PermissionError):
        return False


class ChildProcess:
    """One process with its output in ``log_path``; ``stop`` ends only this process."""

    def __init__(self, name: str, cmd: Sequence[str], env: dict, log_path: str,
                 process_group: Optional[int] = None):
        """``process_group``: None, a session of its own; 0, a new process group (its pid);
        a pgid, join that group. With a group, the child also dies with its parent."""
        self.name = name
        self.cmd = list(cmd)
        self.log_path = log_path
        self._log = open(log_path, 'w+')
        # Own session or group: a terminal Ctrl-C reaches only the parent, which stops the
        # children in order.
        if process_group is None:
            kwargs = {'start_new_session': True}
        else:
            kwargs = {'process_group': process_group}
            if sys.platform.startswith('linux'):
                kwargs['preexec_fn'] = _die_with_parent
        self.proc = subprocess.Popen(self.cmd, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, **kwargs)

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
