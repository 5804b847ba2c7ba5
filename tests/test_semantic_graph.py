"""Semantic graphs: clustering on constructed scenes, exactness, cap, invariances, ground plane."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError, LabelError
from sgpr_logs.label_maps import NODE_CLASS_NAMES, LabelMap
from sgpr_logs.semantic_graph import (
    GraphConfig,
    SemanticGraph,
    build_graph,
    estimate_ground,
    euclidean_clusters,
    rotation_to_z,
)

POLE, BUILDING, CAR, ROAD, TRUNK = 80, 50, 10, 40, 71


def cls(name: str) -> int:
    return NODE_CLASS_NAMES.index(name)


def pole(x: float, y: float, rings: int = 60, around: int = 8, radius: float = 0.05) -> np.ndarray:
    """Points on a vertical cylinder surface, 5 cm between rings."""
    a = np.linspace(0, 2 * np.pi, around, endpoint=False)
    z = -1.7 + 0.05 * np.arange(rings)
    ring = np.stack([x + radius * np.cos(a), y + radius * np.sin(a)], axis=1)
    return np.concatenate([np.column_stack([ring, np.full(around, h)]) for h in z])


def wall(x0: float, x1: float, y: float = 15.0, step: float = 0.25) -> np.ndarray:
    xs = np.arange(x0, x1 + 1e-9, step)
    zs = np.arange(-1.7, 4.0, step)
    gx, gz = np.meshgrid(xs, zs)
    return np.column_stack([gx.ravel(), np.full(gx.size, y), gz.ravel()])


def box(centre, size=(4.0, 1.8, 1.5), step: float = 0.2) -> np.ndarray:
    axes = [np.arange(-s / 2, s / 2 + 1e-9, step) for s in size]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return g + np.asarray(centre)


def scene(*parts: tuple[np.ndarray, int]) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.concatenate([p for p, _ in parts]).astype(np.float32)
    labels = np.concatenate([np.full(len(p), lab, dtype=np.uint32) for p, lab in parts])
    return xyz, labels


def test_two_poles_03m_apart_stay_two_nodes():
    a, b = pole(5.0, 0.0), pole(5.4, 0.0)  # centres 0.4 m apart, radius 0.05: 0.3 m between surfaces
    gap = cKDTree(a).query(b)[0].min()
    assert gap == pytest.approx(0.3, abs=1e-6)
    g = build_graph(*scene((a, POLE), (b, POLE)))
    assert g.num_nodes == 2 and (g.classes == cls("pole")).all()
    np.testing.assert_allclose(np.sort(g.centroids[:, 0]), [5.0, 5.4], atol=1e-5)
    # with a tolerance above the gap they become one
    one = build_graph(*scene((a, POLE), (b, POLE)), GraphConfig.with_class("pole", tolerance_m=0.31))
    assert one.num_nodes == 1 and one.point_counts[0] == len(a) + len(b)


@pytest.mark.parametrize(("gap", "nodes"), [(3.0, 2), (1.5, 1)])
def test_building_split_by_a_gap(gap: float, nodes: int):
    g = build_graph(*scene((wall(0.0, 10.0), BUILDING), (wall(10.0 + gap, 20.0 + gap), BUILDING)))
    assert g.num_nodes == nodes and (g.classes == cls("building")).all()


def test_clusters_below_the_minimum_size_vanish():
    small = pole(3.0, 3.0, rings=10)  # 80 points, poles need 100
    big = pole(-3.0, 3.0, rings=15)  # 120 points
    g = build_graph(*scene((small, POLE), (big, POLE)))
    assert g.num_nodes == 1 and g.point_counts[0] == 120
    np.testing.assert_allclose(g.centroids[0, :2], [-3.0, 3.0], atol=1e-5)
    # trunks need only 50: the same 80 points are a trunk node
    assert build_graph(*scene((small, TRUNK))).num_nodes == 1


def test_max_points_drops_huge_clusters_like_pcl_and_can_be_lifted():
    w = wall(0.0, 10.0)  # 943 points
    assert build_graph(*scene((w, BUILDING)), GraphConfig(max_points=500)).num_nodes == 0
    assert build_graph(*scene((w, BUILDING)), GraphConfig(max_points=None)).num_nodes == 1


def test_vehicles_split_by_instance_id():
    a, b = box((10.0, 0.0, -1.0)), box((10.0, 1.9, -1.0))  # 0.1 m apart: one Euclidean cluster
    tiny = box((20.0, 0.0, -1.0), size=(0.4, 0.4, 0.2))  # 27 points... keep only > 20
    tiny = tiny[:18]
    xyz, labels = scene((a, CAR), (b, CAR), (tiny, CAR))
    assert build_graph(xyz, labels).num_nodes == 1  # no instance ids: Euclidean, tiny too small
    inst = np.concatenate([np.full(len(a), 1), np.full(len(b), 2), np.full(len(tiny), 3)]).astype(np.uint32)
    g = build_graph(xyz, labels | (inst << 16))
    assert g.num_nodes == 2 and (g.classes == cls("car")).all()
    assert sorted(g.point_counts.tolist()) == [len(a), len(b)]
    # instance ids on a class not listed for instance splitting are ignored
    cfg = GraphConfig(instance_classes=())
    assert build_graph(xyz, labels | (inst << 16), cfg).num_nodes == 1


def test_instance_split_keeps_21_points_and_drops_20():
    a = box((10.0, 0.0, -1.0))
    for n, kept in ((21, 2), (20, 1)):
        b = box((20.0, 0.0, -1.0))[:n]
        xyz, labels = scene((a, CAR), (b, CAR))
        inst = np.concatenate([np.full(len(a), 1), np.full(n, 2)]).astype(np.uint32)
        assert build_graph(xyz, labels | (inst << 16)).num_nodes == kept


def test_at_most_100_nodes_largest_kept_in_class_order():
    rng = np.random.default_rng(3)
    sizes = rng.permutation(np.arange(13, 13 + 150))  # rings per pole: 104..1296 points
    parts = [
        (pole(2.0 * (i % 15) - 15, 2.0 * (i // 15) + 3, rings=int(s)), POLE) for i, s in enumerate(sizes)
    ]
    parts += [(wall(-40, -30, y=-30), BUILDING), (wall(30, 40, y=-30), BUILDING)]
    g = build_graph(*scene(*parts))
    assert g.num_nodes == 100
    all_counts = sorted([8 * int(s) for s in sizes] + [len(wall(-40, -30))] * 2, reverse=True)
    assert sorted(g.point_counts.tolist(), reverse=True) == all_counts[:100]
    # class order (building before pole), larger first within a class
    assert (np.diff(g.classes) >= 0).all()
    for c in np.unique(g.classes):
        assert (np.diff(g.point_counts[g.classes == c]) <= 0).all()
    assert build_graph(*scene(*parts), GraphConfig(max_nodes=10)).num_nodes == 10


def street(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    parts = [(pole(4.0 + 7 * i, -4.0 + rng.normal(0, 0.1)), POLE) for i in range(6)]
    parts += [(wall(-20, -5), BUILDING), (wall(0, 18), BUILDING), (wall(-15, 15, y=-25), BUILDING)]
    parts += [(box((6.0 * i - 12, 3.0, -1.0)), CAR) for i in range(5)]
    road = rng.uniform(-20, 20, size=(4000, 3)) * [1, 1, 0] + [0, 0, -1.73]
    parts.append((road, ROAD))
    xyz, labels = scene(*parts)
    xyz += rng.normal(0, 0.01, xyz.shape).astype(np.float32)
    return xyz, labels


def assert_same_graph(a: SemanticGraph, b: SemanticGraph, atol: float = 1e-5) -> None:
    np.testing.assert_array_equal(a.classes, b.classes)
    np.testing.assert_array_equal(a.point_counts, b.point_counts)
    np.testing.assert_allclose(a.centroids, b.centroids, atol=atol)


def test_deterministic_and_independent_of_point_order():
    xyz, labels = street()
    g1, g2 = build_graph(xyz, labels), build_graph(xyz, labels)
    assert g1.num_nodes == 6 + 3 + 5
    assert_same_graph(g1, g2, atol=0)
    perm = np.random.default_rng(1).permutation(len(xyz))
    assert_same_graph(g1, build_graph(xyz[perm], labels[perm]))


@pytest.mark.parametrize(
    "rotation", [Rotation.from_euler("z", 37, degrees=True), Rotation.from_rotvec([0.3, -0.2, 1.1])]
)
def test_rotating_the_scan_rotates_the_centroids_and_nothing_else(rotation: Rotation):
    xyz, labels = street()
    g = build_graph(xyz, labels)
    r = build_graph((xyz.astype(np.float64) @ rotation.as_matrix().T).astype(np.float32), labels)
    np.testing.assert_array_equal(g.classes, r.classes)
    np.testing.assert_array_equal(g.point_counts, r.point_counts)
    np.testing.assert_allclose(rotation.apply(g.centroids), r.centroids, atol=1e-4)


def brute_force(points: np.ndarray, groups: np.ndarray, tol: np.ndarray) -> list[frozenset]:
    out = []
    for k in np.unique(groups):
        idx = np.flatnonzero(groups == k)
        pairs = cKDTree(points[idx]).query_pairs(tol[k], output_type="ndarray")
        m = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
        lab = connected_components(m, directed=False)[1]
        out += [frozenset(idx[lab == c].tolist()) for c in np.unique(lab)]
    return sorted(out, key=min)


@pytest.mark.parametrize("seed", range(6))
def test_equals_brute_force_euclidean_clustering(seed: int):
    rng = np.random.default_rng(seed)
    n = 3000
    centres = rng.uniform(-8, 8, size=(25, 3))
    points = centres[rng.integers(0, 25, n)] + rng.normal(0, rng.uniform(0.2, 1.5), size=(n, 3))
    groups = rng.integers(0, 3, n)
    tol = rng.uniform(0.15, 0.8, size=3)
    lab = euclidean_clusters(points, groups, tol)
    got = sorted((frozenset(np.flatnonzero(lab == c).tolist()) for c in np.unique(lab)), key=min)
    assert got == brute_force(points, groups, tol)
    assert all(len({int(groups[i]) for i in c}) == 1 for c in got)


def test_ground_plane_and_gravity_rotation():
    rng = np.random.default_rng(0)
    normal = np.array([0.05, -0.03, 1.0])
    normal /= np.linalg.norm(normal)
    xy = rng.uniform(-15, 15, size=(5000, 2))
    z = -1.8 - (normal[0] * xy[:, 0] + normal[1] * xy[:, 1]) / normal[2] + rng.normal(0, 0.02, 5000)
    ground = np.column_stack([xy, z])
    outliers = rng.uniform(-15, 15, size=(800, 3))  # mislabelled points: 14 %
    height, rot = estimate_ground(np.concatenate([ground, outliers]))
    assert height == pytest.approx(-1.8, abs=0.02)
    np.testing.assert_allclose(rot @ normal, [0, 0, 1], atol=2e-3)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    # a pole standing on that ground: its aligned z is height above ground
    p = pole(5.0, 2.0)
    p[:, 2] += -1.8 - (normal[0] * 5.0 + normal[1] * 2.0) / normal[2] + 1.7  # base on the ground
    xyz, labels = scene((p, POLE), (ground, ROAD))
    g = build_graph(xyz, labels)
    assert g.ground_height == pytest.approx(-1.8, abs=0.02)
    assert g.aligned_centroids()[0, 2] == pytest.approx(1.475, abs=0.05)  # mid-height of a 2.95 m pole


def test_no_ground_means_nan_and_identity():
    height, rot = estimate_ground(np.zeros((10, 3)))
    assert np.isnan(height) and (rot == np.eye(3)).all()
    g = build_graph(*scene((pole(1.0, 1.0), POLE)))
    assert np.isnan(g.ground_height) and (g.gravity_rotation == np.eye(3)).all()
    np.testing.assert_allclose(g.aligned_centroids(), g.centroids)
    wall_like = np.column_stack([np.zeros(500), np.linspace(-5, 5, 500), np.linspace(-2, 2, 500) ** 2])
    assert np.isnan(estimate_ground(wall_like)[0])  # vertical: rejected by the tilt limit


def test_rotation_to_z():
    for v in ([0, 0, 1], [0.1, 0.2, 0.9], [1e-9, 0, 1]):
        v = np.asarray(v, float) / np.linalg.norm(v)
        r = rotation_to_z(v)
        np.testing.assert_allclose(r @ v, [0, 0, 1], atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_bad_input():
    xyz, labels = street()
    with pytest.raises(LabelError, match="label"):
        build_graph(xyz, None)
    with pytest.raises(LabelError, match="labels for"):
        build_graph(xyz, labels[:-1])
    with pytest.raises(ConfigError):
        GraphConfig(tolerance_m=(0.5,) * 11)
    with pytest.raises(ConfigError):
        GraphConfig.with_class("spaceship", tolerance_m=1.0)
    empty = build_graph(np.zeros((0, 3), np.float32), np.zeros(0, np.uint32))
    assert empty.num_nodes == 0 and empty.centroids.shape == (0, 3)
    nan_row = xyz.copy()
    nan_row[0] = np.nan
    assert build_graph(nan_row, labels).num_nodes == build_graph(xyz, labels).num_nodes


def test_graph_is_frozen():
    g = build_graph(*street())
    with pytest.raises(ValueError):
        g.centroids[0, 0] = 1.0
    with pytest.raises(AttributeError):
        g.ground_height = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        SemanticGraph(np.array([12]), np.zeros((1, 3)), np.array([5]))


def test_other_label_maps():
    xyz, labels = scene((pole(1.0, 1.0), 18), (wall(0, 10), 13))  # training ids: pole 18, building 13
    g = build_graph(xyz, labels, label_map=LabelMap.semantickitti_training())
    assert sorted(g.classes.tolist()) == [cls("building"), cls("pole")]


# Real SemanticKITTI scans: a faithful re-implementation of the authors' clustering gives 45, 49 and
# 48 nodes (the authors' published graphs of this sequence have 31 to 43).
@pytest.mark.parametrize(("frame", "nodes"), [("000052", 45), ("000088", 49), ("000850", 48)])
def test_real_semantickitti_scans(shared_data: Path, frame: str, nodes: int):
    root = shared_data / "semantickitti" / "seq00"
    xyz = np.fromfile(root / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    labels = np.fromfile(root / "labels" / f"{frame}.label", dtype=np.uint32)
    g = build_graph(xyz, labels)
    assert 25 <= g.num_nodes <= 60
    assert g.num_nodes == nodes
    counts = g.class_counts()
    assert counts[cls("car")] >= 10 and counts[cls("building")] >= 5 and counts[cls("vegetation")] >= 5
    assert -1.9 < g.ground_height < -1.6  # HDL-64E about 1.73 m above the road
    assert g.gravity_rotation[2, 2] > np.cos(np.radians(3))


def test_exact_check_in_small_chunks_gives_the_same_clusters(monkeypatch):
    import sgpr_logs.graph.clustering as sg

    rng = np.random.default_rng(11)
    points = rng.uniform(-3, 3, size=(2500, 3)) * [1, 1, 0.2]
    groups = np.zeros(len(points), dtype=np.int64)
    tol = np.array([0.12])
    expected = euclidean_clusters(points, groups, tol)
    monkeypatch.setattr(sg, "_CROSS_CHUNK", 7)
    got = euclidean_clusters(points, groups, tol)

    def as_sets(lab: np.ndarray) -> list[frozenset]:
        return sorted((frozenset(np.flatnonzero(lab == c).tolist()) for c in np.unique(lab)), key=min)

    assert as_sets(got) == as_sets(expected) == brute_force(points, groups, tol)


def test_slow_paths_for_huge_extents_give_the_same_clusters(monkeypatch):
    """Keys that would overflow packed int64 take lexsort / argsort / a Chebyshev tree instead."""
    import sgpr_logs.graph.clustering as sg

    rng = np.random.default_rng(5)
    n = 2500
    centres = rng.uniform(-6, 6, size=(20, 3))
    points = centres[rng.integers(0, 20, n)] + rng.normal(0, 0.6, size=(n, 3))
    groups = rng.integers(0, 3, n)
    tol = np.array([0.3, 0.5, 0.2])
    fast = euclidean_clusters(points, groups, tol)
    xyz, labels = street()
    inst = np.where(labels == CAR, 1 + np.arange(len(labels)) // 300, 0).astype(np.uint32)
    graph = build_graph(xyz, labels | (inst << 16))
    monkeypatch.setattr(sg, "_KEY_BOUND", 1.0)
    slow = euclidean_clusters(points, groups, tol)
    np.testing.assert_array_equal(slow, fast)  # same cluster numbering too
    assert sorted((frozenset(np.flatnonzero(slow == c).tolist()) for c in np.unique(slow)), key=min) == (
        brute_force(points, groups, tol)
    )
    assert_same_graph(build_graph(xyz, labels | (inst << 16)), graph, atol=0)


def test_cell_pairs_are_all_cells_within_2_on_every_axis():
    from sgpr_logs.graph.clustering import _cell_pairs

    rng = np.random.default_rng(2)
    for spread, n in ((4, 150), (12, 800), (40, 400)):
        cells = np.unique(rng.integers(0, [spread, spread, 2 * spread], size=(n, 3)), axis=0)  # sorted
        a, b = _cell_pairs(np.ascontiguousarray(cells.T))
        assert (a < b).all()
        cheb = np.abs(cells[:, None, :] - cells[None, :, :]).max(axis=2)
        want_a, want_b = np.nonzero(np.triu(cheb <= 2, k=1))  # row-major: sorted by (a, b)
        order = np.lexsort((b, a))
        np.testing.assert_array_equal(a[order], want_a)
        np.testing.assert_array_equal(b[order], want_b)


def test_components_match_scipy_and_number_by_smallest_node():
    from sgpr_logs.graph.clustering import _components

    rng = np.random.default_rng(4)
    for n, m in ((1, 0), (50, 0), (200, 150), (500, 2000), (300, 299)):
        if n == 300:  # a long chain in a shuffled order: many rounds of hooking
            perm = rng.permutation(n)
            a, b = perm[:-1], perm[1:]
        else:
            a, b = rng.integers(0, n, m), rng.integers(0, n, m)
        label = _components(n, a, b)
        graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
        count, want = connected_components(graph, directed=False)
        assert len(np.unique(label)) == count
        assert (label <= np.arange(n)).all() and (label[label] == label).all()
        np.testing.assert_array_equal(np.unique(label, return_inverse=True)[1].reshape(-1), want)


def test_points_with_extra_columns_or_float64_give_the_same_graph():
    xyz, labels = street()
    g = build_graph(xyz, labels)
    with_intensity = np.column_stack([xyz, np.ones(len(xyz), np.float32)])
    assert_same_graph(build_graph(with_intensity, labels), g, atol=0)
    assert_same_graph(build_graph(xyz.astype(np.float64), labels), g, atol=0)
    assert build_graph(np.asfortranarray(xyz), labels).num_nodes == g.num_nodes
