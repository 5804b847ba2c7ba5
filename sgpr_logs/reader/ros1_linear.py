"""ROS 1 bag records parsed from memory: bags without an index, and indexed bags without copies.

rosbags needs the index at the end of the file; a bag cut short has none. Its records
(connections, chunks of messages) still parse one after another, so this reader yields every
message before the damage and warns once where it stopped, as `rosbag reindex` would recover.

For an indexed bag, `indexed_batches` follows rosbags' index in rosbags' order but maps
uncompressed chunks (adjacent ones together) and yields each message as a view of the map, a
batch per map: rosbags copies every chunk and then every message out of it, which costs more than
decoding a LiDAR cloud.
"""

from __future__ import annotations

import bz2
import contextlib
import heapq
import io
import logging
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from sgpr_logs.errors import LogReadError, MessageDecodeError
from sgpr_logs.reader.containers import ROS1_MAGIC, RawMessage, TopicInfo, normalize_msgtype
from sgpr_logs.reader.file_maps import populated_map
from sgpr_logs.reader.pose_messages import definition_mismatch

log = logging.getLogger(__name__)

OP_MSG_DATA, OP_BAG_HEADER, OP_CHUNK, OP_CONNECTION = 0x02, 0x03, 0x05, 0x07
_U32 = struct.Struct("<I")
IndexedMessage = tuple[object, int, memoryview]  # (rosbags connection, log time ns, data)


MAP_MIN = 1 << 20  # chunks at least this large are mapped rather than read
MAP_WINDOW = 16 << 20  # adjacent chunks are mapped together up to this many bytes
WINDOW_GAP = 1 << 16  # "adjacent": at most this many bytes (index records) between them
# Map and fault the pages in at once (in the read-ahead thread), so the decoder never page-faults.
_CAN_MAP = hasattr(mmap, "MAP_SHARED") and hasattr(mmap, "PROT_READ")


def _fields(buf: memoryview) -> dict[str, memoryview]:
    out: dict[str, memoryview] = {}
    i = 0
    while i < len(buf):
        (n,) = _U32.unpack_from(buf, i)
        i += 4
        if i + n > len(buf):
            raise ValueError("a header field runs past its header")
        item = buf[i : i + n]
        i += n
        eq = bytes(item[:64]).find(b"=")
        if eq < 0:
            raise ValueError("a header field without '='")
        out[bytes(item[:eq]).decode("ascii", errors="replace")] = item[eq + 1 :]
    return out


def _records(buf: memoryview) -> Iterator[tuple[dict[str, memoryview], memoryview, int]]:
    """(header fields, data, end offset) of each record in a buffer; ValueError when one is cut."""
    i = 0
    while i < len(buf):
        if i + 4 > len(buf):
            raise ValueError("a record header length is cut")
        (hlen,) = _U32.unpack_from(buf, i)
        if i + 8 + hlen > len(buf):
            raise ValueError("a record header is cut")
        header = _fields(buf[i + 4 : i + 4 + hlen])
        (dlen,) = _U32.unpack_from(buf, i + 4 + hlen)
        start = i + 8 + hlen
        if start + dlen > len(buf):
            raise ValueError("a record's data is cut")
        i = start + dlen
        yield header, buf[start:i], i


def _read_record(fh: BinaryIO, size: int) -> tuple[dict[str, memoryview], memoryview, bool] | None:
    """The next top-level record and whether it is whole, None at the end; ValueError when the file
    ends inside it (an uncompressed chunk cut short is returned as far as it goes)."""
    head = fh.read(4)
    if not head:
        return None
    if len(head) < 4:
        raise ValueError("the file ends inside a record")
    (hlen,) = _U32.unpack(head)
    if fh.tell() + hlen + 4 > size:
        raise ValueError("the file ends inside a record header")
    header = _fields(memoryview(fh.read(hlen)))
    (dlen,) = _U32.unpack(fh.read(4))
    op = header.get("op")
    if op is not None and op[0] in (OP_CHUNK, OP_CONNECTION, OP_MSG_DATA):
        data = fh.read(dlen)
        if len(data) < dlen:
            if op[0] == OP_CHUNK and bytes(header.get("compression", b"none")) == b"none":
                return header, memoryview(data), False
            raise ValueError("the file ends inside a chunk")
        return header, memoryview(data), True
    if fh.tell() + dlen > size:
        raise ValueError("the file ends inside a record")
    fh.seek(dlen, 1)
    return header, memoryview(b""), True


