"""Estimates to messages and back: the layouts of ``~/state``, ``~/prediction``, ``~/model``.

Every output is a ``sensor_msgs/JointState``: the only common_interfaces type with a header
(the stamp of the measurement an estimate incorporates) and a labelled float64 vector of any
length, so a plain rclpy consumer reads each entry by name, without this package. Layouts:

- ``~/state`` / ``~/prediction``: ``name = [s_0..s_N-1, 'P[0,0]', 'P[0,1]', ..., 'P[N-1,N-1]']``,
  ``position = [x_0..x_N-1, P row-major]`` (``velocity``, ``effort`` empty).
- ``~/model``: ``name = ['A[0,0]', ..., 'A[N-1,N-1]', 'C[0,0]', ..., 'C[P-1,N-1]']``,
  ``position`` = Â then Ĉ, both row-major. In the multiple-model mode (``filter.mode: mm``)
  followed by ``'probability[<name>]'`` per bank model (``mm.models.names`` order): the
  posterior model probabilities μ_k, summing to 1 (Â, Ĉ: Σ μ_i A_i, Σ μ_i C_i).
- ground truth (simulator): ``name = [s_0..s_N-1]``, ``position = x_k``.

Functions take the message *class* (or instance) so they work with rclpy classes, classes
decoded from MCAP, and fakes. Plain attribute access only.
"""

from __future__ import annotations

import array
import math
import re
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.fields import set_stamp

_INDEXED = re.compile(r'^(?P<sym>[A-Za-z]+)\[(?P<i>\d+),(?P<j>\d+)\]$')


def _as_double_array(values) -> array.array:
    # rclpy's float64[] setters take an array.array('d') without a per-element check.
    out = array.array('d')
    out.frombytes(np.ascontiguousarray(values, dtype=float).tobytes())
    return out


def matrix_names(symbol: str, rows: int, cols: int):
    return [f'{symbol}[{i},{j}]' for i in range(rows) for j in range(cols)]


class VectorCovLayout:
    """Names and writer for a state (or prediction) with its covariance."""

    def __init__(self, state_names: Sequence[str], frame_id: str = ''):
        self.state_names = list(state_names)
        n = len(self.state_names)
        self.n = n
        self.names = self.state_names + matrix_names('P', n, n)
        self.frame_id = frame_id
        self._views = {}

    def fill(self, msg, stamp_ns: int, x, P, reuse: bool = False):
        """Fill ``msg``. With ``reuse=True`` (one instance per topic, published before it is
        filled again) names and frame are set once, and the values go through one reused
        float64 buffer (rclpy copies an array.array('d') without a per-element check)."""
        cached = self._views.get(id(msg)) if reuse else None
        if cached is None:
            set_stamp(msg, stamp_ns, self.frame_id)
            msg.name = self.names
            buf = _as_double_array(np.concatenate((np.ravel(x), np.ravel(P))))
            msg.position = buf
            if reuse:
                self._views[id(msg)] = (msg, buf, np.frombuffer(buf, dtype=float))
            return msg
        _, buf, values = cached
        stamp = msg.header.stamp
        stamp.sec, stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        n = self.n
        values[:n] = x
        values[n:] = np.ravel(P)
        msg.position = buf
        return msg


def probability_names(models: Sequence[str]):
    return [f'probability[{m}]' for m in models]


class ModelLayout:
    """Names and writer for the model estimates Â (N x N) and Ĉ (P x N), and with
    ``models`` (the bank's names) the layout ``mm_names`` that adds their probabilities."""

    def __init__(self, n_states: int, n_outputs: int, frame_id: str = '',
                 models: Sequence[str] = ()):
        self.names = matrix_names('A', n_states, n_states) + \
            matrix_names('C', n_outputs, n_states)
        self.mm_names = self.names + probability_names(models)
        self.frame_id = frame_id

    def fill(self, msg, stamp_ns: int, A, C, probabilities=None):
        set_stamp(msg, stamp_ns, self.frame_id)
        parts = (np.ravel(A), np.ravel(C))
        if probabilities is None:
            msg.name = self.names
        else:
            msg.name = self.mm_names
            parts += (np.ravel(probabilities),)
        msg.position = _as_double_array(np.concatenate(parts))
        return msg


