"""Pose samples from nav_msgs/Odometry, geometry_msgs/PoseStamped,
PoseWithCovarianceStamped and tf2_msgs/TFMessage messages."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sgpr_logs.records import PoseSample
from sgpr_logs.transforms import normalise_quaternion

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED)
TF_TOPICS = ("/tf", "/tf_static")
# Top-level fields the decoders read, by type: a bag may name a type whose definition is another's.
DECODED_FIELDS: dict[str, tuple[str, ...]] = {
    POINTCLOUD2: ("header", "height", "width", "fields", "is_bigendian", "point_step", "row_step", "data"),
    ODOMETRY: ("header", "child_frame_id", "pose"),
    POSE_STAMPED: ("header", "pose"),
    POSE_COV_STAMPED: ("header", "pose"),
    TRANSFORM_STAMPED: ("header", "child_frame_id", "transform"),
    TF_MESSAGE: ("transforms",),
}


def definition_mismatch(fielddefs: dict, msgtype: str) -> str | None:
    """Why a type store's definition of a decoded type lacks fields the decoders read, else None."""
    want = DECODED_FIELDS.get(msgtype)
    if want is None or msgtype not in fielddefs:
        return None
    have = [name for name, _ in fielddefs[msgtype][1]]
    missing = [name for name in want if name not in have]
    if not missing:
        return None
    fields = ", ".join(have) or "none"
    return f"the log defines {msgtype} without the field(s) {', '.join(missing)} (its fields: {fields})"


def frame_name(frame_id: str) -> str:
    """ROS 1 frames may carry a leading slash; `/base_link` and `base_link` are one frame."""
    return str(frame_id).strip().lstrip("/")


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _sample(stamp_ns: int, parent: str, child: str, t, q, topic: str, is_static: bool) -> PoseSample | None:
    translation = np.array([t.x, t.y, t.z], dtype=np.float64)
    quat = normalise_quaternion(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
    if quat is None or not np.isfinite(translation).all():
        return None
    return PoseSample(stamp_ns, frame_name(parent), frame_name(child), translation, quat, topic, is_static)


def pose_samples(
    msg,
    msgtype: str,
    topic: str,
    log_time_ns: int,
    use_log_time: bool,
    on_zero_stamp: Callable[[str], None] | None = None,
) -> list[PoseSample]:
    """The samples one message carries (a TFMessage may carry many); invalid ones are skipped.

    A zero header stamp (a recorder that never set it) takes the log time, as clouds do, and
    calls `on_zero_stamp(topic)`; static transforms keep theirs (their stamp is not used).
    PoseStamped and PoseWithCovarianceStamped name no child frame: child is "".
    """

    def stamp_of(header, static: bool = False) -> int:
        if use_log_time:
            return log_time_ns
        stamp = _stamp_ns(header)
        if stamp == 0 and not static:
            if on_zero_stamp is not None:
                on_zero_stamp(topic)
            return log_time_ns
        return stamp

    out: list[PoseSample | None] = []
    if msgtype == TF_MESSAGE:
        static = topic.rstrip("/").endswith("tf_static")
        for tr in msg.transforms:
            stamp = stamp_of(tr.header, static)
            out.append(
                _sample(
                    stamp,
                    tr.header.frame_id,
                    tr.child_frame_id,
                    tr.transform.translation,
                    tr.transform.rotation,
                    topic,
                    static,
                )
            )
    else:
        stamp = stamp_of(msg.header)
        parent = msg.header.frame_id
        if msgtype == ODOMETRY:
            pose, child = msg.pose.pose, msg.child_frame_id
        elif msgtype == POSE_COV_STAMPED:
            pose, child = msg.pose.pose, ""
        elif msgtype == POSE_STAMPED:
            pose, child = msg.pose, ""
        elif msgtype == TRANSFORM_STAMPED:
            out.append(
                _sample(
                    stamp,
                    parent,
                    msg.child_frame_id,
                    msg.transform.translation,
                    msg.transform.rotation,
                    topic,
                    False,
                )
            )
            return [s for s in out if s is not None]
        else:
            return []
        out.append(_sample(stamp, parent, child, pose.position, pose.orientation, topic, False))
    return [s for s in out if s is not None]
