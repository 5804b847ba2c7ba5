"""The private rosbags API the readers build on, checked so that a rosbags release that changes it
fails here, loudly and by name, instead of reading bags wrongly or slowly.

`reader/rosbags_container.py` overrides `AnyReader._open` (the ROS 1 type store, cached per
process) and `reader/ros1_linear.py` walks a ROS 1 reader's `indexes` and `chunks` with
`rosbags.rosbag1.reader.decompressors`. pyproject.toml pins rosbags to the releases these tests pass
on; widen the pin only after running them on the new release.
"""

from __future__ import annotations

import inspect
from importlib.metadata import version
from pathlib import Path

import pytest
from reader_log_fixtures import sim_messages, write_log

CHANGED = "rosbags {v} changed the private API sgpr-logs overrides ({what}); see {here}"


def _fail(what: str) -> str:
    return CHANGED.format(v=version("rosbags"), what=what, here="tests/test_dependency_internals.py")


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    msgs = sim_messages(n_scans=3, points=50)
    return write_log(tmp_path_factory.mktemp("bag") / "drive.bag", "ros1", msgs, chunk_size=4096)


def test_anyreader_open_still_delegates_to_the_open_we_override(bag: Path) -> None:
    from rosbags.highlevel import AnyReader

    assert callable(getattr(AnyReader, "_open", None)), _fail("AnyReader._open is gone")
    assert list(inspect.signature(AnyReader._open).parameters) == ["self"], _fail(
        "AnyReader._open takes arguments"
    )
    assert "self._open()" in inspect.getsource(AnyReader.open), _fail("AnyReader.open no longer calls _open")
    reader = AnyReader([bag])
    for name in ("is2", "stack", "readers", "connections", "typestore"):
        assert hasattr(reader, name), _fail(f"AnyReader has no attribute {name!r}")
    assert reader.stack is None and reader.is2 is False, _fail("AnyReader.stack / is2 before open")


def test_ros1_reader_index_and_chunks_keep_their_shape(bag: Path) -> None:
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.rosbag1 import Reader
    from rosbags.rosbag1.reader import decompressors

    from sgpr_logs.reader.ros1_linear import supports_indexed_messages

    assert "none" in decompressors, _fail("rosbag1.reader.decompressors has no 'none'")
    with Reader(bag) as reader:
        assert supports_indexed_messages(reader), _fail("a ROS 1 reader without indexes / chunks")
        conn = reader.connections[0]
        for name in ("id", "topic", "msgtype", "digest", "msgdef"):
            assert hasattr(conn, name), _fail(f"Connection has no attribute {name!r}")
        assert conn.msgdef.format == MessageDefinitionFormat.MSG and conn.msgdef.data, _fail("msgdef")
        entries = reader.indexes[conn.id]
        assert entries, _fail("Reader.indexes holds no entries for a written connection")
        for name in ("chunk_pos", "offset", "time"):
            assert hasattr(entries[0], name), _fail(f"index entries have no {name!r}")
        entries_sorted = sorted(entries)  # heapq.merge of the indexes needs them ordered by time
        assert [e.time for e in entries_sorted] == sorted(e.time for e in entries), _fail("index order")
        chunk = reader.chunks[entries[0].chunk_pos]
        for name in ("datapos", "datasize", "decompressor"):
            assert hasattr(chunk, name), _fail(f"chunks have no {name!r}")


def test_typestore_calls_we_make_still_exist() -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    for name in ("fielddefs", "register", "generate_msgdef", "deserialize_ros1", "deserialize_cdr"):
        assert hasattr(store, name), _fail(f"Typestore has no {name!r}")
    assert callable(get_types_from_msg)


def test_our_reader_reads_what_rosbags_own_reader_reads(bag: Path) -> None:
    """The behaviour the overrides must keep: the same type store, connections and messages."""
    from rosbags.highlevel import AnyReader

    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    ours = RosbagsContainer(bag, kind="ros1 bag")
    try:
        with AnyReader([bag]) as plain:
            assert ours._reader.typestore.fielddefs == plain.typestore.fielddefs, _fail("type store")
            topics = sorted({c.topic for c in plain.connections})
            want = [(c.topic, t, bytes(d)) for c, t, d in plain.messages(connections=plain.connections)]
        got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in ours.messages(topics)]
        assert got == want, _fail("messages differ from AnyReader.messages")
        clouds = [m for m in ours.messages(["/lidar/points"])]
        assert len(clouds) == 3 and ours.decode(clouds[0]).width > 0
    finally:
        ours.close()


def test_mcap_writer_still_takes_its_compressor_from_the_module_we_swap(tmp_path: Path) -> None:
    """`simulate --zstd-level` swaps `mcap.writer.zstandard` (mcap's Writer has no level option)."""
    import mcap.writer
    from mcap.reader import make_reader

    from sgpr_logs.simulation import log_writer

    assert hasattr(mcap.writer, "zstandard"), (
        f"mcap {version('mcap')} no longer imports zstandard in mcap.writer: `simulate --zstd-level` "
        "cannot set the level; see sgpr_logs/simulation/log_writer.py"
    )
    calls = []

    class Spy(log_writer._ZstdLevel):
        def compress(self, data: bytes) -> bytes:
            calls.append(len(data))
            return super().compress(data)

    saved = mcap.writer.zstandard
    mcap.writer.zstandard = Spy(1)
    try:
        with open(tmp_path / "x.mcap", "wb") as fh:
            w = mcap.writer.Writer(fh, compression=mcap.writer.CompressionType.ZSTD)
            w.start()
            sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
            ch = w.register_channel(topic="/t", message_encoding="json", schema_id=sid)
            w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
            w.finish()
    finally:
        mcap.writer.zstandard = saved
    assert calls, f"mcap {version('mcap')} compresses chunks without mcap.writer.zstandard"
    with open(tmp_path / "x.mcap", "rb") as fh:
        assert [m.data for _, _, m in make_reader(fh).iter_messages()] == [b"{}"]
