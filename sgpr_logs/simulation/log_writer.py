"""Writes the simulated drive as a ROS 2 MCAP (CDR) or a ROS 1 bag with the simulator's topics.

Deterministic: messages go out in a fixed order with stamps from the drive (never the wall
clock), and the container options (chunk size, compression, library string) are fixed, so the
same seed and options give the same bytes. The file appears under its name only when complete."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError

CLOUD_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odom"
GT_TOPIC = "/ground_truth/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
LIDAR_FRAME, BASE_FRAME, ODOM_FRAME, MAP_FRAME = "lidar", "base_link", "odom", "map"

_TYPES = {
    CLOUD_TOPIC: "sensor_msgs/msg/PointCloud2",
    ODOM_TOPIC: "nav_msgs/msg/Odometry",
    GT_TOPIC: "nav_msgs/msg/Odometry",
    TF_TOPIC: "tf2_msgs/msg/TFMessage",
    TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage",
}
_TOPIC_ORDER = (TF_STATIC_TOPIC, GT_TOPIC, ODOM_TOPIC, TF_TOPIC, CLOUD_TOPIC)
_LIBRARY = "sgpr-logs simulate"
POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "label"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4"],
        "offsets": [0, 4, 8, 12, 16],
        "itemsize": 20,
    }
)


class _Messages:
    """Builds messages with one typestore (ROS 1 headers carry a sequence number, ROS 2 do not)."""

    def __init__(self, ros_version: int) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros_version == 1
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # rosbags' noetic store lacks it
            from rosbags.typesys import get_types_from_msg

            self.ts.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.T = self.ts.types
        self.seq: dict[str, int] = {}

    def header(self, stamp_ns: int, frame: str, topic: str):
        t = self.T["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )
        if self.ros1:
            seq = self.seq.get(topic, 0)
            self.seq[topic] = seq + 1
            return self.T["std_msgs/msg/Header"](seq=seq, stamp=t, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame)

    def transform(self, T: np.ndarray):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        return (
            self.T["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            self.T["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        )

    def tf(self, stamp_ns: int, parent: str, child: str, T: np.ndarray, topic: str):
        tr, rot = self.transform(T)
        ts = self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent, topic),
            child_frame_id=child,
            transform=self.T["geometry_msgs/msg/Transform"](translation=tr, rotation=rot),
        )
        return self.T["tf2_msgs/msg/TFMessage"](transforms=[ts])

    def odometry(
        self,
        stamp_ns: int,
        parent: str,
        child: str,
        T: np.ndarray,
        twist: np.ndarray,
        pose_sigma: float,
        topic: str,
    ):
        tr, rot = self.transform(T)
        G = self.T
        cov = np.zeros(36)
        cov[[0, 7, 14, 21, 28, 35]] = [pose_sigma**2] * 3 + [(pose_sigma / 10) ** 2] * 3
        tcov = np.zeros(36)
        tcov[[0, 7, 14, 21, 28, 35]] = [0.01] * 3 + [1e-4] * 3
        pose = G["geometry_msgs/msg/PoseWithCovariance"](
            pose=G["geometry_msgs/msg/Pose"](
                position=G["geometry_msgs/msg/Point"](x=tr.x, y=tr.y, z=tr.z), orientation=rot
            ),
            covariance=cov,
        )
        tw = G["geometry_msgs/msg/TwistWithCovariance"](
            twist=G["geometry_msgs/msg/Twist"](
                linear=G["geometry_msgs/msg/Vector3"](
                    x=float(twist[0]), y=float(twist[1]), z=float(twist[2])
                ),
                angular=G["geometry_msgs/msg/Vector3"](
                    x=float(twist[3]), y=float(twist[4]), z=float(twist[5])
                ),
            ),
            covariance=tcov,
        )
        return G["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent, topic), child_frame_id=child, pose=pose, twist=tw
        )

    def cloud(self, stamp_ns: int, xyz: np.ndarray, intensity: np.ndarray, labels: np.ndarray, topic: str):
        G = self.T
        n = xyz.shape[0]
        rec = np.zeros(n, POINT_DTYPE)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["intensity"] = intensity
        rec["label"] = labels
        PF = G["sensor_msgs/msg/PointField"]
        fields = [
            PF(name=nm, offset=off, datatype=dt, count=1)
            for nm, off, dt in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("label", 16, 6))
        ]
        return G["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, LIDAR_FRAME, topic),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=20,
            row_step=20 * n,
            data=np.frombuffer(rec.tobytes(), np.uint8),
            is_dense=True,
        )

    def serialize(self, msg, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))


class _ZstdLevel:
    """Stands in for the `zstandard` module inside mcap's writer so chunks are compressed at a
    chosen level (mcap's Writer offers no level option; output stays standard zstd)."""

    def __init__(self, level: int) -> None:
        import zstandard

        self._c = zstandard.ZstdCompressor(level=level)

    def compress(self, data: bytes) -> bytes:
        return self._c.compress(data)


class LogWriter:
    """Context manager writing one simulated log; `fmt` is "mcap" (ROS 2) or "bag" (ROS 1)."""

    def __init__(self, path: str | Path, fmt: str = "mcap", zstd_level: int | None = None) -> None:
        if fmt not in ("mcap", "bag"):
            raise ConfigError(f"unknown log format {fmt!r}; choose mcap or bag", option="--format")
        self.path = Path(path)
        self.fmt = fmt
        if not self.path.parent.is_dir():
            raise ConfigError("output folder does not exist", path=self.path.parent, option="-o")
        self.tmp = self.path.with_name(f".{self.path.name}.partial")
        self.msgs = _Messages(1 if fmt == "bag" else 2)
        if zstd_level is not None and not 1 <= zstd_level <= 22:
            raise ConfigError(f"zstd level {zstd_level} outside 1..22", option="--zstd-level")
        self.zstd_level = zstd_level
        self._pending: list[tuple[int, int, str, bytes]] = []

    def __enter__(self) -> LogWriter:
        if self.tmp.exists():
            self.tmp.unlink()
        if self.fmt == "mcap":
            from mcap.writer import CompressionType, IndexType, Writer

            self._fh = open(self.tmp, "wb")
            self._w: Any = Writer(  # mcap's Writer here, rosbags' rosbag1 Writer for bag
                self._fh,
                chunk_size=4 * 1024 * 1024,
                compression=CompressionType.ZSTD,
                index_types=IndexType.ALL,
                enable_crcs=True,
            )
            if self.zstd_level is not None:
                import mcap.writer

                self._saved_zstd = mcap.writer.zstandard
                mcap.writer.zstandard = _ZstdLevel(self.zstd_level)  # type: ignore[assignment]  # a stand-in
            self._w.start(profile="ros2", library=_LIBRARY)
            self._channels: dict[str, int] = {}
            for topic in _TOPIC_ORDER:
                msgtype = _TYPES[topic]
                text, _ = self.msgs.ts.generate_msgdef(msgtype, ros_version=2)
                sid = self._w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
                meta = {"offered_qos_profiles": _STATIC_QOS} if topic == TF_STATIC_TOPIC else {}
                self._channels[topic] = self._w.register_channel(
                    topic=topic, message_encoding="cdr", schema_id=sid, metadata=meta
                )
        else:
            from rosbags.rosbag1 import Writer as BagWriter

            self._w = BagWriter(self.tmp)
            self._w.set_compression(BagWriter.CompressionFormat.LZ4)
            self._w.open()
            self._conns = {}
            for topic in _TOPIC_ORDER:
                self._conns[topic] = self._w.add_connection(
                    topic,
                    _TYPES[topic],
                    typestore=self.msgs.ts,
                    latching=1 if topic == TF_STATIC_TOPIC else None,
                )
        self._seq: dict[str, int] = {}
        return self

    def write(self, topic: str, stamp_ns: int, msg) -> None:
        """Write one message with log time = header stamp."""
        data = self.msgs.serialize(msg, _TYPES[topic])
        if self.fmt == "mcap":
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            self._w.add_message(
                self._channels[topic],
                log_time=int(stamp_ns),
                data=data,
                publish_time=int(stamp_ns),
                sequence=seq,
            )
        else:
            self._w.write(self._conns[topic], int(stamp_ns), data)

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.fmt == "mcap":
            try:
                self._w.finish()
            finally:
                self._fh.close()
                if self.zstd_level is not None:
                    import mcap.writer

                    mcap.writer.zstandard = self._saved_zstd
        else:
            self._w.close()
        if exc_type is None:
            os.replace(self.tmp, self.path)
        elif self.tmp.exists():
            self.tmp.unlink()


_STATIC_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 2147483647\n"
    "    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false"
)
