"""Every container written by the rosbags / mcap writers gives the same scans; damage and user mistakes."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from reader_log_fixtures import FORMATS, PC2, TS2, Msg, sim_messages, suffix, write_log, xyz_label_cloud

from sgpr_logs.errors import LogReadError, MessageDecodeError, TopicError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.sync import posed_scans

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def sim():
    return sim_messages(n_scans=6, points=300)


def _clouds(sim):
    return [m.msg for m in sim if m.topic == "/lidar/points"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_each_container_gives_the_written_clouds(tmp_path, sim, fmt):
    path = write_log(tmp_path / f"log{suffix(fmt)}", fmt, sim)
    with open_log(path) as log:
        topics = log.topics()
        assert topics["/lidar/points"].count == 6
        assert topics["/odom"].msgtype == "nav_msgs/msg/Odometry"
        scans = list(log.scans())
        info = log.info()
    assert info.cloud_frame == "lidar"
    assert [f.name for f in info.cloud_fields] == ["x", "y", "z", "intensity", "label"]
    assert [s.index for s in scans] == list(range(6))
    for scan, msg in zip(scans, _clouds(sim), strict=True):
        raw = np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(-1, 5)
        np.testing.assert_array_equal(scan.xyz, raw[:, :3])
        np.testing.assert_array_equal(scan.labels, raw[:, 4].view(np.uint32))
        assert scan.stamp_ns == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert scan.log_time_ns == scan.stamp_ns + 5000
        assert scan.topic == "/lidar/points" and scan.frame_id == "lidar"


def test_stamp_source_log_uses_log_time(tmp_path, sim):
    path = write_log(tmp_path / "log.mcap", "mcap", sim)
    with open_log(path, ReadOptions(stamp_source="log")) as log:
        scans = list(log.scans())
    assert all(s.stamp_ns == s.log_time_ns for s in scans)
    assert scans[0].stamp_ns % 1_000_000 == 5000


def test_ros2_folder_opened_by_metadata_or_db3(tmp_path, sim):
    folder = write_log(tmp_path / "bag", "ros2-sqlite3", sim)
    db3 = next(folder.glob("*.db3"))
    for target in (folder, folder / "metadata.yaml", db3):
        with open_log(target) as log:
            assert log.kind == "ros2 bag (sqlite3)"
            assert len(list(log.scans())) == 6


def test_old_ros2_bag_without_definitions_uses_default_types(tmp_path, sim):
    import sqlite3

    folder = write_log(tmp_path / "old", "ros2-sqlite3", sim)
    db3 = next(folder.glob("*.db3"))
    con = sqlite3.connect(db3)
    tables = {r[0] for r in con.execute("select name from sqlite_master where type='table'")}
    if "message_definitions" in tables:
        con.execute("delete from message_definitions")
    con.commit()
    con.close()
    meta = folder / "metadata.yaml"
    meta.write_text(meta.read_text().replace("type_description_hash: RIHS01_", "type_description_hash: x"))
    with open_log(folder) as log:
        assert all(c.msgdef.format.name == "NONE" for c in log.container._reader.connections)
        assert len(list(log.scans())) == 6


def test_mcap_with_empty_schemas_uses_default_types(tmp_path, sim):
    from mcap.writer import Writer

    path = tmp_path / "noschema.mcap"
    clouds = [m for m in sim if m.topic == "/lidar/points"]
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(PC2, "ros2msg", b"")
        cid = w.register_channel("/lidar/points", "cdr", sid)
        for m in clouds:
            w.add_message(cid, m.log_time_ns, TS2.serialize_cdr(m.msg, PC2), m.log_time_ns)
        w.finish()
    with open_log(path) as log:
        scans = list(log.scans())
    assert len(scans) == 6 and scans[0].num_points == 300


@pytest.fixture(params=["mapped", "read"])
def record_io(request, monkeypatch):
    """MCAP records memory-mapped (every record, however small) or read into memory."""
    from sgpr_logs.reader import mcap_records

    monkeypatch.setattr(mcap_records, "MAP_MIN", 0 if request.param == "mapped" else 1 << 62)
    return request.param


@pytest.mark.parametrize("fmt", ["mcap", "mcap-zstd"])
def test_mapped_and_read_records_give_the_same_scans(tmp_path, fmt, monkeypatch):
    from sgpr_logs.reader import mcap_records

    msgs = sim_messages(n_scans=8, points=1500)
    path = write_log(tmp_path / "log.mcap", fmt, msgs, chunk_size=32 * 1024)
    got = {}
    for mode, map_min in (("mapped", 0), ("read", 1 << 62)):
        monkeypatch.setattr(mcap_records, "MAP_MIN", map_min)
        with open_log(path) as log:
            got[mode] = [(s.stamp_ns, s.xyz, s.labels) for s in log.scans()]
    assert len(got["mapped"]) == len(got["read"]) == 8
    for (sa, xa, la), (sb, xb, lb) in zip(got["mapped"], got["read"], strict=True):
        assert sa == sb
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(la, lb)


@pytest.mark.parametrize("fmt", ["mcap", "mcap-zstd"])
def test_truncated_mcap_reads_what_is_before_the_damage(tmp_path, fmt, caplog, record_io):
    msgs = sim_messages(n_scans=20, points=2000)
    path = write_log(tmp_path / "full.mcap", fmt, msgs, chunk_size=32 * 1024)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    with caplog.at_level(logging.WARNING), open_log(cut) as log:
        scans = list(log.scans())
    assert 5 <= len(scans) < 20
    assert [s.index for s in scans] == list(range(len(scans)))
    full = [m.msg for m in msgs if m.topic == "/lidar/points"]
    np.testing.assert_array_equal(
        scans[-1].xyz[:3, 0], np.frombuffer(bytes(full[len(scans) - 1].data), "<f4")[:15:5]
    )
    assert "truncated after byte" in caplog.text
    assert caplog.text.count("truncated after byte") == 1  # once per file, not once per pass


def test_damaged_mcap_chunk_stops_with_warning(tmp_path, caplog, record_io):
    msgs = sim_messages(n_scans=20, points=2000)
    path = write_log(tmp_path / "full.mcap", "mcap-zstd", msgs, chunk_size=32 * 1024)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b"\xff" * 64
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions(verify_crc=True)) as log:
        scans = list(log.scans())
    assert 0 < len(scans) < 20
    assert "CRC" in caplog.text and "damaged" in caplog.text


def test_user_mistakes_are_one_line_errors(tmp_path):
    with pytest.raises(LogReadError, match="no such file"):
        open_log(tmp_path / "missing.mcap")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(LogReadError, match="not a ROS 2 bag"):
        open_log(tmp_path / "empty_dir")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not a log at all")
    with pytest.raises(LogReadError, match="unknown magic"):
        open_log(junk)
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    with pytest.raises(LogReadError, match="empty"):
        open_log(empty)
    bad_mcap = tmp_path / "bad.mcap"
    bad_mcap.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(LogReadError, match="not a readable MCAP"):
        open_log(bad_mcap)


def test_truncated_ros1_bag_is_read_linearly_up_to_the_damage(tmp_path, caplog):
    msgs = sim_messages(n_scans=12, points=2000)
    path = write_log(tmp_path / "log.bag", "ros1", msgs)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) * 6 // 10])
    with caplog.at_level(logging.WARNING), open_log(cut) as log:
        assert log.kind.startswith("ros1 bag (no index")
        scans = list(log.scans())
        posed = list(posed_scans(log))
    assert 3 <= len(scans) < 12 and len(posed) >= 2
    clouds = [m.msg for m in msgs if m.topic == "/lidar/points"]
    first_x = np.frombuffer(bytes(clouds[len(scans) - 1].data), "<f4")[:20:5]
    np.testing.assert_array_equal(scans[-1].xyz[:4, 0], first_x)
    assert "stops after byte" in caplog.text and "reading the bag linearly" in caplog.text
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\xff" * 100)
    with pytest.raises(TopicError):
        open_log(junk)


def test_unsupported_message_encoding_is_decode_error(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "proto.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(PC2, "ros2msg", TS2.generate_msgdef(PC2, ros_version=2)[0].encode())
        cid = w.register_channel("/points", "protobuf", sid)
        w.add_message(cid, T0, b"\x00\x01\x02", T0)
        w.finish()
    with open_log(path) as log, pytest.raises(MessageDecodeError, match="not supported"):
        list(log.scans())


def test_unknown_message_type_is_decode_error(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "custom.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", b"this is not a msg definition !!")
        cid = w.register_channel("/points", "cdr", sid)
        w.add_message(cid, T0, b"\x00\x01\x00\x00", T0)
        w.finish()
    with open_log(path) as log, pytest.raises(MessageDecodeError) as err:
        list(log.scans())
    assert "/points" in str(err.value)


def test_scans_stream_one_cloud_at_a_time(tmp_path):
    """Memory stays bounded: earlier scans are not kept alive by the reader."""
    import gc
    import weakref

    msgs = [
        Msg("/c", PC2, T0 + i, xyz_label_cloud(T0 + i, "l", np.ones((1000, 3), np.float32)))
        for i in range(30)
    ]
    path = write_log(tmp_path / "s.mcap", "mcap", msgs)
    with open_log(path) as log:
        refs = []
        for scan in log.scans():
            refs.append(weakref.ref(scan.xyz))
        del scan
        gc.collect()
        assert sum(r() is not None for r in refs) <= 1


def test_copy_of_a_ros2_folder_reads_the_same(tmp_path, sim):
    folder = write_log(tmp_path / "bag", "ros2-mcap", sim)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    with open_log(copy) as a, open_log(folder) as b:
        assert [s.stamp_ns for s in a.scans()] == [s.stamp_ns for s in b.scans()]


def test_one_undecodable_cloud_is_skipped_but_a_bad_first_cloud_is_an_error(tmp_path, caplog):
    def clouds(bad: int) -> list[Msg]:
        out = []
        for i in range(5):
            msg = xyz_label_cloud(T0 + i, "l", np.full((20, 3), i, np.float32))
            data = TS2.serialize_cdr(msg, PC2)
            out.append(Msg("/c", PC2, T0 + i, bytes(data[:40]) if i == bad else msg))
        return out

    path = write_log(tmp_path / "bad2.mcap", "mcap", clouds(bad=2))
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        scans = list(log.scans())
    assert [s.index for s in scans] == [0, 1, 3, 4]
    assert any("message 2 skipped" in r.getMessage() for r in caplog.records)
    path = write_log(tmp_path / "bad0.mcap", "mcap", clouds(bad=0))
    with open_log(path) as log, pytest.raises(MessageDecodeError, match="/c"):
        list(log.scans())


def test_two_streams_of_one_zstd_log_read_together(tmp_path):
    """Each stream has its own read-ahead thread (and zstd decompressor); interleaved, both are whole."""
    msgs = sim_messages(n_scans=10, points=1500)
    path = write_log(tmp_path / "z.mcap", "mcap-zstd", msgs, chunk_size=16 * 1024)
    with open_log(path) as a, open_log(path) as b:
        pairs = list(zip(a.scans(), b.scans(), strict=True))
    assert len(pairs) == 10
    for sa, sb in pairs:
        assert sa.stamp_ns == sb.stamp_ns
        np.testing.assert_array_equal(sa.xyz, sb.xyz)
        np.testing.assert_array_equal(sa.labels, sb.labels)


def _write_bag(path, compression: str, chunk_threshold: int):
    """A ROS 1 bag: clouds of two publishers on one topic plus odometry, equal stamps across
    connections and messages written out of time order, chunks of a few messages."""
    from reader_log_fixtures import TS1, to_ros1
    from rosbags.rosbag1 import Writer

    msgs = sim_messages(n_scans=8, points=1500)
    w = Writer(path)
    if compression != "none":
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    w.chunk_threshold = chunk_threshold
    with w:
        cloud_a = w.add_connection("/lidar/points", PC2, typestore=TS1, callerid="/a")
        cloud_b = w.add_connection("/lidar/points", PC2, typestore=TS1, callerid="/b")
        others = {}
        for i, m in enumerate(msgs):
            data = TS1.serialize_ros1(to_ros1(m.msg), m.msgtype)
            if m.topic == "/lidar/points":
                w.write(cloud_a if i % 2 else cloud_b, m.log_time_ns, data)
                w.write(cloud_b if i % 2 else cloud_a, m.log_time_ns, data)  # the same stamp twice
            else:
                if m.topic not in others:
                    others[m.topic] = w.add_connection(m.topic, m.msgtype, typestore=TS1)
                w.write(others[m.topic], m.log_time_ns - (7 if i % 3 else 0), data)
    return path


def _raw_messages(path, topics, zero_copy: bool, monkeypatch):
    from sgpr_logs.reader import ros1_linear
    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    with monkeypatch.context() as m:
        if not zero_copy:
            m.setattr(ros1_linear, "supports_indexed_messages", lambda reader: False)
        c = RosbagsContainer(path, kind="ros1 bag")
        try:
            out = [(r.topic, r.msgtype, r.log_time_ns, bytes(r.data)) for r in c.messages(topics)]
            first = next(iter(c.messages(topics)), None)
            kind = type(first.data) if first is not None else None
        finally:
            c.close()
    return out, kind


@pytest.mark.parametrize("compression", ["none", "bz2"])
@pytest.mark.parametrize("map_min", [0, 1 << 40])  # every chunk mapped / every chunk read
@pytest.mark.parametrize("map_window", [0, 200_000, 16 << 20])  # chunks alone / a few / all together
def test_ros1_messages_without_copies_are_rosbags_messages(
    tmp_path, monkeypatch, compression, map_min, map_window
):
    from sgpr_logs.reader import ros1_linear

    monkeypatch.setattr(ros1_linear, "MAP_MIN", map_min)
    monkeypatch.setattr(ros1_linear, "MAP_WINDOW", map_window)
    path = _write_bag(tmp_path / "b.bag", compression, chunk_threshold=64 * 1024)
    for topics in (["/lidar/points"], ["/lidar/points", "/odom", "/tf", "/tf_static"], ["/odom"]):
        fast, kind = _raw_messages(path, topics, True, monkeypatch)
        slow, slow_kind = _raw_messages(path, topics, False, monkeypatch)
        assert kind is memoryview and slow_kind is bytes  # the fast path really ran
        assert len(fast) > 8 and fast == slow
    scans = {}
    for zero_copy in (True, False):
        with monkeypatch.context() as m:
            if not zero_copy:
                m.setattr(ros1_linear, "supports_indexed_messages", lambda reader: False)
            with open_log(path) as log:
                scans[zero_copy] = list(log.scans())
    assert len(scans[True]) == len(scans[False]) == 16
    for a, b in zip(scans[True], scans[False], strict=True):
        assert (a.stamp_ns, a.topic, a.index) == (b.stamp_ns, b.topic, b.index)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.labels, b.labels)


@pytest.mark.parametrize("compression", ["none", "bz2"])
def test_damaged_chunk_of_an_indexed_ros1_bag(tmp_path, monkeypatch, caplog, compression):
    """A chunk broken in the middle of the file (index intact): the messages before it, a warning,
    the same with and without copies."""
    from rosbags.highlevel import AnyReader

    path = _write_bag(tmp_path / "b.bag", compression, chunk_threshold=64 * 1024)
    topics = ["/lidar/points", "/odom", "/tf", "/tf_static"]
    whole, _ = _raw_messages(path, topics, True, monkeypatch)
    with AnyReader([path]) as r:
        chunks = sorted(r.readers[0].chunks.values(), key=lambda c: c.datapos)
    chunk = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[chunk.datapos : chunk.datapos + 64] = b"\xff" * 64  # a record header (or bz2 stream) broken
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        fast, _ = _raw_messages(path, topics, True, monkeypatch)
        slow, _ = _raw_messages(path, topics, False, monkeypatch)
    assert 0 < len(fast) < len(whole) and fast == slow and fast == whole[: len(fast)]
    assert "damaged bag" in caplog.text


def test_adjacent_ros1_chunks_share_one_map_and_one_batch(tmp_path, monkeypatch):
    """Uncompressed chunks next to each other are mapped as one range and handed over as one
    batch, in rosbags' order; a range never passes MAP_WINDOW (unless one chunk does)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1.reader import decompressors

    from sgpr_logs.reader import ros1_linear

    monkeypatch.setattr(ros1_linear, "MAP_WINDOW", 200_000)
    path = _write_bag(tmp_path / "b.bag", "none", chunk_threshold=64 * 1024)
    with AnyReader([path]) as r, path.open("rb") as fh:
        reader = r.readers[0]
        conns = list(r.connections)
        windows = ros1_linear._windows(reader, conns, decompressors["none"], path.stat().st_size)
        batches = list(ros1_linear.indexed_batches(fh, reader, conns))
        expected = [(c.id, t, bytes(d)) for c, t, d in r.messages(connections=conns)]
        chunks = dict(reader.chunks)
    ranges = set(windows.values())
    assert len(windows) == len(chunks) > len(ranges) > 1
    for start, size in ranges:
        inside = [chunks[p] for p, w in windows.items() if w == (start, size)]
        assert size <= 200_000 or len(inside) == 1
        assert start == min(c.datapos for c in inside)
        assert start + size == max(c.datapos + c.datasize for c in inside)
    assert len(ranges) <= len(batches) < len(expected)
    assert [(c.id, t, bytes(d)) for b in batches for c, t, d in b] == expected


