"""rosbag2 bags: a directory with ``metadata.yaml`` and ``<name>_N.mcap`` (or ``.db3``) files.

:class:`BagWriter` writes what ``ros2 bag record -s mcap`` (Jazzy, metadata version 9) writes:
schemas in ros2msg with the full concatenated definition, channels with message encoding
cdr and ``offered_qos_profiles`` / ``topic_type_hash`` metadata, and a metadata.yaml whose
times and counts are the MCAP's. Log times are whatever the caller passes (the data's
stamps), never the wall clock, so a bag is a function of its data.

:class:`BagReader` reads a bag directory (metadata.yaml of any version or none, one or
several files, ordered by their numeric index), a bare ``.mcap`` or a bare ``.db3``. MCAP goes
through :mod:`rs_estimator.bag.mcap_io` (the `mcap` library); sqlite3 through rosbags'
storage reader. Types come from the bag's own definitions (MCAP schemas, rosbag2's stored
definitions), so nothing needs to be installed to list or replay a bag. Service-event and
action topics, and channels that are not CDR, are listed and skipped. Every failure is a
:class:`BagError` of one line naming the file (and the byte offset, where there is one).
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import yaml
from mcap.records import Message

from rs_estimator.bag import cdr
from rs_estimator.bag.mcap_io import (BagCorruptError, BagError, McapReader, McapWriter,
                                      MessageBlock, messages_block, Summary)
from rs_estimator.bag.msgdef import (full_definition, normalize_type, schema_matches,
                                     type_hash, type_kind)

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
    """A topic as the bag records it: type, count, offered QoS (the recorded text), message
    encoding and its kind (``msg``; ``srv`` / ``action`` topics are skipped unless asked)."""

    name: str
    type: str
    count: int
    qos: str = ''
    encoding: str = 'cdr'
    kind: str = 'msg'

    @property
    def readable(self) -> bool:
        """Whether replay and play take this topic by default (a CDR message topic)."""
        return self.encoding == 'cdr' and self.kind == 'msg'


class BagWriter:
    """Write a bag directory: ``path/metadata.yaml`` and ``path/<basename>_0.mcap``.

    Everything is written under a temporary name beside ``path`` and moved into place by
    :meth:`close`, so an error (or :meth:`discard`) leaves nothing behind; ``overwrite``
    replaces an existing bag only then.
    """

    def __init__(self, path, compression: str = 'zstd', chunk_size: int = 1 << 20,
                 overwrite: bool = False):
        self.path = os.path.normpath(str(path))
        if os.path.exists(self.path) and not overwrite:
            raise FileExistsError(f'bag {self.path} exists; not overwriting (use --force)')
        if os.path.exists(self.path) and not _looks_like_bag(self.path):
            raise FileExistsError(f'{self.path} exists and is not a bag; not overwriting it')
        parent = os.path.dirname(os.path.abspath(self.path))
        self._tmp = os.path.join(parent, f'.{os.path.basename(self.path)}.partial-{os.getpid()}')
        if os.path.exists(self._tmp):
            shutil.rmtree(self._tmp)
        os.makedirs(self._tmp)
        self.file_name = os.path.basename(self.path) + '_0.mcap'
        self.mcap = McapWriter(os.path.join(self._tmp, self.file_name),
                               library='rs_estimator rs-bag', compression=compression,
                               chunk_size=chunk_size)
        self._schemas: Dict[Tuple[str, str, bytes], int] = {}
        self.topics: Dict[str, Tuple[int, str, tuple, str]] = {}
        self._done = False

    def add_topic(self, topic: str, type_name: str,
                  qos: Sequence[QosProfile] = (QosProfile(),), schema=None,
                  metadata: Optional[Dict[str, str]] = None) -> int:
        """Register a topic; returns its channel id (idempotent for the same type).

        ``schema`` (name, encoding, data) and ``metadata`` (the channel metadata) copy a
        recorded topic as it was; by default the installed definition and ``qos`` are used.
        """
        type_name = normalize_type(type_name)
        if topic in self.topics:
            cid, t, _, _ = self.topics[topic]
            if t != type_name:
                raise BagTopicError(f'topic {topic} already has type {t}, not {type_name}')
            return cid
        if schema is None:
            schema = (type_name, 'ros2msg', full_definition(type_name).encode())
        key = (schema[0], schema[1], bytes(schema[2]))
        if key not in self._schemas:
            self._schemas[key] = self.mcap.add_schema(*key)
        if metadata is None:
            metadata = {'offered_qos_profiles': qos_yaml(qos),
                        'topic_type_hash': type_hash(type_name)}
        cid = self.mcap.add_channel(topic, self._schemas[key], 'cdr', dict(metadata))
        self.topics[topic] = (cid, type_name, tuple(qos), metadata.get('offered_qos_profiles',
                                                                       ''))
        return cid

    def write(self, topic: str, log_time_ns: int, data: bytes,
              publish_time_ns: Optional[int] = None):
        self.mcap.write(self.topics[topic][0], log_time_ns, data, publish_time_ns)

    def write_columns(self, topic: str, log_time_ns, columns: Dict[str, object]):
        """Encode n messages of the topic's type from columns (see cdr) and buffer them."""
        cid, type_name, _, _ = self.topics[topic]
        lt = np.asarray(log_time_ns, dtype=np.int64).reshape(-1)
        for idx, rows in cdr.encode_rows(type_name, columns, lt.shape[0]):
            self.mcap.write_block(cid, lt[idx], rows)

    def flush(self):
        self.mcap.flush()

    def discard(self):
        """Drop everything written: the temporary directory goes, ``path`` is untouched."""
        if not self._done:
            self._done = True
            self.mcap.abort()
            shutil.rmtree(self._tmp, ignore_errors=True)

    def close(self) -> dict:
        """Finish the MCAP, write metadata.yaml, move the bag into place; returns metadata.

        Like rosbag2, the MCAP also carries the bag information as a Metadata record named
        ``rosbag2`` (key ``serialized_metadata``), so a bare .mcap file is self-describing.
        """
        if self._done:
            raise BagError(f'{self.path}: the bag writer is closed')
        self.mcap.flush()
        m = self.mcap
        start = m.start_time or 0
        duration = (m.end_time - m.start_time) if m.start_time is not None else 0
        topics = []
        for topic, (cid, type_name, qos, qos_text) in self.topics.items():
            try:
                q = yaml.safe_load(qos_text) if qos_text else []
            except yaml.YAMLError:
                q = qos_text
            topics.append({'topic_metadata': {
                'name': topic, 'type': type_name, 'serialization_format': 'cdr',
                'offered_qos_profiles': q if isinstance(q, list) else qos_text,
                'type_description_hash': m.channels[cid].metadata.get(
                    'topic_type_hash', '')},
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
        try:
            self.mcap.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
                info, sort_keys=False, default_flow_style=False).strip(),
                'ROS_DISTRO': 'jazzy'})
            self.mcap.close()
            with open(os.path.join(self._tmp, 'metadata.yaml'), 'w') as f:
                yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=False)
            if os.path.exists(self.path):
                if os.path.isdir(self.path):
                    shutil.rmtree(self.path)
                else:
                    os.remove(self.path)
            os.rename(self._tmp, self.path)
        except BaseException:
            self.discard()
            raise
        self._done = True
        return doc

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.discard()


