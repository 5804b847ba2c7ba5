"""JSON-encoded foxglove.PointCloud in MCAP: decoded like a PointCloud2, found as the cloud topic."""

from __future__ import annotations

import base64
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from reader_log_fixtures import TS2, cloud_msg, odom_msg

from sgpr_logs.cli import main
from sgpr_logs.errors import MessageDecodeError, TopicError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.reader.pointcloud2 import decode_pointcloud2

T0 = 1_700_000_000_000_000_000
# foxglove.NumericType (not PointField's order: UINT8 is 1 there, INT8 is 1 in PointField).
FOX = {"u1": 1, "i1": 2, "u2": 3, "i2": 4, "u4": 5, "i4": 6, "f4": 7, "f8": 8}
SCHEMA = {
    "title": "foxglove.PointCloud",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "pose": {"type": "object"},
        "point_stride": {"type": "integer"},
        "fields": {"type": "array"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
RNG = np.random.default_rng(11)


def columns(n: int, nan_rows=(), label_dtype=np.uint32, xyz_dtype=np.float32) -> dict[str, np.ndarray]:
    xyz = RNG.normal(0, 10, size=(n, 3)).astype(xyz_dtype)
    for k, i in enumerate(nan_rows):
        xyz[i, k % 3] = np.nan if k % 2 == 0 else np.inf
    labels = (RNG.integers(0, 260, n) | (RNG.integers(0, 5, n) << 16)).astype(label_dtype)
    return {
        "x": xyz[:, 0],
        "y": xyz[:, 1],
        "z": xyz[:, 2],
        "intensity": RNG.random(n).astype(np.float32),
        "label": labels,
    }


def packed(cols: dict[str, np.ndarray], stride: int) -> tuple[bytes, list[dict]]:
    """Little-endian points of `stride` bytes (fields in order, padding at the end)."""
    offsets, pos = {}, 0
    for name, col in cols.items():
        offsets[name] = pos
        pos += col.dtype.itemsize
    assert stride >= pos
    dtype = np.dtype(
        {
            "names": list(cols),
            "formats": [c.dtype.newbyteorder("<") for c in cols.values()],
            "offsets": list(offsets.values()),
            "itemsize": stride,
        }
    )
    n = len(next(iter(cols.values())))
    arr = np.zeros(n, dtype=dtype)
    for name, col in cols.items():
        arr[name] = col
    fields = [{"name": k, "offset": offsets[k], "type": FOX[c.dtype.str[1:]]} for k, c in cols.items()]
    return arr.tobytes(), fields


def fox_message(stamp_ns: int, frame: str, cols: dict[str, np.ndarray], stride: int = 24, pose=None) -> bytes:
    data, fields = packed(cols, stride)
    msg = {
        "timestamp": {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9},
        "frame_id": frame,
        "pose": pose
        or {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
        "point_stride": stride,
        "fields": fields,
        "data": base64.b64encode(data).decode("ascii"),
    }
    return json.dumps(msg).encode()


def write_fox_mcap(
    path: Path,
    clouds: dict[str, list[tuple[int, bytes]]],
    odom: list[tuple[int, object]] | None = None,
    extra_pc2: list[tuple[int, object]] | None = None,
) -> Path:
    """An MCAP with JSON foxglove.PointCloud channels (and optionally cdr /odom and a PointCloud2)."""
    from mcap.writer import CompressionType, Writer

    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.PointCloud", "jsonschema", json.dumps(SCHEMA).encode())
        records = []
        for topic, msgs in clouds.items():
            cid = w.register_channel(topic, "json", sid)
            records += [(stamp, cid, data) for stamp, data in msgs]
        for topic, msgtype, msgs in (
            ("/odom", "nav_msgs/msg/Odometry", odom),
            ("/points2", "sensor_msgs/msg/PointCloud2", extra_pc2),
        ):
            if not msgs:
                continue
            rsid = w.register_schema(
                msgtype, "ros2msg", TS2.generate_msgdef(msgtype, ros_version=2)[0].encode()
            )
            cid = w.register_channel(topic, "cdr", rsid)
            records += [(stamp, cid, TS2.serialize_cdr(m, msgtype)) for stamp, m in msgs]
        for stamp, cid, data in sorted(records, key=lambda r: (r[0], r[1])):
            w.add_message(cid, stamp, data, stamp)
        w.finish()
    return path


def test_decodes_to_the_same_scan_as_pointcloud2(tmp_path):
    n = 500
    cols = [columns(n, nan_rows=(3, 77, 78, 499)), columns(n), columns(n, nan_rows=(0,))]
    stamps = [T0 + i * 100_000_000 + 123 for i in range(3)]
    path = write_fox_mcap(
        tmp_path / "fox.mcap",
        {"/fox/points": [(s, fox_message(s, "lidar", c)) for s, c in zip(stamps, cols, strict=True)]},
    )
    with open_log(path) as log:
        assert log.roles.cloud_topic == "/fox/points"
        scans = list(log.scans())
    assert [s.stamp_ns for s in scans] == stamps
    for scan, c, stamp in zip(scans, cols, stamps, strict=True):
        ref = decode_pointcloud2(cloud_msg(stamp, "lidar", c, point_step=24))
        np.testing.assert_array_equal(scan.xyz, ref.xyz)
        np.testing.assert_array_equal(scan.labels, ref.labels)
        assert scan.frame_id == "lidar" and scan.xyz.dtype == np.float32 and scan.labels.dtype == np.uint32
    assert scans[0].xyz.shape == (n - 4, 3) and np.isfinite(scans[0].xyz).all()
    keep = np.delete(np.arange(n), [3, 77, 78, 499])
    np.testing.assert_array_equal(scans[0].labels, cols[0]["label"][keep])


def test_foxglove_numeric_types_map_to_the_right_dtypes(tmp_path):
    # UINT16 (3) labels and FLOAT64 (8) coordinates: PointField's 3 would be INT16.
    cols = columns(40, label_dtype=np.uint16, xyz_dtype=np.float64)
    cols["label"][:5] = [65535, 40000, 1, 2, 3]
    path = write_fox_mcap(tmp_path / "t.mcap", {"/c": [(T0, fox_message(T0, "f", cols, stride=40))]})
    with open_log(path) as log:
        (scan,) = list(log.scans())
        text = log.info().to_text()
    assert scan.labels[:5].tolist() == [65535, 40000, 1, 2, 3]
    np.testing.assert_allclose(scan.xyz, np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float32))
    assert "x:float64@0" in text and "label:uint16@28" in text


def test_pose_of_the_cloud_is_applied(tmp_path):
    cols = columns(30)
    pose = {
        "position": {"x": 1.0, "y": -2.0, "z": 0.5},
        "orientation": {"x": 0.0, "y": 0.0, "z": np.sin(np.pi / 4), "w": np.cos(np.pi / 4)},  # 90 deg yaw
    }
    path = write_fox_mcap(tmp_path / "p.mcap", {"/c": [(T0, fox_message(T0, "base", cols, pose=pose))]})
    with open_log(path) as log:
        (scan,) = list(log.scans())
    x, y, z = cols["x"], cols["y"], cols["z"]
    expected = np.stack([-y + 1.0, x - 2.0, z + 0.5], 1)
    np.testing.assert_allclose(scan.xyz, expected, atol=1e-5)


def test_roles_info_and_cloud_topic_option(tmp_path, capsys):
    c = columns(20)
    odom = [
        (T0 + i * 50_000_000, odom_msg(T0 + i * 50_000_000, "odom", "base_link", np.eye(4))) for i in range(5)
    ]
    path = write_fox_mcap(
        tmp_path / "r.mcap", {"/fox/points": [(T0, fox_message(T0, "lidar", c))]}, odom=odom
    )
    with open_log(path) as log:
        assert log.roles.cloud_topic == "/fox/points" and log.roles.pose_topic == "/odom"
    with pytest.raises(SystemExit) as exc:
        main(["info", str(path)])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "/fox/points" in out and "foxglove.PointCloud" in out
    assert "cloud:  /fox/points" in out and "label:uint32@16" in out and "frame 'lidar', 1x20 points" in out

    # A foxglove cloud beside a PointCloud2: ambiguous until --cloud-topic picks one.
    pc2 = [(T0, cloud_msg(T0, "lidar", columns(20)))]
    both = write_fox_mcap(
        tmp_path / "b.mcap", {"/fox/points": [(T0, fox_message(T0, "lidar", c))]}, extra_pc2=pc2
    )
    with pytest.raises(TopicError, match=r"2 PointCloud2 topics.*/fox/points \(foxglove\.PointCloud, 1\)"):
        open_log(both)
    with open_log(both, ReadOptions(cloud_topic="/fox/points")) as log:
        (scan,) = list(log.scans())
        assert scan.topic == "/fox/points" and scan.xyz.shape == (20, 3)
    with open_log(both, ReadOptions(cloud_topic="/points2")) as log:
        assert log.roles.cloud_topic == "/points2"


def test_malformed_messages(tmp_path, caplog):
    good = fox_message(T0, "f", columns(10))
    bad = json.loads(good)
    bad["data"] = "not base64!"
    path = write_fox_mcap(
        tmp_path / "m.mcap",
        {"/c": [(T0, json.dumps(bad).encode()), (T0 + 1, good)]},
    )
    with open_log(path) as log, pytest.raises(MessageDecodeError, match=r"foxglove\.PointCloud JSON") as exc:
        list(log.scans())
    assert exc.value.topic == "/c"
    # After the first cloud, a damaged one is skipped with a warning.
    path = write_fox_mcap(tmp_path / "m2.mcap", {"/c": [(T0, good), (T0 + 1, b"{not json"), (T0 + 2, good)]})
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        assert len(list(log.scans())) == 2
    assert "message 1 skipped" in caplog.text
    no_z = columns(10)
    del no_z["z"]
    path = write_fox_mcap(tmp_path / "z.mcap", {"/c": [(T0, fox_message(T0, "f", no_z, stride=16))]})
    with open_log(path) as log, pytest.raises(MessageDecodeError, match="no field z"):
        list(log.scans())


def test_protobuf_foxglove_cloud_is_a_clear_decode_error(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "pb.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.PointCloud", "protobuf", b"\x00")
        cid = w.register_channel("/c", "protobuf", sid)
        w.add_message(cid, T0, b"\x00\x01", T0)
        w.finish()
    with open_log(path) as log, pytest.raises(MessageDecodeError, match=r"'protobuf'.*not supported"):
        list(log.scans())
