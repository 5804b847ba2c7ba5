"""What `sgpr-logs info` reports about a log: container, span, topics, roles, cloud layout."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sgpr_logs.errors import printable
from sgpr_logs.reader.containers import TopicInfo
from sgpr_logs.reader.pointcloud2 import CloudField, cloud_fields
from sgpr_logs.reader.topic_roles import TopicRoles


@dataclass(frozen=True)
class LogInfo:
    path: str
    container: str
    start_ns: int | None
    end_ns: int | None
    topics: list[TopicInfo]
    roles: TopicRoles | None
    role_error: str | None = None
    partial_roles: TopicRoles | None = None  # when role_error: the roles that could be chosen
    cloud_frame: str | None = None
    cloud_fields: list[CloudField] = field(default_factory=list)
    cloud_shape: tuple[int, int] | None = None  # (height, width) of the first cloud
    point_step: int | None = None
    is_bigendian: bool | None = None

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    def to_text(self) -> str:
        """A plain-text report, one topic per line."""
        lines = [
            f"log:       {self.path}",
            f"container: {self.container}",
            f"duration:  {self.duration_s:.3f} s",
        ]
        lines.append("topics:")
        width = max((len(t.name) for t in self.topics), default=5)
        for t in self.topics:
            rate = f"{t.rate_hz:8.2f} Hz" if t.rate_hz is not None else "       - Hz"
            lines.append(f"  {t.name:<{width}}  {t.msgtype.replace('/msg/', '/'):<40} {t.count:>8}  {rate}")
        lines.append("roles:")
        r = self.roles or self.partial_roles
        if self.roles is None:
            lines.append(f"  (not chosen) {self.role_error}")
        if r is not None:
            if r.cloud_topic:
                lines.append(f"  cloud:  {r.cloud_topic}")
            if r.cloud_topic and r.label_topic:
                lines.append(f"  labels: topic {r.label_topic} (field {r.label_field})")
            elif r.cloud_topic:
                has = any(f.name == r.label_field for f in self.cloud_fields)
                lines.append(
                    f"  labels: field {r.label_field!r} of the cloud"
                    + ("" if has else " (absent: no labels)")
                )
            frame = self.cloud_frame or "the LiDAR frame"
            pose = {
                "topic": f"topic {r.pose_topic}",
                "tf": f"TF ({', '.join(r.tf_topics)}) from {frame} to its root",
                "file": f"file {r.pose_file}",
                "none": "none found (use --pose-topic or --pose-file)",
            }[r.pose_source]
            lines.append(f"  pose:   {pose}")
            gt = {"topic": f"topic {r.gt_topic}", "file": f"file {r.gt_file}", "none": "none"}[r.gt_source]
            lines.append(f"  gt:     {gt}")
        if self.cloud_shape is not None:
            h, w = self.cloud_shape
            lines.append(
                f"cloud:     frame {self.cloud_frame!r}, {h}x{w} points, point_step {self.point_step}, "
                f"{'big' if self.is_bigendian else 'little'}-endian"
            )
            lines.append(
                "fields:    "
                + ", ".join(
                    f"{f.name}:{f.type_name}@{f.offset}" + (f"x{f.count}" if f.count > 1 else "")
                    for f in self.cloud_fields
                )
            )
        return "\n".join(lines)


def build_info(log) -> LogInfo:
    start, end = log.container.time_range()
    roles = log._roles
    kwargs: dict[str, Any] = {}
    if roles is not None:
        msg = log.first_cloud()
        if msg is not None:
            kwargs = {
                "cloud_frame": str(msg.header.frame_id).lstrip("/"),
                "cloud_fields": cloud_fields(msg),
                "cloud_shape": (int(msg.height), int(msg.width)),
                "point_step": int(msg.point_step),
                "is_bigendian": bool(msg.is_bigendian),
            }
    return LogInfo(
        path=printable(log.path),
        container=log.kind,
        start_ns=start,
        end_ns=end,
        topics=list(log.topics().values()),
        roles=roles,
        role_error=None if log.role_error is None else log.role_error.one_line(),
        partial_roles=log.partial_roles,
        **kwargs,
    )
