"""MCAP files through the `mcap` library, with numpy only where a benchmark shows it matters.

The library does the container: :class:`mcap.stream_reader.StreamReader` walks every file
(summary or not; unknown opcodes skipped as the spec says; data-section and chunk CRCs
checked), its record classes parse every record, :func:`mcap.stream_reader.
get_chunk_data_stream` decompresses chunks, and :class:`mcap.writer.Writer` writes the header,
schemas, channels, metadata, statistics, indexes, summary and footer. Two fast paths remain,
both measured against the library's per-message calls in ``bench/bench_replay.py`` (about 3 µs
of Python per message each way, which would cap a replay at ~150k msg/s):

* reading: a chunk's messages come from the chunk's own MessageIndex records (the library's
  records, taken as raw bytes so that 10^4 offsets are one ``np.frombuffer``), checked to tile
  the decompressed chunk; a chunk without a usable index is walked by the library
  (:func:`mcap.stream_reader.breakup_chunk`). One reader: there is no second parser of the file.
* writing: the message records of a chunk are laid out as arrays and handed to the library's
  ``Chunk`` / ``MessageIndex`` / ``ChunkIndex`` records (:class:`McapWriter`).

Hand-written MCAP byte handling: ~480 code lines before the library took over (a record
parser and walker, a summary/footer writer), ~100 now (the message-record layout of a chunk
both ways, MessageIndex bytes, the head of a cut chunk, zstd block ends).

Damage: reading stops at the first record that is cut short or malformed, after yielding every
complete message before it -- including the complete messages at the front of a chunk the
file cuts (the writer ends a zstd block every 16 KiB so that a cut loses little). The error
(:class:`BagTruncatedError` / :class:`BagCorruptError`) names the file and the byte offset.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from dataclasses import dataclass
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
                          Schema, Statistics)
from mcap.stream_reader import (breakup_chunk, CRCValidationError, get_chunk_data_stream,
                                StreamReader)
from mcap.writer import CompressionType, IndexType, Writer

from rs_estimator.errors import RsEstimatorError

MAGIC = b'\x89MCAP0\r\n'

# A Message record: opcode u8, length u64, channel_id u16, sequence u32, log_time u64,
# publish_time u64, then the payload.
MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
_MSG_HEAD_DTYPE = np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'),
                            ('sequence', '<u4'), ('log_time', '<u8'), ('publish_time', '<u8')])
assert _MSG_HEAD_DTYPE.itemsize == MESSAGE_HEAD

__all__ = ['BagError', 'BagTruncatedError', 'BagCorruptError', 'Channel', 'McapReader',
           'McapWriter', 'MessageBlock', 'Schema', 'Summary']


class BagError(RsEstimatorError):
    """A bag cannot be read as asked; the message says why and what the bag holds."""


class BagTruncatedError(BagError):
    """The file ends inside a record: every complete message before ``offset`` was yielded."""

    def __init__(self, path: str, offset: int, detail: str, messages_read: int):
        self.path = path
        self.offset = offset
        self.messages_read = messages_read
        super().__init__(f'{path}: truncated at byte {offset} ({detail}); '
                         f'{messages_read} complete messages before it were read')


class BagCorruptError(BagError):
    """Bytes at ``offset`` are not valid MCAP (bad CRC, length or opcode)."""

    def __init__(self, path: str, offset: int, detail: str, messages_read: int):
        self.path = path
        self.offset = offset
        self.messages_read = messages_read
        super().__init__(f'{path}: corrupt data at byte {offset} ({detail}); '
                         f'{messages_read} messages before it were read')


# ----------------------------------------------------------------------------- writing

FLUSH_EVERY = 16384
_COMPRESSION = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                '': CompressionType.NONE}


def _compress(data: bytes, compression: str) -> bytes:
    if compression == 'zstd':
        import zstandard
        # A block ends every FLUSH_EVERY input bytes, so a chunk cut short still decompresses
        # up to its last complete block: a cut loses at most ~16 KiB of messages, not the chunk.
        # Level -3 pays for the block ends: on a replay's output chunks 525 MB/s and a ratio
        # of 8.0, against 342 MB/s and 8.1 at level 1 (and 419 MB/s, 8.5 for level 1 in one
        # shot, the library's way).
        c = zstandard.ZstdCompressor(level=-3).compressobj(size=len(data))
        parts = []
        mv = memoryview(data)
        for a in range(0, len(data), FLUSH_EVERY):
            parts.append(c.compress(mv[a:a + FLUSH_EVERY]))
            parts.append(c.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK))
        parts.append(c.flush())
        return b''.join(parts)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.compress(data)
    return data


class _LibraryWriter(Writer):
    """The library's Writer plus one call: a chunk whose message records are already laid out.

    Everything else -- header, schemas, channels, metadata, DataEnd, summary, statistics,
    chunk indexes, summary offsets, footer -- is the library's code. The attributes used are
    mcap 1.6.0's (pinned in requirements.txt); test_bag_io reads every file back with the
    library's own readers.
    """

    def add_chunk(self, records: bytes, t0: int, t1: int, compression: str,
                  index: Dict[int, np.ndarray], counts: Dict[int, int]):
        builder = self._Writer__chunk_builder
        if builder.num_messages:
            self._Writer__finalize_chunk()
        # Schemas and channels registered since the last chunk wait in the library's chunk
        # builder; they are written ahead of this chunk, outside it, so that a chunk cut
        # short or damaged never takes the channel definitions with it.
        head = builder.end()
        builder.reset()
        rb = self._Writer__record_builder
        stream = self._Writer__stream
        if head:
            rb.write(head)
        data = records
        comp = _compress(data, compression)
        chunk = Chunk(compression=compression, data=comp, message_start_time=t0,
                      message_end_time=t1, uncompressed_crc=zlib.crc32(data),
                      uncompressed_size=len(data))
        self._Writer__flush()
        start = stream.tell()
        chunk.write(rb)
        ci = ChunkIndex(message_start_time=t0, message_end_time=t1, chunk_start_offset=start,
                        chunk_length=rb.count, message_index_offsets={},
                        message_index_length=0, compression=compression,
                        compressed_size=len(comp), uncompressed_size=len(data))
        self._Writer__flush()
        index_start = stream.tell()
        for cid, pairs in index.items():
            ci.message_index_offsets[cid] = index_start + rb.count
            body = np.ascontiguousarray(pairs, dtype='<u8').tobytes()
            rb.start_record(Opcode.MESSAGE_INDEX)
            rb.write2(cid)
            rb.write4(len(body))
            rb.write(body)
            rb.finish_record()
        ci.message_index_length = rb.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(ci)
        st = self._Writer__statistics
        first = st.message_count == 0
        n = sum(counts.values())
        st.message_start_time = t0 if first else min(st.message_start_time, t0)
        st.message_end_time = t1 if first else max(st.message_end_time, t1)
        st.message_count += n
        st.chunk_count += 1
        for cid, k in counts.items():
            st.channel_message_counts[cid] += k


class McapWriter:
    """Write an MCAP file (profile ros2 by default) from single messages or array blocks.

    Messages are buffered; :meth:`flush` sorts everything pending by log time (stable, so
    ties keep the order they were added in) and writes it as chunks of about ``chunk_size``
    uncompressed bytes; :meth:`close` has the library write the summary and footer. The
    output depends only on the calls made, never on the clock.
    """

    def __init__(self, path, profile: str = 'ros2', library: str = 'rs_estimator',
                 compression: str = 'zstd', chunk_size: int = 1 << 20,
                 auto_flush: Optional[int] = None):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")
        self._auto_flush = int(chunk_size if auto_flush is None else auto_flush)
        self.path = str(path)
        self._f = open(self.path, 'wb')
        self._w = _LibraryWriter(self._f, chunk_size=chunk_size,
                                 compression=_COMPRESSION[compression],
                                 index_types=IndexType.ALL)
        self._w.start(profile, library)
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self._pending: List[Tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._single: Dict[Tuple[int, int], list] = {}
        self._pending_bytes = 0
        self._added = 0
        self.message_count = 0
        self.channel_counts: Dict[int, int] = {}
        self.start_time: Optional[int] = None
        self.end_time: Optional[int] = None
        self._seq: Dict[int, int] = {}
        self._metadata: List[Tuple[str, Dict[str, str]]] = []
        self._closed = False

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._w.register_schema(name, encoding, bytes(data))
        self.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(data))
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = 'cdr',
                    metadata: Optional[Dict[str, str]] = None) -> int:
        md = dict(metadata or {})
        cid = self._w.register_channel(topic, message_encoding, schema_id, md)
        self.channels[cid] = Channel(id=cid, schema_id=schema_id, topic=topic,
                                     message_encoding=message_encoding, metadata=md)
        self.channel_counts[cid] = 0
        self._seq[cid] = 0
        return cid

    def write(self, channel_id: int, log_time: int, data: bytes,
              publish_time: Optional[int] = None):
        """Buffer one message; everything pending is flushed once ``auto_flush`` bytes are."""
        if channel_id not in self.channels:
            raise ValueError(f'unknown channel id {channel_id}')
        self._single.setdefault((channel_id, len(data)), []).append(
            (int(log_time), int(log_time if publish_time is None else publish_time),
             self._added, bytes(data)))
        self._added += 1
        self._pending_bytes += MESSAGE_HEAD + len(data)
        if self._pending_bytes >= self._auto_flush:
            self.flush()

    def write_block(self, channel_id: int, log_time, payload: np.ndarray,
                    publish_time=None):
        """Buffer n messages of one channel: payload (n, L) uint8, log_time (n,) ns.

        Nothing is written until :meth:`flush`, so a caller adds the blocks of every channel
        for a time window and then flushes, and the chunks come out in log-time order.
        """
        payload = np.ascontiguousarray(payload, dtype=np.uint8)
        log_time = np.asarray(log_time, dtype=np.uint64).reshape(-1)
        if payload.ndim != 2 or payload.shape[0] != log_time.shape[0]:
            raise ValueError(f'payload must be (n, L) with n = len(log_time) = '
                             f'{log_time.shape[0]}, got shape {payload.shape}')
        pub = log_time if publish_time is None else \
            np.asarray(publish_time, dtype=np.uint64).reshape(-1)
        if channel_id not in self.channels:
            raise ValueError(f'unknown channel id {channel_id}')
        n = log_time.shape[0]
        added = np.arange(self._added, self._added + n, dtype=np.int64)
        self._added += n
        self._pending.append((channel_id, log_time, pub, added, payload))
        self._pending_bytes += n * (MESSAGE_HEAD + payload.shape[1])

    def _blocks(self):
        for (cid, L), items in self._single.items():
            lt = np.array([g[0] for g in items], dtype=np.uint64)
            pt = np.array([g[1] for g in items], dtype=np.uint64)
            added = np.array([g[2] for g in items], dtype=np.int64)
            pay = np.frombuffer(b''.join(g[3] for g in items), dtype=np.uint8)
            yield cid, lt, pt, added, pay.reshape(len(items), L)
        yield from self._pending

    def flush(self):
        """Write everything pending as chunks, ordered by log time, ties in call order."""
        blocks = list(self._blocks())
        self._pending = []
        self._single = {}
        self._pending_bytes = 0
        if not blocks:
            return
        cids = np.concatenate([np.full(b[1].shape[0], b[0], dtype=np.uint16) for b in blocks])
        lts = np.concatenate([b[1] for b in blocks])
        pts = np.concatenate([b[2] for b in blocks])
        added = np.concatenate([b[3] for b in blocks])
        blk = np.concatenate([np.full(b[1].shape[0], i, dtype=np.int32)
                              for i, b in enumerate(blocks)])
        row = np.concatenate([np.arange(b[1].shape[0]) for b in blocks])
        plen = np.concatenate([np.full(b[1].shape[0], b[4].shape[1], dtype=np.int64)
                               for b in blocks])
        order = np.lexsort((added, lts))
        ends = np.cumsum(MESSAGE_HEAD + plen[order])
        start = 0
        n = order.shape[0]
        while start < n:
            base = ends[start - 1] if start else 0
            stop = int(np.searchsorted(ends, base + self._chunk_size, side='left')) + 1
            stop = min(max(stop, start + 1), n)
            self._write_chunk(order[start:stop], cids, lts, pts, blk, row, plen, blocks)
            start = stop

    def _write_chunk(self, idx, cids, lts, pts, blk, row, plen, blocks):
        m = idx.shape[0]
        c = cids[idx]
        lengths = MESSAGE_HEAD + plen[idx]
        offsets = np.zeros(m, dtype=np.int64)
        np.cumsum(lengths[:-1], out=offsets[1:])
        total = int(offsets[-1] + lengths[-1])
        by_channel = [(cid, np.flatnonzero(c == cid)) for cid in _values(c)]
        seqs = np.empty(m, dtype=np.uint32)
        for cid, sel in by_channel:
            s0 = self._seq[cid]
            seqs[sel] = np.arange(s0, s0 + sel.shape[0], dtype=np.uint64).astype(np.uint32)
            self._seq[cid] = s0 + sel.shape[0]
        # Each block's records are written straight into the chunk through a strided view
        # when they are evenly spaced (a topic alone, or topics at the same stamps
        # interleaved): heads as the fields of a structured view, payloads as one 2-D copy.
        # Unevenly spaced ones are built as rows and scattered.
        bsel = blk[idx]
        out = np.empty(total, dtype=np.uint8)
        for b in _values(bsel):
            sel = np.flatnonzero(bsel == b)
            rows = row[idx[sel]]
            src = blocks[b][4]
            pay = src[int(rows[0]):int(rows[-1]) + 1] \
                if rows[-1] - rows[0] + 1 == rows.shape[0] else src[rows]
            k, width = sel.shape[0], MESSAGE_HEAD + pay.shape[1]
            dest = offsets[sel]
            step = int(dest[1] - dest[0]) if k > 1 else width
            even = k == 1 or (step >= width and np.all(np.diff(dest) == step))
            rec = np.lib.stride_tricks.as_strided(
                out[int(dest[0]):], shape=(k, width), strides=(step, 1), writeable=True) \
                if even else np.empty((k, width), dtype=np.uint8)
            head = rec.view(_head_view(width))[:, 0]
            head['op'] = Opcode.MESSAGE
            head['length'] = width - 9
            head['channel'] = int(blocks[b][0])
            head['sequence'] = seqs[sel]
            head['log_time'] = lts[idx[sel]]
            head['publish_time'] = pts[idx[sel]]
            rec[:, MESSAGE_HEAD:] = pay
            if not even:
                out[dest[:, None] + np.arange(width)] = rec
        t0 = int(lts[idx].min())
        t1 = int(lts[idx].max())
        index, counts = {}, {}
        for cid, sel in by_channel:
            pairs = np.empty((sel.shape[0], 2), dtype='<u8')
            pairs[:, 0] = lts[idx[sel]]
            pairs[:, 1] = offsets[sel]
            index[cid] = pairs
            counts[cid] = int(sel.shape[0])
            self.channel_counts[cid] += counts[cid]
        self._w.add_chunk(memoryview(out), t0, t1, self._compression, index, counts)
        self.message_count += m
        self.start_time = t0 if self.start_time is None else min(self.start_time, t0)
        self.end_time = t1 if self.end_time is None else max(self.end_time, t1)

    def add_metadata(self, name: str, data: Dict[str, str]):
        """A Metadata record (written at close, before DataEnd, and indexed in the summary)."""
        self._metadata.append((name, dict(data)))

    def close(self):
        if self._closed:
            return
        self.flush()
        for name, data in self._metadata:
            self._w.add_metadata(name, data)
        self._w.finish()
        self._f.close()
        self._closed = True

    def abort(self):
        """Close the file as is (no summary): what a crash would leave."""
        if not self._closed:
            self._f.close()
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()


# ----------------------------------------------------------------------------- reading

@dataclass
class MessageBlock:
    """Messages of one chunk (or a run of loose records) in log-time order.

    ``buf`` holds the decompressed chunk; message i is ``buf[offset[i]:offset[i] + length[i]]``.
    """

    channel: np.ndarray
    log_time: np.ndarray
    publish_time: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    buf: np.ndarray

    def __len__(self):
        return int(self.channel.shape[0])

    def select(self, mask) -> 'MessageBlock':
        return MessageBlock(self.channel[mask], self.log_time[mask], self.publish_time[mask],
                            self.offset[mask], self.length[mask], self.buf)

    def payload(self, i: int) -> bytes:
        o = int(self.offset[i])
        return self.buf[o:o + int(self.length[i])].tobytes()

    def payloads(self) -> List[bytes]:
        raw = self.buf.tobytes() if not isinstance(self.buf, bytes) else self.buf
        return [raw[o:o + L] for o, L in zip(self.offset.tolist(), self.length.tolist())]

    def gather(self, idx=None) -> np.ndarray:
        """Payloads of equal length L as an (n, L) uint8 array (one fancy index)."""
        off = self.offset if idx is None else self.offset[idx]
        ln = self.length if idx is None else self.length[idx]
        if off.shape[0] == 0:
            return np.empty((0, 0), dtype=np.uint8)
        L = int(ln[0])
        if np.any(ln != L):
            raise ValueError('payloads differ in length; gather them per length group')
        return self.buf[off[:, None] + np.arange(L)]


def _values(a: np.ndarray) -> List[int]:
    """The distinct values of an array of small non-negative ints (ids), ascending: one
    bincount, where np.unique sorts or hashes."""
    return np.flatnonzero(np.bincount(a)).tolist() if a.shape[0] else []


_HEAD_VIEWS: Dict[int, np.dtype] = {}


def _head_view(width: int) -> np.dtype:
    """A Message record's head fields as a structured dtype of ``width`` bytes (the record),
    so a (k, width) byte array of records views as k records."""
    if width not in _HEAD_VIEWS:
        _HEAD_VIEWS[width] = np.dtype({
            'names': list(_MSG_HEAD_DTYPE.names),
            'formats': [_MSG_HEAD_DTYPE.fields[n][0] for n in _MSG_HEAD_DTYPE.names],
            'offsets': [_MSG_HEAD_DTYPE.fields[n][1] for n in _MSG_HEAD_DTYPE.names],
            'itemsize': width})
    return _HEAD_VIEWS[width]


def messages_block(msgs: List[Message]) -> MessageBlock:
    """A block from the library's Message records (payloads concatenated into one buffer)."""
    lengths = np.array([len(m.data) for m in msgs], dtype=np.int64)
    offsets = np.zeros(len(msgs), dtype=np.int64)
    np.cumsum(lengths[:-1], out=offsets[1:])
    buf = np.frombuffer(b''.join(m.data for m in msgs), dtype=np.uint8)
    return MessageBlock(np.array([m.channel_id for m in msgs], dtype=np.uint16),
                        np.array([m.log_time for m in msgs], dtype=np.int64),
                        np.array([m.publish_time for m in msgs], dtype=np.int64),
                        offsets, lengths, buf)


