"""Message type definitions for field-spec validation, without importing rclpy.

A field spec is checked against the type's fields once, at start-up, so the same check works
for rclpy message classes, messages decoded from MCAP by mcap-ros2-support, and simple
fakes. The definitions come from a built-in table for the supported types (always
available) and otherwise from the ``.msg`` files under ``share/<pkg>/msg/`` of every prefix
in ``AMENT_PREFIX_PATH`` (and ``sys.prefix``, where the PyPI wheels install them).
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from functools import lru_cache
from typing import Dict, Optional, Tuple

from rs_estimator.errors import RsEstimatorError

NUMERIC = frozenset(('float64', 'float32', 'double', 'float', 'int8', 'uint8', 'int16',
                     'uint16', 'int32', 'uint32', 'int64', 'uint64', 'byte', 'char'))
PRIMITIVE = NUMERIC | frozenset(('bool', 'string', 'wstring'))


class FieldSpecError(RsEstimatorError, ValueError):
    """A field spec names no numeric field of the message type (raised at start-up)."""


@dataclass(frozen=True)
class FieldType:
    """One field's type: a primitive or a message name, and its array kind.

    ``array`` is None for a scalar, -1 for an unbounded (or bounded) sequence, or the fixed
    length of a static array.
    """

    base: str
    array: Optional[int] = None

    @property
    def is_message(self) -> bool:
        return self.base not in PRIMITIVE

    @property
    def is_numeric(self) -> bool:
        return self.base in NUMERIC


_BUILTIN = {
    'builtin_interfaces/Time': 'int32 sec\nuint32 nanosec',
    'std_msgs/Header': 'builtin_interfaces/Time stamp\nstring frame_id',
    'std_msgs/Float64': 'float64 data',
    'std_msgs/Float32': 'float32 data',
    'std_msgs/MultiArrayDimension': 'string label\nuint32 size\nuint32 stride',
    'std_msgs/MultiArrayLayout': 'std_msgs/MultiArrayDimension[] dim\nuint32 data_offset',
    'std_msgs/Float64MultiArray': 'std_msgs/MultiArrayLayout layout\nfloat64[] data',
    'std_msgs/Float32MultiArray': 'std_msgs/MultiArrayLayout layout\nfloat32[] data',
    'geometry_msgs/Vector3': 'float64 x\nfloat64 y\nfloat64 z',
    'geometry_msgs/Point': 'float64 x\nfloat64 y\nfloat64 z',
    'geometry_msgs/Quaternion': 'float64 x\nfloat64 y\nfloat64 z\nfloat64 w',
    'geometry_msgs/Vector3Stamped': 'std_msgs/Header header\ngeometry_msgs/Vector3 vector',
    'geometry_msgs/PointStamped': 'std_msgs/Header header\ngeometry_msgs/Point point',
    'sensor_msgs/Imu': (
        'std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n'
        'float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n'
        'float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n'
        'float64[9] linear_acceleration_covariance'),
    'sensor_msgs/JointState': (
        'std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n'
        'float64[] effort'),
}

_ARRAY = re.compile(r'^(?P<base>[A-Za-z0-9_/]+)'
                    r'(?P<brackets>\[(?P<bound><=)?(?P<size>\d*)\])?$')


def normalize_type(type_name: str) -> str:
    """'geometry_msgs/msg/Vector3Stamped' or 'geometry_msgs/Vector3Stamped' -> the latter."""
    parts = [p for p in str(type_name).strip().split('/') if p]
    if len(parts) == 3 and parts[1] == 'msg':
        parts = [parts[0], parts[2]]
    if len(parts) != 2 or not all(re.fullmatch(r'[A-Za-z0-9_]+', p) for p in parts):
        raise FieldSpecError(f'message type {type_name!r} is not of the form pkg/msg/Name')
    return '/'.join(parts)


def parse_definition(text: str, package: str) -> Dict[str, FieldType]:
    """Fields of one .msg definition (constants and comments skipped), in order."""
    fields: Dict[str, FieldType] = {}
    for raw in text.splitlines():
        line = raw.split('#', 1)[0].strip()
        tokens = line.split()
        if len(tokens) < 2:
            continue
        if '=' in tokens[1]:
            continue        # a constant: TYPE NAME=value
        m = _ARRAY.match(tokens[0])
        if m is None:
            continue
        base = m.group('base')
        if base == 'Header':
            base = 'std_msgs/Header'
        elif base == 'time':
            base = 'builtin_interfaces/Time'
        elif base not in PRIMITIVE and '/' not in base:
            base = f'{package}/{base}'
        if m.group('brackets') is None:
            array = None
        elif m.group('size') and not m.group('bound'):
            array = int(m.group('size'))
        else:
            array = -1
        fields[tokens[1]] = FieldType(base=normalize_type(base) if '/' in base else base,
                                      array=array)
    return fields


def _search_prefixes():
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return prefixes


@lru_cache(maxsize=None)
def fields_of(type_name: str) -> Tuple[Tuple[str, FieldType], ...]:
    """The (name, FieldType) pairs of a message type; raises :class:`FieldSpecError`."""
    name = normalize_type(type_name)
    text = _BUILTIN.get(name)
    if text is None:
        pkg, msg = name.split('/')
        for prefix in _search_prefixes():
            path = os.path.join(prefix, 'share', pkg, 'msg', msg + '.msg')
            if os.path.isfile(path):
                with open(path, encoding='utf-8') as f:
                    text = f.read()
                break
    if text is None:
        raise FieldSpecError(f'message type {name!r} is unknown: no built-in definition and '
                             f'no share/{name.split("/")[0]}/msg/{name.split("/")[1]}.msg')
    return tuple(parse_definition(text, name.split('/')[0]).items())


def has_header(type_name: str) -> bool:
    """True when the type's first-level fields include ``header: std_msgs/Header``."""
    return any(n == 'header' and t.base == 'std_msgs/Header' for n, t in fields_of(type_name))
