"""ROS 1 `.bag` files and ROS 2 sqlite3 bag folders, read with rosbags' AnyReader.

Bags without embedded message definitions (old ROS 2 bags) are decoded with the default
ROS 2 Humble type store.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path

from sgpr_logs.errors import LogReadError, MessageDecodeError
from sgpr_logs.reader.containers import RawMessage, TopicInfo
from sgpr_logs.reader.pose_messages import definition_mismatch

log = logging.getLogger(__name__)

BATCHES_AHEAD = 2  # chunks (batches of messages) read ahead of the caller
RUN = 64  # messages per batch where rosbags' own reader yields them one at a time


# Type stores by the definitions they hold: rosbags generates a deserializer per type and store on
# first use (~10 ms for a PointCloud2 bag), so logs opened again in one process share them.
_STORES: OrderedDict[tuple[bool, str], object] = OrderedDict()
_STORES_MAX = 16
_STORES_LOCK = threading.Lock()


def _shared_store(is2: bool, store):
    """The store holding exactly the definitions of `store` that an earlier bag opened, else `store`."""
    key = (is2, repr(sorted(store.fielddefs.items())))
    with _STORES_LOCK:
        shared = _STORES.get(key)
        if shared is None:
            _STORES[key] = shared = store
            if len(_STORES) > _STORES_MAX:
                _STORES.popitem(last=False)
        else:
            _STORES.move_to_end(key)
        return shared


def _runs(it: Iterator) -> Iterator[list]:
    """Consecutive items of `it` in lists of up to RUN; an error follows the items before it."""
    run: list = []
    try:
        for item in it:
            run.append(item)
            if len(run) == RUN:
                yield run
                run = []
    except Exception:
        if run:
            yield run
        raise
    if run:
        yield run


@functools.lru_cache(maxsize=16)
def _ros1_store(definitions: tuple[tuple[str, str, str], ...]):
    """The type store of a ROS 1 bag's connections ((msgtype, definition, md5sum), ...), built
    and checked as rosbags' AnyReader builds it, once per process: parsing the definitions and
    generating their classes costs about 3 ms, each time a bag is opened."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    types: dict = {}
    digests: dict[str, str] = {}
    for msgtype, text, digest in definitions:
        types.update(get_types_from_msg(text, msgtype))
        if digest:
            digests[msgtype] = digest
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    for msgtype, digest in digests.items():
        if (have := store.generate_msgdef(msgtype)[1]) != digest:
            raise AnyReaderError(f"Message type {msgtype!r} hash mismatch {have} != {digest}")
    return store


@functools.cache
def _any_reader():
    """rosbags' AnyReader, whose ROS 1 type store comes from `_ros1_store`."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.interfaces import MessageDefinitionFormat

    class CachedTypesReader(AnyReader):
        def _open(self) -> None:
            if self.is2 or self.stack is None:
                return super()._open()
            for reader in self.readers:
                self.stack.enter_context(reader)
            connections = [c for reader in self.readers for c in reader.connections]
            if any(c.msgdef.format != MessageDefinitionFormat.MSG for c in connections):
                raise AnyReaderError("a ROS 1 connection without a message definition")
            self.connections = connections
            self.typestore = _ros1_store(tuple((c.msgtype, c.msgdef.data, c.digest) for c in connections))
            return None

    return CachedTypesReader


class RosbagsContainer:
    """A rosbags-readable bag, opened once and kept open while the log is used."""

    def __init__(self, path: Path, *, kind: str) -> None:
        from rosbags.highlevel import AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.kind = kind
        self._reader = _any_reader()([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            self._reader.open()
        except (AnyReaderError, OSError, ValueError, KeyError) as exc:
            raise LogReadError(f"cannot open the bag ({exc})", path=path) from None
        except Exception as exc:  # sqlite3 and struct errors of a damaged file
            raise LogReadError(f"cannot open the bag ({type(exc).__name__}: {exc})", path=path) from None
        self._encoding = "cdr" if self._reader.is2 else "ros1"
        self._store = _shared_store(self._reader.is2, self._reader.typestore)
        self._warned = False

    def topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for name, info in self._reader.topics.items():
            msgtype = info.msgtype or ""
            out[name] = TopicInfo(name, msgtype, int(info.msgcount), *self._topic_span(info.connections))
        return dict(sorted(out.items()))

    def _topic_span(self, connections) -> tuple[int | None, int | None]:
        """First and last message time of a topic: from a ROS 1 bag's index, else the bag's range."""
        times = []
        for c in connections:
            index = getattr(c.owner, "indexes", {}).get(c.id)
            if index:
                times += [index[0].time, index[-1].time]
        if times:
            return (min(times), max(times))
        return self.time_range()

    def time_range(self) -> tuple[int | None, int | None]:
        if self._reader.message_count == 0:
            return (None, None)
        return (self._reader.start_time, self._reader.end_time)

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        """The messages of the topics in file order, read (and decompressed) a chunk ahead on a
        worker thread while the caller decodes; one queue hand-off per chunk, not per message."""
        from sgpr_logs.reader.read_ahead import read_ahead

        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        for batch in read_ahead(lambda: self._batches(conns), depth=BATCHES_AHEAD):
            yield from batch

    def _batches(self, conns: list) -> Iterator[list[RawMessage]]:
        from sgpr_logs.reader.ros1_linear import indexed_batches, supports_indexed_messages

        with contextlib.ExitStack() as stack:
            readers = self._reader.readers
            if not self._reader.is2 and len(readers) == 1 and supports_indexed_messages(readers[0]):
                # The same messages in the same order as rosbags' reader, without its copies.
                fh = stack.enter_context(self.path.open("rb"))
                it = indexed_batches(fh, readers[0], conns)
            else:
                it = _runs(self._reader.messages(connections=conns))
            yield from self._guarded(it)

    def _guarded(self, it: Iterator[list]) -> Iterator[list[RawMessage]]:
        encoding = self._encoding
        while True:
            try:
                batch = next(it)
            except StopIteration:
                return
            except Exception as exc:  # a damaged chunk or index ends the stream, with a warning
                if not self._warned:
                    self._warned = True
                    log.warning(
                        "%s: damaged bag (%s: %s); read the messages before it",
                        self.path,
                        type(exc).__name__,
                        exc,
                    )
                return
            yield [RawMessage(c.topic, c.msgtype, int(stamp), data, encoding) for c, stamp, data in batch]

    def decode(self, raw: RawMessage) -> object:
        from rosbags.serde import SerdeError

        store = self._store
        if raw.msgtype not in store.fielddefs:
            raise MessageDecodeError(f"unknown message type {raw.msgtype!r}", path=self.path, topic=raw.topic)
        if (why := definition_mismatch(store.fielddefs, raw.msgtype)) is not None:
            raise MessageDecodeError(why, path=self.path, topic=raw.topic)
        try:
            if self._encoding == "cdr":
                return store.deserialize_cdr(raw.data, raw.msgtype)
            return store.deserialize_ros1(raw.data, raw.msgtype)
        except (SerdeError, ValueError, IndexError) as exc:
            raise MessageDecodeError(
                f"cannot decode {raw.msgtype}: {exc}", path=self.path, topic=raw.topic
            ) from None

    def close(self) -> None:
        if self._reader.stack is not None:
            self._reader.close()
