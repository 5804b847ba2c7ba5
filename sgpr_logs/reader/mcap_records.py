"""A zero-copy MCAP record scanner: schemas, channels and messages in file order.

The `mcap` package's stream reader copies every message twice (chunk stream, then record);
for 4 MB LiDAR clouds that costs as much as reading the file. Here a large record (a chunk) is
memory-mapped, not read: an uncompressed chunk's messages are memoryview slices of the page
cache itself (no copy at all), a compressed one is decompressed straight from the map. Each map
covers one record and goes when the last message view of it goes, so memory stays bounded.
Every length field is bounded by the file and by its record or chunk before anything is read
or allocated. Anything that does not parse (a short read, a length past the end, a bad zstd frame,
a CRC mismatch when asked) raises McapDamageError with the offset of the last whole record, except
a chunk whose length the summary's chunk index confirms: that one is a SkippedChunk and the scan
goes on after it. (A file
that another process truncates *while* it is being read would fault, SIGBUS, on mapped pages past
its new end; recorders append to their files, they do not truncate them.)
"""

from __future__ import annotations

import bisect
import io
import mmap
import os
import struct
import threading
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, BinaryIO

from sgpr_logs.reader.file_maps import populated_map

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x06,
    0x0F,
)
_OP_LEN = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")
MAP_MIN = 1 << 20  # records at least this large are mapped rather than read
# Map and fault the pages in at once (in the read-ahead thread), so the decoder never page-faults.
# Where the platform has no POSIX mmap flags (Windows), records are read instead.
_CAN_MAP = hasattr(mmap, "MAP_SHARED") and hasattr(mmap, "PROT_READ")


