"""Relative pose of a match from two graphs: known transforms, outliers, look-alikes, determinism."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.geometry_check import estimate_relative_pose


@dataclass(frozen=True)
class G:
    classes: np.ndarray
    centroids: np.ndarray
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))


def _scene(n: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    cls = rng.integers(0, 12, n)
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-1.5, 3, n)]
    return cls, xyz


def _transform(yaw_deg: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("yaw", [0.0, 37.0, 180.0, -148.0])
def test_recovers_a_known_relative_pose(mode: str, yaw: float) -> None:
    cls, xq = _scene()
    T = _transform(yaw, [2.5, -1.0, 0.2])
    rng = np.random.default_rng(1)
    xm = (xq - T[:3, 3]) @ T[:3, :3]  # the same nodes seen from the match keyframe: xq = T xm
    xm = xm + rng.normal(0, 0.05, xm.shape)
    # A third of the match's nodes are things the query does not see.
    keep = rng.random(len(xm)) > 0.33
    xm = np.r_[xm[keep], rng.uniform(-30, 30, (15, 3))]
    cm = np.r_[cls[keep], rng.integers(0, 12, 15)]
    r = estimate_relative_pose(G(cls, xq), G(cm, xm), mode=mode, seed=(0, 5, 9))
    assert r.ok and r.inliers >= keep.sum() - 2
    assert np.allclose(r.T_query_match[:3, 3], T[:3, 3], atol=0.1)
    assert np.allclose(r.T_query_match[:3, :3], T[:3, :3], atol=0.01)
    assert r.residual < 0.15


def test_gravity_frames_are_respected() -> None:
    cls, xq = _scene()
    T = _transform(20.0, [1.0, 2.0, 0.0])
    xm = (xq - T[:3, 3]) @ T[:3, :3]
    tilt_q = Rotation.from_euler("x", 4, degrees=True).as_matrix()  # a sensor pitched on its mount
    tilt_m = Rotation.from_euler("y", -3, degrees=True).as_matrix()
    gq = G(cls, xq @ tilt_q, gravity_rotation=tilt_q)  # sensor-frame points; rotation to gravity frame
    gm = G(cls, xm @ tilt_m, gravity_rotation=tilt_m)
    r = estimate_relative_pose(gq, gm, mode="2d")
    assert r.ok
    # Back in the sensor frames: p_q_sensor = T_query_match p_m_sensor.
    pq = (r.T_query_match[:3, :3] @ gm.centroids.T).T + r.T_query_match[:3, 3]
    assert np.abs(pq - gq.centroids).max() < 0.05


def test_unrelated_places_are_rejected() -> None:
    cls, xq = _scene(seed=0)
    cm, xm = _scene(seed=1)
    r = estimate_relative_pose(G(cls, xq), G(cm, xm), min_inliers=8)
    assert not r.ok and r.inliers < 8


def test_too_few_shared_classes_fail_cleanly() -> None:
    r = estimate_relative_pose(G(np.array([1, 2]), np.zeros((2, 3))), G(np.array([3, 4]), np.ones((2, 3))))
    assert not r.ok and r.inliers == 0 and np.isnan(r.T_query_match).all()


def test_seeded_results_are_reproducible() -> None:
    cls, xq = _scene()
    xm = xq + np.random.default_rng(3).normal(0, 0.3, xq.shape)
    a = estimate_relative_pose(G(cls, xq), G(cls, xm), seed=(7, 1, 2))
    b = estimate_relative_pose(G(cls, xq), G(cls, xm), seed=(7, 1, 2))
    assert np.array_equal(a.T_query_match, b.T_query_match) and a.inliers == b.inliers


def test_offset_and_inlier_ratio_rules() -> None:
    cls, xq = _scene()
    T = _transform(10.0, [6.0, 1.0, 0.0])  # the same street 6 m further on: consistent, but not a revisit
    xm = (xq - T[:3, 3]) @ T[:3, :3]
    r = estimate_relative_pose(G(cls, xq), G(cls, xm))
    assert r.ok and np.allclose(r.T_query_match[:3, 3], T[:3, 3], atol=0.05)
    assert not estimate_relative_pose(G(cls, xq), G(cls, xm), max_offset_m=3.0).ok
    assert estimate_relative_pose(G(cls, xq), G(cls, xm), max_offset_m=7.0).ok
    # 8 of 40 nodes agree: enough by count, too few by share.
    cm = cls.copy()
    cm[8:] = (cm[8:] + 1) % 12
    few = estimate_relative_pose(G(cls, xq), G(cm, xm), min_inliers=6, iterations=2000)
    assert few.ok and few.inliers == 8
    assert not estimate_relative_pose(
        G(cls, xq), G(cm, xm), min_inliers=6, min_inlier_ratio=0.3, iterations=2000
    ).ok
