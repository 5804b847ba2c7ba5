"""Registration on the real KITTI / SemanticKITTI scans: known transforms (yaw 0, 90, 180, -148
degrees, a few metres, a small roll and pitch) recovered from the node RANSAC's typical error
(0.5 m, 5 degrees); overlap of a scan with itself, with a cropped copy, with a place 308 m away;
reverse revisits; the information matrix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.registration import (
    PreparedCloud,
    RegistrationOptions,
    VerificationClouds,
    build_cloud,
    prepare,
    register_pairs,
    register_prepared,
)

OPTIONS = RegistrationOptions()
YAWS = (0.0, 90.0, 180.0, -148.0)


def load_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]


@pytest.fixture(scope="module")
def scans(shared_data: Path) -> dict[str, np.ndarray]:
    """Every real scan in the fixtures that has points, by name."""
    files = sorted((shared_data / "semantickitti" / "seq00" / "velodyne").glob("*.bin"))
    files += sorted((shared_data / "kitti" / "seq00" / "velodyne").glob("*.bin"))
    out = {f"{f.parent.parent.parent.name}/{f.stem}": load_bin(f) for f in files if f.stat().st_size >= 16}
    if not out:
        pytest.skip("no real scans with points in the fixtures")
    return out


@pytest.fixture(scope="module")
def targets(scans: dict[str, np.ndarray]) -> dict[str, PreparedCloud]:
    return {name: prepare(build_cloud(xyz, OPTIONS), OPTIONS) for name, xyz in scans.items()}


def pose(yaw_deg: float, t: tuple[float, float, float], roll_deg: float = 1.5, pitch_deg: float = -1.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [roll_deg, pitch_deg, yaw_deg], degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def perturbation(rng: np.random.Generator, metres: float = 0.5, degrees: float = 5.0) -> np.ndarray:
    """A random rigid motion of exactly `metres` and `degrees` (what the node RANSAC gets wrong)."""
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()
    P[:3, 3] = metres * direction / np.linalg.norm(direction)
    return P


def pose_error(T_true: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) of T_true^-1 T_est."""
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))


def moved_cloud(xyz: np.ndarray, T_target_source: np.ndarray) -> np.ndarray:
    """The scan as seen from a sensor at T_target_source (p_source = T^-1 p_target), rebuilt from
    the raw points so that its voxel grid differs from the target's, as a revisit's would."""
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    return build_cloud((xyz.astype(np.float64) - t) @ R, OPTIONS)


@pytest.mark.parametrize("yaw", YAWS)
def test_known_transforms_are_recovered_on_every_real_scan(scans, targets, yaw: float) -> None:
    rng = np.random.default_rng(int(yaw) % 360)
    failures = []
    for name, xyz in scans.items():
        T = pose(yaw, (3.0, -2.0, 0.2))
        init = T @ perturbation(rng)
        assert pose_error(T, init)[0] > 0.4  # the start really is off
        r = register_prepared(targets[name], prepare(moved_cloud(xyz, T), OPTIONS), init, OPTIONS)
        metres, degrees = pose_error(T, r.T_target_source)
        if not (r.ok and r.converged and metres < 0.05 and degrees < 0.2 and r.overlap > 0.9):
            failures.append(f"{name}: {metres:.3f} m {degrees:.3f} deg overlap {r.overlap:.3f}")
    assert not failures, failures


def test_reverse_revisit_of_a_real_pair_matches_the_same_direction_result(scans, targets) -> None:
    """Two real scans of different poses (KITTI seq 00 frames 0 and 5, 3.6 m apart), the
    second also with its sensor turned 180 degrees: both registrations find the same motion."""
    names = [n for n in ("kitti/000000", "kitti/000005") if n in scans]
    if len(names) < 2:
        pytest.skip("KITTI frames 0 and 5 not in the fixtures")
    target = targets[names[0]]
    source_xyz = scans[names[1]].astype(np.float64)
    same = register_prepared(target, prepare(build_cloud(source_xyz, OPTIONS), OPTIONS), np.eye(4), OPTIONS)
    assert same.ok and same.converged and same.overlap > 0.6
    turn = pose(180.0, (0.0, 0.0, 0.0), 0.0, 0.0)
    rng = np.random.default_rng(5)
    reverse_source = prepare(build_cloud(source_xyz @ turn[:3, :3], OPTIONS), OPTIONS)
    expected = same.T_target_source @ turn
    rev = register_prepared(target, reverse_source, expected @ perturbation(rng), OPTIONS)
    metres, degrees = pose_error(expected, rev.T_target_source)
    assert rev.converged and metres < 0.02 and degrees < 0.1
    assert abs(rev.overlap - same.overlap) < 0.02
    assert abs(rev.rmse - same.rmse) < 0.01


