"""One message at a time, straight from and to its CDR bytes: the estimator node's I/O path.

rclpy can hand a subscription the serialised message (``raw=True``) and publish bytes. Reading
a sensor's stamp and fields from the bytes skips building a Python message (about 15 µs of
the ~50 µs rclpy spends per received message here), and writing the fixed-layout outputs as
bytes skips filling and converting a JointState (an echo node that republishes typed messages
spends 100 µs per message, 47 µs with bytes). Same values as the typed path: the tests
compare both with rclpy's own (de)serialisation.

Layouts come from the installed .msg definitions (:mod:`rs_estimator.bag.cdr`). A message's
layout depends only on the lengths of its strings and sequences, so it is worked out from the
first message and reused while those lengths stay the same: every length field is read and
checked on every message (one ``struct`` call reads them with the values), and a change
re-plans. No ROS import here.
"""

from __future__ import annotations

import struct
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.fields import parse_spec
from msg_adapters.types import has_header, normalize_type
from rs_estimator.bag.cdr import CdrError, encode_one, flat_fields, plan_message, Unsupported

__all__ = ['CdrError', 'RawReader', 'RawVectorWriter', 'Unsupported']

# The primitives a sensor field may be (msg_adapters accepts integer and float kinds only).
_CODES = {'int8': 'b', 'uint8': 'B', 'int16': 'h', 'uint16': 'H', 'int32': 'i',
          'uint32': 'I', 'int64': 'q', 'uint64': 'Q', 'float32': 'f', 'float64': 'd'}
_STAMP = ('header.stamp.sec', 'header.stamp.nanosec')
_MAX_LAYOUTS = 8        # distinct message lengths remembered per topic


class _Layout:
    """Where one layout keeps what a reader needs: one struct over all of it."""

    __slots__ = ('struct', 'checks', 'expected', 'stamp', 'pieces', 'scalars')

    def __init__(self, struct_, checks, expected, stamp, pieces, scalars):
        self.struct = struct_
        self.checks = checks          # tuple indices of the length fields ...
        self.expected = expected      # ... and their values in the planned message
        self.stamp = stamp            # (i_sec, i_nanosec) or None
        self.pieces = pieces          # per spec: (first index, count) after slicing
        self.scalars = scalars        # all specs scalar: their indices, else None


def _struct_over(items: List[Tuple[int, str, int]]) -> Tuple[struct.Struct, Dict[int, int]]:
    """A little-endian struct reading ``(offset, code, count)`` items, with pad bytes between;
    returns it and, per offset, the index of the item's first value in the unpacked tuple."""
    fmt, pos, index, at = ['<'], 0, 0, {}
    for offset, code, count in sorted(items):
        if count == 0:          # an empty sequence: no bytes, and no claim on its offset
            at.setdefault(offset, index)
            continue
        if offset < pos:
            raise CdrError(f'overlapping fields at byte {offset}')
        if offset > pos:
            fmt.append(f'{offset - pos}x')
        fmt.append(f'{count}{code}' if count != 1 else code)
        at[offset] = index
        index += count
        pos = offset + struct.calcsize('<' + code) * count
    return struct.Struct(''.join(fmt)), at


