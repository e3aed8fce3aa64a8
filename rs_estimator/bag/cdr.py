"""CDR (XCDR1, little endian) of ROS 2 messages, many messages per numpy call.

Most sensor messages have a fixed layout once their strings (frame_id) and sequence lengths
are known, and in a recording these are the same in every message of a topic. So a *plan*
(byte offset, dtype and count of every primitive field) is worked out from the first message
of a group, checked against the length fields of all the others, and then each field of all
messages is read (or written) with one strided numpy copy. Messages whose strings or
sequences differ are split into groups of equal layout; types this cannot lay out (arrays of
strings or of messages) raise :class:`Unsupported` and the caller uses mcap_ros2's decoder.

Decoded data are *columns*: ``{'header.stamp.sec': int32 (n,), 'vector.x': float64 (n,),
'header.frame_id': object (n,) of str, 'orientation_covariance': float64 (n, 9), ...}``.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Dict, List, Optional, Tuple

import numpy as np

from rs_estimator.bag.msgdef import field_types, normalize_type
from rs_estimator.errors import RsEstimatorError

ENCAPSULATION = bytes((0, 1, 0, 0))  # CDR_LE

_PRIM = {
    'bool': np.dtype('u1'), 'byte': np.dtype('u1'), 'char': np.dtype('u1'),
    'int8': np.dtype('i1'), 'uint8': np.dtype('u1'),
    'int16': np.dtype('<i2'), 'uint16': np.dtype('<u2'),
    'int32': np.dtype('<i4'), 'uint32': np.dtype('<u4'), 'float32': np.dtype('<f4'),
    'int64': np.dtype('<i8'), 'uint64': np.dtype('<u8'), 'float64': np.dtype('<f8'),
}


class Unsupported(RsEstimatorError, ValueError):
    """The type has a part the array codec does not lay out (string or message arrays)."""


class CdrError(RsEstimatorError, ValueError):
    """Bytes that are not a CDR message of the expected type."""


def _align(pos: int, size: int) -> int:
    # Alignment counts from the end of the 4-byte encapsulation header.
    r = (pos - 4) % size
    return pos if r == 0 else pos + size - r


def _array_spec(arr):
    if arr is None:
        return 'scalar', 1
    inner = arr[1:-1]
    if inner == '' or inner.startswith('<='):
        return 'seq', None
    return 'fixed', int(inner)


def _flatten(type_name: str, prefix: str = '') -> List[Tuple[str, str, str, int]]:
    """(path, primitive or 'string', kind, fixed count) in wire order."""
    out = []
    for name, typ, arr in field_types(type_name):
        kind, count = _array_spec(arr)
        path = prefix + name
        if typ in _PRIM:
            out.append((path, typ, kind, count))
        elif typ == 'string':
            if kind == 'seq':
                # Laid out only when equal in every message (JointState.name).
                out.append((path, 'strseq', 'seq', 0))
            elif kind != 'scalar':
                raise Unsupported(f'{type_name}: fixed string array field {path!r}')
            else:
                out.append((path, 'string', 'scalar', 1))
        elif typ == 'wstring':
            raise Unsupported(f'{type_name}: wstring field {path!r}')
        else:
            if kind == 'seq':
                # Only ever empty here (MultiArrayLayout.dim in practice); checked per message.
                out.append((path, 'msgseq', 'seq', 0))
            elif kind != 'scalar':
                raise Unsupported(f'{type_name}: fixed array of messages in field {path!r}')
            else:
                out.extend(_flatten(typ, path + '.'))
    return out


_FLAT: Dict[str, list] = {}


def flat_fields(type_name: str):
    t = normalize_type(type_name)
    if t not in _FLAT:
        try:
            _FLAT[t] = _flatten(t)
        except FileNotFoundError as exc:   # not installed here: the caller falls back
            raise Unsupported(str(exc)) from None
    return _FLAT[t]


class _Split(Exception):
    def __init__(self, pos):
        self.pos = pos


def _plan_decode(fields, rows: np.ndarray, prefixes: Optional[list] = None):
    """Offsets of every field for the rows (all of one length), from row 0, checked on all.

    ``prefixes``, if given, receives (offset, value) of every length field read (string
    lengths and sequence counts): the bytes that decide the layout."""
    plan = []
    pos = 4
    L = rows.shape[1]
    for path, prim, kind, count in fields:
        if prim in ('string', 'msgseq', 'strseq') or kind == 'seq':
            pos = _align(pos, 4)
            if pos + 4 > L:
                raise CdrError(f'message ends inside field {path!r}')
            col = rows[:, pos:pos + 4].copy().view('<u4')[:, 0]
            if np.any(col != col[0]):
                raise _Split(pos)
            n = int(col[0])
            if prefixes is not None:
                prefixes.append((pos, n))
            pos += 4
            if prim == 'msgseq':
                if n:
                    raise Unsupported(f'non-empty sequence of messages in field {path!r}')
                continue
            if prim == 'strseq':
                start = pos
                names = []
                for _ in range(n):
                    pos = _align(pos, 4)
                    if pos + 4 > L:
                        raise CdrError(f'message ends inside field {path!r}')
                    m = int(rows[0, pos:pos + 4].copy().view('<u4')[0])
                    if m < 1 or pos + 4 + m > L:
                        raise CdrError(f'bad string length {m} in field {path!r}')
                    if prefixes is not None:
                        prefixes.append((pos, m))
                    names.append(rows[0, pos + 4:pos + 3 + m].tobytes().decode())
                    pos += 4 + m
                if rows.shape[0] > 1 and np.any(rows[1:, start:pos] != rows[0, start:pos]):
                    raise Unsupported(f'string array {path!r} differs between messages')
                plan.append((path, 'strseq', start, tuple(names)))
                continue
            if prim == 'string':
                if n < 1 or pos + n > L:
                    raise CdrError(f'bad string length {n} in field {path!r}')
                plan.append((path, 'string', pos, n - 1))
                pos += n
                continue
            count = n
        dt = _PRIM[prim]
        if count:
            pos = _align(pos, dt.itemsize)
        end = pos + dt.itemsize * count
        if end > L:
            raise CdrError(f'message ends inside field {path!r}')
        plan.append((path, prim, pos, count if kind != 'scalar' else None))
        pos = end
    # Trailing bytes past the layout are ignored, as every CDR reader does: rmw_fastrtps
    # hands out buffers with up to 8 bytes of alignment slack after the last field.
    if pos > L:
        raise CdrError(f'message is {L} bytes, its layout ends at {pos}')
    return plan


def plan_message(type_name: str, raw) -> Tuple[list, List[Tuple[int, int]]]:
    """The layout of one message's CDR bytes: ([(path, prim, offset, count)], the (offset,
    value) of every length field). Raises CdrError for bytes that are not such a message."""
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(1, -1)
    if rows.shape[1] < 4 or rows[0, 1] != 1:
        raise CdrError(f'{type_name}: not little-endian CDR')
    prefixes: List[Tuple[int, int]] = []
    return _plan_decode(flat_fields(type_name), rows, prefixes), prefixes


def _apply_plan(plan, rows: np.ndarray, out: Dict[str, np.ndarray], idx: np.ndarray, n: int):
    for path, prim, pos, count in plan:
        if prim == 'strseq':
            if path not in out:
                out[path] = np.empty(n, dtype=object)
            for i in idx.tolist():
                out[path][i] = list(count)
            continue
        if prim == 'string':
            raw = rows[:, pos:pos + count]
            if count == 0:
                vals = np.full(rows.shape[0], '', dtype=object)
            else:
                b = np.ascontiguousarray(raw).view(f'S{count}')[:, 0]
                u = np.unique(b)
                if u.shape[0] == 1:
                    vals = np.full(rows.shape[0], u[0].decode(), dtype=object)
                else:
                    vals = np.array([v.decode() for v in b.tolist()], dtype=object)
            if path not in out:
                out[path] = np.empty(n, dtype=object)
            out[path][idx] = vals
            continue
        dt = _PRIM[prim]
        width = dt.itemsize * (1 if count is None else count)
        vals = np.ascontiguousarray(rows[:, pos:pos + width]).view(dt)
        if count is None:
            vals = vals[:, 0]
        if path not in out:
            out[path] = np.empty((n,) + vals.shape[1:], dtype=dt.newbyteorder('='))
        elif out[path].shape[1:] != vals.shape[1:]:
            raise Unsupported(f'sequence {path!r} differs in length between messages')
        out[path][idx] = vals


def decode_rows(type_name: str, rows: np.ndarray) -> Dict[str, np.ndarray]:
    """Columns of n messages of one type given as an (n, L) uint8 array."""
    fields = flat_fields(type_name)
    n = rows.shape[0]
    out: Dict[str, np.ndarray] = {}
    if n == 0:
        return out
    if rows.shape[1] < 4 or rows[0, 1] != 1:
        raise CdrError(f'{type_name}: not little-endian CDR (encapsulation '
                       f'{bytes(rows[0, :4]).hex() if rows.shape[1] >= 4 else "missing"})')

    def go(idx):
        sub = rows if idx.shape[0] == n else rows[idx]
        try:
            plan = _plan_decode(fields, sub)
        except _Split as s:
            col = np.ascontiguousarray(sub[:, s.pos:s.pos + 4]).view('<u4')[:, 0]
            for v in np.unique(col):
                go(idx[col == v])
            return
        _apply_plan(plan, sub, out, idx, n)
    go(np.arange(n))
    return out


def decode_block(type_name: str, block, idx=None) -> Dict[str, np.ndarray]:
    """Columns of the messages ``idx`` of a :class:`MessageBlock` (any payload lengths)."""
    off = block.offset if idx is None else block.offset[idx]
    ln = block.length if idx is None else block.length[idx]
    n = off.shape[0]
    out: Dict[str, np.ndarray] = {}
    if n == 0:
        return out
    lengths = np.array([ln[0]]) if np.all(ln == ln[0]) else np.unique(ln)
    for L in lengths.tolist():
        sel = np.nonzero(ln == L)[0] if lengths.shape[0] > 1 else np.arange(n)
        o = off[sel]
        step = int(o[1] - o[0]) if o.shape[0] > 1 else L
        if L and step >= L and np.all(np.diff(o) == step):
            # evenly spaced (one topic, or topics interleaved regularly): a strided view of
            # the chunk, no gather
            rows = np.lib.stride_tricks.as_strided(block.buf[int(o[0]):], shape=(o.shape[0], L),
                                                   strides=(step, 1), writeable=False)
        else:
            rows = block.buf[o[:, None] + np.arange(L)]
        part = decode_rows(type_name, rows)
        for k, v in part.items():
            if k not in out:
                out[k] = np.empty((n,) + v.shape[1:], dtype=v.dtype)
            elif out[k].shape[1:] != v.shape[1:]:
                raise Unsupported(f'sequence {k!r} differs in length between messages')
            out[k][sel] = v
    return out


# ----------------------------------------------------------------------------- encoding

def _plan_encode(fields, cols: Dict[str, np.ndarray], i: int):
    plan = []
    pos = 4
    for path, prim, kind, count in fields:
        if prim == 'msgseq':
            pos = _align(pos, 4)
            plan.append((path, 'seqlen', pos, 0))
            pos += 4
            continue
        col = cols[path]
        if prim == 'strseq':
            pos = _align(pos, 4)
            parts = [struct.pack('<I', len(col))]
            p2 = pos + 4
            for name in col:
                b = name.encode()
                pad = _align(p2, 4) - p2
                parts.append(bytes(pad) + struct.pack('<I', len(b) + 1) + b + b'\0')
                p2 += pad + 4 + len(b) + 1
            plan.append((path, 'raw', pos, b''.join(parts)))
            pos = p2
            continue
        if prim == 'string':
            pos = _align(pos, 4)
            v = col if isinstance(col, str) else col[i]
            s = v.encode() if isinstance(v, str) else bytes(v)
            plan.append((path, 'strlen', pos, len(s)))
            pos += 4 + len(s) + 1
            continue
        if kind == 'seq':
            pos = _align(pos, 4)
            count = int(np.shape(col)[1]) if np.ndim(col) > 1 else len(col[i])
            plan.append((path, 'seqlen', pos, count))
            pos += 4
        dt = _PRIM[prim]
        if count:
            pos = _align(pos, dt.itemsize)
        plan.append((path, prim, pos, count if kind != 'scalar' else None))
        pos += dt.itemsize * count
    return plan, pos


def encode_rows(type_name: str, cols: Dict[str, object],
                n: int) -> List[Tuple[np.ndarray, np.ndarray]]:
    """CDR of n messages from columns; returns [(row indices, (m, L) uint8)] per layout.

    A column may be a scalar (the same in every message), an (n,) array, or (n, count) for
    arrays and sequences; strings are str scalars or object arrays of str. Missing fields are
    zero / empty, as in a default-constructed message.
    """
    fields = flat_fields(type_name)
    full: Dict[str, np.ndarray] = {}
    for path, prim, kind, count in fields:
        v = cols.get(path)
        if prim == 'msgseq':
            if v is not None and len(v):
                raise Unsupported(f'{type_name}: cannot encode messages in {path!r}')
            continue
        if prim == 'strseq':
            v = [] if v is None else v
            if isinstance(v, np.ndarray) and v.dtype == object and v.ndim == 1 and \
                    len(v) == n and (n == 0 or isinstance(v[0], (list, tuple))):
                if any(list(x) != list(v[0]) for x in v):
                    raise Unsupported(f'{type_name}: string array {path!r} must be the same '
                                      f'in every message')
                v = v[0] if n else []
            full[path] = [str(x) for x in v]
            continue
        if prim == 'string':
            if v is None or isinstance(v, (str, bytes)):
                # One string for every message (frame_id): no per-message work.
                full[path] = (v or '') if isinstance(v, str) else (v or b'').decode()
            else:
                a = np.empty(n, dtype=object)
                a[:] = list(v)
                u = set(a.tolist())
                full[path] = u.pop() if len(u) == 1 else a
            continue
        dt = _PRIM[prim]
        if v is None:
            shape = (n,) if kind == 'scalar' else (n, count if kind == 'fixed' else 0)
            full[path] = np.zeros(shape, dtype=dt)
        else:
            a = np.asarray(v)
            if kind == 'scalar':
                a = np.broadcast_to(a, (n,))
            else:
                a = np.broadcast_to(a, (n, a.shape[-1]) if a.ndim else (n, 0))
                if kind == 'fixed' and a.shape[1] != count:
                    raise ValueError(f'{type_name}.{path} needs {count} values, got '
                                     f'{a.shape[1]}')
            full[path] = a.astype(dt, copy=False)
    str_paths = [p for p, prim, _, _ in fields if prim == 'string' and
                 not isinstance(full[p], str)]
    if str_paths:
        key = np.array([sum(len(str(s).encode()) << (16 * j) for j, s in
                            enumerate(r)) for r in zip(*(full[p] for p in str_paths))])
        groups = [np.nonzero(key == k)[0] for k in np.unique(key)]
    else:
        groups = [np.arange(n)]
    out = []
    for idx in groups:
        if idx.shape[0] == 0:
            continue
        plan, L = _plan_encode(fields, full, int(idx[0]))
        rows = np.zeros((idx.shape[0], L), dtype=np.uint8)
        rows[:, :4] = np.frombuffer(ENCAPSULATION, dtype=np.uint8)
        for path, prim, pos, count in plan:
            if prim == 'raw':
                rows[:, pos:pos + len(count)] = np.frombuffer(count, np.uint8)
                continue
            if prim == 'strlen':
                rows[:, pos:pos + 4] = np.frombuffer(np.uint32(count + 1).tobytes(), np.uint8)
                if count:
                    col = full[path]
                    if isinstance(col, str):
                        rows[:, pos + 4:pos + 4 + count] = np.frombuffer(col.encode(), np.uint8)
                    else:
                        b = np.array([str(s).encode() for s in col[idx]], dtype=f'S{count}')
                        rows[:, pos + 4:pos + 4 + count] = b.view(np.uint8).reshape(-1, count)
                continue
            if prim == 'seqlen':
                rows[:, pos:pos + 4] = np.frombuffer(np.uint32(count).tobytes(), np.uint8)
                continue
            dt = _PRIM[prim]
            vals = np.ascontiguousarray(full[path][idx], dtype=dt)
            width = dt.itemsize * (1 if count is None else count)
            if width:
                rows[:, pos:pos + width] = vals.reshape(idx.shape[0], -1).view(np.uint8)
        out.append((idx, rows))
    return out


def encode_one(type_name: str, cols: Dict[str, object]) -> bytes:
    """CDR bytes of one message from a dict of field paths (scalars, lists, str)."""
    one = {k: (v if isinstance(v, (str, list)) else np.asarray([v])) for k, v in cols.items()}
    ((_, rows),) = encode_rows(type_name, one, 1)
    return rows[0].tobytes()


# ----------------------------------------------------------------------------- objects

def columns_to_objects(type_name: str, cols: Dict[str, np.ndarray], n: int) -> list:
    """Plain nested objects (attribute access, like rclpy messages) from columns."""
    fields = flat_fields(type_name)
    lists = {}
    for path, prim, kind, _ in fields:
        if prim == 'msgseq':
            lists[path] = [[] for _ in range(n)]
            continue
        col = cols[path]
        if prim == 'strseq':
            lists[path] = list(col)
            continue
        if prim == 'string':
            lists[path] = col.tolist()
        elif kind == 'scalar':
            lists[path] = col.tolist()
        else:
            lists[path] = list(col)
    objs = []
    for i in range(n):
        root = SimpleNamespace()
        for path, _, _, _ in fields:
            node = root
            parts = path.split('.')
            for p in parts[:-1]:
                nxt = getattr(node, p, None)
                if nxt is None:
                    nxt = SimpleNamespace()
                    setattr(node, p, nxt)
                node = nxt
            setattr(node, parts[-1], lists[path][i])
        objs.append(root)
    return objs


def message_to_columns(type_name: str, msg) -> Dict[str, object]:
    """Field paths of one message object (rclpy, mcap_ros2 or plain) for :func:`encode_one`."""
    out = {}
    for path, prim, kind, _ in flat_fields(type_name):
        v = msg
        for p in path.split('.'):
            v = getattr(v, p)
        if prim == 'msgseq':
            if len(v):
                raise Unsupported(f'{type_name}: cannot encode messages in {path!r}')
            continue
        if prim == 'strseq':
            out[path] = [str(x) for x in v]
            continue
        if prim == 'string':
            out[path] = str(v)
        elif kind == 'scalar':
            out[path] = v
        else:
            out[path] = np.asarray(v, dtype=_PRIM[prim])
    return out