class _Short(Exception):
    """Internal: the file ends inside a read of ``need`` bytes at ``pos``."""

    def __init__(self, pos: int, need: int):
        self.pos = pos
        self.need = need


class _Exact:
    """A read-only view of the mapped file whose reads are all or nothing: the library's
    ReadDataStream would otherwise hand a short payload to a record at a cut."""

    def __init__(self, data):
        self._d = data
        self.pos = 0

    def read(self, n=-1):
        if n is None or n < 0:
            n = len(self._d) - self.pos
        if self.pos + n > len(self._d):
            raise _Short(self.pos, n)
        out = self._d[self.pos:self.pos + n]
        self.pos += n
        return out


class _RawIndex:
    """A MessageIndex record kept as bytes (channel u16, length u32, (time, offset) u64 pairs)."""

    __slots__ = ('body',)

    def __init__(self, body: bytes):
        self.body = body


class _Records(StreamReader):
    """The library's stream reader, remembering where each record starts, keeping
    MessageIndex records as bytes, and parsing each record from exactly its own bytes (so a
    malformed record is reported where it is, and cannot throw the walk off)."""

    _PARSE = {Opcode.CHANNEL: Channel, Opcode.SCHEMA: Schema, Opcode.HEADER: Header,
              Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer, Opcode.STATISTICS: Statistics}

    def __init__(self, raw: _Exact):
        super().__init__(raw, emit_chunks=True, validate_crcs=True, record_size_limit=None)
        self._raw = raw
        self.record_start = 8
        self.record_op = None
        self.inside = False     # in a record's body (not its 9-byte head)

    def _read_record(self, opcode: int, length: int):
        self.record_start = self._raw.pos - 9
        self.record_op = opcode
        self.inside = True
        rec = self._one(opcode, length)
        self.inside = False
        return rec

    def _one(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Malformed('message record shorter than its 22-byte header')
            return Message.read(self._stream, length)
        if opcode == Opcode.CHUNK:
            return Chunk.read(self._stream)
        body = self._stream.read(length)
        if opcode == Opcode.MESSAGE_INDEX:
            return _RawIndex(body)
        cls = self._PARSE.get(opcode)
        if cls is None:
            return None     # unknown, or not needed here (indexes, attachments): skipped
        return _parse(cls, body)


class _Malformed(Exception):
    pass


def _parse(cls, body: bytes):
    s = ReadDataStream(io.BytesIO(body))
    try:
        rec = cls.read(s)
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
        raise _Malformed(f'{cls.__name__} record does not parse: {exc}') from None
    if s.count != len(body) and cls not in (Footer, DataEnd, Statistics, Header):
        raise _Malformed(f'{cls.__name__} record is {len(body)} bytes, its fields '
                         f'{s.count}')
    return rec


@dataclass
class Summary:
    """What the summary section says (only present in a complete file)."""

    message_count: int
    start_time: int
    end_time: int
    channel_message_counts: Dict[int, int]
    schemas: Dict[int, Schema]
    channels: Dict[int, Channel]


class McapReader:
    """Read one MCAP file; see the module docstring."""

    def __init__(self, path):
        self.path = str(path)
        with open(self.path, 'rb') as f:
            # Mapped, not read: a bag of many GB costs address space, not memory.
            size = os.fstat(f.fileno()).st_size
            self._data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b''
        self.size = size
        self.profile: Optional[str] = None
        self.library: Optional[str] = None
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self._summary: Optional[Summary] = None
        self._summary_read = False
        d = self._data
        if d[:len(MAGIC)] != MAGIC:
            if len(d) < len(MAGIC) and MAGIC.startswith(bytes(d)):
                raise BagTruncatedError(self.path, len(d), 'file shorter than the MCAP magic', 0)
            raise BagCorruptError(self.path, 0, 'not an MCAP file (bad magic)', 0)
        try:
            rec = next(_Records(_Exact(d)).records)
            if isinstance(rec, Header):
                self.profile, self.library = rec.profile, rec.library
        except (_Short, _Malformed, McapError, struct.error, StopIteration):
            pass

    def summary(self) -> Optional[Summary]:
        """The summary section of a complete file (fast counts), or None if it is missing
        or does not parse."""
        if self._summary_read:
            return self._summary
        self._summary_read = True
        from mcap.reader import make_reader
        try:
            with open(self.path, 'rb') as f:
                s = make_reader(f).get_summary()
        except Exception:  # noqa: BLE001 -- any damage means: no usable summary
            return None
        if s is None or s.statistics is None:
            return None
        st = s.statistics
        self._summary = Summary(st.message_count, st.message_start_time, st.message_end_time,
                                dict(st.channel_message_counts), dict(s.schemas),
                                dict(s.channels))
        return self._summary

    def blocks(self, channel_ids=None) -> Iterator[MessageBlock]:
        """Yield every message as MessageBlocks, in file order of chunks, log-time order inside.

        ``channel_ids``: a set to keep (None keeps all). Raises BagTruncatedError /
        BagCorruptError after the last good message.
        """
        raw = _Exact(self._data)
        reader = _Records(raw)
        state = {'count': 0}
        loose: List[Message] = []
        chunk: Optional[Tuple[Chunk, int]] = None
        indexes: List[bytes] = []

        def emit(blk):
            blk = _finish_block(blk, channel_ids)
            state['count'] += len(blk)
            return blk

        def pending():
            nonlocal loose, chunk, indexes
            out = []
            if loose:
                out.append(emit(messages_block(loose)))
                loose = []
            if chunk is not None:
                c, start = chunk
                chunk = None
                out.append(emit(self._chunk(c, start, indexes, state['count'])))
                indexes = []
            return out

        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                yield from pending()
                return
            except _Short as exc:
                yield from pending()
                if reader.inside and reader.record_op == Opcode.CHUNK:
                    for b in self._partial_chunk(reader.record_start):
                        yield emit(b)
                raise BagTruncatedError(self.path, self.size, self._cut_detail(
                    reader, exc, state.get('data_end', False)), state['count']) from None
            except (_Malformed, McapError, struct.error, ValueError) as exc:
                yield from pending()
                raise BagCorruptError(self.path, reader.record_start,
                                      self._bad_detail(reader, exc), state['count']) from None
            if isinstance(rec, _RawIndex):
                indexes.append(rec.body)
                continue
            if not isinstance(rec, Message) or chunk is not None or len(loose) >= 65536:
                yield from pending()
            if isinstance(rec, Message):
                loose.append(rec)
            elif isinstance(rec, Chunk):
                chunk = (rec, reader.record_start)
            elif isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Header):
                self.profile, self.library = rec.profile, rec.library
            elif isinstance(rec, DataEnd):
                state['data_end'] = True

    def _cut_detail(self, reader, exc: _Short, data_end: bool) -> str:
        if data_end:
            return 'the summary or footer after the data is cut short (every message was read)'
        if exc.pos == self.size and exc.need == 1:
            return 'the file ends without a DataEnd record and footer'
        if not reader.inside:
            return f'the record header at byte {exc.pos} is cut short'
        try:
            name = Opcode(reader.record_op).name.lower()
        except ValueError:
            name = f'opcode 0x{reader.record_op:02x}'
        return (f'the {name} record at byte {reader.record_start} runs past the end of the '
                f'file (a cut file, or a damaged length)')

    @staticmethod
    def _bad_detail(reader, exc) -> str:
        if isinstance(exc, CRCValidationError):
            return f'{type(exc.record).__name__.lower()} CRC mismatch'
        try:
            name = Opcode(reader.record_op).name.lower()
        except (ValueError, TypeError):
            name = f'opcode {reader.record_op}'
        return f'{name} record is malformed: {exc}'

    def _chunk(self, c: Chunk, start: int, indexes: List[bytes], count: int) -> MessageBlock:
        try:
            stream, _ = get_chunk_data_stream(c, validate_crc=True)
        except CRCValidationError:
            raise BagCorruptError(self.path, start, 'chunk CRC mismatch', count) from None
        except Exception as exc:  # noqa: BLE001 -- zstd/lz4 raise their own error types
            raise BagCorruptError(self.path, start, f'chunk does not decompress '
                                  f'({c.compression!r}): {exc}', count) from None
        data = stream._stream.getvalue()
        if len(data) != c.uncompressed_size:
            raise BagCorruptError(self.path, start, f'chunk decompresses to {len(data)} '
                                  f'bytes, its header says {c.uncompressed_size}', count)
        fast = _indexed(data, indexes) if indexes else None
        try:
            if fast is not None:
                first, blk = fast
                if first:     # schemas and channels ahead of the indexed messages
                    self._take(_records_of(data[:first]))
                return blk
            return self._take(_records_of(data))
        except (McapError, struct.error, ValueError) as exc:
            raise BagCorruptError(self.path, start, f'chunk records are malformed: {exc}',
                                  count) from None

    def _take(self, recs) -> MessageBlock:
        msgs = []
        for r in recs:
            if isinstance(r, Message):
                msgs.append(r)
            elif isinstance(r, Schema):
                self.schemas[r.id] = r
            elif isinstance(r, Channel):
                self.channels[r.id] = r
        return messages_block(msgs)

    def _partial_chunk(self, start: int) -> Iterator[MessageBlock]:
        """The complete records at the front of a chunk the file cuts short."""
        d = self._data
        try:
            p = start + 9 + 28
            usize = struct.unpack_from('<Q', d, start + 9 + 16)[0]
            n = struct.unpack_from('<I', d, p)[0]
            comp = bytes(d[p + 4:p + 4 + n]).decode()
            r0 = p + 4 + n + 8
            if r0 > len(d):
                return
            raw = bytes(d[r0:])
            if comp == 'zstd':
                import zstandard
                raw = zstandard.ZstdDecompressor().decompressobj().decompress(raw)
            elif comp == 'lz4':
                import lz4.frame
                raw = lz4.frame.LZ4FrameDecompressor().decompress(raw)
            elif comp != '':
                return
        except Exception:  # noqa: BLE001 -- a damaged head or tail: nothing to trust
            return
        raw = raw[:usize]
        end = 0
        while end + 9 <= len(raw):       # the prefix of complete records
            m = struct.unpack_from('<Q', raw, end + 1)[0]
            if end + 9 + m > len(raw):
                break
            end += 9 + m
        try:
            recs = _records_of(raw[:end])
        except (McapError, struct.error, ValueError):
            return
        blk = self._take(recs)
        if len(blk):
            yield blk


