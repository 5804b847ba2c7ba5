"""Damaged logs found by benchmarks/fuzz_logs.py, each cut down to a small constructed case."""

from __future__ import annotations

import json
import logging
import struct
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import MessageDecodeError
from sgpr_logs.reader.containers import ROS1_MAGIC
from sgpr_logs.reader.foxglove_pointcloud import decode_foxglove_pointcloud
from sgpr_logs.reader.pose_messages import ODOMETRY, pose_samples
from sgpr_logs.reader.ros1_linear import Ros1LinearContainer

STRING_DEF = "string data\n"


def _field(name: str, value: bytes) -> bytes:
    item = name.encode() + b"=" + value
    return struct.pack("<I", len(item)) + item


def _record(fields: bytes, data: bytes) -> bytes:
    return struct.pack("<I", len(fields)) + fields + struct.pack("<I", len(data)) + data


def _connection(cid: int, topic: str, data: bytes | None = None) -> bytes:
    header = _field("op", b"\x07") + _field("conn", struct.pack("<I", cid)) + _field("topic", topic.encode())
    if data is None:
        data = _field("type", b"std_msgs/String") + _field("md5sum", b"0" * 32)
        data += _field("message_definition", STRING_DEF.encode())
    return _record(header, data)


def _message(cid: int, sec: int, text: bytes) -> bytes:
    header = _field("op", b"\x02") + _field("conn", struct.pack("<I", cid))
    header += _field("time", struct.pack("<II", sec, 0))
    return _record(header, struct.pack("<I", len(text)) + text)


def test_linear_ros1_reader_skips_a_connection_whose_fields_are_cut(tmp_path, caplog):
    """A bit flip left a connection record's data ending inside a field length (struct.error)."""
    bag = tmp_path / "damaged.bag"
    bad = _connection(0, "/broken", data=_field("type", b"std_msgs/String") + b"\x05\x00")
    bag.write_bytes(
        ROS1_MAGIC + b"\n" + bad + _connection(1, "/chatter") + _message(1, 5, b"hi") + _message(0, 6, b"x")
    )
    with caplog.at_level(logging.WARNING):
        topics = Ros1LinearContainer(bag).topics()
    assert list(topics) == ["/chatter"] and topics["/chatter"].count == 1
    assert caplog.text.count("skipped a damaged bag record") == 1


def test_linear_ros1_reader_skips_a_message_without_its_time_field(tmp_path, caplog):
    bag = tmp_path / "damaged.bag"
    no_time = _record(_field("op", b"\x02") + _field("conn", struct.pack("<I", 0)), b"\x00" * 4)
    short_conn = _record(_field("op", b"\x02") + _field("conn", b"\x00") + _field("time", bytes(8)), b"")
    bag.write_bytes(
        ROS1_MAGIC + b"\n" + _connection(0, "/chatter") + no_time + short_conn + _message(0, 7, b"a")
    )
    with caplog.at_level(logging.WARNING):
        topics = Ros1LinearContainer(bag).topics()
    assert topics["/chatter"].count == 1 and topics["/chatter"].first_ns == 7_000_000_000
    assert "skipped a damaged bag record" in caplog.text


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("point_stride", "1e400"),  # json reads inf: int(inf) is an OverflowError
        ("timestamp", '{"sec": 1e400}'),
        ("fields", '[{"name": "x", "offset": -1e400, "type": 7}]'),
        ("pose", '{"orientation": {"x": 1e400}}'),
    ],
)
def test_foxglove_pointcloud_with_infinite_numbers_is_a_decode_error(key, value):
    msg = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "lidar", "point_stride": 12, "data": ""}
    msg["fields"] = [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate("xyz")]
    text = json.dumps({k: v for k, v in msg.items() if k != key})[:-1] + f', "{key}": {value}}}'
    with pytest.raises(MessageDecodeError, match=r"foxglove\.PointCloud"):
        decode_foxglove_pointcloud(text.encode())


