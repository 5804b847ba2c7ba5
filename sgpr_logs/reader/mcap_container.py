"""MCAP files (bare, or the storage of a ROS 2 bag folder) read as a stream.

The stream reader never needs the summary at the end of the file, so a truncated or damaged
file still gives every message before the damage; a warning says where reading stopped.
Messages come in file order, which is log-time order for every common writer (ros2 bag record,
rosbags, the mcap writers); one chunk at a time is held in memory.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Generator, Iterable, Iterator
from pathlib import Path
from typing import Any

from sgpr_logs.errors import LogReadError, MessageDecodeError
from sgpr_logs.reader.containers import RawMessage, TopicInfo, normalize_msgtype, require_regular_file
from sgpr_logs.reader.foxglove_pointcloud import FOXGLOVE_POINTCLOUD

log = logging.getLogger(__name__)

_ENCODINGS = {"cdr": "cdr", "ros1": "ros1"}


@functools.lru_cache(maxsize=64)
def _schema_store(encoding: str, msgtype: str, schema_encoding: str, text: str):
    """A type store with one schema's types. Cached per process (by the schema text), so the
    deserializers rosbags generates for it are compiled once however many logs are opened."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    if not text.strip():
        return get_typestore(Stores.ROS2_HUMBLE if encoding == "cdr" else Stores.ROS1_NOETIC)
    if schema_encoding == "ros2idl":
        types = {}
        sep = "=" * 80 + "\n"
        for part in text.split(sep):
            if part.startswith("IDL: "):
                part = part.split("\n", 1)[1]
            if part.strip():
                types.update(get_types_from_idl(part))
    else:
        types = get_types_from_msg(text, msgtype)
    store = get_typestore(Stores.EMPTY)
    store.register({k: v for k, v in types.items() if k not in store.fielddefs})
    return store