def test_overlap_is_near_one_with_itself_and_low_for_places_308_m_apart(scans, targets) -> None:
    if "semantickitti/000088" not in scans or "semantickitti/000850" not in scans:
        pytest.skip("SemanticKITTI frames 88 and 850 not in the fixtures")
    a, b = targets["semantickitti/000088"], targets["semantickitti/000850"]
    itself = register_prepared(
        a, prepare(build_cloud(scans["semantickitti/000088"], OPTIONS), OPTIONS), np.eye(4)
    )
    assert itself.overlap > 0.98 and itself.fitness > 0.99 and itself.rmse < 0.1
    for yaw in (0.0, 90.0, 180.0):  # wherever the wrong hypothesis starts, the points disagree
        start = pose(yaw, (0.0, 0.0, 0.0), 0.0, 0.0)
        for wrong in (register_prepared(a, b, start), register_prepared(b, a, start)):
            assert wrong.ok and wrong.overlap < 0.35, wrong.overlap  # ground alone overlaps a bit


def test_a_cropped_sector_overlaps_in_between(scans, targets) -> None:
    """The source keeps only the half in front of its sensor: every one of its points lies on the
    target, but only about half of the target is seen, so the overlap (the smaller share) is half."""
    name = next(iter(scans))
    T = pose(-148.0, (2.0, 1.5, 0.1))
    full = moved_cloud(scans[name], T)
    half = full[np.abs(np.arctan2(full[:, 1], full[:, 0])) < np.pi / 2]
    init = T @ perturbation(np.random.default_rng(1))
    r_full = register_prepared(targets[name], prepare(full, OPTIONS), init)
    r_half = register_prepared(targets[name], prepare(half, OPTIONS), init)
    metres, degrees = pose_error(T, r_half.T_target_source)
    assert metres < 0.05 and degrees < 0.2
    assert r_half.overlap_source > 0.95
    assert 0.3 < r_half.overlap < 0.75
    assert r_half.overlap < r_full.overlap - 0.2
    # The information: symmetric positive definite, larger where more points overlap.
    for r in (r_full, r_half):
        np.testing.assert_allclose(r.information, r.information.T, rtol=1e-12)
        assert np.linalg.eigvalsh(r.information).min() > 0
    assert np.trace(r_full.information) > 1.3 * np.trace(r_half.information)
    assert np.linalg.slogdet(r_full.information)[1] > np.linalg.slogdet(r_half.information)[1]
    assert np.linalg.eigvalsh(r_full.information - 0.5 * r_half.information).min() > 0


def test_information_blocks_are_rotation_then_translation(scans, targets) -> None:
    """Rotation first: points tens of metres away give rotations far more leverage than shifts,
    and of the shifts the ground pins the height (z) best."""
    name = next(iter(scans))
    r = register_prepared(
        targets[name],
        prepare(moved_cloud(scans[name], pose(90.0, (3.0, -2.0, 0.2))), OPTIONS),
        pose(90.0, (3.0, -2.0, 0.2)),
    )
    d = np.diag(r.information)
    assert d[:3].min() > 10 * d[3:].max()
    assert d[5] == d[3:].max()


def test_register_pairs_through_a_spilling_store_matches_registering_directly(scans, tmp_path) -> None:
    names = list(scans)[:2]
    store = VerificationClouds(tmp_path / "clouds", memory_budget_bytes=70_000, options=OPTIONS)
    T = pose(180.0, (3.0, -2.0, 0.2))
    for k, name in enumerate(names):
        store.add(2 * k, scans[name])
        store.add(2 * k + 1, (scans[name].astype(np.float64) - T[:3, 3]) @ T[:3, :3])
    stats = store.stats()
    assert stats.spilled > 0 and stats.in_memory > 0 and stats.memory_bytes <= 70_000
    pairs = np.array([[2 * k, 2 * k + 1] for k in range(len(names))] + [[0, 0]])
    init = np.stack(
        [T @ perturbation(np.random.default_rng(k)) for k in range(len(names))] + [np.full((4, 4), np.nan)]
    )
    results = register_pairs(store, pairs, init, OPTIONS, num_threads=2)
    assert not results[-1].ok and np.isnan(results[-1].T_target_source).all()
    for (t, s), T0, r in zip(pairs[:-1], init[:-1], results[:-1], strict=True):
        direct = register_prepared(
            prepare(store.get(t), OPTIONS), prepare(store.get(s), OPTIONS), T0, OPTIONS
        )
        assert pose_error(T, r.T_target_source)[0] < 0.05
        np.testing.assert_allclose(r.T_target_source, direct.T_target_source, atol=1e-6)
        assert abs(r.overlap - direct.overlap) < 1e-3
