"""ROS 2 message definitions as rosbag2 stores them in MCAP schemas (encoding ros2msg).

rosbag2 writes the .msg text of the type, then for every type it depends on (each once, in
the order first met) a line of 80 '=' characters, ``MSG: pkg/Name`` and that type's text.
The .msg files and the RIHS01 type hashes come from ``share/<pkg>/msg`` of the install
(AMENT_PREFIX_PATH, then the interpreter's prefix), so no ROS import is needed.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from typing import List, Optional, Tuple

PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))

SEPARATOR = '=' * 80


def _prefixes() -> List[str]:
    out = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out.append(sys.prefix)
    return out


def normalize_type(type_name: str) -> str:
    """'geometry_msgs/Vector3Stamped' or 'geometry_msgs/msg/Vector3Stamped' -> the latter.

    Service-event and action types (``pkg/srv/Name_Event``, ``pkg/action/...``, which
    rosbag2 records for service introspection and action topics) keep their middle part."""
    parts = type_name.strip('/').split('/') if isinstance(type_name, str) else []
    if len(parts) == 2 and all(parts):
        return f'{parts[0]}/msg/{parts[1]}'
    if len(parts) == 3 and parts[1] in ('msg', 'srv', 'action') and parts[0] and parts[2]:
        return '/'.join(parts)
    raise ValueError(f'message type must be pkg/msg/Name, got {type_name!r}')


def type_kind(type_name: str) -> str:
    """'msg', 'srv' or 'action' of a normalized type name."""
    return normalize_type(type_name).split('/')[1]


@functools.lru_cache(maxsize=None)
def _find(type_name: str, ext: str) -> str:
    pkg, kind, name = normalize_type(type_name).split('/')
    if kind != 'msg':
        raise FileNotFoundError(f'{type_name!r} is a {kind} type, not a message')
    for prefix in _prefixes():
        path = os.path.join(prefix, 'share', pkg, 'msg', name + ext)
        if os.path.isfile(path):
            return path
    raise FileNotFoundError(f'no {name}{ext} for message type {type_name!r} under share/{pkg}/msg '
                            f'of {_prefixes()}')


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    with open(_find(type_name, '.msg'), encoding='utf-8') as f:
        return f.read()


_FIELD = re.compile(r'^\s*([A-Za-z_][\w/]*)(?:<=\d+)?(\[[^\]]*\])?\s+([A-Za-z_]\w*)')


def parse_fields(text: str, pkg: str) -> List[Tuple[str, str, Optional[str]]]:
    """(field name, element type as pkg/msg/Name or a primitive, array suffix) per field of a
    .msg text (constants skipped; ``Header`` and bare names resolved as rosidl does)."""
    out = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].rstrip()
        if not line.strip():
            continue
        m = _FIELD.match(line)
        if not m:
            continue
        typ, arr, name = m.group(1), m.group(2), m.group(3)
        rest = line[m.end():].strip()
        if rest.startswith('=') or (typ in PRIMITIVES and name.isupper() and '=' in line):
            continue  # a constant
        if typ not in PRIMITIVES:
            if typ == 'Header':
                typ = 'std_msgs/msg/Header'
            elif '/' in typ:
                typ = normalize_type(typ)
            else:
                typ = f'{pkg}/msg/{typ}'
        out.append((name, typ, arr))
    return out


def field_types(type_name: str) -> List[Tuple[str, str, Optional[str]]]:
    """(field name, element type as pkg/msg/Name or a primitive, array suffix) per field."""
    return parse_fields(msg_text(type_name), normalize_type(type_name).split('/')[0])


def dependencies(type_name: str) -> List[str]:
    """Every non-primitive type the definition uses, each once, depth first in field order."""
    seen: List[str] = []

    def visit(t):
        for _, typ, _ in field_types(t):
            if typ not in PRIMITIVES and typ not in seen:
                seen.append(typ)
                visit(typ)
    visit(normalize_type(type_name))
    return seen


@functools.lru_cache(maxsize=None)
def full_definition(type_name: str) -> str:
    """The concatenated ros2msg definition rosbag2 stores in an MCAP schema."""
    parts = [msg_text(type_name)]
    for dep in dependencies(type_name):
        text = parts[-1]
        if not text.endswith('\n'):
            parts[-1] = text + '\n'
        pkg, _, name = dep.split('/')
        parts.append(f'{SEPARATOR}\nMSG: {pkg}/{name}\n{msg_text(dep)}')
    return ''.join(parts)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 hash rosbag2 (Jazzy) records as type_description_hash, or '' if unknown."""
    try:
        with open(_find(type_name, '.json'), encoding='utf-8') as f:
            doc = json.load(f)
    except (FileNotFoundError, ValueError):
        return ''
    for h in doc.get('type_hashes', []):
        if h.get('type_name') == normalize_type(type_name):
            return h.get('hash_string', '')
    return ''


def message_class(type_name: str):
    """The generated Python class of a message type (imports the ROS package; live use only)."""
    import importlib
    pkg, _, name = normalize_type(type_name).split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


_SAME_LAYOUT = {'byte': 'uint8', 'char': 'uint8'}


def _layout_fields(text: str, type_name: str):
    pkg = normalize_type(type_name).split('/')[0]
    return [(n, _SAME_LAYOUT.get(t, t), a) for n, t, a in parse_fields(text, pkg)]


def _sections(full_text: str, type_name: str):
    """{type: fields} of a concatenated ros2msg definition (what decides the CDR layout)."""
    sections = {}
    current = normalize_type(type_name)
    lines: List[str] = []
    for line in full_text.splitlines():
        if line.strip() == SEPARATOR:
            sections.setdefault(current, _layout_fields('\n'.join(lines), current))
            current, lines = None, []
            continue
        if current is None and line.startswith('MSG: '):
            current = normalize_type(line[5:].strip())
            continue
        lines.append(line)
    if current is not None:
        sections.setdefault(current, _layout_fields('\n'.join(lines), current))
    return sections


@functools.lru_cache(maxsize=256)
def schema_matches(type_name: str, schema_text: str) -> bool:
    """Whether a bag's ros2msg schema defines the type's fields as the installed .msg files do
    (comments, constants and defaults aside), so the installed layout decodes its messages."""
    try:
        ours = _sections(full_definition(type_name), type_name)
        theirs = _sections(schema_text, type_name)
    except (FileNotFoundError, ValueError):
        return False
    return all(theirs.get(t) == fields for t, fields in ours.items())