def test_ros1_maps_are_the_file_bytes_however_their_pages_are_faulted_in(tmp_path, monkeypatch):
    """madvise(MADV_POPULATE_READ) off the GIL, MAP_POPULATE where libc has no madvise, and a
    kernel refusing the advice (EINVAL: MAP_POPULATE from then on) all map the same bytes. Each
    path is forced, so this holds whatever this machine's libc and kernel support."""
    import ctypes
    import errno

    from sgpr_logs.reader import file_maps, ros1_linear

    path = tmp_path / "bytes.bin"
    data = np.random.default_rng(3).integers(0, 256, 3 << 20, dtype=np.uint8).tobytes()
    path.write_bytes(data)
    start, size = 70_001, (2 << 20) + 5
    advised = []

    def accepted(addr, length, advice):
        advised.append((length, advice))
        return 0

    def refused(addr, length, advice):
        advised.append((length, advice))
        ctypes.set_errno(errno.EINVAL)
        return -1

    for madvise in (None, False, accepted, refused):
        advised.clear()
        monkeypatch.setattr(file_maps, "_madvise", madvise)
        with path.open("rb") as fh:
            view = ros1_linear._chunk_bytes(fh, start, size)
        assert isinstance(view.obj, ros1_linear.mmap.mmap) and bytes(view) == data[start : start + size]
        if madvise is None:  # this machine's own answer, whichever it is: looked up once
            assert file_maps._madvise is False or callable(file_maps._madvise)
        if madvise is False:
            assert advised == [] and file_maps._madvise is False
        if madvise is accepted:
            assert [a for _, a in advised] == [file_maps._MADV_POPULATE_READ]
            assert file_maps._madvise is accepted  # kept for the next map
        if madvise is refused:
            assert len(advised) == 1 and file_maps._madvise is False  # MAP_POPULATE from now on


