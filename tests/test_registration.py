"""Registration building blocks without real data: verification clouds, the store's budget and
spill, options, failures, and the g2o / GTSAM block orders of the information matrix."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from sgpr_logs.errors import ConfigError
from sgpr_logs.registration import (
    Registration,
    RegistrationOptions,
    VerificationClouds,
    build_cloud,
    prepare,
    register_pairs,
    register_prepared,
)
from sgpr_logs.writers.g2o import (
    from_g2o_information,
    read_g2o,
    to_g2o_information,
    to_gtsam_information,
    write_g2o,
)

PACKAGE = Path(__file__).resolve().parents[1] / "sgpr_logs"


def room(n: int = 40_000, seed: int = 0) -> np.ndarray:
    """Points on the floor, four walls and a few boxes of a 30 x 20 m room, sensor frame, float32."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(size=(n, 2))
    side = rng.integers(0, 6, n)
    x = np.where(side == 0, -15.0, np.where(side == 1, 15.0, u[:, 0] * 30 - 15))
    y = np.where(side == 2, -10.0, np.where(side == 3, 10.0, u[:, 1] * 20 - 10))
    z = np.where(side == 4, -1.7, np.where(side == 5, u[:, 0] * 2 - 1.7, u[:, 1] * 4 - 1.7))
    box = side == 5  # a pillar at (4, 3): its faces break the room's symmetry
    x = np.where(box, 4 + np.cos(u[:, 1] * 2 * np.pi), x)
    y = np.where(box, 3 + np.sin(u[:, 1] * 2 * np.pi), y)
    return np.c_[x, y, z].astype(np.float32)


def spd(seed: int) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(6, 6))
    return A @ A.T + 6 * np.eye(6)


def test_build_cloud_is_bounded_finite_float32_and_deterministic() -> None:
    xyz = room()
    xyz[::97] = np.nan
    opts = RegistrationOptions(max_points=1500)
    a, b = build_cloud(xyz, opts), build_cloud(xyz.copy(), opts)
    assert a.dtype == np.float32 and a.shape[1] == 3
    assert 1000 < len(a) <= 1500  # coarsened to the cap, not far below it
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert len(build_cloud(xyz, RegistrationOptions())) > len(a)
    assert build_cloud(np.zeros((0, 3)), opts).shape == (0, 3)
    assert build_cloud(np.full((5, 4), np.nan), opts).shape == (0, 3)
    with pytest.raises(ValueError, match="shape"):
        build_cloud(np.zeros(6), opts)


def test_store_spills_past_its_budget_and_reloads_exactly(tmp_path: Path) -> None:
    clouds = [build_cloud(room(seed=s), RegistrationOptions(max_points=800)) for s in range(6)]
    budget = sum(c.nbytes for c in clouds[:2]) + 10
    store = VerificationClouds(tmp_path / "spill", memory_budget_bytes=budget)
    for i, c in enumerate(clouds):
        store.put(10 + i, c)
    s = store.stats()
    assert (s.keyframes, s.in_memory, s.spilled) == (6, 2, 4)
    assert s.memory_bytes <= budget
    assert s.bytes_per_keyframe == pytest.approx(np.mean([c.nbytes for c in clouds]))
    assert sorted(p.name for p in (tmp_path / "spill").iterdir()) == [f"{i:08d}.npy" for i in range(12, 16)]
    for i, c in enumerate(clouds):
        np.testing.assert_array_equal(store.get(10 + i), c)  # a file round trip, not arithmetic
    assert store.keys() == list(range(10, 16)) and 12 in store and 3 not in store
    with pytest.raises(ValueError, match="already"):
        store.put(12, clouds[0])
    with pytest.raises(KeyError):
        store.get(3)
    store.remove_spilled()
    assert not list((tmp_path / "spill").iterdir()) and len(store) == 2


def test_store_without_a_folder_keeps_everything_and_bounds_the_prepared_cache() -> None:
    opts = RegistrationOptions(max_points=800)
    store = VerificationClouds(memory_budget_bytes=0, prepared_budget_bytes=1, options=opts)
    for i in range(3):
        store.add(i, room(seed=i))
    assert store.stats().spilled == 0 and store.stats().in_memory == 3
    first = store.prepared(0)
    assert store.prepared(0) is first  # a hit
    store.prepared(1)
    assert store.stats().prepared_cached == 1  # over budget: only the newest kept
    assert store.prepared(0) is not first


def test_registration_is_refused_without_a_pose_or_points() -> None:
    opts = RegistrationOptions(max_points=1000)
    cloud = prepare(build_cloud(room(), opts), opts)
    few = prepare(build_cloud(room()[:30], opts), opts)
    assert not register_prepared(cloud, cloud, np.full((4, 4), np.nan), opts).ok
    bad = register_prepared(cloud, few, np.eye(4), opts)
    assert not bad.ok and np.isnan(bad.information).all() and np.isnan(bad.overlap)
    assert Registration.failed().iterations == 0
    store = VerificationClouds(options=opts)
    store.add(0, room())
    with pytest.raises(ValueError, match="2 pairs but 1"):
        register_pairs(store, [(0, 0), (0, 0)], np.eye(4)[None])