def _decompress(header: dict[str, memoryview], data: memoryview) -> memoryview:
    compression = bytes(header.get("compression", b"none")).decode()
    if compression == "none":
        return data
    if compression == "bz2":
        return memoryview(bz2.decompress(data))
    if compression == "lz4":
        import lz4.frame

        return memoryview(lz4.frame.decompress(bytes(data)))
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _chunk_bytes(fh: BinaryIO, start: int, size: int) -> memoryview:
    """Bytes [start, start + size) of the file: a read-only map when large (the map lives as long
    as a view of it does), else read; ValueError when the file ends before them."""
    if size >= MAP_MIN and _CAN_MAP:
        base = start - start % mmap.ALLOCATIONGRANULARITY
        try:
            m = populated_map(fh, base, start + size - base)
        except (OSError, ValueError, io.UnsupportedOperation):
            pass  # past the end of the file (read below says so), or a file that cannot be mapped
        else:
            return memoryview(m)[start - base :]
    fh.seek(start)
    data = fh.read(size)
    if len(data) < size:
        raise ValueError(f"the file ends inside the chunk at byte {start}")
    return memoryview(data)


def supports_indexed_messages(reader) -> bool:
    """Whether a rosbags ROS 1 reader exposes the index `indexed_messages` follows."""
    try:
        from rosbags.rosbag1.reader import decompressors
    except ImportError:
        return False
    return "none" in decompressors and all(hasattr(reader, a) for a in ("indexes", "chunks", "connections"))


def _windows(reader, connections: list, identity, size: int) -> dict[int, tuple[int, int]]:
    """Chunk position -> (start, length) of the file range mapped for it: runs of adjacent
    uncompressed chunks that hold the connections' messages share one range of up to MAP_WINDOW
    bytes, so one map (and one unmap, and one read-ahead hand-off) serves several chunks."""
    wanted = sorted({e.chunk_pos for c in connections for e in reader.indexes[c.id]})
    out: dict[int, tuple[int, int]] = {}
    run: list[int] = []
    start = end = 0

    def close() -> None:
        for pos in run:
            out[pos] = (start, end - start)

    for pos in wanted:
        chunk = reader.chunks[pos]
        stop = chunk.datapos + chunk.datasize
        if chunk.decompressor is not identity or stop > size:
            continue  # read alone (a chunk past the end of the file fails alone, as before)
        if run and pos - end <= WINDOW_GAP and stop - start <= MAP_WINDOW:
            run.append(pos)
            end = max(end, stop)
            continue
        close()
        run, start, end = [pos], chunk.datapos, stop
    close()
    return out


