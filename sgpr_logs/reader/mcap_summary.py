"""An MCAP file's summary section (footer, statistics, chunk indexes, channels, schemas), parsed
with every offset and length bounded by the file, so a damaged tail gives None, never a huge read.

The summary is what lets `info` list topics and counts without reading the data. Writers may leave
channels and schemas out of it (`repeat_channels=False`, `repeat_schemas=False`); then only the
statistics and chunk indexes are here and `McapContainer` finds the definitions in the data.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO

from sgpr_logs.reader.mcap_records import (
    MAGIC,
    OP_CHANNEL,
    OP_FOOTER,
    OP_SCHEMA,
    ChannelRecord,
    SchemaRecord,
    _channel,
    _schema,
    _string,
)

OP_CHUNK_INDEX, OP_STATISTICS = 0x08, 0x0B
_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary_start, summary_offset_start, crc
_STATS = struct.Struct("<QHIIIIQQI")
_CHUNK_INDEX = struct.Struct("<QQQQI")
_ID_U64 = struct.Struct("<HQ")
_OP_LEN = struct.Struct("<BQ")


@dataclass(frozen=True)
class Statistics:
    message_count: int
    schema_count: int
    channel_count: int
    start_ns: int
    end_ns: int
    channel_message_counts: dict[int, int]


@dataclass(frozen=True)
class ChunkIndex:
    start_ns: int
    end_ns: int
    channel_ids: tuple[int, ...]  # the channels the chunk's message indexes name
    offset: int = 0  # where the chunk record starts in the file
    length: int = 0  # the chunk record's length, opcode and length field included


@dataclass
class Summary:
    statistics: Statistics | None = None
    schemas: dict[int, SchemaRecord] = field(default_factory=dict)
    channels: dict[int, ChannelRecord] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)

    def missing_definitions(self) -> tuple[set[int], set[int]]:
        """(channel ids, schema ids) the statistics and channels refer to but the summary lacks."""
        stats = self.statistics
        wanted = set(stats.channel_message_counts) if stats else set()
        channels = wanted - set(self.channels)
        schemas = {c.schema_id for c in self.channels.values() if c.schema_id} - set(self.schemas)
        return channels, schemas


def _id_map(body: memoryview, pos: int) -> tuple[dict[int, int], int]:
    (n,) = struct.unpack_from("<I", body, pos)
    pos += 4
    if pos + n > len(body) or n % _ID_U64.size:
        raise ValueError("a map runs past the end of its record")
    out = dict(_ID_U64.iter_unpack(body[pos : pos + n]))
    return out, pos + n


def _statistics(body: memoryview) -> Statistics:
    count, schemas, channels, _att, _meta, _chunks, start, end, _ = _STATS.unpack_from(body, 0)
    per_channel, _ = _id_map(body, _STATS.size - 4)
    return Statistics(count, schemas, channels, start, end, per_channel)


def _chunk_index(body: memoryview) -> ChunkIndex:
    start, end, offset, length, _ = _CHUNK_INDEX.unpack_from(body, 0)
    offsets, pos = _id_map(body, _CHUNK_INDEX.size - 4)
    _string(body, pos + 8)  # compression: checks the record is whole
    return ChunkIndex(start, end, tuple(offsets), offset, length)


def read_summary(fh: BinaryIO, verify_crc: bool = False) -> Summary | None:
    """The summary of an MCAP file, or None where it has none or it does not parse (a damaged or
    truncated tail: the caller then reads the data section, which reports the damage)."""
    size = os.fstat(fh.fileno()).st_size
    footer_at = size - len(MAGIC) - _FOOTER.size
    if footer_at < len(MAGIC):
        return None
    fh.seek(footer_at)
    tail = fh.read(_FOOTER.size + len(MAGIC))
    if len(tail) != _FOOTER.size + len(MAGIC) or tail[_FOOTER.size :] != MAGIC:
        return None
    op, length, start, offsets_start, crc = _FOOTER.unpack_from(tail, 0)
    if op != OP_FOOTER or length != _FOOTER.size - _OP_LEN.size or start == 0:
        return None
    end = offsets_start or footer_at
    if not len(MAGIC) < start <= end <= footer_at:
        return None
    fh.seek(start)
    data = fh.read(footer_at - start)
    if len(data) != footer_at - start:
        return None
    if verify_crc and crc and zlib.crc32(data + tail[: _FOOTER.size - 4]) != crc:
        return None
    view = memoryview(data)[: end - start]
    out = Summary()
    pos = 0
    try:
        while pos < len(view):
            op, length = _OP_LEN.unpack_from(view, pos)
            pos += _OP_LEN.size
            if pos + length > len(view):
                return None
            body = view[pos : pos + length]
            pos += length
            if op == OP_STATISTICS:
                out.statistics = _statistics(body)
            elif op == OP_CHUNK_INDEX:
                out.chunk_indexes.append(_chunk_index(body))
            elif op == OP_CHANNEL:
                channel = _channel(body)
                out.channels[channel.id] = channel
            elif op == OP_SCHEMA:
                schema = _schema(body)
                out.schemas[schema.id] = schema
    except (struct.error, ValueError):
        return None
    return out
