"""Field specs: which numeric fields of a message form a sensor's part of y.

A spec is a dotted attribute path, optionally indexed or sliced on its last (array) field:
``vector.x``, ``point.z``, ``linear_acceleration.y``, ``data``, ``data[1]``, ``data[0:2]``,
``orientation_covariance[0:9]``. Specs are parsed and checked against the message type once
(:func:`compile_reader`); the returned reader does no string parsing per message: every
scalar field (and the header stamp) is fetched by one ``operator.attrgetter`` call.
"""

from __future__ import annotations

import operator
import re
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.types import FieldSpecError, fields_of, has_header, normalize_type

_SPEC = re.compile(r'^(?P<path>[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*)'
                   r'(?P<index>\[(?P<start>\d+)?(?P<colon>:)?(?P<stop>\d+)?\])?$')


@dataclass(frozen=True)
class FieldSpec:
    """A parsed, validated spec: ``path`` and, for an array field, a slice.

    ``size`` is the number of entries the spec contributes to y, or None for a whole
    unbounded array (its length is known only from the data).
    """

    text: str
    path: str
    is_array: bool
    start: int = 0
    stop: Optional[int] = None
    size: Optional[int] = None


def parse_spec(text: str, type_name: str, topic: str = '?') -> FieldSpec:
    """Parse ``text`` and check it names a numeric field of ``type_name``.

    Raises :class:`FieldSpecError` naming the topic, the type and the field.
    """
    type_name = normalize_type(type_name)
    where = f'topic {topic!r} (type {type_name})'
    m = _SPEC.match(str(text).strip())
    if m is None:
        raise FieldSpecError(f'{where}: field spec {text!r} is not of the form a.b, a[i] or '
                             f'a[i:j]')
    path = m.group('path')
    current = type_name
    ftype = None
    walked = []
    for part in path.split('.'):
        if ftype is not None and (not ftype.is_message or ftype.array is not None):
            raise FieldSpecError(f'{where}: field {".".join(walked)!r} of spec {text!r} has '
                                 f'no sub-fields')
        fields = dict(fields_of(current))
        if part not in fields:
            raise FieldSpecError(
                f'{where}: field spec {text!r}: {current} has no field {part!r} '
                f'(it has {", ".join(fields) or "no fields"})')
        ftype = fields[part]
        walked.append(part)
        current = ftype.base
    if not ftype.is_numeric:
        raise FieldSpecError(f'{where}: field spec {text!r} names {ftype.base}'
                             f'{"[]" if ftype.array is not None else ""}, not a numeric field')
    indexed = m.group('index') is not None
    if ftype.array is None:
        if indexed:
            raise FieldSpecError(f'{where}: field spec {text!r} indexes the scalar {path!r}')
        return FieldSpec(text=text, path=path, is_array=False, size=1)
    start = int(m.group('start') or 0)
    if not indexed:
        stop = None
    elif m.group('colon') is None:
        if m.group('start') is None:
            raise FieldSpecError(f'{where}: field spec {text!r} has an empty index')
        stop = start + 1
    else:
        stop = None if m.group('stop') is None else int(m.group('stop'))
    if stop is None and ftype.array > 0:
        stop = ftype.array
    if stop is not None and stop <= start:
        raise FieldSpecError(f'{where}: field spec {text!r} selects no entries')
    if stop is not None and ftype.array > 0 and stop > ftype.array:
        raise FieldSpecError(f'{where}: field spec {text!r} goes past the end of '
                             f'{path!r} (a fixed array of {ftype.array})')
    return FieldSpec(text=text, path=path, is_array=True, start=start, stop=stop,
                     size=None if stop is None else stop - start)


_NUMERIC_KINDS = frozenset('fiu')


def _numeric(values) -> np.ndarray:
    """Values as a 1-D float64 array, or TypeError: no string is parsed as a number ('1e3'),
    no bool, object (an int beyond float64) or nested sequence (a list in a scalar field)
    passes -- rclpy messages cannot hold them, but fakes and dynamic types can. Always a copy:
    an array field's values (a numpy array or array.array of the message) are not aliased
    into the estimator's history, whatever the caller does with the message afterwards."""
    arr = np.array(values)
    if arr.dtype.kind not in _NUMERIC_KINDS or arr.ndim != 1:
        raise TypeError(f'not a flat numeric sequence: {values!r:.80}')
    return arr if arr.dtype == np.float64 else arr.astype(np.float64)


@dataclass(frozen=True)
class MessageReader:
    """``read(msg) -> (stamp_ns or None, y)`` for one topic, compiled once.

    ``size`` is the length of y, or None when a whole unbounded array makes it data-dependent
    (the pipeline checks the length of every message against the model then).
    """

    topic: str
    type_name: str
    specs: Tuple[FieldSpec, ...]
    size: Optional[int]
    stamped: bool
    read: Callable