def _records_of(data: bytes) -> list:
    """The records of uncompressed chunk bytes, parsed by the library."""
    return breakup_chunk(Chunk(compression='', data=data, message_start_time=0,
                               message_end_time=0, uncompressed_crc=0,
                               uncompressed_size=len(data)))


def _finish_block(blk: MessageBlock, channel_ids) -> MessageBlock:
    lt = blk.log_time
    if lt.shape[0] > 1 and np.any(lt[1:] < lt[:-1]):   # writers mostly log in time order
        blk = blk.select(np.lexsort((blk.offset, lt)))
    if channel_ids is not None:
        blk = blk.select(np.isin(blk.channel, np.fromiter(channel_ids, dtype=np.int64)))
    return blk


def _indexed(raw: bytes, indexes: List[bytes]) -> Optional[Tuple[int, MessageBlock]]:
    """(where the first message starts, the chunk's messages) from its MessageIndex records,
    if the indexed messages tile the chunk from the first one to the end (anything before it
    -- schemas, channels -- is the library's to parse); None sends the chunk to the library's
    walk."""
    offs, chans = [], []
    for body in indexes:
        if len(body) < 6:
            return None
        cid, m = struct.unpack_from('<HI', body, 0)
        if 6 + m != len(body) or m % 16:
            return None
        pairs = np.frombuffer(body, dtype='<u8', count=m // 8, offset=6).reshape(-1, 2)
        offs.append(pairs[:, 1].astype(np.int64))
        chans.append(np.full(pairs.shape[0], cid, dtype=np.int64))
    off = np.concatenate(offs)
    chan = np.concatenate(chans)
    if off.shape[0] > 1 and np.any(off[1:] < off[:-1]):
        order = np.argsort(off, kind='stable')
        off, chan = off[order], chan[order]
    n = len(raw)
    if off.shape[0] == 0 or off[0] < 0 or off[-1] + MESSAGE_HEAD > n:
        return None
    if off.shape[0] > 1 and np.any(np.diff(off) < MESSAGE_HEAD):
        return None
    buf = np.frombuffer(raw, dtype=np.uint8)
    # The heads, read through a view of a head at every byte offset: one gather of 31-byte
    # items instead of an index array of 31 entries per message.
    heads = np.ndarray(shape=(n - MESSAGE_HEAD + 1,), dtype=_MSG_HEAD_DTYPE, buffer=raw,
                       strides=(1,))
    head = heads[off]
    if np.any(head['op'] != Opcode.MESSAGE) or np.any(head['channel'] != chan) or \
            np.any(head['length'] < 22):
        return None
    ends = off + 9 + head['length'].astype(np.int64)
    # Tiling: each message ends where the next begins and the last ends the chunk, so there
    # is no byte the index does not account for.
    if ends[-1] != n or (off.shape[0] > 1 and np.any(ends[:-1] != off[1:])):
        return None
    return int(off[0]), MessageBlock(
        head['channel'].astype(np.uint16), head['log_time'].astype(np.int64),
        head['publish_time'].astype(np.int64), off + MESSAGE_HEAD,
        head['length'].astype(np.int64) - 22, buf)