def indexed_batches(fh: BinaryIO, reader, connections: list) -> Iterator[list[IndexedMessage]]:
    """(connection, log time ns, data) of the connections' messages in the order rosbags'
    `Reader.messages` gives them (by time; ties by connection order, then index order), in one
    list per mapped file range (`_windows`) or compressed chunk, each data a view of its chunk:
    uncompressed chunks mapped, compressed ones decompressed once. Raises where rosbags would on
    a damaged chunk (ValueError, struct.error, KeyError, or the decompressor's error), after the
    batch of the messages before the damage."""
    from rosbags.rosbag1.reader import decompressors

    identity = decompressors["none"]
    connmap = {c.id: c for c in reader.connections}
    windows = _windows(reader, connections, identity, os.fstat(fh.fileno()).st_size)
    current, buf = None, memoryview(b"")
    window, wbuf = None, memoryview(b"")
    recent: dict[tuple[int, int] | None, memoryview] = {}
    batch: list[IndexedMessage] = []
    u32 = _U32.unpack_from
    strays = 0  # index entries whose record is a message of another connection (damage)
    # Each entry with its connection id; the key keeps heapq.merge's order (stable on ties).
    entries = [[(e, c.id) for e in reader.indexes[c.id]] for c in connections]
    try:
        for entry, cid in heapq.merge(*entries, key=_entry_key):
            if entry.chunk_pos != current:
                chunk = reader.chunks[entry.chunk_pos]
                where = windows.get(entry.chunk_pos)
                if batch and (where is None or where != window):
                    yield batch
                    batch = []
                if where is not None:
                    if where != window:
                        # The window before stays mapped: messages a little out of time order
                        # step back across a window edge without mapping it again.
                        wbuf = recent[where] if where in recent else _chunk_bytes(fh, *where)
                        recent = {window: recent[window], where: wbuf} if window in recent else {where: wbuf}
                        window = where
                    offset = chunk.datapos - where[0]
                    buf = wbuf[offset : offset + chunk.datasize]
                elif chunk.decompressor is identity:
                    window, buf = None, _chunk_bytes(fh, chunk.datapos, chunk.datasize)
                else:
                    raw = bytes(_chunk_bytes(fh, chunk.datapos, chunk.datasize))
                    window, buf = None, memoryview(chunk.decompressor(raw))
                current = entry.chunk_pos
            pos = entry.offset
            while True:  # connection records may sit between the index's offset and the message
                (hlen,) = u32(buf, pos)
                if pos + 8 + hlen > len(buf):
                    raise ValueError(f"a record header runs past its chunk at byte {chunk.datapos}")
                header = _fields(buf[pos + 4 : pos + 4 + hlen])
                (dlen,) = u32(buf, pos + 4 + hlen)
                start = pos + 8 + hlen
                if start + dlen > len(buf):
                    raise ValueError(f"a record's data runs past its chunk at byte {chunk.datapos}")
                op = header["op"][0]
                if op != OP_CONNECTION:
                    break
                pos = start + dlen
            if op != OP_MSG_DATA:
                raise ValueError(f"the index points at no message in the chunk at byte {chunk.datapos}")
            if u32(header["conn"])[0] != cid:
                strays += 1
                continue
            batch.append((connmap[cid], entry.time, buf[start : start + dlen]))
    except Exception:
        if batch:
            yield batch  # the messages before the damage; the error follows on the next step
        raise
    finally:
        if strays:
            log.warning(
                "%s: %d index entries point at a message of another connection (a damaged chunk); "
                "skipped them",
                getattr(fh, "name", "bag"),
                strays,
            )
    if batch:
        yield batch


def _entry_key(item: tuple[Any, int]) -> Any:
    return item[0]


def indexed_messages(fh: BinaryIO, reader, connections: list) -> Iterator[IndexedMessage]:
    """The messages of `indexed_batches`, one at a time."""
    for batch in indexed_batches(fh, reader, connections):
        yield from batch