def test_foxglove_pointcloud_pose_with_huge_quaternion_is_normalised_without_overflow():
    quat = {"x": 1e308, "y": 1e308, "z": 0.0, "w": 0.0}
    msg = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "l", "point_stride": 12, "data": "", "fields": []}
    msg["pose"] = {"position": {"x": 1.0, "y": 0.0, "z": 0.0}, "orientation": quat}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cloud = decode_foxglove_pointcloud(json.dumps(msg).encode())
    expected = Rotation.from_quat([1.0, 1.0, 0.0, 0.0]).as_matrix()
    np.testing.assert_allclose(cloud.origin[:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(cloud.origin[:3, 3], [1.0, 0.0, 0.0])


def _odometry(quat: tuple[float, float, float, float]):
    v = SimpleNamespace
    pose = v(position=v(x=1.0, y=2.0, z=3.0), orientation=v(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))
    return v(
        header=v(stamp=v(sec=4, nanosec=5), frame_id="odom"), child_frame_id="base_link", pose=v(pose=pose)
    )


def test_pose_with_huge_quaternion_is_normalised_without_overflow():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (sample,) = pose_samples(_odometry((0.0, 0.0, 1e308, 1e308)), ODOMETRY, "/odom", 9, False)
        assert pose_samples(_odometry((0.0, 0.0, float("inf"), 1.0)), ODOMETRY, "/odom", 9, False) == []
        assert pose_samples(_odometry((0.0, 0.0, 0.0, 0.0)), ODOMETRY, "/odom", 9, False) == []
    np.testing.assert_allclose(sample.rotation_xyzw, [0.0, 0.0, 2**-0.5, 2**-0.5], atol=1e-15)
    assert sample.stamp_ns == 4_000_000_005 and sample.child_frame == "base_link"


def test_indexed_ros1_bag_does_not_give_another_topics_message_for_a_damaged_record(tmp_path, caplog):
    """A message record whose op became 'connection': the index entry of /a must not yield /b's message."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    store = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "two.bag"
    with Writer(path) as w:
        a = w.add_connection("/a", "std_msgs/msg/String", typestore=store)
        b = w.add_connection("/b", "std_msgs/msg/String", typestore=store)
        w.write(
            a,
            1,
            store.serialize_ros1(store.types["std_msgs/msg/String"](data="from a"), "std_msgs/msg/String"),
        )
        w.write(
            b,
            2,
            store.serialize_ros1(store.types["std_msgs/msg/String"](data="from b"), "std_msgs/msg/String"),
        )
    data = bytearray(path.read_bytes())
    first_msg = data.index(b"op=\x02")  # the first message record in the (uncompressed) chunk is /a's
    data[first_msg + 3] = 0x07
    path.write_bytes(bytes(data))
    bag = RosbagsContainer(path, kind="ros1 bag")
    with caplog.at_level(logging.WARNING):
        only_a = list(bag.messages(["/a"]))
        both = list(bag.messages(["/a", "/b"]))
    bag.close()
    assert only_a == []
    assert [(m.topic, bytes(m.data)[4:]) for m in both] == [("/b", b"from b")]
    assert "point at a message of another connection" in caplog.text


def test_ros1_bag_naming_a_cloud_type_with_another_definition_is_a_decode_error(tmp_path):
    """A connection typed sensor_msgs/PointCloud2 whose definition is Point's: no AttributeError."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    store = get_typestore(Stores.ROS1_NOETIC)
    point_def, point_md5 = store.generate_msgdef("geometry_msgs/msg/Point")
    path = tmp_path / "renamed.bag"
    with Writer(path) as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", msgdef=point_def, md5sum=point_md5)
        w.write(conn, 1, struct.pack("<ddd", 1.0, 2.0, 3.0))  # a Point
    bag = RosbagsContainer(path, kind="ros1 bag")
    (raw,) = list(bag.messages(["/points"]))
    with pytest.raises(
        MessageDecodeError, match=r"defines sensor_msgs/msg/PointCloud2 without the field\(s\) header"
    ):
        bag.decode(raw)
    bag.close()
    linear = Ros1LinearContainer(path)
    (raw,) = list(linear.messages(["/points"]))
    with pytest.raises(MessageDecodeError, match="without the field"):
        linear.decode(raw)
