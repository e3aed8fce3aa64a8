"""rosbag2-compatible bags: a directory with ``metadata.yaml`` and ``<name>_0.mcap`` files.

:class:`BagWriter` writes what ``ros2 bag record -s mcap`` (Jazzy, metadata version 9) writes:
schemas in ros2msg with the full concatenated definition, channels with message encoding
cdr and ``offered_qos_profiles`` / ``topic_type_hash`` metadata, and a metadata.yaml whose
times and counts are the MCAP's. Log times are whatever the caller passes (the data's
stamps), never the wall clock, so a bag is a function of its data.

:class:`BagReader` reads a bag directory (metadata.yaml of any version, one or several
files) or a bare .mcap, and checks topics and types up front with errors that list what
the bag does have.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, Iterator, Optional, Sequence, Tuple

import numpy as np
import yaml

from rs_estimator.bag import cdr
from rs_estimator.bag.mcap_io import BagError, McapReader, McapWriter, MessageBlock
from rs_estimator.bag.msgdef import full_definition, normalize_type, schema_matches, type_hash

INFINITE = {'sec': 9223372036, 'nsec': 854775807}


@dataclass(frozen=True)
class QosProfile:
    """The offered QoS of a publisher as rosbag2 records it."""

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    liveliness: str = 'automatic'

    def as_dict(self) -> dict:
        return {'history': self.history, 'depth': int(self.depth),
                'reliability': self.reliability, 'durability': self.durability,
                'deadline': dict(INFINITE), 'lifespan': dict(INFINITE),
                'liveliness': self.liveliness,
                'liveliness_lease_duration': dict(INFINITE),
                'avoid_ros_namespace_conventions': False}


def qos_yaml(profiles: Sequence[QosProfile]) -> str:
    """The channel-metadata string form (a YAML list), as rosbag2 stores it in MCAP."""
    return yaml.safe_dump([p.as_dict() for p in profiles], sort_keys=False,
                          default_flow_style=False).strip()


class BagTopicError(BagError):
    """The configured topic is missing from the bag or carries another type."""


@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    count: int
    qos: str = ''


class BagWriter:
    """Write a bag directory: ``path/metadata.yaml`` and ``path/<basename>_0.mcap``."""

    def __init__(self, path, compression: str = 'zstd', chunk_size: int = 1 << 20,
                 overwrite: bool = False):
        self.path = str(path)
        if os.path.exists(self.path):
            if not overwrite:
                raise FileExistsError(f'bag {self.path} exists; not overwriting')
            if os.path.isdir(self.path):
                for name in os.listdir(self.path):
                    if name.endswith('.mcap') or name == 'metadata.yaml':
                        os.remove(os.path.join(self.path, name))
        os.makedirs(self.path, exist_ok=True)
        self.file_name = os.path.basename(os.path.normpath(self.path)) + '_0.mcap'
        self.mcap = McapWriter(os.path.join(self.path, self.file_name),
                               library='rs_estimator rs-bag', compression=compression,
                               chunk_size=chunk_size)
        self._schemas: Dict[str, int] = {}
        self.topics: Dict[str, Tuple[int, str, Tuple[QosProfile, ...]]] = {}

    def add_topic(self, topic: str, type_name: str,
                  qos: Sequence[QosProfile] = (QosProfile(),)) -> int:
        """Register a topic; returns its channel id (idempotent for the same type)."""
        type_name = normalize_type(type_name)
        if topic in self.topics:
            cid, t, _ = self.topics[topic]
            if t != type_name:
                raise BagTopicError(f'topic {topic} already has type {t}, not {type_name}')
            return cid
        if type_name not in self._schemas:
            self._schemas[type_name] = self.mcap.add_schema(
                type_name, 'ros2msg', full_definition(type_name).encode())
        cid = self.mcap.add_channel(topic, self._schemas[type_name], 'cdr', {
            'offered_qos_profiles': qos_yaml(qos), 'topic_type_hash': type_hash(type_name)})
        self.topics[topic] = (cid, type_name, tuple(qos))
        return cid

    def write(self, topic: str, log_time_ns: int, data: bytes):
        self.mcap.write(self.topics[topic][0], log_time_ns, data)

    def write_columns(self, topic: str, log_time_ns, columns: Dict[str, object]):
        """Encode n messages of the topic's type from columns (see cdr) and buffer them."""
        cid, type_name, _ = self.topics[topic]
        lt = np.asarray(log_time_ns, dtype=np.int64).reshape(-1)
        for idx, rows in cdr.encode_rows(type_name, columns, lt.shape[0]):
            self.mcap.write_block(cid, lt[idx], rows)

    def flush(self):
        self.mcap.flush()

    def close(self) -> dict:
        """Finish the MCAP and write metadata.yaml; returns the metadata mapping.

        Like rosbag2, the MCAP also carries the bag information as a Metadata record named
        ``rosbag2`` (key ``serialized_metadata``), so a bare .mcap file is self-describing.
        """
        self.mcap.flush()
        m = self.mcap
        start = m.start_time or 0
        duration = (m.end_time - m.start_time) if m.start_time is not None else 0
        topics = []
        for topic, (cid, type_name, qos) in self.topics.items():
            topics.append({'topic_metadata': {
                'name': topic, 'type': type_name, 'serialization_format': 'cdr',
                'offered_qos_profiles': [q.as_dict() for q in qos],
                'type_description_hash': type_hash(type_name)},
                'message_count': int(m.channel_counts.get(cid, 0))})
        info = {
            'version': 9,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': int(duration)},
            'starting_time': {'nanoseconds_since_epoch': int(start)},
            'message_count': int(m.message_count),
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [self.file_name],
            'files': [{'path': self.file_name,
                       'starting_time': {'nanoseconds_since_epoch': int(start)},
                       'duration': {'nanoseconds': int(duration)},
                       'message_count': int(m.message_count)}],
            'custom_data': None,
            'ros_distro': 'jazzy',
        }
        doc = {'rosbag2_bagfile_information': info}
        self.mcap.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
            info, sort_keys=False, default_flow_style=False).strip(), 'ROS_DISTRO': 'jazzy'})
        self.mcap.close()
        with open(os.path.join(self.path, 'metadata.yaml'), 'w') as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=False)
        return doc

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()