class RawReader:
    """``read(raw) -> (stamp_ns or None, y)`` like :func:`msg_adapters.compile_reader`'s
    reader, from the CDR bytes of the message.

    Raises :class:`Unsupported` at construction for a type or field this cannot lay out.
    ``fallback(raw)`` (optional) reads a message whose layout cannot be planned (e.g. a
    Float64MultiArray with a non-empty ``layout.dim``) another way; without it such a
    message raises :class:`CdrError`, a ValueError, as do truncated or garbled bytes.
    """

    def __init__(self, type_name: str, fields: Sequence[str], topic: str = '?',
                 fallback: Optional[Callable] = None):
        self.type_name = normalize_type(type_name)
        if isinstance(fields, str):
            fields = [fields]
        self.specs = tuple(parse_spec(f, self.type_name, topic) for f in fields)
        self.stamped = has_header(self.type_name)
        self._fields = flat_fields(self.type_name)
        prims = {path: prim for path, prim, _, _ in self._fields}
        for spec in self.specs:
            if prims.get(spec.path) not in _CODES:
                raise Unsupported(f'{self.type_name}: field {spec.path!r} is not laid out as '
                                  f'a number ({prims.get(spec.path)})')
        self._fallback = fallback
        self._layouts: Dict[int, _Layout] = {}

    def _plan(self, raw) -> _Layout:
        fields, prefixes = plan_message(self.type_name, raw)
        plan = {path: (prim, pos, count) for path, prim, pos, count in fields}
        # The encapsulation's byte 1 (1: little endian) is checked with the length fields.
        prefixes = [(1, 1)] + prefixes
        items = [(1, 'B', 1)] + [(pos, 'I', 1) for pos, _ in prefixes[1:]]
        wanted = list(_STAMP) if self.stamped else []
        wanted += [s.path for s in self.specs]
        for path in wanted:
            prim, pos, count = plan[path]
            items.append((pos, _CODES[prim], 1 if count is None else count))
        s, at = _struct_over(list(set(items)))
        pieces = []
        for spec in self.specs:
            prim, pos, count = plan[spec.path]
            if count is None:
                pieces.append((at[pos], 1))
                continue
            # the typed reader slices the field's sequence: the same bounds on its count
            start, stop, _ = slice(spec.start, spec.stop).indices(count)
            pieces.append((at[pos] + start, max(0, stop - start)))
        scalars = tuple(i for i, _ in pieces) if all(
            not spec.is_array for spec in self.specs) else None
        stamp = (at[plan[_STAMP[0]][1]], at[plan[_STAMP[1]][1]]) if self.stamped else None
        layout = _Layout(s, tuple(at[pos] for pos, _ in prefixes),
                         tuple(n for _, n in prefixes), stamp, pieces, scalars)
        if len(self._layouts) >= _MAX_LAYOUTS:
            self._layouts.clear()
        self._layouts[len(raw)] = layout
        return layout

    def read(self, raw) -> Tuple[Optional[int], np.ndarray]:
        lay = self._layouts.get(len(raw))
        t = None
        if lay is not None:
            t = lay.struct.unpack_from(raw)
            for i, n in zip(lay.checks, lay.expected):
                if t[i] != n:
                    t = None
                    break
        if t is None:
            try:
                lay = self._plan(raw)
            except (Unsupported, CdrError, KeyError):
                if self._fallback is None:
                    raise CdrError(f'{self.type_name}: cannot lay out this message') from None
                return self._fallback(raw)
            t = lay.struct.unpack_from(raw)
        stamp = None
        if lay.stamp is not None:
            stamp = t[lay.stamp[0]] * 1_000_000_000 + t[lay.stamp[1]]
        if lay.scalars is not None:
            if len(lay.scalars) == 1:
                return stamp, np.array((t[lay.scalars[0]],), dtype=float)
            return stamp, np.array([t[i] for i in lay.scalars], dtype=float)
        values: List[float] = []
        for i, n in lay.pieces:
            values.extend(t[i:i + n])
        return stamp, np.array(values, dtype=float)


class RawVectorWriter:
    """The CDR bytes of a sensor_msgs/JointState with fixed ``name`` and frame and a float64
    ``position`` of fixed length (``velocity``, ``effort`` empty): the layout of the node's
    outputs (:mod:`msg_adapters.outputs`). ``encode(stamp_ns, *parts)`` writes the stamp and
    the parts (arrays, flattened row-major, in order) into a template and returns bytes."""

    TYPE = 'sensor_msgs/msg/JointState'

    def __init__(self, names: Sequence[str], frame_id: str = ''):
        n = len(names)
        template = encode_one(self.TYPE, {
            'header.stamp.sec': 0, 'header.stamp.nanosec': 0, 'header.frame_id': frame_id,
            'name': list(names), 'position': [0.0] * n, 'velocity': [], 'effort': []})
        plan = {path: pos for path, _, pos, _ in plan_message(self.TYPE, template)[0]}
        self.size = n
        self._buf = bytearray(template)
        self._stamp = struct.Struct('<iI')
        # a float64 view into the template: the values are written where the bytes go
        self._values = np.frombuffer(self._buf, dtype='<f8', count=n, offset=plan['position'])

    def encode(self, stamp_ns: int, *parts) -> bytes:
        self._stamp.pack_into(self._buf, 4, *divmod(int(stamp_ns), 1_000_000_000))
        values, i = self._values, 0
        for part in parts:
            # the method, not np.ravel: a third of the cost at these sizes
            flat = part.reshape(-1) if part.__class__ is np.ndarray else np.ravel(part)
            values[i:i + flat.shape[0]] = flat
            i += flat.shape[0]
        if i != self.size:
            raise ValueError(f'{i} values for a position of {self.size}')
        return bytes(self._buf)