def compile_reader(type_name: str, fields: Sequence[str], topic: str = '?') -> MessageReader:
    """Build the reader for ``fields`` of ``type_name`` (validated here, at start-up).

    Every FieldSpecError names the topic, whatever is wrong (the type, a field, the list)."""
    try:
        type_name = normalize_type(type_name)
        if isinstance(fields, str):
            fields = [fields]
        if not fields:
            raise FieldSpecError(f'topic {topic!r} (type {type_name}): no fields given')
        specs = tuple(parse_spec(f, type_name, topic) for f in fields)
    except FieldSpecError as exc:
        if f'topic {topic!r}' in str(exc):
            raise
        raise FieldSpecError(f'topic {topic!r}: {exc}') from exc
    stamped = has_header(type_name)
    size = None if any(s.size is None for s in specs) else sum(s.size for s in specs)
    if all(not s.is_array for s in specs):
        paths = [s.path for s in specs]
        if stamped:
            get = operator.attrgetter('header.stamp.sec', 'header.stamp.nanosec', *paths)

            def read(msg):
                t = get(msg)
                return t[0] * 1_000_000_000 + t[1], _numeric(t[2:])
        else:
            if len(paths) == 1:
                get1 = operator.attrgetter(paths[0])

                def read(msg):
                    return None, _numeric((get1(msg),))
            else:
                get = operator.attrgetter(*paths)

                def read(msg):
                    return None, _numeric(get(msg))
    else:
        parts = []
        for s in specs:
            g = operator.attrgetter(s.path)
            if not s.is_array:
                parts.append((g, None))
            else:
                parts.append((g, slice(s.start, s.stop)))
        stamp_get = operator.attrgetter('header.stamp.sec', 'header.stamp.nanosec') \
            if stamped else None
        single = len(parts) == 1

        def read(msg):
            stamp = None
            if stamp_get is not None:
                sec, nsec = stamp_get(msg)
                stamp = sec * 1_000_000_000 + nsec
            if single:
                g, sl = parts[0]
                return stamp, _numeric(g(msg)[sl])
            chunks = [_numeric((g(msg),) if sl is None else g(msg)[sl]) for g, sl in parts]
            return stamp, np.concatenate(chunks)
    return MessageReader(topic=topic, type_name=type_name, specs=specs, size=size,
                         stamped=stamped, read=read)


def set_stamp(msg, stamp_ns: int, frame_id: Optional[str] = None):
    """Write a header stamp (and frame) in place: plain attribute access."""
    header = msg.header
    header.stamp.sec = int(stamp_ns // 1_000_000_000)
    header.stamp.nanosec = int(stamp_ns % 1_000_000_000)
    if frame_id is not None:
        header.frame_id = frame_id


@dataclass(frozen=True)
class MessageWriter:
    """``write(msg, y, stamp_ns)`` fills a message of the type from y (the simulator side)."""

    topic: str
    type_name: str
    specs: Tuple[FieldSpec, ...]
    stamped: bool
    write: Callable


def compile_writer(type_name: str, fields: Sequence[str], topic: str = '?',
                   frame_id: str = '') -> MessageWriter:
    """The inverse of :func:`compile_reader`: put y's entries into the spec'd fields."""
    type_name = normalize_type(type_name)
    if isinstance(fields, str):
        fields = [fields]
    specs = tuple(parse_spec(f, type_name, topic) for f in fields)
    stamped = has_header(type_name)
    steps = []
    offset = 0
    for s in specs:
        parent, _, leaf = s.path.rpartition('.')
        pget = operator.attrgetter(parent) if parent else (lambda m: m)
        steps.append((pget, leaf, s, offset))
        offset += s.size if s.size is not None else 0
    n_unbounded = sum(s.size is None for s in specs)
    if n_unbounded > 1:
        raise FieldSpecError(f'topic {topic!r} (type {type_name}): at most one whole unbounded '
                             f'array may be written, got {[s.text for s in specs]}')

    def write(msg, y, stamp_ns=None):
        y = np.asarray(y, dtype=float).reshape(-1)
        if stamped and stamp_ns is not None:
            set_stamp(msg, stamp_ns, frame_id)
        pos = 0
        for pget, leaf, s, _ in steps:
            target = pget(msg)
            if not s.is_array:
                setattr(target, leaf, float(y[pos]))
                pos += 1
                continue
            n = s.size if s.size is not None else y.shape[0] - pos
            values = [float(v) for v in y[pos:pos + n]]
            current = list(getattr(target, leaf))
            end = s.start + n
            if len(current) < end:
                current.extend([0.0] * (end - len(current)))
            current[s.start:end] = values
            setattr(target, leaf, current)
            pos += n

    return MessageWriter(topic=topic, type_name=type_name, specs=specs, stamped=stamped,
                         write=write)