class BagReader:
    """A bag directory (metadata.yaml of any rosbag2 version) or a bare .mcap file."""

    def __init__(self, path):
        self.path = str(path)
        self.metadata: Optional[dict] = None
        if os.path.isdir(self.path):
            meta = os.path.join(self.path, 'metadata.yaml')
            if os.path.isfile(meta):
                with open(meta) as f:
                    doc = yaml.safe_load(f) or {}
                info = doc.get('rosbag2_bagfile_information')
                if not isinstance(info, dict):
                    raise BagError(f'{meta}: no rosbag2_bagfile_information mapping')
                self.metadata = info
                storage = info.get('storage_identifier', 'mcap')
                if storage != 'mcap':
                    raise BagError(f'{self.path}: storage {storage!r} is not supported, '
                                   f'only mcap')
                if info.get('compression_mode'):
                    raise BagError(f'{self.path}: rosbag2 file/message compression '
                                   f'({info.get("compression_mode")}) is not supported')
                rel = info.get('relative_file_paths') or \
                    [f['path'] for f in info.get('files', [])]
                self.files = [os.path.join(self.path, r) for r in rel]
            else:
                self.files = sorted(os.path.join(self.path, n) for n in os.listdir(self.path)
                                    if n.endswith('.mcap'))
            if not self.files:
                raise BagError(f'{self.path}: no .mcap files in the bag')
        elif os.path.isfile(self.path):
            self.files = [self.path]
        else:
            raise FileNotFoundError(f'no bag at {self.path}')
        for f in self.files:
            if not os.path.isfile(f):
                raise BagError(f'{self.path}: file {f} listed in metadata.yaml is missing')
        self._readers: Dict[str, McapReader] = {}

    def reader(self, file: str) -> McapReader:
        if file not in self._readers:
            self._readers[file] = McapReader(file)
        return self._readers[file]

    def topics(self) -> Dict[str, TopicInfo]:
        """Topic -> (type, count, qos): from metadata.yaml, else the MCAP summaries."""
        out: Dict[str, TopicInfo] = {}
        if self.metadata is not None and self.metadata.get('topics_with_message_count'):
            for t in self.metadata['topics_with_message_count']:
                md = t['topic_metadata']
                q = md.get('offered_qos_profiles', '')
                q = q if isinstance(q, str) else yaml.safe_dump(q, sort_keys=False).strip()
                out[md['name']] = TopicInfo(md['name'], normalize_type(md['type']),
                                            int(t.get('message_count', 0)), q)
            return out
        counts: Dict[str, int] = {}
        types: Dict[str, str] = {}
        qos: Dict[str, str] = {}
        for f in self.files:
            r = self.reader(f)
            s = r.summary()
            if s is not None:
                for cid, c in s.channels.items():
                    types[c.topic] = normalize_type(s.schemas[c.schema_id].name) \
                        if c.schema_id in s.schemas else ''
                    qos[c.topic] = c.metadata.get('offered_qos_profiles', '')
                    counts[c.topic] = counts.get(c.topic, 0) + \
                        int(s.channel_message_counts.get(cid, 0))
            else:
                try:  # no summary (a cut file): count what can be read
                    for blk in r.blocks():
                        for cid in np.unique(blk.channel).tolist():
                            c = r.channels[cid]
                            counts[c.topic] = counts.get(c.topic, 0) + \
                                int(np.count_nonzero(blk.channel == cid))
                except BagError:
                    pass
                for c in r.channels.values():
                    types[c.topic] = normalize_type(r.schemas[c.schema_id].name)
                    qos[c.topic] = c.metadata.get('offered_qos_profiles', '')
                    counts.setdefault(c.topic, 0)
        for t in types:
            out[t] = TopicInfo(t, types[t], counts.get(t, 0), qos.get(t, ''))
        return out

    def describe(self) -> str:
        ts = self.topics()
        if not ts:
            return '  (no topics)'
        return '\n'.join(f'  {t.name} [{t.type}] {t.count} messages' for t in ts.values())

    def require(self, topic: str, type_names) -> str:
        """Check ``topic`` is in the bag with one of ``type_names``; return its type."""
        if isinstance(type_names, str):
            type_names = [type_names]
        wanted = [normalize_type(t) for t in type_names]
        ts = self.topics()
        if topic not in ts:
            raise BagTopicError(f'{self.path}: topic {topic!r} (type {" or ".join(wanted)}) is '
                                f'not in the bag; it has:\n{self.describe()}')
        if wanted and ts[topic].type not in wanted:
            raise BagTopicError(f'{self.path}: topic {topic!r} has type {ts[topic].type}, '
                                f'expected {" or ".join(wanted)}; the bag has:\n'
                                f'{self.describe()}')
        return ts[topic].type

    def blocks(self, topics: Optional[Sequence[str]] = None
               ) -> Iterator[Tuple[Dict[int, str], Dict[int, str], MessageBlock]]:
        """(channel id -> topic, channel id -> type, block) over all files, in order."""
        for f in self.files:
            r = self.reader(f)
            for blk in r.blocks():
                if len(blk) == 0:
                    continue
                names = {cid: c.topic for cid, c in r.channels.items()}
                types = {cid: normalize_type(r.schemas[c.schema_id].name)
                         if c.schema_id in r.schemas else '' for cid, c in r.channels.items()}
                if topics is not None:
                    keep = [cid for cid, t in names.items() if t in topics]
                    blk = blk.select(np.isin(blk.channel, keep))
                    if len(blk) == 0:
                        continue
                yield names, types, blk

    def _schema_texts(self) -> Dict[str, bytes]:
        out = {}
        for r in self._readers.values():
            for sc in r.schemas.values():
                out.setdefault(normalize_type(sc.name), sc.data)
        return out

    def messages(self, topics: Optional[Sequence[str]] = None
                 ) -> Iterator[Tuple[str, int, object]]:
        """(topic, log_time_ns, decoded message) one by one (plain attribute objects)."""
        for names, types, blk in self.blocks(topics):
            decoded = decode_block_objects(types, blk, self._schema_texts())
            for i in range(len(blk)):
                yield names[int(blk.channel[i])], int(blk.log_time[i]), decoded[i]