class McapDamageError(Exception):
    """The file stops parsing; `offset` is where the last whole record ended."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


@dataclass(frozen=True)
class SchemaRecord:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclass(frozen=True)
class MessageRecord:
    channel_id: int
    log_time: int
    data: memoryview
    sequence: int = 0
    publish_time: int = 0


@dataclass(frozen=True)
class DataEndRecord:
    pass


@dataclass(frozen=True)
class SkippedChunk:
    """A chunk whose contents do not parse but whose length the summary confirms: read on after it.
    With `resumed_at`, a damaged record (a bad length, say) whose end is unknown: reading went on
    at the next chunk the summary indexes, at that byte."""

    offset: int
    why: str
    resumed_at: int | None = None


def _prefixed(buf, pos: int) -> tuple[memoryview | bytes, int]:
    """A u32-length-prefixed byte string at `pos`, bounded by its record."""
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError(f"a field of {n} bytes runs past the end of its {len(buf)}-byte record")
    return buf[pos : pos + n], pos + n


def _string(buf, pos: int) -> tuple[str, int]:
    raw, pos = _prefixed(buf, pos)
    return bytes(raw).decode("utf-8", errors="replace"), pos


def _schema(body) -> SchemaRecord:
    (sid,) = _U16.unpack_from(body, 0)
    name, pos = _string(body, 2)
    encoding, pos = _string(body, pos)
    data, _ = _prefixed(body, pos)
    return SchemaRecord(sid, name, encoding, bytes(data))


def _channel(body) -> ChannelRecord:
    cid, schema_id = struct.unpack_from("<HH", body, 0)
    topic, pos = _string(body, 4)
    encoding, _ = _string(body, pos)
    return ChannelRecord(cid, schema_id, topic, encoding)


def _message(body: memoryview) -> MessageRecord:
    cid, seq, log_time, pub = _MSG.unpack_from(body, 0)
    return MessageRecord(cid, log_time, body[_MSG.size :], seq, pub)


_local = threading.local()


def _zstd():
    """This thread's decompressor (a ZstdDecompressor must not be shared between threads, and two
    read-ahead threads run at once when two streams of a log are read together)."""
    dec = getattr(_local, "zstd", None)
    if dec is None:
        import zstandard

        dec = _local.zstd = zstandard.ZstdDecompressor()
    return dec


def _decompress(compression: str, data: memoryview, size: int) -> memoryview:
    """A chunk's records. The header's uncompressed size is checked against the frame's own before
    any buffer of that size is allocated: a damaged size field must not ask for terabytes."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        declared = zstandard.frame_content_size(data)
        if declared >= 0 and declared != size:
            raise ValueError(f"chunk's zstd frame holds {declared} bytes, its header says {size}")
        if declared < 0:  # no size in the frame: let the output grow with what is really there
            return memoryview(_zstd().decompressobj().decompress(data))
        return memoryview(_zstd().decompress(data, max_output_size=size))
    if compression == "lz4":
        import lz4.frame

        declared = lz4.frame.get_frame_info(data)["content_size"]
        if declared and declared != size:
            raise ValueError(f"chunk's lz4 frame holds {declared} bytes, its header says {size}")
        return memoryview(lz4.frame.decompress(bytes(data)))
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _chunk_records(body: memoryview, verify_crc: bool) -> list[MessageRecord | ChannelRecord | SchemaRecord]:
    (
        _start,
        _end,
        size,
        crc,
    ) = _CHUNK.unpack_from(body, 0)
    compression, pos = _string(body, _CHUNK.size)
    (n,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if pos + n > len(body):
        raise ValueError("chunk records run past the chunk")
    if compression == "" and n != size:
        raise ValueError(f"uncompressed chunk holds {n} bytes, its header says {size}")
    data = _decompress(compression, body[pos : pos + n], size)
    if len(data) != size:
        raise ValueError(f"chunk holds {len(data)} bytes, its header says {size}")
    if verify_crc and crc and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch")
    out: list[MessageRecord | ChannelRecord | SchemaRecord] = []
    i = 0
    while i < size:
        op, length = _OP_LEN.unpack_from(data, i)
        i += _OP_LEN.size
        if i + length > size:
            raise ValueError("a record runs past the end of its chunk")
        rec = data[i : i + length]
        i += length
        if op == OP_MESSAGE:
            out.append(_message(rec))
        elif op == OP_CHANNEL:
            out.append(_channel(rec))
        elif op == OP_SCHEMA:
            out.append(_schema(rec))
    return out


def _mapped(fh: BinaryIO, start: int, length: int) -> memoryview | None:
    """Bytes [start, start + length) of the file as a read-only map (None where mapping fails:
    then the caller reads them); the file position moves past them as a read would."""
    if not _CAN_MAP:
        return None
    base = start - start % mmap.ALLOCATIONGRANULARITY
    try:
        m = populated_map(fh, base, start + length - base)
    except (OSError, ValueError, io.UnsupportedOperation):
        return None
    fh.seek(start + length)
    return memoryview(m)[start - base :]


def _damaged(offset: int, op: int, length: int, why: str, chunk_lengths: Mapping[int, int] | None) -> list:
    """A record that does not parse: skipped where the chunk index vouches for its length (the next
    record starts where the index says), else the end of what can be read."""
    if op == OP_CHUNK and chunk_lengths is not None and chunk_lengths.get(offset) == _OP_LEN.size + length:
        return [SkippedChunk(offset, why)]
    raise McapDamageError(offset, why)


def scan_records(fh: BinaryIO, verify_crc: bool = False) -> Iterator:
    """Schema, Channel, Message and DataEnd records in file order; McapDamageError where parsing stops."""
    for batch in scan_batches(fh, verify_crc):
        yield from batch


def scan_batches(
    fh: BinaryIO, verify_crc: bool = False, chunk_lengths: Mapping[int, int] | None = None
) -> Iterator[list]:
    """The records of one top-level record (a chunk's, or a single one) per item, file order.
    `chunk_lengths` (offset -> record length, from the summary's chunk indexes): a chunk found
    there with that length whose contents are damaged is a SkippedChunk, not the end."""
    size = os.fstat(fh.fileno()).st_size
    if fh.read(len(MAGIC)) != MAGIC:
        raise McapDamageError(0, "no MCAP magic at the start")
    good = len(MAGIC)
    starts = sorted(chunk_lengths or ())
    while True:
        try:
            batch = _next_batch(fh, good, size, verify_crc, chunk_lengths)
        except McapDamageError as exc:
            k = bisect.bisect_right(starts, exc.offset)
            if k == len(starts):  # no indexed chunk after the damage: the end of what can be read
                raise
            fh.seek(starts[k])  # the summary says where the next chunk starts: read on there
            yield [SkippedChunk(exc.offset, exc.why, resumed_at=starts[k])]
            good = starts[k]
            continue
        if batch is None:
            return
        good, records = batch
        if records:
            yield records


def _next_batch(
    fh: BinaryIO, good: int, size: int, verify_crc: bool, chunk_lengths: Mapping[int, int] | None
) -> tuple[int, list] | None:
    """The top-level record at `good`: (where the next one starts, its records); None at the footer."""
    while True:
        head = fh.read(_OP_LEN.size)
        if not head:
            raise McapDamageError(good, "the file ends before its footer")
        if len(head) < _OP_LEN.size:
            raise McapDamageError(good, "the file ends inside a record header")
        op, length = _OP_LEN.unpack(head)
        if op in (OP_CHUNK, OP_MESSAGE, OP_SCHEMA, OP_CHANNEL):
            start = good + _OP_LEN.size
            if start + length > size:  # a file still being written may have grown since
                size = os.fstat(fh.fileno()).st_size
            if start + length > size:  # a damaged length: never allocate more than the file holds
                raise McapDamageError(
                    good, f"a record of {length} bytes runs past the end of the file ({size} bytes)"
                )
            view = _mapped(fh, start, length) if length >= MAP_MIN and start + length <= size else None
            if view is None:
                body = fh.read(length)
                if len(body) < length:
                    raise McapDamageError(good, f"the file ends inside a record of {length} bytes")
                view = memoryview(body)
            batch: list[Any]
            try:
                if op == OP_CHUNK:
                    batch = _chunk_records(view, verify_crc)
                elif op == OP_MESSAGE:
                    batch = [_message(view)]
                elif op == OP_CHANNEL:
                    batch = [_channel(view)]
                else:
                    batch = [_schema(view)]
            except (struct.error, ValueError, MemoryError) as exc:
                batch = _damaged(good, op, length, str(exc) or type(exc).__name__, chunk_lengths)
            except Exception as exc:  # zstd / lz4 errors have their own classes
                batch = _damaged(good, op, length, f"{type(exc).__name__}: {exc}", chunk_lengths)
            return good + _OP_LEN.size + length, batch
        elif op == OP_FOOTER:
            return None
        else:
            if good + _OP_LEN.size + length > size:
                size = os.fstat(fh.fileno()).st_size
            if good + _OP_LEN.size + length > size:
                raise McapDamageError(
                    good, f"a record of {length} bytes runs past the end of the file ({size} bytes)"
                )
            fh.seek(length, 1)
            if op == OP_DATA_END:
                return good + _OP_LEN.size + length, [DataEndRecord()]
            good += _OP_LEN.size + length
