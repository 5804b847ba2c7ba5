"""`Keyframes`: what the pipeline keeps per keyframe while it streams a log (never the cloud)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Keyframes:
    """Per keyframe, in stream order: stamp, scan index, pose, ground truth, graph, points,
    embeddings (one array per embedded batch)."""

    stamps_ns: list[int] = field(default_factory=list)
    scan_index: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    gt_poses: list[np.ndarray | None] = field(default_factory=list)
    graphs: list[Any] = field(default_factory=list)
    points: list[int] = field(default_factory=list)
    embeddings: list[np.ndarray] = field(default_factory=list)
    usable: np.ndarray | None = None  # (N,) bool: graphs with nodes, the only ones matched
    gt_name: str | None = None  # the log's ground truth (topic or file), None when it has none
    gt_source: dict | None = None  # which ground truth, in which frame (ground_truth.describe_source)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def has_gt(self) -> bool:
        return len(self) > 0 and all(g is not None for g in self.gt_poses)
