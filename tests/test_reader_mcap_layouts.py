"""MCAP layouts other writers make (definitions only in the data section), damaged length fields,
and paths that are no regular file or whose name is not UTF-8."""

from __future__ import annotations

import logging
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap_rewrite import rewrite_mcap
from reader_log_fixtures import sim_messages, write_log

from sgpr_logs.errors import LogReadError, printable
from sgpr_logs.reader import open_log
from sgpr_logs.reader.containers import open_container
from sgpr_logs.reader.mcap_container import McapContainer
from sgpr_logs.reader.mcap_records import MAGIC, OP_CHANNEL, OP_CHUNK, OP_FOOTER

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_logs" / "town.mcap"
_OP_LEN = struct.Struct("<BQ")


def _top_level(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record up to the footer."""
    out, pos = [], len(MAGIC)
    while True:
        op, length = _OP_LEN.unpack_from(data, pos)
        out.append((pos, op, length))
        if op == OP_FOOTER:
            return out
        pos += _OP_LEN.size + length


def _no_counting(monkeypatch) -> None:
    def fail(self, f):
        raise AssertionError(f"{f}: counted messages though the summary has statistics")

    monkeypatch.setattr(McapContainer, "_counting_pass", fail)


def _scans(path: Path) -> list[tuple[int, np.ndarray, np.ndarray | None]]:
    with open_log(path) as log:
        return [(s.stamp_ns, s.xyz, s.labels) for s in log.scans()]


def test_sample_log_without_repeated_definitions_reads_like_the_original(tmp_path, monkeypatch) -> None:
    """The official writer with repeat_channels=False, repeat_schemas=False leaves channels and
    schemas out of the summary: topics still come from it (no counting pass), the rest from the data."""
    plain = rewrite_mcap(SAMPLE, tmp_path / "norepeat.mcap", repeat_channels=False, repeat_schemas=False)
    data = plain.read_bytes()
    footer = data[-len(MAGIC) - 29 :]
    summary_start = struct.unpack_from("<Q", footer, 9)[0]
    assert summary_start and OP_CHANNEL not in {op for _, op, _ in _top_level(data)}  # all in chunks
    _no_counting(monkeypatch)
    want, got = open_container(SAMPLE), open_container(plain)
    # (first / last stamps of a topic are known at chunk granularity, and the chunks differ)
    assert {t: (i.msgtype, i.count) for t, i in got.topics().items()} == {
        t: (i.msgtype, i.count) for t, i in want.topics().items()
    }
    assert [(t, i.msgtype) for t, i in got.topics().items()][:2] == [
        ("/ground_truth/odom", "nav_msgs/msg/Odometry"),
        ("/lidar/points", "sensor_msgs/msg/PointCloud2"),
    ]
    assert got.time_range() == want.time_range()
    a, b = _scans(SAMPLE), _scans(plain)
    assert len(a) == len(b) == want.topics()["/lidar/points"].count
    for (sa, xa, la), (sb, xb, lb) in zip(a, b, strict=True):
        assert sa == sb
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(la, lb)


# -- damaged length fields ---------------------------------------------------------------------


def _log(tmp_path: Path, fmt: str) -> Path:
    return write_log(tmp_path / "full.mcap", fmt, sim_messages(n_scans=20, points=2000), chunk_size=32 * 1024)


def _put(data: bytearray, offset: int, fmt: str, value: int) -> None:
    struct.pack_into(fmt, data, offset, value)


def _middle_chunk(data: bytes) -> int:
    chunks = [pos for pos, op, _ in _top_level(data) if op == OP_CHUNK]
    return chunks[len(chunks) // 2]


def _damage_chunk_length(data: bytearray) -> None:
    _put(data, _middle_chunk(data) + 1, "<Q", 1 << 62)


def _damage_uncompressed_size(data: bytearray) -> None:
    _put(data, _middle_chunk(data) + _OP_LEN.size + 16, "<Q", 1 << 60)


def _damage_records_length(data: bytearray) -> None:
    pos = _middle_chunk(data) + _OP_LEN.size + 28
    (n,) = struct.unpack_from("<I", data, pos)  # the compression string
    _put(data, pos + 4 + n, "<Q", (1 << 63) - 1)


def _damage_record_in_chunk(data: bytearray) -> None:
    pos = _middle_chunk(data) + _OP_LEN.size + 28
    (n,) = struct.unpack_from("<I", data, pos)
    _put(data, pos + 4 + n + 8 + 1, "<Q", 1 << 61)  # the first record inside the chunk


# case: (format, damage, why). A chunk whose own length is sound (the summary's chunk index confirms
# it) is skipped; after a damaged chunk length, reading goes on at the next chunk the summary indexes.
DAMAGE = {
    "chunk length": ("mcap-zstd", _damage_chunk_length, "runs past the end of the file"),
    "chunk uncompressed size": ("mcap-zstd", _damage_uncompressed_size, "its header says"),
    "chunk records length": ("mcap", _damage_records_length, "run past the chunk"),
    "record length in a chunk": ("mcap", _damage_record_in_chunk, "runs past the end of its chunk"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_length_fields_read_all_that_is_readable_with_a_warning(tmp_path, caplog, case) -> None:
    fmt, damage, why = DAMAGE[case]
    path = _log(tmp_path, fmt)
    data = bytearray(path.read_bytes())
    damage(data)
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        topics = log.topics()
        scans = list(log.scans())
    assert topics["/lidar/points"].count == 20  # from the summary, which is intact
    assert [s.index for s in scans] == list(range(len(scans)))
    assert why in caplog.text
    assert 15 <= len(scans) < 20
    assert "and read on" in caplog.text


def test_a_damaged_length_before_the_chunks_reads_every_indexed_chunk(tmp_path, caplog) -> None:
    path = _log(tmp_path, "mcap-zstd")
    full = _scans(path)
    data = bytearray(path.read_bytes())
    _put(data, len(MAGIC) + 1, "<Q", 1 << 62)  # the header record, the first after the magic
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        got = _scans(path)
    assert len(got) == len(full) == 20  # every chunk, found through the summary's chunk index
    assert f"damaged record at byte {len(MAGIC)}" in caplog.text and "and read on" in caplog.text


def test_damaged_summary_lengths_fall_back_to_counting(tmp_path, caplog) -> None:
    path = _log(tmp_path, "mcap-zstd")
    data = bytearray(path.read_bytes())
    footer_at = len(data) - len(MAGIC) - 29
    summary_start = struct.unpack_from("<Q", data, footer_at + 9)[0]
    _put(data, summary_start + 1, "<Q", 1 << 62)  # the first summary record's length
    bad_length = tmp_path / "bad_length.mcap"
    bad_length.write_bytes(bytes(data))
    _put(data, footer_at + 9, "<Q", 1 << 62)  # summary_start past the end of the file
    bad_start = tmp_path / "bad_start.mcap"
    bad_start.write_bytes(bytes(data))
    for path in (bad_length, bad_start):
        with caplog.at_level(logging.WARNING), open_log(path) as log:
            assert log.topics()["/lidar/points"].count == 20
            assert len(list(log.scans())) == 20


def test_damaged_string_length_in_a_channel_is_damage(tmp_path, caplog) -> None:
    path = write_log(tmp_path / "a.mcap", "mcap", sim_messages(n_scans=3, points=50))
    data = bytearray(path.read_bytes())
    pos = _top_level(bytes(data))[1][0] + _OP_LEN.size + 28  # first chunk's compression string
    (n,) = struct.unpack_from("<I", data, pos)
    inner = pos + 4 + n + 8  # its first record: a schema
    op, _ = _OP_LEN.unpack_from(data, inner)
    assert op == 0x03
    _put(data, inner + _OP_LEN.size + 2, "<I", 0xFFFFFFF0)  # the schema name's length
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        container = open_container(path)
        container.topics()  # the summary repeats the definitions
        assert list(container.messages(container.topics())) == []
    assert "runs past the end of its" in caplog.text


# -- paths that are not regular files, names that are not UTF-8 ---------------------------------


def _cli(*args: str | bytes, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONIOENCODING": "utf-8:strict"}
    return subprocess.run(
        [sys.executable, "-m", "sgpr_logs", *args], cwd=cwd, env=env, capture_output=True, timeout=120
    )


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes on this platform")
def test_a_fifo_is_refused_before_it_is_opened(tmp_path) -> None:
    fifo = tmp_path / "drive.mcap"
    os.mkfifo(fifo)
    with pytest.raises(LogReadError, match="is a named pipe"):
        open_log(fifo)
    bag = tmp_path / "bag"
    bag.mkdir()
    os.mkfifo(bag / "metadata.yaml")
    with pytest.raises(LogReadError, match=r"metadata\.yaml: is a named pipe"):
        open_log(bag)
    for command in ("info", "detect", "graphs"):
        res = _cli(command, str(fifo), cwd=tmp_path)
        err = res.stderr.decode()
        assert res.returncode == 2, err
        assert err.strip().splitlines() == [
            f"error: {fifo}: is a named pipe (FIFO), not a log file: pass a .mcap or .bag file, "
            "or a ROS 2 bag folder"
        ]


@pytest.mark.skipif(not Path("/dev/null").exists(), reason="no /dev/null")
def test_a_device_is_refused(tmp_path) -> None:
    with pytest.raises(LogReadError, match="is a character device"):
        open_log("/dev/null")


def test_printable_escapes_the_bytes_of_a_name_that_is_not_utf8() -> None:
    assert printable(os.fsdecode(b"drive\xff.mcap")) == "drive\\xff.mcap"
    assert printable("caf\u00e9 \ud800") == "caf\u00e9 \\ud800"
    err = LogReadError("no such file or directory", path=os.fsdecode(b"/x/drive\xff.mcap"))
    assert err.one_line().encode("utf-8") == b"/x/drive\\xff.mcap: no such file or directory"


@pytest.mark.skipif(sys.platform != "linux", reason="file names are bytes on Linux")
def test_a_file_name_that_is_not_utf8_reads_and_prints(tmp_path) -> None:
    name = b"drive\xff.mcap"
    path = Path(os.fsdecode(bytes(tmp_path) + b"/" + name))
    write_log(path, "mcap-zstd", sim_messages(n_scans=4, points=300))
    info = _cli("info", os.fsdecode(name), cwd=tmp_path)
    assert info.returncode == 0, info.stderr.decode(errors="replace")
    assert info.stdout.startswith(b"log:       drive\\xff.mcap\n")
    assert b"/lidar/points" in info.stdout
    graphs = _cli("graphs", os.fsdecode(name), cwd=tmp_path)
    assert graphs.returncode == 0, graphs.stderr.decode(errors="replace")
    assert b"Traceback" not in graphs.stderr
    # The status line (stderr) names the folder after the log, its odd byte escaped, never a crash.
    assert b"drive\\udcff.sgpr/graphs" in graphs.stderr
    missing = _cli("detect", os.fsdecode(b"gone\xfe.mcap"), cwd=tmp_path)
    assert missing.returncode == 2
    (line,) = missing.stderr.strip().splitlines()
    assert line.startswith(b"error: gone\\xfe.mcap: ")


def _record(op: int, body: bytes) -> bytes:
    return _OP_LEN.pack(op, len(body)) + body


def _s(text: str | bytes) -> bytes:
    raw = text.encode() if isinstance(text, str) else text
    return struct.pack("<I", len(raw)) + raw


def _hand_made(compression: str, size_field: int | None = None) -> bytes:
    """A minimal MCAP whose one chunk is compressed without the frame's content size (zstd) or
    with it (lz4), as other writers do; `size_field` overrides the chunk's uncompressed size."""
    records = (
        _record(0x03, struct.pack("<H", 1) + _s("pkg/Blob") + _s("ros2msg") + _s(b"uint8[] data"))
        + _record(0x04, struct.pack("<HH", 1, 1) + _s("/blob") + _s("cdr") + struct.pack("<I", 0))
        + b"".join(
            _record(0x05, struct.pack("<HIQQ", 1, i, 10 + i, 5 + i) + bytes([i]) * 3) for i in range(4)
        )
    )
    if compression == "zstd":
        import zstandard

        packed = zstandard.ZstdCompressor(write_content_size=False).compress(records)
    else:
        import lz4.frame

        packed = lz4.frame.compress(records, store_size=True)
    size = len(records) if size_field is None else size_field
    chunk = struct.pack("<QQQI", 10, 13, size, 0) + _s(compression) + struct.pack("<Q", len(packed)) + packed
    return (
        MAGIC
        + _record(0x01, _s("") + _s("hand"))
        + _record(OP_CHUNK, chunk)
        + _record(0x0F, struct.pack("<I", 0))
        + _record(OP_FOOTER, struct.pack("<QQI", 0, 0, 0))
        + MAGIC
    )


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_chunks_compressed_by_other_writers_and_their_damaged_sizes(tmp_path, caplog, compression) -> None:
    good = tmp_path / "good.mcap"
    good.write_bytes(_hand_made(compression))
    container = open_container(good)
    assert {t: (i.msgtype, i.count) for t, i in container.topics().items()} == {"/blob": ("pkg/msg/Blob", 4)}
    got = [(m.log_time_ns, bytes(m.data)) for m in container.messages(["/blob"])]
    assert got == [(10 + i, bytes([i]) * 3) for i in range(4)]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_hand_made(compression, size_field=1 << 60))
    with caplog.at_level(logging.WARNING):
        container = open_container(bad)
        assert container.topics() == {}
    assert "damaged or truncated after byte" in caplog.text
    assert ("its header says 1152921504606846976" if compression == "lz4" else "holds") in caplog.text


