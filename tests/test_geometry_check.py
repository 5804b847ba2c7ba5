"""Relative pose of a match from two graphs: known transforms, outliers, look-alikes, determinism,
batches (one query, many matches); the oracle tests are in tests/test_geometry_oracle.py."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.geometry_check import estimate_relative_pose, estimate_relative_poses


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


def _revisit(xq: np.ndarray, cls: np.ndarray, T: np.ndarray, rng, noise: float, drop: float, extra: int):
    """The query's nodes seen from a match keyframe at `T` (xq = T xm): noisy, some dropped, some added."""
    xm = (xq - T[:3, 3]) @ T[:3, :3] + rng.normal(0, noise, xq.shape)
    keep = rng.random(len(xm)) > drop
    n_cls = int(cls.max()) + 1 if len(cls) else 12
    xm = np.r_[xm[keep], np.c_[rng.uniform(-30, 30, (extra, 2)), rng.uniform(-1.5, 3, extra)]]
    return G(np.r_[cls[keep], rng.integers(0, n_cls, extra)], xm)


def _random_graph(rng, n: int, n_classes: int, offset: int = 0) -> G:
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-1.5, 3, n)]
    return G(rng.integers(0, n_classes, n) + offset, xyz)


def _match_set(rng, query: G, n: int) -> list[G]:
    """Revisits at known offsets, neighbours a few metres on, unrelated places, tiny, empty and
    class-disjoint graphs: the mix one query's shortlist holds."""
    out = []
    for _ in range(n):
        kind = rng.integers(0, 6)
        if kind <= 2:
            T = _transform(rng.uniform(-180, 180), [*rng.uniform(-6, 6, 2), rng.uniform(-0.3, 0.3)])
            noise, drop, extra = rng.uniform(0, 0.4), rng.uniform(0, 0.6), int(rng.integers(0, 30))
            out.append(_revisit(query.centroids, query.classes, T, rng, noise, drop, extra))
        elif kind == 3:
            out.append(_random_graph(rng, int(rng.integers(10, 100)), int(rng.integers(2, 14))))
        elif kind == 4:
            out.append(_random_graph(rng, int(rng.integers(0, 4)), 3))
        else:
            out.append(_random_graph(rng, int(rng.integers(5, 40)), 4, offset=100))  # no shared class
    return out


def test_batched_check_covers_successes_and_failures() -> None:
    """The shortlists the tests use hold both outcomes: checks that only ever fail (or pass) prove little."""
    outcomes = []
    for case in range(12):
        rng = np.random.default_rng(100 + case)
        n_q = [0, 1, 3, 8, 15, 30, 45, 60, 80, 100, 25, 50][case]
        query = _random_graph(rng, n_q, int(rng.integers(3, 14)))
        matches = _match_set(rng, query, 24)
        seeds = [(case, 7, m) for m in range(len(matches))]
        outcomes += [r.ok for r in estimate_relative_poses(query, matches, seeds, min_inliers=6)]
    assert 30 < sum(outcomes) < len(outcomes) - 30


def test_batched_check_recovers_known_offsets() -> None:
    rng = np.random.default_rng(5)
    cls, xq = _scene(60, seed=4)
    offsets = [(0, 1, 0), (95, -2, 1.5), (-170, 0.5, -2.5), (33, 2, 2)]
    truths = [_transform(yaw, [dx, dy, 0.1]) for yaw, dx, dy in offsets]
    matches = [_revisit(xq, cls, T, rng, 0.05, 0.3, 12) for T in truths]
    got = estimate_relative_poses(G(cls, xq), matches, [(0, 1, k) for k in range(4)], max_offset_m=3.5)
    for T, r in zip(truths, got, strict=True):
        assert r.ok and r.inliers >= 30
        assert np.allclose(r.T_query_match[:3, 3], T[:3, 3], atol=0.1)
        assert np.allclose(r.T_query_match[:3, :3], T[:3, :3], atol=0.01)


def test_a_pair_does_not_depend_on_its_batch() -> None:
    rng = np.random.default_rng(9)
    query = _random_graph(rng, 50, 8)
    matches = _match_set(rng, query, 16)
    seeds = [(3, 1, m) for m in range(16)]
    whole = estimate_relative_poses(query, matches, seeds)
    reverse = estimate_relative_poses(query, matches[::-1], seeds[::-1])[::-1]
    for k in range(16):
        alone = estimate_relative_poses(query, [matches[k]], [seeds[k]])[0]
        for other in (reverse[k], alone):
            assert (other.ok, other.inliers) == (whole[k].ok, whole[k].inliers)
            # other batch shapes may take other BLAS kernels: equal up to rounding, never another pose
            assert np.allclose(other.T_query_match, whole[k].T_query_match, rtol=0, atol=1e-9, equal_nan=True)


def test_memory_bound_splits_the_scoring_without_changing_results(monkeypatch) -> None:
    import sgpr_logs.geometry.ransac as gr

    rng = np.random.default_rng(4)
    query = _random_graph(rng, 40, 6)
    matches = _match_set(rng, query, 12)
    seeds = [(0, 2, m) for m in range(12)]
    whole = estimate_relative_poses(query, matches, seeds)
    monkeypatch.setattr(gr, "MAX_SCORES", 1000)  # about one pair per pass
    for a, b in zip(whole, estimate_relative_poses(query, matches, seeds), strict=True):
        assert (a.ok, a.inliers) == (b.ok, b.inliers)
        assert np.allclose(a.T_query_match, b.T_query_match, rtol=0, atol=1e-9, equal_nan=True)


def test_batched_3d_mode_and_empty_batches() -> None:
    rng = np.random.default_rng(2)
    cls, xq = _scene(40)
    T = _transform(25, [1, 1, 0.2])
    matches = [_revisit(xq, cls, T, rng, 0.05, 0.3, 10), _random_graph(rng, 30, 12)]
    seeds = [(0, 0, 1), (0, 0, 2)]
    found, unrelated = estimate_relative_poses(G(cls, xq), matches, seeds, mode="3d")
    assert found.ok and np.allclose(found.T_query_match, T, atol=0.1)
    assert not unrelated.ok
    alone = estimate_relative_pose(G(cls, xq), matches[0], mode="3d", seed=seeds[0])
    assert alone.inliers == found.inliers
    assert np.allclose(alone.T_query_match, found.T_query_match, rtol=0, atol=1e-9)
    assert estimate_relative_poses(G(cls, xq), [], []) == []
    with pytest.raises(ValueError, match="seeds"):
        estimate_relative_poses(G(cls, xq), matches, seeds[:1])