def test_ros1_type_store_is_built_once_and_checked_like_rosbags(tmp_path):
    """A bag opened again reuses its parsed definitions; a connection whose md5sum does not match
    its definition fails to open as it does in rosbags' own AnyReader."""
    from reader_log_fixtures import TS1, to_ros1
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag1 import Writer

    from sgpr_logs.reader import rosbags_container
    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    msgs = sim_messages(n_scans=2, points=100)
    path = write_log(tmp_path / "one.bag", "ros1", msgs)
    RosbagsContainer(path, kind="ros1 bag").close()
    hits = rosbags_container._ros1_store.cache_info().hits
    c = RosbagsContainer(path, kind="ros1 bag")
    assert rosbags_container._ros1_store.cache_info().hits == hits + 1
    with AnyReader([path]) as plain:
        assert c._reader.typestore.fielddefs == plain.typestore.fielddefs
        assert [x.msgtype for x in c._reader.connections] == [x.msgtype for x in plain.connections]
    c.close()

    bad = tmp_path / "bad.bag"
    cloud = next(m for m in msgs if m.topic == "/lidar/points")
    with Writer(bad) as w:
        msgdef, _ = TS1.generate_msgdef(PC2)
        conn = w.add_connection("/lidar/points", PC2, msgdef=msgdef, md5sum="0" * 32)
        w.write(conn, cloud.log_time_ns, TS1.serialize_ros1(to_ros1(cloud.msg), PC2))
    with pytest.raises(AnyReaderError, match="hash mismatch") as theirs, AnyReader([bad]):
        pass
    with pytest.raises(AnyReaderError, match="hash mismatch") as ours, rosbags_container._any_reader()([bad]):
        pass
    assert str(ours.value) == str(theirs.value)
    with pytest.raises(LogReadError, match="hash mismatch"):
        RosbagsContainer(bad, kind="ros1 bag")


def test_bags_with_the_same_definitions_share_one_type_store(tmp_path):
    """rosbags' generated deserializers are kept across opens of bags whose definitions match."""
    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    msgs = sim_messages(n_scans=2, points=100)
    one = write_log(tmp_path / "one.bag", "ros1", msgs)
    two = write_log(tmp_path / "two.bag", "ros1", msgs)
    clouds_only = write_log(tmp_path / "three.bag", "ros1", [m for m in msgs if m.topic == "/lidar/points"])
    stores = []
    for path in (one, two, clouds_only):
        c = RosbagsContainer(path, kind="ros1 bag")
        stores.append(c._store)
        first = next(iter(c.messages(["/lidar/points"])))
        cloud = c.decode(first)
        np.testing.assert_array_equal(np.asarray(cloud.data), np.asarray(_clouds(msgs)[0].data))
        c.close()
    assert stores[0] is stores[1] and stores[2] is not stores[0]