def _looks_like_bag(path: str) -> bool:
    if os.path.isfile(path):
        return path.endswith(('.mcap', '.db3'))
    return os.path.isdir(path) and all(
        n == 'metadata.yaml' or n.endswith(('.mcap', '.db3')) for n in os.listdir(path))


# ----------------------------------------------------------------------------- reading

_INDEX = re.compile(r'_(\d+)\.(mcap|db3)$')


def _file_order(name: str):
    """Split-bag files by their numeric index (``x_2`` before ``x_10``), then by name."""
    m = _INDEX.search(name)
    return (name[:m.start()] if m else name, int(m.group(1)) if m else -1, name)


def _meta_error(meta: str, what: str) -> BagError:
    return BagError(f'{meta}: {what}')


def _parse_metadata(meta: str) -> dict:
    """The rosbag2_bagfile_information mapping of a metadata.yaml, checked field by field."""
    try:
        with open(meta, 'rb') as f:
            doc = yaml.safe_load(f.read().decode('utf-8', errors='replace'))
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(exc, 'problem', None) or type(exc).__name__
        raise _meta_error(meta, f'is not valid YAML{where}: {problem}') from None
    except (OSError, ValueError) as exc:
        raise _meta_error(meta, f'cannot be read: {exc}') from None
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise _meta_error(meta, 'has no rosbag2_bagfile_information mapping')
    topics = info.get('topics_with_message_count') or []
    if not isinstance(topics, list):
        raise _meta_error(meta, f'topics_with_message_count must be a list, got '
                          f'{type(topics).__name__}')
    for i, t in enumerate(topics):
        md = t.get('topic_metadata') if isinstance(t, dict) else None
        if not isinstance(md, dict):
            raise _meta_error(meta, f'topics_with_message_count[{i}] has no topic_metadata '
                              f'mapping')
        for key in ('name', 'type'):
            if not isinstance(md.get(key), str) or not md.get(key):
                raise _meta_error(meta, f'topics_with_message_count[{i}].topic_metadata has '
                                  f'no {key}')
        count = t.get('message_count', 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise _meta_error(meta, f'topics_with_message_count[{i}].message_count must be '
                              f'an integer >= 0, got {count!r}')
    rel = info.get('relative_file_paths')
    if rel is None:
        files = info.get('files') or []
        if not isinstance(files, list) or not all(isinstance(f, dict) and isinstance(
                f.get('path'), str) for f in files):
            raise _meta_error(meta, 'files must be a list of mappings with a path')
        rel = [f['path'] for f in files]
    if not isinstance(rel, list) or not all(isinstance(r, str) and r for r in rel):
        raise _meta_error(meta, f'relative_file_paths must be a list of file names, got '
                          f'{rel!r}'[:200])
    info['relative_file_paths'] = rel
    storage = info.get('storage_identifier', 'mcap')
    if storage not in ('mcap', 'sqlite3'):
        raise _meta_error(meta, f'storage_identifier {storage!r} is not supported '
                          f'(mcap, sqlite3)')
    if info.get('compression_mode'):
        raise _meta_error(meta, f'rosbag2 file/message compression '
                          f'({info.get("compression_mode")}) is not supported')
    for key, sub in (('starting_time', 'nanoseconds_since_epoch'),
                     ('duration', 'nanoseconds')):
        v = info.get(key)
        if v is not None and not (isinstance(v, dict) and isinstance(v.get(sub), int)):
            raise _meta_error(meta, f'{key}.{sub} must be an integer, got {v!r}'[:200])
    return info


def _safe_type(name) -> Tuple[str, str]:
    """(type, kind) of a recorded type name; kind 'unknown' for a name that is not one."""
    try:
        t = normalize_type(name)
        return t, type_kind(t)
    except (ValueError, AttributeError):
        return str(name), 'unknown'


class _Sqlite3File:
    """One .db3 file of a rosbag2 bag, through rosbags' sqlite3 storage reader, seen as the
    MCAP reader sees a file: schemas, channels, summary, message blocks."""

    def __init__(self, path: str):
        from pathlib import Path
        from rosbags.rosbag2.errors import ReaderError
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
        self.path = path
        self.size = os.path.getsize(path)
        self._r = Sqlite3Reader(Path(path))
        try:
            self._r.open()
        except (ReaderError, Exception) as exc:  # noqa: BLE001 -- apsw raises many types
            raise BagCorruptError(path, 0, f'not a rosbag2 sqlite3 database: '
                                  f'{str(exc).splitlines()[0] if str(exc) else exc}', 0) \
                from None
        import sqlite3
        raw_qos = {}
        try:
            con = sqlite3.connect(f'file:{path}?immutable=1', uri=True)
            cols = [c[1] for c in con.execute('PRAGMA table_info(topics)')]
            if 'offered_qos_profiles' in cols:
                raw_qos = dict(con.execute('SELECT id, offered_qos_profiles FROM topics'))
            con.close()
        except sqlite3.Error:
            pass
        from mcap.records import Channel, Schema
        self.schemas, self.channels, self._counts = {}, {}, {}
        for c in self._r.connections:
            fmt = getattr(c.msgdef.format, 'name', '')
            enc = {'MSG': 'ros2msg', 'IDL': 'ros2idl'}.get(fmt, '')
            self.schemas[c.id] = Schema(id=c.id, name=c.msgtype, encoding=enc,
                                        data=(c.msgdef.data or '').encode())
            self.channels[c.id] = Channel(
                id=c.id, schema_id=c.id, topic=c.topic,
                message_encoding=c.ext.serialization_format,
                metadata={'offered_qos_profiles': raw_qos.get(c.id) or '',
                          'topic_type_hash': c.digest or ''})
            self._counts[c.id] = int(c.msgcount)
        md = self._r.metadata
        self._summary = Summary(int(md.message_count), int(md.start_time) if md.message_count
                                else 0, int(md.end_time) - 1 if md.message_count else 0,
                                dict(self._counts), dict(self.schemas), dict(self.channels))

    def summary(self):
        return self._summary

    def blocks(self, channel_ids=None):
        conns = [c for c in self._r.connections
                 if channel_ids is None or c.id in channel_ids]
        batch: list = []
        try:
            for c, t, data in self._r.messages(conns):
                batch.append(Message(channel_id=c.id, log_time=t, publish_time=t, data=data,
                                     sequence=0))
                if len(batch) >= 65536:
                    yield messages_block(batch)
                    batch = []
        except Exception as exc:  # noqa: BLE001 -- apsw's errors for a damaged database
            if batch:
                yield messages_block(batch)
            raise BagCorruptError(self.path, 0, f'the database is damaged: {exc}', 0) from None
        if batch:
            yield messages_block(batch)


class BagReader:
    """A bag directory (metadata.yaml of any rosbag2 version, or none), a bare .mcap or .db3."""

    def __init__(self, path):
        self.path = str(path)
        self.metadata: Optional[dict] = None
        self.storage = 'mcap'
        if os.path.isdir(self.path):
            meta = os.path.join(self.path, 'metadata.yaml')
            if os.path.isfile(meta):
                info = _parse_metadata(meta)
                self.metadata = info
                self.storage = info.get('storage_identifier', 'mcap')
                self.files = [os.path.join(self.path, r) for r in info['relative_file_paths']]
                for f in self.files:
                    if not os.path.isfile(f):
                        raise BagError(f'{meta}: file {f} it lists is missing')
            else:
                names = [n for n in os.listdir(self.path) if n.endswith(('.mcap', '.db3'))]
                if any(n.endswith('.db3') for n in names):
                    self.storage = 'sqlite3'
                    names = [n for n in names if n.endswith('.db3')]
                self.files = [os.path.join(self.path, n) for n in sorted(names, key=_file_order)]
            if not self.files:
                raise BagError(f'{self.path}: no .mcap or .db3 files in the bag')
        elif os.path.isfile(self.path):
            self.files = [self.path]
            if self.path.endswith('.db3'):
                self.storage = 'sqlite3'
        else:
            raise FileNotFoundError(f'no bag at {self.path}')
        self._readers: Dict[str, object] = {}
        self._topics: Optional[Dict[str, TopicInfo]] = None
        self.damage: List[BagError] = []
        self.warnings: List[str] = []

    def reader(self, file: str):
        if file not in self._readers:
            if self.storage == 'sqlite3' or file.endswith('.db3'):
                self._readers[file] = _Sqlite3File(file)
            else:
                self._readers[file] = McapReader(file)
        return self._readers[file]

    def file_summaries(self):
        """[(file, Summary or None, error or None)]: every file's summary, or what it holds
        when it has none (read to its end or its damage)."""
        out = []
        for f in self.files:
            try:
                r = self.reader(f)
            except BagError as exc:
                out.append((f, None, exc))
                continue
            s = r.summary()
            if s is not None:
                out.append((f, s, None))
                continue
            counts: Dict[int, int] = {}
            t0 = t1 = None
            err = None
            try:
                for blk in r.blocks():
                    if len(blk):
                        for cid in np.unique(blk.channel).tolist():
                            counts[cid] = counts.get(cid, 0) + \
                                int(np.count_nonzero(blk.channel == cid))
                        lo, hi = int(blk.log_time.min()), int(blk.log_time.max())
                        t0 = lo if t0 is None else min(t0, lo)
                        t1 = hi if t1 is None else max(t1, hi)
            except BagError as exc:
                err = exc
            if err is None:      # complete, but no summary (e.g. written without one)
                pass
            out.append((f, Summary(sum(counts.values()), t0 or 0, t1 or 0, counts,
                                   dict(r.schemas), dict(r.channels)), err))
        return out

    def topics(self) -> Dict[str, TopicInfo]:
        """Topic -> TopicInfo: from metadata.yaml where it lists the topics, else the files."""
        if self._topics is not None:
            return self._topics
        out: Dict[str, TopicInfo] = {}
        if self.metadata is not None and self.metadata.get('topics_with_message_count'):
            for t in self.metadata['topics_with_message_count']:
                md = t['topic_metadata']
                q = md.get('offered_qos_profiles', '')
                q = q if isinstance(q, str) else yaml.safe_dump(q, sort_keys=False).strip()
                typ, kind = _safe_type(md['type'])
                enc = md.get('serialization_format') or 'cdr'
                out[md['name']] = TopicInfo(md['name'], typ, int(t.get('message_count', 0)), q,
                                            str(enc), kind)
            self._topics = out
            return out
        counts: Dict[str, int] = {}
        for f, s, err in self.file_summaries():
            if err is not None:
                self.damage.append(err)
            if s is None:
                continue
            for cid, c in s.channels.items():
                sc = s.schemas.get(c.schema_id)
                typ, kind = _safe_type(sc.name) if sc is not None else ('', 'unknown')
                counts[c.topic] = counts.get(c.topic, 0) + int(
                    s.channel_message_counts.get(cid, 0))
                if c.topic not in out:
                    out[c.topic] = TopicInfo(c.topic, typ, 0,
                                             c.metadata.get('offered_qos_profiles', ''),
                                             c.message_encoding, kind)
        self._topics = {t: TopicInfo(i.name, i.type, counts.get(t, 0), i.qos, i.encoding,
                                     i.kind) for t, i in out.items()}
        return self._topics

    def describe(self) -> str:
        ts = self.topics()
        if not ts:
            return '(no topics)'
        return ', '.join(f'{t.name} [{t.type}] {t.count} messages' for t in ts.values())

    def require(self, topic: str, type_names) -> str:
        """Check ``topic`` is in the bag with one of ``type_names`` as CDR; return its type."""
        if isinstance(type_names, str):
            type_names = [type_names]
        wanted = [normalize_type(t) for t in type_names]
        ts = self.topics()
        if topic not in ts:
            cut = ''
            if self.damage:
                cut = f' (the bag is damaged: {self.damage[0]})'
            raise BagTopicError(f'{self.path}: topic {topic!r} (type {" or ".join(wanted)}) is '
                                f'not in the bag{cut}; it has: {self.describe()}')
        if wanted and ts[topic].type not in wanted:
            raise BagTopicError(f'{self.path}: topic {topic!r} has type {ts[topic].type}, '
                                f'expected {" or ".join(wanted)}; the bag has: '
                                f'{self.describe()}')
        if ts[topic].encoding != 'cdr':
            raise BagTopicError(f'{self.path}: topic {topic!r} is {ts[topic].encoding}-'
                                f'encoded, not cdr: rs-bag reads only CDR channels')
        return ts[topic].type

    def schema_of(self, topic: str):
        """(name, encoding, data) of the topic's recorded schema, or None."""
        for c, schemas in self._channels():
            if c.topic == topic and c.schema_id in schemas:
                sc = schemas[c.schema_id]
                return sc.name, sc.encoding, bytes(sc.data)
        return None

    def _channels(self):
        """(channel, the file's schemas) for every channel record of every readable file,
        from the summary where the file has one, else from what its reader walked."""
        for f in self.files:
            try:
                r = self.reader(f)
                s = r.summary()
            except BagError:
                continue
            chans = s.channels if s is not None else r.channels
            schemas = s.schemas if s is not None else r.schemas
            for c in chans.values():
                yield c, schemas

    def channel_metadata(self, topic: str) -> Optional[Dict[str, str]]:
        """The recorded channel metadata of the topic (offered QoS and type hash), or None."""
        for c, _ in self._channels():
            if c.topic == topic:
                return dict(c.metadata)
        return None

    def blocks(self, topics: Optional[Sequence[str]] = None
               ) -> Iterator[Tuple[Dict[int, str], Dict[int, str], MessageBlock]]:
        """(channel id -> topic, channel id -> type, block) over all files, in order.

        Without ``topics``, only the CDR message topics (service-event, action and non-CDR
        channels are skipped); with ``topics``, those and nothing else.
        """
        for f in self.files:
            r = self.reader(f)
            for blk in r.blocks():
                if len(blk) == 0:
                    continue
                names = {cid: c.topic for cid, c in r.channels.items()}
                types, keep = {}, []
                for cid, c in r.channels.items():
                    sc = r.schemas.get(c.schema_id)
                    typ, kind = _safe_type(sc.name) if sc is not None else ('', 'unknown')
                    types[cid] = typ
                    if topics is not None:
                        if c.topic in topics:
                            keep.append(cid)
                    elif kind == 'msg' and c.message_encoding == 'cdr':
                        keep.append(cid)
                present = np.unique(blk.channel).tolist()
                if not set(present) <= set(keep):
                    blk = blk.select(np.isin(blk.channel, keep))
                    if len(blk) == 0:
                        continue
                yield names, types, blk

    def _schema_texts(self) -> Dict[str, bytes]:
        """Type -> the bag's definition; a definition that is not UTF-8 (damaged) is left
        out, with a warning, so the installed one decodes the type if there is one."""
        out = {}
        for f, r in self._readers.items():
            for sc in r.schemas.values():
                t, _ = _safe_type(sc.name)
                try:
                    bytes(sc.data).decode('utf-8')
                except UnicodeDecodeError as exc:
                    w = (f'{f}: the schema of {t} is not valid UTF-8 (byte {exc.start} of its '
                         f'definition): using the installed definition')
                    if w not in self.warnings:
                        self.warnings.append(w)
                    continue
                out.setdefault(t, sc.data)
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
