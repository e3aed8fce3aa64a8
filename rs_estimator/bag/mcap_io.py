"""MCAP files, written and read in array blocks rather than one Python call per message.

The `mcap` package spends about 3 µs of Python per message each way, which alone would cap a
replay at ~150k msg/s. Here a chunk's records are built and parsed with numpy: the writer
lays out many fixed-size messages of a channel at once, and the reader takes the per-chunk
MessageIndex records (which follow every chunk in the data section, so they survive a lost
summary) as arrays of offsets and gathers the payloads with one fancy index.

Damage handling: the reader never trusts the summary. It walks the data section record by
record from the start, checks every length against the bytes that are there, every chunk
against its CRC, and proves that the indexed messages and the other records tile each chunk.
A record cut short at the end of the file ends the walk with :class:`BagTruncatedError` after
every complete message before the cut (including those at the front of a cut chunk) has been
yielded; bytes that fail a CRC or make no sense raise :class:`BagCorruptError`. Both carry
the byte offset.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np

MAGIC = b'\x89MCAP0\r\n'

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_STATISTICS = 0x0B
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

# A Message record: opcode u8, length u64, channel_id u16, sequence u32, log_time u64,
# publish_time u64, then the payload.
MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
_MSG_HEAD_DTYPE = np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'),
                            ('sequence', '<u4'), ('log_time', '<u8'), ('publish_time', '<u8')])
assert _MSG_HEAD_DTYPE.itemsize == MESSAGE_HEAD


class BagError(Exception):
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


# ----------------------------------------------------------------------------- encoding

def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack('<I', len(b)) + b


def _map_str(m: Dict[str, str]) -> bytes:
    body = b''.join(_str(k) + _str(v) for k, v in sorted(m.items()))
    return struct.pack('<I', len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack('<BQ', op, len(body)) + body


@dataclass(frozen=True)
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: Dict[str, str] = field(default_factory=dict)


FLUSH_EVERY = 16384


def _compress(data: bytes, compression: str) -> bytes:
    if compression == 'zstd':
        import zstandard
        # A block ends every FLUSH_EVERY input bytes, so a chunk cut short still decompresses
        # up to its last complete block: a cut loses at most ~16 KiB of messages, not the chunk.
        c = zstandard.ZstdCompressor(level=1).compressobj(size=len(data))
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
    if compression == '':
        return data
    raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")


class McapWriter:
    """Write an MCAP file (profile ros2 by default) from single messages or array blocks.

    Messages are buffered; :meth:`flush` sorts everything pending by log time (stable, so
    ties keep the order they were added in) and writes it as chunks of about ``chunk_size``
    uncompressed bytes, each followed by its MessageIndex records; :meth:`close` writes the
    summary (schemas, channels, statistics, chunk indexes, summary offsets) and the footer.
    The output depends only on the calls made, never on the clock, so equal inputs give
    byte-equal files.
    """

    def __init__(self, path, profile: str = 'ros2', library: str = 'rs_estimator',
                 compression: str = 'zstd', chunk_size: int = 1 << 20,
                 auto_flush: Optional[int] = None):
        _compress(b'', compression)
        self._auto_flush = int(chunk_size if auto_flush is None else auto_flush)
        self.path = str(path)
        self._f = open(self.path, 'wb')
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._crc = 0
        self._pos = 0
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self._pending: List[Tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._single: Dict[Tuple[int, int], list] = {}
        self._pending_bytes = 0
        self._added = 0
        self._chunk_indexes: List[bytes] = []
        self.message_count = 0
        self.channel_counts: Dict[int, int] = {}
        self.start_time: Optional[int] = None
        self.end_time: Optional[int] = None
        self._seq: Dict[int, int] = {}
        self._metadata: List[Tuple[str, Dict[str, str]]] = []
        self._closed = False
        self._emit(MAGIC)
        self._emit(_record(OP_HEADER, _str(profile) + _str(library)))

    def _emit(self, data: bytes, crc: bool = True):
        self._f.write(data)
        if crc:
            self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        s = Schema(sid, name, encoding, bytes(data))
        self.schemas[sid] = s
        self._emit(self._schema_record(s))
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = 'cdr',
                    metadata: Optional[Dict[str, str]] = None) -> int:
        cid = len(self.channels) + 1
        c = Channel(cid, schema_id, topic, message_encoding, dict(metadata or {}))
        self.channels[cid] = c
        self.channel_counts[cid] = 0
        self._seq[cid] = 0
        self._emit(self._channel_record(c))
        return cid

    @staticmethod
    def _schema_record(s: Schema) -> bytes:
        return _record(OP_SCHEMA, struct.pack('<H', s.id) + _str(s.name) + _str(s.encoding)
                       + struct.pack('<I', len(s.data)) + s.data)

    @staticmethod
    def _channel_record(c: Channel) -> bytes:
        return _record(OP_CHANNEL, struct.pack('<HH', c.id, c.schema_id) + _str(c.topic)
                       + _str(c.message_encoding) + _map_str(c.metadata))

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
        seqs = np.empty(m, dtype=np.uint32)
        for cid in np.unique(c):
            sel = np.nonzero(c == cid)[0]
            s0 = self._seq[int(cid)]
            seqs[sel] = np.arange(s0, s0 + sel.shape[0], dtype=np.uint64).astype(np.uint32)
            self._seq[int(cid)] = s0 + sel.shape[0]
        head = np.empty(m, dtype=_MSG_HEAD_DTYPE)
        head['op'] = OP_MESSAGE
        head['length'] = lengths - 9
        head['channel'] = c
        head['sequence'] = seqs
        head['log_time'] = lts[idx]
        head['publish_time'] = pts[idx]
        # Each block's records are laid out contiguously (row copies), then one byte gather
        # puts them in log-time order: cheaper than scattering heads and payloads apart.
        bsel = blk[idx]
        pieces = []
        src_start = np.empty(m, dtype=np.int64)
        base = 0
        for b in np.unique(bsel).tolist():
            sel = np.nonzero(bsel == b)[0]
            pay = blocks[b][4][row[idx[sel]]]
            rec = np.empty((sel.shape[0], MESSAGE_HEAD + pay.shape[1]), dtype=np.uint8)
            rec[:, :MESSAGE_HEAD] = head[sel].view(np.uint8).reshape(-1, MESSAGE_HEAD)
            rec[:, MESSAGE_HEAD:] = pay
            pieces.append(rec.reshape(-1))
            src_start[sel] = base + np.arange(sel.shape[0]) * rec.shape[1]
            base += rec.size
        nb = len(pieces)
        if nb == 1:
            out = pieces[0]        # one block: already in order
        elif m % nb == 0 and np.all(np.diff(bsel[:nb]) > 0) and np.array_equal(
                bsel.reshape(-1, nb), np.broadcast_to(bsel[:nb], (m // nb, nb))):
            # Blocks at the same stamps (inputs and the estimates of each step) interleave
            # round robin: the rows side by side are the chunk.
            out = np.hstack([p.reshape(m // nb, -1) for p in pieces]).reshape(-1)
        else:
            src = np.concatenate(pieces)
            gather = np.repeat(src_start - offsets, lengths) + np.arange(total)
            out = src[gather]
        data = out.tobytes()
        t0 = int(lts[idx].min())
        t1 = int(lts[idx].max())
        comp = _compress(data, self._compression)
        body = (struct.pack('<QQQI', t0, t1, len(data), zlib.crc32(data)) +
                _str(self._compression) + struct.pack('<Q', len(comp)) + comp)
        chunk_start = self._pos
        self._emit(_record(OP_CHUNK, body))
        chunk_length = self._pos - chunk_start
        index_start = self._pos
        index_offsets = {}
        for cid in np.unique(c):
            sel = np.nonzero(c == cid)[0]
            pairs = np.empty((sel.shape[0], 2), dtype='<u8')
            pairs[:, 0] = lts[idx[sel]]
            pairs[:, 1] = offsets[sel]
            pb = pairs.tobytes()
            index_offsets[int(cid)] = self._pos
            self._emit(_record(OP_MESSAGE_INDEX,
                               struct.pack('<HI', int(cid), len(pb)) + pb))
            self.channel_counts[int(cid)] += int(sel.shape[0])
        mi = b''.join(struct.pack('<HQ', k, v) for k, v in index_offsets.items())
        self._chunk_indexes.append(_record(OP_CHUNK_INDEX, (
            struct.pack('<QQQQ', t0, t1, chunk_start, chunk_length) +
            struct.pack('<I', len(mi)) + mi +
            struct.pack('<Q', self._pos - index_start) + _str(self._compression) +
            struct.pack('<QQ', len(comp), len(data)))))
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
        meta_index = []
        for name, data in self._metadata:
            start = self._pos
            self._emit(_record(OP_METADATA, _str(name) + _map_str(data)))
            meta_index.append(_record(OP_METADATA_INDEX, struct.pack(
                '<QQ', start, self._pos - start) + _str(name)))
        self._emit(_record(OP_DATA_END, struct.pack('<I', self._crc)))
        summary_start = self._pos
        groups = []
        summary = []

        def group(op, records):
            start = summary_start + sum(len(r) for r in summary)
            summary.extend(records)
            length = sum(len(r) for r in records)
            if records:
                groups.append((op, start, length))

        group(OP_SCHEMA, [self._schema_record(s) for s in self.schemas.values()])
        group(OP_CHANNEL, [self._channel_record(c) for c in self.channels.values()])
        counts = b''.join(struct.pack('<HQ', k, v) for k, v in self.channel_counts.items())
        stats = struct.pack('<QHIIII', self.message_count, len(self.schemas),
                            len(self.channels), 0, len(self._metadata),
                            len(self._chunk_indexes))
        stats += struct.pack('<QQ', self.start_time or 0, self.end_time or 0)
        stats += struct.pack('<I', len(counts)) + counts
        group(OP_STATISTICS, [_record(OP_STATISTICS, stats)])
        group(OP_CHUNK_INDEX, self._chunk_indexes)
        group(OP_METADATA_INDEX, meta_index)
        summary_offset_start = summary_start + sum(len(r) for r in summary)
        for op, start, length in groups:
            summary.append(_record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', op, start, length)))
        sdata = b''.join(summary)
        footer_head = struct.pack('<BQQQ', OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(sdata))
        self._emit(sdata, crc=False)
        self._emit(footer_head + struct.pack('<I', crc), crc=False)
        self._emit(MAGIC, crc=False)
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
        if exc_type is None:
            self.close()
        else:
            self.flush()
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


_U64 = struct.Struct('<Q')
_U32 = struct.Struct('<I')
_U16 = struct.Struct('<H')


class _Cut(Exception):
    """Internal: a record runs past the end of the data it is in."""


def _read_str(b, pos: int, end: int) -> Tuple[str, int]:
    if pos + 4 > end:
        raise _Cut()
    n = _U32.unpack_from(b, pos)[0]
    if pos + 4 + n > end:
        raise _Cut()
    return bytes(b[pos + 4:pos + 4 + n]).decode('utf-8', errors='replace'), pos + 4 + n


def _read_map(b, pos: int, end: int) -> Tuple[Dict[str, str], int]:
    if pos + 4 > end:
        raise _Cut()
    n = _U32.unpack_from(b, pos)[0]
    stop = pos + 4 + n
    if stop > end:
        raise _Cut()
    pos += 4
    out = {}
    while pos < stop:
        k, pos = _read_str(b, pos, stop)
        v, pos = _read_str(b, pos, stop)
        out[k] = v
    return out, stop


def _parse_schema(b, pos, end) -> Schema:
    sid = _U16.unpack_from(b, pos)[0]
    name, p = _read_str(b, pos + 2, end)
    enc, p = _read_str(b, p, end)
    if p + 4 > end:
        raise _Cut()
    n = _U32.unpack_from(b, p)[0]
    if p + 4 + n > end:
        raise _Cut()
    return Schema(sid, name, enc, bytes(b[p + 4:p + 4 + n]))


def _parse_channel(b, pos, end) -> Channel:
    if pos + 4 > end:
        raise _Cut()
    cid, sid = struct.unpack_from('<HH', b, pos)
    topic, p = _read_str(b, pos + 4, end)
    enc, p = _read_str(b, p, end)
    meta, p = _read_map(b, p, end)
    return Channel(cid, sid, topic, enc, meta)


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
    """Read an MCAP file by walking its data section; see the module docstring."""

    def __init__(self, path):
        self.path = str(path)
        with open(self.path, 'rb') as f:
            # Mapped, not read: a bag of many GB costs address space, not memory.
            size = os.fstat(f.fileno()).st_size
            self._data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b''
        self.profile: Optional[str] = None
        self.library: Optional[str] = None
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self._summary: Optional[Summary] = None
        self._summary_read = False
        self._read_header()

    # -- header, footer, summary

    def _read_header(self):
        d = self._data
        if len(d) < len(MAGIC):
            if MAGIC.startswith(d):
                raise BagTruncatedError(self.path, len(d), 'file shorter than the MCAP magic', 0)
            raise BagCorruptError(self.path, 0, 'not an MCAP file (bad magic)', 0)
        if d[:8] != MAGIC:
            raise BagCorruptError(self.path, 0, 'not an MCAP file (bad magic)', 0)
        if len(d) >= 17 and d[8] == OP_HEADER:
            n = _U64.unpack_from(d, 9)[0]
            try:
                self.profile, p = _read_str(d, 17, min(len(d), 17 + n))
                self.library, _ = _read_str(d, p, min(len(d), 17 + n))
            except _Cut:
                pass

    def summary(self) -> Optional[Summary]:
        """The summary section of a complete file (fast counts), or None if it is missing."""
        if self._summary_read:
            return self._summary
        self._summary_read = True
        d = self._data
        if len(d) < 8 + 9 + 29 + 8 or d[-8:] != MAGIC:
            return None
        fpos = len(d) - 8 - 29
        if d[fpos] != OP_FOOTER:
            return None
        summary_start, _, crc = struct.unpack_from('<QQI', d, fpos + 9)
        if summary_start == 0 or summary_start > fpos:
            return None
        if crc and zlib.crc32(d[summary_start:fpos + 25]) != crc:
            return None
        schemas, channels, counts = {}, {}, {}
        stats = None
        pos = summary_start
        try:
            while pos < fpos:
                op = d[pos]
                n = _U64.unpack_from(d, pos + 1)[0]
                b0, b1 = pos + 9, pos + 9 + n
                if b1 > fpos:
                    return None
                if op == OP_SCHEMA:
                    s = _parse_schema(d, b0, b1)
                    schemas[s.id] = s
                elif op == OP_CHANNEL:
                    c = _parse_channel(d, b0, b1)
                    channels[c.id] = c
                elif op == OP_STATISTICS:
                    mc = _U64.unpack_from(d, b0)[0]
                    t0, t1 = struct.unpack_from('<QQ', d, b0 + 8 + 2 + 4 * 4)
                    p = b0 + 8 + 2 + 16 + 16
                    m = _U32.unpack_from(d, p)[0]
                    for i in range(m // 10):
                        k, v = struct.unpack_from('<HQ', d, p + 4 + 10 * i)
                        counts[k] = v
                    stats = (mc, t0, t1)
                pos = b1
        except (_Cut, struct.error):
            return None
        if stats is None:
            return None
        self._summary = Summary(stats[0], stats[1], stats[2], counts, schemas, channels)
        return self._summary

    # -- the walk

    def _cut(self, pos, detail, count):
        return BagTruncatedError(self.path, pos, detail, count)

    def _corrupt(self, pos, detail, count):
        return BagCorruptError(self.path, pos, detail, count)

    def blocks(self, channel_ids=None) -> Iterator[MessageBlock]:
        """Yield every message as MessageBlocks, in file order of chunks, log-time order inside.

        ``channel_ids``: a set to keep (None keeps all). Raises BagTruncatedError /
        BagCorruptError after the last good message.
        """
        d = self._data
        view = np.frombuffer(d, dtype=np.uint8)
        size = len(d)
        pos = 8
        count = 0
        loose: List[Tuple[int, int, int, int, int]] = []

        def flush_loose():
            nonlocal loose
            if not loose:
                return None
            arr = np.array(loose, dtype=np.int64)
            loose = []
            blk = MessageBlock(arr[:, 0].astype(np.uint16), arr[:, 1], arr[:, 2], arr[:, 3],
                               arr[:, 4], view)
            return self._finish_block(blk, channel_ids)

        while True:
            if pos == size:
                b = flush_loose()
                if b is not None:
                    count += len(b)
                    yield b
                raise self._cut(pos, 'the file ends without a DataEnd record and footer', count)
            if size - pos < 9:
                b = flush_loose()
                if b is not None:
                    count += len(b)
                    yield b
                raise self._cut(pos, 'record header cut short', count)
            op = d[pos]
            n = _U64.unpack_from(d, pos + 1)[0]
            b0 = pos + 9
            b1 = b0 + n
            if op == 0 or 0x10 <= op < 0x80:
                b = flush_loose()
                if b is not None:
                    count += len(b)
                    yield b
                raise self._corrupt(pos, f'invalid record opcode 0x{op:02x}', count)
            if op != OP_MESSAGE:
                b = flush_loose()
                if b is not None:
                    count += len(b)
                    yield b
            if b1 > size:
                if op == OP_CHUNK:
                    for b in self._partial_chunk(view, b0, size, channel_ids, pos, count):
                        count += len(b)
                        yield b
                raise self._cut(pos, f'record (opcode 0x{op:02x}) of {n} bytes runs past the '
                                f'end of the file at byte {size}', count)
            try:
                if op == OP_SCHEMA:
                    s = _parse_schema(d, b0, b1)
                    self.schemas[s.id] = s
                elif op == OP_CHANNEL:
                    c = _parse_channel(d, b0, b1)
                    self.channels[c.id] = c
                elif op == OP_MESSAGE:
                    if n < MESSAGE_HEAD - 9:
                        raise _Cut()
                    cid, _, lt, pt = struct.unpack_from('<HIQQ', d, b0)
                    loose.append((cid, lt, pt, b0 + 22, n - 22))
                    if len(loose) >= 65536:
                        b = flush_loose()
                        if b is not None:
                            count += len(b)
                            yield b
                elif op == OP_CHUNK:
                    # The chunk's MessageIndex records follow it directly.
                    indexes = []
                    q = b1
                    while q + 9 <= size and d[q] == OP_MESSAGE_INDEX:
                        m = _U64.unpack_from(d, q + 1)[0]
                        if q + 9 + m > size:
                            break
                        indexes.append((q + 9, q + 9 + m))
                        q += 9 + m
                    blk = self._chunk(view, b0, b1, indexes, pos, count)
                    blk = self._finish_block(blk, channel_ids)
                    count += len(blk)
                    yield blk
                elif op in (OP_DATA_END, OP_FOOTER):
                    self._check_end(pos, count)
                    return
            except (_Cut, struct.error):
                raise self._corrupt(pos, f'record (opcode 0x{op:02x}) is malformed', count)
            pos = b1

    def _check_end(self, pos, count):
        d = self._data
        if d[-8:] != MAGIC or len(d) < pos + 8:
            raise self._cut(len(d), 'the summary or footer after the data is cut short '
                            '(every message was read)', count)

    def _finish_block(self, blk: MessageBlock, channel_ids) -> MessageBlock:
        order = np.lexsort((blk.offset, blk.log_time))
        blk = blk.select(order)
        if channel_ids is not None:
            blk = blk.select(np.isin(blk.channel, np.fromiter(channel_ids, dtype=np.int64)))
        return blk

    @staticmethod
    def _decompress(comp: str, data, size: int, partial: bool):
        if comp == '':
            return bytes(data)
        if comp == 'zstd':
            import zstandard
            if partial:
                return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
            return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
        if comp == 'lz4':
            import lz4.frame
            if partial:
                return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data))
            return lz4.frame.decompress(bytes(data))
        raise ValueError(f'unsupported chunk compression {comp!r}')

    def _chunk_head(self, d, b0, end):
        if b0 + 28 > end:
            raise _Cut()
        t0, t1, usize, crc = struct.unpack_from('<QQQI', d, b0)
        comp, p = _read_str(d, b0 + 28, end)
        if p + 8 > end:
            raise _Cut()
        rlen = _U64.unpack_from(d, p)[0]
        return usize, crc, comp, p + 8, rlen

    def _chunk(self, view, b0, b1, indexes, pos, count) -> MessageBlock:
        d = self._data
        usize, crc, comp, r0, rlen = self._chunk_head(d, b0, b1)
        if r0 + rlen != b1:
            raise self._corrupt(pos, 'chunk record length disagrees with its data length', count)
        try:
            raw = self._decompress(comp, d[r0:b1], usize, partial=False)
        except ValueError as exc:
            raise self._corrupt(pos, f'chunk does not decompress ({comp}): {exc}', count)
        except Exception as exc:  # zstd/lz4 raise their own error types
            raise self._corrupt(pos, f'chunk does not decompress ({comp}): {exc}', count)
        if len(raw) != usize:
            raise self._corrupt(pos, f'chunk decompresses to {len(raw)} bytes, header says '
                                f'{usize}', count)
        if crc and zlib.crc32(raw) != crc:
            raise self._corrupt(pos, 'chunk CRC mismatch', count)
        buf = np.frombuffer(raw, dtype=np.uint8)
        if indexes:
            blk = self._indexed(raw, buf, indexes)
            if blk is not None:
                return blk
        rows, end = self._scan(raw, 0, len(raw))
        if end != len(raw):
            raise self._corrupt(pos, 'chunk records do not fill the chunk', count)
        return self._rows_block(rows, buf)

    @staticmethod
    def _rows_block(rows, buf) -> MessageBlock:
        arr = np.array(rows, dtype=np.int64).reshape(-1, 5)
        return MessageBlock(arr[:, 0].astype(np.uint16), arr[:, 1], arr[:, 2], arr[:, 3],
                            arr[:, 4], buf)

    def _scan(self, raw, start, stop):
        """Walk records in raw[start:stop]; return message rows and where complete ones end."""
        rows = []
        off = start
        while off + 9 <= stop:
            op = raw[off]
            n = _U64.unpack_from(raw, off + 1)[0]
            if off + 9 + n > stop:
                break
            if op == OP_MESSAGE:
                if n < 22:
                    break
                cid, _, lt, pt = struct.unpack_from('<HIQQ', raw, off + 9)
                rows.append((cid, lt, pt, off + MESSAGE_HEAD, n - 22))
            elif op == OP_SCHEMA:
                s = _parse_schema(raw, off + 9, off + 9 + n)
                self.schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = _parse_channel(raw, off + 9, off + 9 + n)
                self.channels[c.id] = c
            off += 9 + n
        return rows, off

    def _indexed(self, raw, buf, indexes) -> Optional[MessageBlock]:
        """Messages from the MessageIndex records, checked to tile the chunk with the rest."""
        d = self._data
        offs, chans = [], []
        for i0, i1 in indexes:
            if i1 - i0 < 6:
                return None
            cid = _U16.unpack_from(d, i0)[0]
            m = _U32.unpack_from(d, i0 + 2)[0]
            if i0 + 6 + m != i1 or m % 16:
                return None
            pairs = np.frombuffer(d, dtype='<u8', count=m // 8, offset=i0 + 6).reshape(-1, 2)
            offs.append(pairs[:, 1].astype(np.int64))
            chans.append(np.full(pairs.shape[0], cid, dtype=np.int64))
        off = np.concatenate(offs)
        chan = np.concatenate(chans)
        order = np.argsort(off, kind='stable')
        off, chan = off[order], chan[order]
        n = len(raw)
        if off.shape[0] and (off[0] < 0 or off[-1] + MESSAGE_HEAD > n):
            return None
        if off.shape[0] > 1 and np.any(np.diff(off) < MESSAGE_HEAD):
            return None
        head = np.ascontiguousarray(buf[off[:, None] + np.arange(MESSAGE_HEAD)])
        head = head.view(_MSG_HEAD_DTYPE).reshape(-1)
        if np.any(head['op'] != OP_MESSAGE) or np.any(head['channel'] != chan) or \
                np.any(head['length'] < 22):
            return None
        ends = off + 9 + head['length'].astype(np.int64)
        if np.any(ends > n) or (off.shape[0] > 1 and np.any(ends[:-1] > off[1:])):
            return None
        # Everything between indexed messages (schemas, channels, unindexed messages) is
        # walked, so a chunk is accepted only if every byte is accounted for.
        starts = np.concatenate([[0], ends])
        stops = np.concatenate([off, [n]])
        extra = []
        for g0, g1 in zip(starts[starts != stops].tolist(), stops[starts != stops].tolist()):
            rows, end = self._scan(raw, g0, g1)
            if end != g1:
                return None
            extra.extend(rows)
        blk = MessageBlock(head['channel'].astype(np.uint16),
                           head['log_time'].astype(np.int64),
                           head['publish_time'].astype(np.int64),
                           off + MESSAGE_HEAD, head['length'].astype(np.int64) - 22, buf)
        if extra:
            e = self._rows_block(extra, buf)
            blk = MessageBlock(*(np.concatenate([a, b]) for a, b in (
                (blk.channel, e.channel), (blk.log_time, e.log_time),
                (blk.publish_time, e.publish_time), (blk.offset, e.offset),
                (blk.length, e.length))), buf)
        return blk

    def _partial_chunk(self, view, b0, size, channel_ids, pos, count):
        """The complete records at the front of a chunk the file cuts short."""
        d = self._data
        try:
            usize, crc, comp, r0, rlen = self._chunk_head(d, b0, size)
        except (_Cut, struct.error):
            return
        try:
            raw = self._decompress(comp, d[r0:size], usize, partial=True)
        except Exception:  # a damaged compressed tail: nothing in it can be trusted
            return
        raw = raw[:usize]
        rows, _ = self._scan(raw, 0, len(raw))
        if rows:
            yield self._finish_block(self._rows_block(rows, np.frombuffer(raw, np.uint8)),
                                     channel_ids)