def test_a_synthetic_room_is_registered_from_a_rough_start() -> None:
    opts = RegistrationOptions(max_points=2000)
    T = np.eye(4)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1.0, -0.5, 0.05]
    xyz = room(80_000)
    store = VerificationClouds(options=opts)
    store.add(0, xyz)
    store.add(1, (xyz.astype(np.float64) - T[:3, 3]) @ T[:3, :3])
    start = T.copy()
    start[:3, 3] += [0.3, 0.3, 0.0]
    (r,) = register_pairs(store, [(0, 1)], start[None])
    assert r.ok and r.converged and 1 <= r.iterations <= opts.max_iterations
    np.testing.assert_allclose(r.T_target_source, T, atol=0.03)
    assert r.overlap > 0.9 and r.fitness > 0.95 and r.rmse < 0.3


@pytest.mark.parametrize(
    "field",
    ["voxel_m", "max_correspondence_m", "overlap_radius_m", "information_scale", "max_points", "num_threads"],
)
def test_options_refuse_nonsense(field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        RegistrationOptions(**{field: 0})
    with pytest.raises(ConfigError, match="covariance_neighbors"):
        RegistrationOptions(covariance_neighbors=3)


def test_g2o_order_is_translation_first_and_round_trips() -> None:
    info = spd(0)
    g2o = to_g2o_information(info)
    np.testing.assert_array_equal(g2o[:3, :3], info[3:, 3:])  # translation block
    np.testing.assert_array_equal(g2o[3:, 3:], info[:3, :3])  # rotation block
    np.testing.assert_array_equal(g2o[:3, 3:], info[3:, :3])
    np.testing.assert_array_equal(from_g2o_information(g2o), info)
    stack = np.stack([spd(1), spd(2)])
    np.testing.assert_array_equal(from_g2o_information(to_g2o_information(stack)), stack)
    np.testing.assert_array_equal(to_gtsam_information(info), info)
    with pytest.raises(ValueError, match="6x6"):
        to_g2o_information(np.eye(3))


def two_vertex_g2o(tmp_path: Path, info: np.ndarray) -> Path:
    """A g2o file of two vertices and one loop edge carrying `info` (rotation first)."""
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    return write_g2o(
        tmp_path / "g.g2o",
        np.stack([np.eye(4), T]),
        [(1, 0, np.linalg.inv(T))],
        loop_information=to_g2o_information(info),
    )


def test_information_through_the_g2o_writer_and_back(tmp_path: Path) -> None:
    info = spd(3)
    path = two_vertex_g2o(tmp_path, info)
    loop = read_g2o(path).edges[-1]
    np.testing.assert_allclose(from_g2o_information(loop[3]), info, atol=1e-5)


def test_gtsam_reads_the_g2o_file_back_into_its_own_order(tmp_path: Path) -> None:
    gtsam = pytest.importorskip("gtsam")
    info = spd(4)
    path = two_vertex_g2o(tmp_path, info)
    graph, _ = gtsam.readG2o(str(path), True)
    R = graph.at(graph.size() - 1).noiseModel().R()
    np.testing.assert_allclose(R.T @ R, to_gtsam_information(info), rtol=1e-6, atol=1e-5)


def test_gtsam_weighs_a_right_perturbation_with_the_rotation_block_first() -> None:
    """The frame and order the docstring promises: a between factor on T_target_source with this
    information costs 0.5 xi^T I xi for the estimate T @ Expmap(xi), xi = (rotation, translation)."""
    gtsam = pytest.importorskip("gtsam")
    info = spd(5)
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.05), gtsam.Point3(2.0, -1.0, 0.3))
    factor = gtsam.BetweenFactorPose3(
        0, 1, T, gtsam.noiseModel.Gaussian.Information(to_gtsam_information(info))
    )
    for xi in (
        np.r_[0.01, 0, 0, 0, 0, 0],
        np.r_[0, 0, 0, 0.05, 0, 0],
        np.r_[0.002, -0.01, 0.004, 0.03, 0.01, -0.02],
    ):
        values = gtsam.Values()
        values.insert(0, gtsam.Pose3())
        values.insert(1, T.compose(gtsam.Pose3.Expmap(xi)))
        assert factor.error(values) == pytest.approx(0.5 * xi @ info @ xi, rel=1e-9)


def test_only_the_registration_package_imports_small_gicp() -> None:
    pattern = re.compile(r"^\s*(import small_gicp|from small_gicp\b)", re.MULTILINE)
    outside = [
        str(p.relative_to(PACKAGE))
        for p in PACKAGE.rglob("*.py")
        if "registration" not in p.relative_to(PACKAGE).parts and pattern.search(p.read_text())
    ]
    assert outside == []