_MCAP_ROS2 = {}


def _fallback_decoder(type_name: str, schema_text: bytes):
    from mcap.records import Schema as _Schema
    from mcap_ros2.decoder import DecoderFactory
    key = type_name
    if key not in _MCAP_ROS2:
        _MCAP_ROS2[key] = DecoderFactory().decoder_for(
            'cdr', _Schema(id=1, name=type_name, encoding='ros2msg', data=schema_text))
    return _MCAP_ROS2[key]


def decode_block_objects(types, blk: MessageBlock, schemas=None) -> list:
    """Message objects for every message in the block, in block order.

    The array codec where it can lay the type out, else mcap_ros2's decoder on the bag's own
    schema text (``schemas``: type -> definition bytes), else the installed definition.
    """
    out = [None] * len(blk)
    for cid in np.unique(blk.channel).tolist():
        idx = np.nonzero(blk.channel == cid)[0]
        t = types[cid]
        text = (schemas or {}).get(t)
        try:
            if text is not None and not schema_matches(t, text.decode('utf-8', 'replace')):
                raise cdr.Unsupported(f'the bag defines {t} differently from the install')
            cols = cdr.decode_block(t, blk, idx)
            objs = cdr.columns_to_objects(t, cols, idx.shape[0])
        except cdr.Unsupported:
            text = (schemas or {}).get(t) or full_definition(t).encode()
            dec = _fallback_decoder(t, text)
            objs = [dec(blk.payload(int(i))) for i in idx]
        for i, o in zip(idx.tolist(), objs):
            out[i] = o
    return out