def test_a_damaged_chunk_the_summary_indexes_is_skipped_and_reading_goes_on(tmp_path, caplog) -> None:
    path = _log(tmp_path, "mcap-zstd")
    full = _scans(path)
    data = bytearray(path.read_bytes())
    at = _middle_chunk(bytes(data))
    length = _OP_LEN.unpack_from(data, at)[1]
    data[at + length - 40 : at + length - 8] = b"\x5a" * 32  # inside its zstd frame
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        got = _scans(path)
    assert 15 <= len(got) < len(full) == 20
    stamps = [s for s, _, _ in full]
    assert [s for s, _, _ in got][-1] == stamps[-1]  # read on to the end
    assert {s for s, _, _ in got} < set(stamps)
    assert f"damaged chunk at byte {at}" in caplog.text and "read on" in caplog.text
    assert caplog.text.count("damaged chunk") == 1


def test_a_topic_whose_channels_carry_two_types_reads_only_the_listed_type(tmp_path, caplog) -> None:
    src = _log(tmp_path, "mcap-zstd")
    mixed = rewrite_mcap(src, tmp_path / "mixed.mcap", rename={"/ground_truth/odom": "/lidar/points"})
    with caplog.at_level(logging.WARNING), open_log(mixed) as log:
        assert log.topics()["/lidar/points"].msgtype == "sensor_msgs/msg/PointCloud2"
        assert "/lidar/points" in log.info().to_text()
        scans = list(log.scans())
    assert len(scans) == len(_scans(src)) == 20
    assert "carries nav_msgs/msg/Odometry messages beside its sensor_msgs/msg/PointCloud2" in caplog.text
