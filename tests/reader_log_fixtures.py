"""Small logs written in tests with the rosbags / mcap writers: clouds, odometry, TF."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

TS2 = get_typestore(Stores.ROS2_HUMBLE)
TS1 = get_typestore(Stores.ROS1_NOETIC)
TS1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
T = TS2.types
PC2 = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
TFM = "tf2_msgs/msg/TFMessage"
POSE = "geometry_msgs/msg/PoseStamped"

FORMATS = ("mcap", "mcap-zstd", "mcap-ros1", "ros1", "ros2-sqlite3", "ros2-mcap")


@dataclass
class Msg:
    topic: str
    msgtype: str
    log_time_ns: int
    msg: object


def header(stamp_ns: int, frame: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        ),
        frame_id=frame,
    )


def cloud_msg(
    stamp_ns: int,
    frame: str,
    columns: dict[str, np.ndarray],
    *,
    point_step: int | None = None,
    offsets: dict[str, int] | None = None,
    bigendian: bool = False,
    height: int = 1,
    row_pad: int = 0,
):
    """A PointCloud2 with the given columns (name -> 1-D array) packed by an explicit layout."""
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    order = ">" if bigendian else "<"
    names = list(columns)
    offs = {}
    pos = 0
    for name in names:
        offs[name] = (offsets or {}).get(name, pos)
        pos = offs[name] + columns[name].dtype.itemsize
    step = point_step or pos
    dtype = np.dtype(
        {
            "names": names,
            "formats": [np.dtype(order + columns[n].dtype.str[1:]) for n in names],
            "offsets": [offs[n] for n in names],
            "itemsize": step,
        }
    )
    n = len(next(iter(columns.values())))
    arr = np.zeros(n, dtype=dtype)
    for name in names:
        arr[name] = columns[name]
    width = n // height
    raw = arr.tobytes()
    if row_pad:
        rows = [raw[r * width * step : (r + 1) * width * step] + b"\xee" * row_pad for r in range(height)]
        raw = b"".join(rows)
    fields = [
        T["sensor_msgs/msg/PointField"](
            name=nm, offset=offs[nm], datatype=codes[columns[nm].dtype.str[1:]], count=1
        )
        for nm in names
    ]
    return T[PC2](
        header=header(stamp_ns, frame),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=step,
        row_step=width * step + row_pad,
        data=np.frombuffer(raw, dtype=np.uint8),
        is_dense=False,
    )


def xyz_label_cloud(stamp_ns: int, frame: str, xyz: np.ndarray, labels: np.ndarray | None = None, **kw):
    cols = {
        "x": xyz[:, 0].astype(np.float32),
        "y": xyz[:, 1].astype(np.float32),
        "z": xyz[:, 2].astype(np.float32),
    }
    cols["intensity"] = np.ones(len(xyz), np.float32)
    if labels is not None:
        cols["label"] = labels.astype(np.uint32)
    return cloud_msg(stamp_ns, frame, cols, **kw)


def _pose_parts(T4: np.ndarray):
    q = Rotation.from_matrix(T4[:3, :3]).as_quat()
    return T4[:3, 3], q


def odom_msg(stamp_ns: int, parent: str, child: str, T4: np.ndarray):
    t, q = _pose_parts(T4)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=t[0], y=t[1], z=t[2]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    twist = T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
    )
    return T[ODOM](
        header=header(stamp_ns, parent),
        child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def tf_msg(transforms: list[tuple[int, str, str, np.ndarray]]):
    out = []
    for stamp_ns, parent, child, T4 in transforms:
        t, q = _pose_parts(T4)
        out.append(
            T["geometry_msgs/msg/TransformStamped"](
                header=header(stamp_ns, parent),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
        )
    return T[TFM](transforms=out)


def to_ros1(msg):
    """The same message built from ROS 1 types (the ROS 1 Header has a seq field)."""
    if isinstance(msg, list):
        return [to_ros1(m) for m in msg]
    if not hasattr(msg, "__msgtype__"):
        return msg
    cls = TS1.types[msg.__msgtype__]
    values = {}
    for name in cls.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        values[name] = to_ros1(getattr(msg, name)) if hasattr(msg, name) else 0
    return cls(**values)


def write_log(path: Path, fmt: str, messages: list[Msg], chunk_size: int = 1 << 20) -> Path:
    """Write messages (log-time order is kept as given) in one of FORMATS; returns the log path."""
    messages = sorted(messages, key=lambda m: m.log_time_ns)
    topics: dict[str, str] = {}
    for m in messages:
        topics.setdefault(m.topic, m.msgtype)
    if fmt in ("mcap", "mcap-zstd", "mcap-ros1"):
        from mcap.writer import CompressionType, Writer

        ros1 = fmt == "mcap-ros1"
        compression = CompressionType.ZSTD if fmt == "mcap-zstd" else CompressionType.NONE
        with path.open("wb") as f:
            w = Writer(f, compression=compression, chunk_size=chunk_size)
            w.start(profile="ros1" if ros1 else "ros2", library="sgpr-logs tests")
            channels = {}
            for topic, msgtype in topics.items():
                text = (TS1 if ros1 else TS2).generate_msgdef(msgtype, ros_version=1 if ros1 else 2)[0]
                name = msgtype.replace("/msg/", "/") if ros1 else msgtype
                sid = w.register_schema(name, "ros1msg" if ros1 else "ros2msg", text.encode())
                channels[topic] = w.register_channel(topic, "ros1" if ros1 else "cdr", sid)
            for m in messages:
                if isinstance(m.msg, bytes):  # raw (e.g. damaged) message data, written as given
                    data = m.msg
                elif ros1:
                    data = TS1.serialize_ros1(to_ros1(m.msg), m.msgtype)
                else:
                    data = TS2.serialize_cdr(m.msg, m.msgtype)
                w.add_message(channels[m.topic], m.log_time_ns, data, m.log_time_ns)
            w.finish()
        return path
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = {t: w.add_connection(t, mt, typestore=TS1) for t, mt in topics.items()}
            for m in messages:
                w.write(conns[m.topic], m.log_time_ns, TS1.serialize_ros1(to_ros1(m.msg), m.msgtype))
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, mt, typestore=TS2) for t, mt in topics.items()}
        for m in messages:
            w.write(conns[m.topic], m.log_time_ns, TS2.serialize_cdr(m.msg, m.msgtype))
    return path


def suffix(fmt: str) -> str:
    return ".bag" if fmt == "ros1" else ("" if fmt.startswith("ros2") else ".mcap")


# -- a simulator-like drive ------------------------------------------------------------------

T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
T_BASE_LIDAR[:3, 3] = [0.5, 0.0, 1.8]


def base_pose(t_s: float, drift: float = 0.0) -> np.ndarray:
    """A car driving a circle of 20 m radius at 5 m/s (yaw follows the heading)."""
    yaw = 0.25 * t_s
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("z", yaw + drift * t_s).as_matrix()
    P[:3, 3] = [20.0 * np.sin(yaw) * (1 + drift), 20.0 * (1 - np.cos(yaw)), 0.0]
    return P


def sim_messages(
    n_scans: int = 5,
    points: int = 200,
    t0_ns: int = 1_700_000_000_000_000_000,
    scan_dt_ns: int = 100_000_000,
    odom_dt_ns: int = 20_000_000,
    with_labels: bool = True,
) -> list[Msg]:
    """The topics of `sgpr-logs simulate`: /lidar/points, /odom, /ground_truth/odom, /tf, /tf_static."""
    rng = np.random.default_rng(7)
    out: list[Msg] = [Msg("/tf_static", TFM, t0_ns, tf_msg([(t0_ns, "base_link", "lidar", T_BASE_LIDAR)]))]
    end = t0_ns + (n_scans + 1) * scan_dt_ns
    for k, stamp in enumerate(range(t0_ns, end + 1, odom_dt_ns)):
        ts = (stamp - t0_ns) * 1e-9
        odo = base_pose(ts, drift=0.01)
        out.append(Msg("/odom", ODOM, stamp + 1000, odom_msg(stamp, "odom", "base_link", odo)))
        out.append(
            Msg("/ground_truth/odom", ODOM, stamp + 2000, odom_msg(stamp, "map", "base_link", base_pose(ts)))
        )
        out.append(Msg("/tf", TFM, stamp + 3000, tf_msg([(stamp, "odom", "base_link", odo)])))
        del k
    for i in range(n_scans):
        stamp = t0_ns + scan_dt_ns // 2 + i * scan_dt_ns + 7_000_000
        xyz = rng.normal(0, 10, size=(points, 3)).astype(np.float32)
        labels = (rng.integers(0, 4, points) * 10 + (i << 16)).astype(np.uint32) if with_labels else None
        out.append(Msg("/lidar/points", PC2, stamp + 5000, xyz_label_cloud(stamp, "lidar", xyz, labels)))
    return out
