"""Small synthetic keyframe sets for model and training tests (no clouds: graphs directly)."""

from __future__ import annotations

import numpy as np

from sgpr_logs.model.keyframe_sets import CachedGraph, KeyframeSet

SENSOR_HEIGHT = 1.73


def synthetic_town(seed: int, n_objects: int = 400, size_m: float = 160.0) -> tuple[np.ndarray, np.ndarray]:
    """Objects (x, y, z above ground) and classes scattered over a square town."""
    rng = np.random.default_rng(seed)
    classes = rng.integers(0, 12, n_objects)
    xy = rng.uniform(-size_m / 2, size_m / 2, (n_objects, 2))
    z = rng.uniform(0.0, 4.0, n_objects)
    return np.c_[xy, z], classes


def synthetic_drive(
    seed: int, laps: float = 1.6, side_m: float = 60.0, step_m: float = 2.0, radius_m: float = 35.0
) -> KeyframeSet:
    """Keyframes one second apart around a square loop driven `laps` times (revisits after one lap)."""
    rng = np.random.default_rng(seed + 1)
    objects, classes = synthetic_town(seed)
    perimeter = 4 * side_m
    s = np.arange(0.0, laps * perimeter, step_m)
    u = np.mod(s, perimeter) / side_m  # 0..4 along the four sides
    side = np.floor(u).astype(int)
    f = u - side
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * side_m / 2
    xy = corners[side] + (corners[side + 1] - corners[side]) * f[:, None]
    heading = np.arctan2(*(corners[side + 1] - corners[side]).T[::-1])
    graphs = []
    for p, yaw in zip(xy, heading, strict=True):
        rel = objects[:, :2] - p
        near = np.flatnonzero(np.linalg.norm(rel, axis=1) < radius_m)[:100]
        c, sn = np.cos(yaw), np.sin(yaw)
        local = rel[near] @ np.array([[c, -sn], [sn, c]])  # world -> sensor (yaw only)
        centroids = np.c_[local, objects[near, 2] - SENSOR_HEIGHT] + rng.normal(0, 0.1, (len(near), 3))
        graphs.append(
            CachedGraph(
                classes[near], centroids.astype(np.float32), rng.integers(50, 3000, len(near)), -SENSOR_HEIGHT
            )
        )
    stamps = (np.arange(len(xy)) * 1_000_000_000).astype(np.int64)
    return KeyframeSet(f"synthetic-{seed}", stamps, np.c_[xy, np.zeros(len(xy))], graphs)
