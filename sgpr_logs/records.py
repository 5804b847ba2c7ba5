"""Plain records passed from the reader to the later stages; they know nothing of file formats."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One LiDAR cloud: points in the sensor frame `frame_id`, finite rows only.

    `labels` is the raw per-point label (SemanticKITTI style uint32: class in the low 16 bits,
    instance in the high 16), or None when the log carries none.
    """

    stamp_ns: int
    frame_id: str
    xyz: np.ndarray  # (N, 3) float32
    labels: np.ndarray | None  # (N,) uint32 or None
    topic: str = ""
    index: int = 0  # position of this cloud within its topic, 0-based
    log_time_ns: int = 0

    @property
    def num_points(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class PoseSample:
    """A rigid transform parent <- child at a stamp: p_parent = R @ p_child + t."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    translation: np.ndarray  # (3,) float64
    rotation_xyzw: np.ndarray  # (4,) float64, unit quaternion (x, y, z, w), scipy order
    topic: str = ""
    is_static: bool = False

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        from sgpr_logs.transforms import pose_from

        return pose_from(self.translation, self.rotation_xyzw)


@dataclass(frozen=True)
class PosedScan:
    """A scan with the pose of its sensor frame in the fixed frame at the scan stamp."""

    scan: Scan
    pose: np.ndarray  # (4, 4) float64, fixed <- sensor
    gt_pose: np.ndarray | None = None  # (4, 4) ground truth, when given
    extras: dict = field(default_factory=dict)


@runtime_checkable
class NodeGraph(Protocol):
    """What the model, the geometric check and the writers read of a scan's graph: its nodes'
    classes, centroids (sensor frame) and point counts, the ground height under the sensor and the
    rotation into the gravity-aligned frame (`SemanticGraph` and `CachedGraph` have them)."""

    @property
    def classes(self) -> np.ndarray: ...
    @property
    def centroids(self) -> np.ndarray: ...
    @property
    def point_counts(self) -> np.ndarray: ...
    @property
    def ground_height(self) -> float: ...
    @property
    def gravity_rotation(self) -> np.ndarray: ...