class Ros1LinearContainer:
    """A ROS 1 bag without a usable index, read as a stream of records."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.kind = "ros1 bag (no index: read linearly)"
        self._store = get_typestore(Stores.EMPTY)
        self._warned = False
        self._skipped = 0  # damaged connection / message records passed over
        self._topics: dict[str, TopicInfo] | None = None
        with path.open("rb") as fh:
            if fh.read(len(ROS1_MAGIC) + 1) != ROS1_MAGIC + b"\n":
                raise LogReadError("not a ROS 1 bag", path=path)

    def _stream(self) -> Iterator[tuple[str, str, int, memoryview]]:
        """(topic, msgtype, stamp_ns, data) of every message, file order."""
        conns: dict[int, tuple[str, str]] = {}
        size = self.path.stat().st_size
        good = len(ROS1_MAGIC) + 1
        with self.path.open("rb") as fh:
            fh.seek(good)
            while True:
                try:
                    rec = _read_record(fh, size)
                    if rec is None:
                        return
                    header, data, whole = rec
                    op = header["op"][0]
                    if not whole:  # an uncompressed chunk cut short: the records that fit
                        inner: list[tuple[dict[str, memoryview], memoryview, int]] = []
                        with contextlib.suppress(ValueError, struct.error):
                            inner.extend(_records(data))  # keeps the records read before the cut
                        yield from self._messages_of(inner, conns)
                        self._damage(good, size, "the file ends inside a chunk; read its whole records")
                        return
                    inner = list(_records(_decompress(header, data))) if op == OP_CHUNK else []
                    if op in (OP_CONNECTION, OP_MSG_DATA):
                        inner = [(header, data, 0)]
                except (ValueError, KeyError, IndexError, struct.error, OSError, EOFError) as exc:
                    self._damage(good, size, str(exc))
                    return
                except Exception as exc:  # bz2 / lz4 errors of a damaged chunk
                    self._damage(good, size, f"{type(exc).__name__}: {exc}")
                    return
                good = fh.tell()
                yield from self._messages_of(inner, conns)

    def _messages_of(self, records, conns) -> Iterator[tuple[str, str, int, memoryview]]:
        """Messages of whole records; a record whose own fields are damaged is skipped (a warning)."""
        for h, d, _ in records:
            try:
                kind = h["op"][0]
                if kind == OP_CONNECTION:
                    self._connection(h, d, conns)
                    continue
                if kind != OP_MSG_DATA:
                    continue
                (cid,) = _U32.unpack(h["conn"])
                sec, nsec = struct.unpack("<II", h["time"])
            except (ValueError, KeyError, IndexError, struct.error) as exc:
                self._skipped += 1
                if self._skipped == 1:
                    log.warning(
                        "%s: skipped a damaged bag record (%s); messages it describes may be missing",
                        self.path,
                        exc,
                    )
                continue
            if cid in conns:
                topic, msgtype = conns[cid]
                yield topic, msgtype, sec * 1_000_000_000 + nsec, d

    def _connection(self, header, data, conns) -> None:
        from rosbags.typesys import TypesysError, get_types_from_msg

        (cid,) = _U32.unpack(header["conn"])
        fields = _fields(data)
        topic = bytes(header["topic"]).decode()
        msgtype = normalize_msgtype(bytes(fields["type"]).decode())
        conns[cid] = (topic, msgtype)
        if msgtype not in self._store.fielddefs:
            try:
                types = get_types_from_msg(bytes(fields["message_definition"]).decode(), msgtype)
                self._store.register({k: v for k, v in types.items() if k not in self._store.fielddefs})
            except (TypesysError, KeyError, ValueError) as exc:
                log.warning("%s: cannot parse the definition of %s (%s)", self.path, msgtype, exc)

    def _damage(self, offset: int, size: int, why: str) -> None:
        if not self._warned:
            self._warned = True
            log.warning(
                "%s: bag has no index and stops after byte %d of %d (%s); read the messages before it",
                self.path,
                offset,
                size,
                why,
            )

    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is None:
            acc: dict[str, list] = {}
            for topic, msgtype, stamp, _ in self._stream():
                e = acc.setdefault(topic, [msgtype, 0, stamp, stamp])
                e[1] += 1
                e[2], e[3] = min(e[2], stamp), max(e[3], stamp)
            self._topics = {t: TopicInfo(t, e[0], e[1], e[2], e[3]) for t, e in sorted(acc.items())}
        return self._topics

    def time_range(self) -> tuple[int | None, int | None]:
        infos = list(self.topics().values())
        if not infos:
            return (None, None)
        firsts = [i.first_ns for i in infos if i.first_ns is not None]  # all set by the counting pass
        lasts = [i.last_ns for i in infos if i.last_ns is not None]
        return (min(firsts, default=None), max(lasts, default=None))

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        wanted = set(topics)
        for topic, msgtype, stamp, data in self._stream():
            if topic in wanted:
                yield RawMessage(topic, msgtype, stamp, data, "ros1")

    def decode(self, raw: RawMessage) -> object:
        from rosbags.serde import SerdeError

        if raw.msgtype not in self._store.fielddefs:
            raise MessageDecodeError(f"unknown message type {raw.msgtype!r}", path=self.path, topic=raw.topic)
        if (why := definition_mismatch(self._store.fielddefs, raw.msgtype)) is not None:
            raise MessageDecodeError(why, path=self.path, topic=raw.topic)
        try:
            return self._store.deserialize_ros1(raw.data, raw.msgtype)
        except (SerdeError, ValueError, IndexError, KeyError) as exc:
            raise MessageDecodeError(
                f"cannot decode {raw.msgtype}: {exc}", path=self.path, topic=raw.topic
            ) from None
