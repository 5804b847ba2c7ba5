"""The ground plane under the sensor, which gives a graph its height reference and gravity axis."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sgpr_logs.graph.clustering import rows_of, sq_norm

if TYPE_CHECKING:
    from sgpr_logs.semantic_graph import GraphConfig

_GROUND_SAMPLE = 4096  # ground points used for the plane (seeded subsample)


def ground_plane(xyz: np.ndarray, ground: np.ndarray, config: GraphConfig) -> tuple[float, np.ndarray]:
    """`estimate_ground` of the points of the (N, >= 3) array `xyz` where the (N,) mask `ground` is set."""
    identity = np.eye(3)
    x, y = xyz[:, 0], xyz[:, 1]
    near = np.flatnonzero((x * x + y * y <= config.ground_radius_m**2) & ground)
    if len(near) < max(config.ground_min_points, 3):
        return float("nan"), identity
    rng = np.random.default_rng(config.seed)
    if len(near) > _GROUND_SAMPLE:  # a seeded subsample is plenty for three plane parameters
        near = np.take(near, np.sort(rng.choice(len(near), size=_GROUND_SAMPLE, replace=False)))
    p = rows_of(xyz, near)
    tri = p[:, rng.integers(0, p.shape[1], size=(3, 64))]  # (3 xyz, 3 corners, 64 hypotheses)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], axis=0)
    length = np.sqrt(sq_norm(normals))
    min_nz = math.cos(math.radians(config.ground_max_tilt_deg))
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = normals / length * np.where(normals[2] < 0, -1.0, 1.0)
    upright = (length > 1e-9) & (normals[2] >= min_nz)
    if not upright.any():
        return float("nan"), identity
    normals, origin = normals[:, upright], tri[:, 0, upright]
    offsets = -(normals * origin).sum(axis=0)
    scored = p[:, :1024]  # hypotheses are scored on part of the (random) sample
    support = (np.abs(normals.T @ scored + offsets[:, None]) < config.ground_inlier_m).sum(axis=1)
    best = int(np.argmax(support))
    n, d = normals[:, best], offsets[best]
    for _ in range(2):
        inl = np.compress(np.abs(n @ p + d) < config.ground_inlier_m, p, axis=1)
        if inl.shape[1] < 3:
            break
        centre = inl.mean(axis=1)
        spread = inl - centre[:, None]
        cov = np.dot(spread, spread.T)  # np.cov(inl), without its argument handling
        cov *= 1.0 / (inl.shape[1] - 1)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0] * (1.0 if vecs[2, 0] >= 0 else -1.0)
        d = -float(n @ centre)
    if n[2] < min_nz:
        return float("nan"), identity
    return float(-d / n[2]), rotation_to_z(n)


def rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector `normal` (z > 0) onto +z (no turn about z)."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    v = np.array([n[1], -n[0], 0.0])  # n x z
    s2 = float(v @ v)
    if s2 < 1e-24:
        return np.eye(3)
    c = float(n[2])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / s2)
