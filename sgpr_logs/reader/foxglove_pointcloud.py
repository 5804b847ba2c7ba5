"""JSON-encoded `foxglove.PointCloud` (MCAP channels written for Foxglove) as a PointCloud2 view.

The message becomes an object with PointCloud2's attributes (one row of `point_stride`-byte
points, little-endian, PointField datatype codes), so the one PointCloud2 decoder handles both and
every reader path (labels, NaN rows, stamps, `info`) stays the same. Its `pose` (the cloud origin
in `frame_id`) is kept as `origin` and applied to the decoded points.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass

import numpy as np

from sgpr_logs.errors import MessageDecodeError
from sgpr_logs.transforms import normalise_quaternion, pose_from

FOXGLOVE_POINTCLOUD = "foxglove.PointCloud"

# foxglove.NumericType -> sensor_msgs/PointField datatype (the two enums order types differently).
NUMERIC_TO_POINTFIELD: dict[int, int] = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}
NUMERIC_NAMES: dict[str, int] = {
    "UINT8": 1,
    "INT8": 2,
    "UINT16": 3,
    "INT16": 4,
    "UINT32": 5,
    "INT32": 6,
    "FLOAT32": 7,
    "FLOAT64": 8,
}


@dataclass(frozen=True)
class Time:
    sec: int
    nanosec: int


@dataclass(frozen=True)
class Header:
    stamp: Time
    frame_id: str


@dataclass(frozen=True)
class Field:
    name: str
    offset: int
    datatype: int  # PointField code; 0 for a type this reader does not know
    count: int = 1


@dataclass(frozen=True)
class FoxglovePointCloud:
    """A foxglove.PointCloud with PointCloud2's attribute names (height 1, little-endian)."""

    header: Header
    fields: list[Field]
    point_step: int
    width: int
    data: np.ndarray  # uint8
    origin: np.ndarray | None  # 4x4 float64 pose of the cloud in frame_id; None when identity
    height: int = 1
    is_bigendian: bool = False
    is_dense: bool = False

    @property
    def row_step(self) -> int:
        return self.width * self.point_step


def _numeric_type(value) -> int:
    if isinstance(value, str):
        return NUMERIC_NAMES.get(value.upper(), 0)
    return int(value)


def _origin(pose) -> np.ndarray | None:
    """The pose as a 4x4 transform; None when absent or the identity (a zero quaternion is unset)."""
    if not pose:
        return None
    p = pose.get("position") or {}
    q = pose.get("orientation") or {}
    t = np.array([float(p.get(k, 0.0)) for k in "xyz"])
    quat = np.array([float(q.get(k, 0.0)) for k in "xyzw"])
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(quat)):
        raise ValueError("pose is not finite")
    unit = normalise_quaternion(quat)
    T = pose_from(t, np.array([0.0, 0.0, 0.0, 1.0]) if unit is None else unit)
    return None if np.allclose(T, np.eye(4), rtol=0.0, atol=1e-12) else T


def decode_foxglove_pointcloud(data: bytes | memoryview) -> FoxglovePointCloud:
    """Parse one JSON message; a malformed one is a MessageDecodeError saying what is wrong."""
    try:
        obj = json.loads(bytes(data))
        stamp = obj.get("timestamp") or {}
        sec, nsec = int(stamp.get("sec", 0)), int(stamp.get("nsec", stamp.get("nanosec", 0)))
        stride = int(obj.get("point_stride", 0))
        fields = []
        for f in obj.get("fields") or []:
            code = NUMERIC_TO_POINTFIELD.get(_numeric_type(f.get("type", 0)), 0)
            fields.append(Field(str(f["name"]), int(f.get("offset", 0)), code))
        payload = base64.b64decode(obj.get("data") or "", validate=True)
        origin = _origin(obj.get("pose"))
        frame = str(obj.get("frame_id", ""))
    except (ValueError, TypeError, KeyError, AttributeError, OverflowError, binascii.Error) as exc:
        raise MessageDecodeError(f"cannot decode {FOXGLOVE_POINTCLOUD} JSON: {exc}") from None
    if stride <= 0 and payload:
        raise MessageDecodeError(f"{FOXGLOVE_POINTCLOUD} has point_stride {stride} for {len(payload)} bytes")
    width = len(payload) // stride if stride > 0 else 0
    buf = np.frombuffer(payload, dtype=np.uint8)
    return FoxglovePointCloud(Header(Time(sec, nsec), frame), fields, stride, width, buf, origin)