def fill_vector(msg, stamp_ns: int, names: Sequence[str], values, frame_id: str = ''):
    """A labelled vector (ground truth): ``name = names``, ``position = values``."""
    set_stamp(msg, stamp_ns, frame_id)
    msg.name = list(names)
    msg.position = _as_double_array(values)
    return msg


def stamp_of(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def decode_vector_cov(msg) -> Tuple[int, np.ndarray, np.ndarray]:
    """(stamp_ns, x, P) from a ``~/state`` or ``~/prediction`` message."""
    values = np.asarray(msg.position, dtype=float)
    L = values.shape[0]
    n = int(round((-1.0 + math.sqrt(1.0 + 4.0 * L)) / 2.0))
    if n + n * n != L:
        raise ValueError(f'position has {L} entries, not N + N^2 for any N')
    return stamp_of(msg), values[:n].copy(), values[n:].reshape(n, n).copy()


def decode_indexed(msg) -> Dict[str, np.ndarray]:
    """Matrices by symbol from a message whose names are ``S[i,j]`` (``~/model``)."""
    entries: Dict[str, Dict[Tuple[int, int], float]] = {}
    for name, value in zip(msg.name, msg.position):
        m = _INDEXED.match(name)
        if m is None:
            continue
        entries.setdefault(m.group('sym'), {})[(int(m.group('i')), int(m.group('j')))] = value
    out = {}
    for sym, cells in entries.items():
        rows = 1 + max(i for i, _ in cells)
        cols = 1 + max(j for _, j in cells)
        M = np.full((rows, cols), np.nan)
        for (i, j), v in cells.items():
            M[i, j] = v
        out[sym] = M
    return out


_PROBABILITY = re.compile(r'^probability\[(?P<model>[^\]]+)\]$')


def decode_probabilities(msg) -> Dict[str, float]:
    """The model probabilities of a ``~/model`` message by bank model name ({} outside
    the multiple-model mode)."""
    out = {}
    for name, value in zip(msg.name, msg.position):
        m = _PROBABILITY.match(name)
        if m is not None:
            out[m.group('model')] = float(value)
    return out


def _level_constant(status_cls, level: str):
    value = getattr(status_cls, level, None)
    if value is None:
        return {'OK': 0, 'WARN': 1, 'ERROR': 2, 'STALE': 3}[level]
    return value


def _format(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return '[' + ', '.join(_format(float(v)) for v in np.ravel(value)) + ']'
    return str(value)


def fill_diagnostics(array_msg, status_cls, key_value_cls, stamp_ns: int, name: str,
                     hardware_id: str, level: str, message: str,
                     values: Mapping[str, object]):
    """One DiagnosticStatus (``level`` 'OK', 'WARN', 'ERROR') with values as strings."""
    set_stamp(array_msg, stamp_ns)
    status = status_cls()
    status.level = _level_constant(status_cls, level)
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    kvs = []
    for key, value in values.items():
        kv = key_value_cls()
        kv.key = str(key)
        kv.value = _format(value)
        kvs.append(kv)
    status.values = kvs
    array_msg.status = [status]
    return array_msg


def decode_diagnostics(msg, name: Optional[str] = None) -> Dict[str, Dict[str, object]]:
    """{status name: {'level': int, 'message': str, 'values': {key: str}}}."""
    out = {}
    for st in msg.status:
        if name is not None and st.name != name:
            continue
        level = st.level
        if isinstance(level, (bytes, bytearray)):
            level = level[0]
        out[st.name] = {'level': int(level), 'message': st.message,
                        'values': {kv.key: kv.value for kv in st.values}}
    return out