class McapContainer:
    """One or more MCAP files read in order (a split ROS 2 bag has several)."""

    def __init__(self, files: list[Path], *, kind: str, path: Path, verify_crc: bool = False) -> None:
        self.files = list(files)
        self.verify_crc = verify_crc
        self.kind = kind
        self.path = path
        self._stores: dict[tuple[str, str], Any] = {}  # (encoding, msgtype) -> type store
        self._known: dict[str, set[str]] = {"cdr": set(), "ros1": set()}
        self._warned: set[Path | tuple[Path, str | int]] = set()
        self._chunk_lengths: dict[Path, dict[int, int]] = {}  # file -> chunk offset -> length
        self._topics: dict[str, TopicInfo] | None = None
        self._range: tuple[int | None, int | None] = (None, None)
        for f in self.files:
            self._check_header(f)

    @staticmethod
    def _check_header(f: Path) -> None:
        from sgpr_logs.reader.mcap_records import MAGIC, OP_HEADER

        require_regular_file(f)
        try:
            with f.open("rb") as fh:
                head = fh.read(len(MAGIC) + 1)
        except OSError as exc:
            raise LogReadError(f"cannot read the file ({exc.strerror or exc})", path=f) from None
        if len(head) < len(MAGIC) + 1 or head[: len(MAGIC)] != MAGIC or head[-1] != OP_HEADER:
            raise LogReadError("not a readable MCAP file (no header record after the magic)", path=f)

    # -- index -----------------------------------------------------------------------------

    def _summary_topics(self, f: Path) -> tuple[dict[str, TopicInfo], int | None, int | None] | None:
        """Topics and counts from the summary section, when the file has statistics; channels and
        schemas the summary does not repeat are looked up in the data section. None: count instead."""
        from sgpr_logs.reader.mcap_summary import read_summary

        try:
            with f.open("rb") as fh:
                summary = read_summary(fh, self.verify_crc)
        except OSError:
            return None
        if summary is None:
            return None
        self._chunk_lengths[f] = {c.offset: c.length for c in summary.chunk_indexes}
        if summary.statistics is None:
            return None
        stats = summary.statistics
        if sum(stats.channel_message_counts.values()) != stats.message_count:
            return None  # no per-channel counts (or inconsistent ones): count the messages
        if any(summary.missing_definitions()) and not self._definitions_from_data(f, summary):
            return None
        # Per-channel span at chunk granularity (the chunks that index the channel).
        spans: dict[int, list[int]] = {}
        for ci in summary.chunk_indexes:
            for cid in ci.channel_ids:
                span = spans.setdefault(cid, [ci.start_ns, ci.end_ns])
                span[0] = min(span[0], ci.start_ns)
                span[1] = max(span[1], ci.end_ns)
        out: dict[str, TopicInfo] = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas.get(channel.schema_id)
            msgtype = normalize_msgtype(schema.name) if schema else ""
            count = stats.channel_message_counts.get(cid, 0)
            prev = out.get(channel.topic)
            span = spans.get(cid, [stats.start_ns, stats.end_ns])
            first = span[0] if count else None
            last = span[1] if count else None
            if prev is not None:
                count += prev.count
                first = min((x for x in (first, prev.first_ns) if x is not None), default=None)
                last = max((x for x in (last, prev.last_ns) if x is not None), default=None)
            out[channel.topic] = TopicInfo(
                channel.topic, msgtype or (prev.msgtype if prev else ""), count, first, last
            )
        if not stats.message_count:  # no messages: the statistics' times are zeros, not a span
            return out, None, None
        return out, stats.start_ns, stats.end_ns

    def _definitions_from_data(self, f: Path, summary) -> bool:
        """Fill in the channels and schemas a summary does not repeat from the data section, read
        from the start only until every one is found (writers define them before their first
        message, so usually in the first chunk). False: some are not in the file (or it is damaged
        before them): the caller counts messages instead."""
        from sgpr_logs.reader.mcap_records import ChannelRecord, McapDamageError, SchemaRecord

        try:
            with contextlib.closing(self._batches(f)) as batches:
                for batch in batches:
                    for rec in batch:
                        if isinstance(rec, SchemaRecord):
                            summary.schemas.setdefault(rec.id, rec)
                        elif isinstance(rec, ChannelRecord):
                            summary.channels.setdefault(rec.id, rec)
                    if not any(summary.missing_definitions()):
                        return True
        except McapDamageError:
            return False
        return False

    def _counting_pass(self, f: Path) -> tuple[dict[str, TopicInfo], int | None, int | None]:
        counts: dict[str, list] = {}
        for raw in self._file_messages(f, None):
            entry = counts.get(raw.topic)
            if entry is None:
                counts[raw.topic] = [raw.msgtype, 1, raw.log_time_ns, raw.log_time_ns]
            else:
                entry[1] += 1
                entry[2] = min(entry[2], raw.log_time_ns)
                entry[3] = max(entry[3], raw.log_time_ns)
        out = {t: TopicInfo(t, e[0], e[1], e[2], e[3]) for t, e in counts.items()}
        firsts = [e[2] for e in counts.values()]
        lasts = [e[3] for e in counts.values()]
        return out, (min(firsts) if firsts else None), (max(lasts) if lasts else None)

    def _index(self) -> None:
        topics: dict[str, TopicInfo] = {}
        start: int | None = None
        end: int | None = None
        for f in self.files:
            found = self._summary_topics(f)
            if found is None:
                found = self._counting_pass(f)
            file_topics, s, e = found
            for name, info in file_topics.items():
                prev = topics.get(name)
                if prev is None:
                    topics[name] = info
                else:
                    firsts = [x for x in (prev.first_ns, info.first_ns) if x is not None]
                    lasts = [x for x in (prev.last_ns, info.last_ns) if x is not None]
                    topics[name] = TopicInfo(
                        name,
                        prev.msgtype or info.msgtype,
                        prev.count + info.count,
                        min(firsts) if firsts else None,
                        max(lasts) if lasts else None,
                    )
            if s is not None:
                start = s if start is None else min(start, s)
            if e is not None:
                end = e if end is None else max(end, e)
        self._topics = dict(sorted(topics.items()))
        self._range = (start, end)

    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is None:
            self._index()
        assert self._topics is not None
        return self._topics

    def time_range(self) -> tuple[int | None, int | None]:
        if self._topics is None:
            self._index()
        return self._range

    # -- messages --------------------------------------------------------------------------

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        """The topics' messages in file order. A topic carries one message type (what `topics()`
        lists and the roles were chosen by): channels of another type on the same topic name are
        skipped with a warning, not decoded as the listed type."""
        wanted = set(topics)
        listed = self.topics()
        types = {t: listed[t].msgtype for t in wanted if t in listed}
        for f in self.files:
            for raw in self._file_messages(f, wanted):
                expected = types.get(raw.topic)
                if expected and raw.msgtype and raw.msgtype != expected:
                    if (f, f"type {raw.topic} {raw.msgtype}") not in self._warned:
                        self._warned.add((f, f"type {raw.topic} {raw.msgtype}"))
                        log.warning(
                            "%s: topic %s carries %s messages beside its %s ones; skipped them "
                            "(a topic holds one message type)",
                            f,
                            raw.topic,
                            raw.msgtype,
                            expected,
                        )
                    continue
                yield raw

    def _file_messages(self, f: Path, wanted: set[str] | None) -> Iterator[RawMessage]:
        from sgpr_logs.reader.mcap_records import (
            ChannelRecord,
            DataEndRecord,
            McapDamageError,
            MessageRecord,
            SchemaRecord,
            SkippedChunk,
        )
        from sgpr_logs.reader.read_ahead import read_ahead

        schemas: dict[int, SchemaRecord] = {}
        channels: dict[int, tuple[ChannelRecord, str, str]] = {}
        seen_data_end = False
        orphans: dict[int, int] = {}  # channel id -> messages with no channel record before them
        try:
            for batch in read_ahead(lambda: self._batches(f)):
                for rec in batch:
                    if isinstance(rec, MessageRecord):
                        entry = channels.get(rec.channel_id)
                        if entry is None:
                            orphans[rec.channel_id] = orphans.get(rec.channel_id, 0) + 1
                            continue
                        channel, msgtype, encoding = entry
                        if wanted is not None and channel.topic not in wanted:
                            continue
                        yield RawMessage(channel.topic, msgtype, rec.log_time, rec.data, encoding)
                    elif isinstance(rec, SchemaRecord):
                        schemas[rec.id] = rec
                    elif isinstance(rec, ChannelRecord):
                        schema = schemas.get(rec.schema_id)
                        msgtype = normalize_msgtype(schema.name) if schema else ""
                        encoding = _ENCODINGS.get(rec.message_encoding, rec.message_encoding)
                        channels[rec.id] = (rec, msgtype, encoding)
                        if schema is not None and encoding in self._known:
                            self._register(schema, msgtype, encoding)
                    elif isinstance(rec, DataEndRecord):
                        seen_data_end = True
                    elif isinstance(rec, SkippedChunk) and (f, rec.offset) not in self._warned:
                        self._warned.add((f, rec.offset))
                        if rec.resumed_at is None:
                            log.warning(
                                "%s: damaged chunk at byte %d (%s); skipped its messages and read on "
                                "after it (the summary's chunk index gives its length)",
                                f,
                                rec.offset,
                                rec.why,
                            )
                        else:
                            log.warning(
                                "%s: damaged record at byte %d (%s); skipped to the next chunk the "
                                "summary indexes, at byte %d, and read on",
                                f,
                                rec.offset,
                                rec.why,
                                rec.resumed_at,
                            )
        except McapDamageError as exc:
            self._warn_damage(f, exc.offset, f.stat().st_size, exc.why, seen_data_end)
        if orphans and (f, "orphans") not in self._warned:
            self._warned.add((f, "orphans"))
            log.warning(
                "%s: %d messages skipped: no channel record before them (channel ids %s); "
                "the file breaks the MCAP rule that a channel is defined before its messages",
                f,
                sum(orphans.values()),
                ", ".join(map(str, sorted(orphans))),
            )

    def _batches(self, f: Path) -> Generator[list, None, None]:
        from sgpr_logs.reader.mcap_records import scan_batches

        with f.open("rb") as fh:
            if f not in self._chunk_lengths:  # where the chunks are, to read on past a damaged one
                from sgpr_logs.reader.mcap_summary import read_summary

                summary = read_summary(fh, self.verify_crc)
                self._chunk_lengths[f] = (
                    {c.offset: c.length for c in summary.chunk_indexes} if summary else {}
                )
                fh.seek(0)
            yield from scan_batches(fh, self.verify_crc, self._chunk_lengths[f])

    def _warn_damage(self, f: Path, pos: int, size: int, what: str, complete: bool) -> None:
        if f in self._warned:
            return
        self._warned.add(f)
        if complete:
            log.warning(
                "%s: damaged summary section after byte %d of %d (%s); all messages were read",
                f,
                pos,
                size,
                what,
            )
        else:
            log.warning(
                "%s: damaged or truncated after byte %d of %d (%s); read the messages before it",
                f,
                pos,
                size,
                what,
            )

    # -- decoding --------------------------------------------------------------------------

    def _register(self, schema, msgtype: str, encoding: str) -> None:
        """The type store of a message type, from its channel's schema (the first schema seen for
        a type wins); an empty schema falls back to the default ROS types."""
        if msgtype in self._known[encoding]:
            return
        self._known[encoding].add(msgtype)
        from rosbags.typesys import TypesysError

        text = bytes(schema.data).decode("utf-8", errors="replace")
        try:
            self._stores[(encoding, msgtype)] = _schema_store(encoding, msgtype, schema.encoding, text)
        except (TypesysError, ValueError, KeyError) as exc:
            log.warning("%s: cannot parse the schema of %s (%s)", self.path, msgtype, exc)

    def decode(self, raw: RawMessage) -> object:
        from rosbags.serde import SerdeError

        if raw.encoding == "json" and raw.msgtype == FOXGLOVE_POINTCLOUD:
            from sgpr_logs.reader.foxglove_pointcloud import decode_foxglove_pointcloud

            try:
                return decode_foxglove_pointcloud(raw.data)
            except MessageDecodeError as exc:
                raise MessageDecodeError(exc.message, path=self.path, topic=raw.topic) from None
        if raw.encoding not in self._known:
            raise MessageDecodeError(
                f"message encoding {raw.encoding!r} of {raw.msgtype or 'this topic'} is not supported "
                f"(cdr, ros1, or json {FOXGLOVE_POINTCLOUD})",
                path=self.path,
                topic=raw.topic,
            )
        store = self._stores.get((raw.encoding, raw.msgtype))
        if store is None or raw.msgtype not in store.fielddefs:
            raise MessageDecodeError(f"unknown message type {raw.msgtype!r}", path=self.path, topic=raw.topic)
        try:
            if raw.encoding == "cdr":
                return store.deserialize_cdr(raw.data, raw.msgtype)
            return store.deserialize_ros1(raw.data, raw.msgtype)
        except KeyError as exc:
            raise MessageDecodeError(
                f"unknown message type {raw.msgtype!r} (its definition uses unknown type {exc})",
                path=self.path,
                topic=raw.topic,
            ) from None
        except (SerdeError, ValueError, IndexError) as exc:
            raise MessageDecodeError(
                f"cannot decode {raw.msgtype}: {exc}", path=self.path, topic=raw.topic
            ) from None
