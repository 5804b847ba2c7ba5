"""The simulated world: class coverage, revisit geometry, label noise, drift, change between visits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation import DriveConfig, LidarConfig, SimConfig, TownConfig, build_world
from sgpr_logs.simulation.label_noise import corrupt_labels
from sgpr_logs.simulation.lidar import Lidar
from sgpr_logs.simulation.preview import revisits
from sgpr_logs.simulation.simulator import sweeps
from sgpr_logs.simulation.town import build_town

VEHICLES = [10, 18, 20, 252, 258, 259]


@pytest.fixture(scope="module")
def default_world():
    return build_world(SimConfig(seed=0))


def _revisit_flags(world):
    T = world.scan_poses()
    heading = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    stamps = (world.scan_stamps_ns - world.scan_stamps_ns[0]) / 1e9
    return T, stamps, *revisits(T[:, :3, 3], heading, stamps)


def test_every_node_class_in_typical_scans_of_the_default_town(default_world):
    from sgpr_logs.label_maps import NODE_CLASS_NAMES, LabelMap
    from sgpr_logs.semantic_graph import build_graph

    lm = LabelMap.semantickitti()
    n = len(default_world.drive.scan_index)
    seen: set[int] = set()
    for _, pts in sweeps(default_world, np.linspace(0, n - 1, 8).astype(int)):
        seen |= set(lm.node_classes(pts.labels).tolist()) - {-1}
        g = build_graph(pts.xyz, pts.labels)
        common = {0, 3, 5, 7}  # car, sidewalk, building, vegetation: in every street scene
        assert common <= set(g.classes.tolist())
        assert len(set(g.classes.tolist())) >= 6
        assert 15 <= g.num_nodes <= 80
    assert seen == set(range(len(NODE_CLASS_NAMES)))


def test_route_revisits_same_way_and_reverse_with_long_new_stretches(default_world):
    _, _, rev, back = _revisit_flags(default_world)
    assert (rev & ~back).sum() > 50  # same-direction revisits
    assert back.sum() > 50  # reverse revisits
    # a long stretch with no revisit: at least 300 m of consecutive new scans
    s = default_world.drive.pose_s[default_world.drive.scan_index]
    runs, start = [], 0
    for k in range(1, len(rev) + 1):
        if k == len(rev) or rev[k] != rev[start]:
            if not rev[start]:
                runs.append(s[k - 1] - s[start])
            start = k
    assert max(runs) > 300.0


@pytest.mark.parametrize("reverse", [False, True])
def test_scans_from_two_visits_overlap(reverse):
    world = build_world(SimConfig(seed=7, lidar=LidarConfig(beams=32, columns=512)))
    T, stamps, rev, back = _revisit_flags(world)
    cand = np.flatnonzero(back if reverse else rev & ~back)
    i = int(cand[len(cand) // 2])
    pos = T[:, :3, 3]
    old = [j for j in cKDTree(pos[:, :2]).query_ball_point(pos[i, :2], 3.0) if stamps[j] < stamps[i] - 30]
    j = min(old, key=lambda j: np.hypot(*(pos[j, :2] - pos[i, :2])))
    if reverse:
        heading = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        assert np.cos(heading[i] - heading[j]) < -0.9
    (_, a), (_, b) = sweeps(world, np.array([i, j]))

    def static_map(p, pose):
        keep = ~np.isin(p.labels & 0xFFFF, [*VEHICLES, 30]) & (np.linalg.norm(p.xyz[:, :2], axis=1) < 30)
        return p.xyz[keep] @ pose[:3, :3].T + pose[:3, 3]

    dist, _ = cKDTree(static_map(b, T[j])).query(static_map(a, T[i]))
    assert (dist < 0.3).mean() > 0.5
    # and a scan far away does not overlap
    far = int(np.argmax(np.linalg.norm(pos[:, :2] - pos[i, :2], axis=1)))
    ((_, c),) = sweeps(world, np.array([far]))
    dist, _ = cKDTree(static_map(c, T[far])).query(static_map(a, T[i]))
    assert (dist < 0.3).mean() < 0.05


@pytest.mark.parametrize("rate", [0.05, 0.15, 0.3])
def test_label_noise_changes_labels_at_the_requested_rate(rate):
    world = build_world(SimConfig(seed=1, lidar=LidarConfig(beams=32, columns=1024)))
    ((_, pts),) = sweeps(world, np.array([20]))
    out = corrupt_labels(pts.labels, pts.row, pts.col, 32, 1024, rate, np.random.default_rng(0))
    changed = (out & 0xFFFF) != (pts.labels & 0xFFFF)
    assert abs(changed.mean() - rate) < 2.0 / len(out)
    assert np.array_equal(out[~changed], pts.labels[~changed])
    # segmenter-like: mean IoU over the classes present falls with the rate, ~0.5 near 0.15
    cls, noisy = pts.labels & 0xFFFF, out & 0xFFFF
    ious = [((cls == c) & (noisy == c)).sum() / ((cls == c) | (noisy == c)).sum() for c in np.unique(cls)]
    expected = {0.05: (0.65, 0.9), 0.15: (0.35, 0.65), 0.3: (0.15, 0.45)}[rate]
    assert expected[0] < np.mean(ious) < expected[1]


def test_label_noise_zero_and_invalid():
    labels = np.array([40, 50, 10 | (3 << 16)], np.uint32)
    row, col = np.zeros(3, np.int64), np.arange(3)
    assert np.array_equal(corrupt_labels(labels, row, col, 1, 3, 0.0, np.random.default_rng(0)), labels)
    with pytest.raises(ConfigError):
        corrupt_labels(labels, row, col, 1, 3, 1.5, np.random.default_rng(0))
    with pytest.raises(ConfigError):
        SimConfig(label_noise=-0.1)


def test_simulated_label_noise_keeps_geometry():
    base = SimConfig(seed=2, lidar=LidarConfig(beams=16, columns=512), drive=DriveConfig(length_m=20))
    ((_, clean),) = sweeps(build_world(base), np.array([3]))
    ((_, noisy),) = sweeps(build_world(replace(base, label_noise=0.2)), np.array([3]))
    np.testing.assert_array_equal(clean.xyz, noisy.xyz)
    assert abs(((clean.labels & 0xFFFF) != (noisy.labels & 0xFFFF)).mean() - 0.2) < 0.01


def test_odometry_drifts_about_one_percent(default_world):
    d = default_world.drive
    gt, od, s = d.T_map_base, d.T_odom_base, d.pose_s
    errs = []
    for length in (100, 200, 400, 800):  # KITTI-style relative translation error
        for i in range(0, len(s), 50):
            j = int(np.searchsorted(s, s[i] + length))
            if j >= len(s):
                break
            e = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ (np.linalg.inv(od[i]) @ od[j])
            errs.append(np.linalg.norm(e[:3, 3]) / length)
    assert 0.003 < np.mean(errs) < 0.03
    assert np.allclose(od[0][:2, 3], 0.0)  # odom starts at its origin


def test_parked_vehicles_change_between_visits():
    town = build_town(5, TownConfig(change_share=0.3))
    b = town.scene.boxes
    parked = np.isin(b.label & 0xFFFF, [10, 18, 20])
    changing = parked & ((b.present[:, 0] > 0) | (b.present[:, 1] < 2))
    assert 0.15 < changing.sum() / parked.sum() < 0.45
    still = build_town(5, TownConfig(change_share=0.0)).scene.boxes
    assert ((still.present[:, 0] == 0) & (still.present[:, 1] == 2)).all()
    # the same pose early and late in the drive sees different parked cars
    k = int(np.flatnonzero(changing)[0])
    pose = np.eye(4)
    pose[:2, 3] = b.center[k, :2] + [0.0, 4.0]
    pose[2, 3] = 1.73
    lidar = Lidar(LidarConfig(beams=32, columns=1024))
    early = lidar.cast(town.scene, pose, 0.01, np.random.default_rng(0))
    late = lidar.cast(town.scene, pose, 0.99, np.random.default_rng(0))
    inst = [set((p.labels[np.isin(p.labels & 0xFFFF, VEHICLES)] >> 16).tolist()) for p in (early, late)]
    assert inst[0] != inst[1]


def test_moving_vehicles_on_the_road(default_world):
    d = default_world.drive
    t_pose = (d.pose_stamps_ns - d.pose_stamps_ns[0]) / 1e9
    times = np.linspace(0, d.duration_s, 60)
    boxes = [d.traffic.boxes_at(float(t), float(np.interp(t, t_pose, d.pose_s))) for t in times]
    assert sum(len(b) > 0 for b in boxes) > 10
    labels = np.concatenate([b.label for b in boxes])
    assert set(np.unique(labels & 0xFFFF).tolist()) <= {252, 258, 259}
    assert (labels >> 16).min() > 0


def test_town_is_deterministic_per_seed():
    a, b, c = build_town(11), build_town(11), build_town(12)
    np.testing.assert_array_equal(a.scene.boxes.center, b.scene.boxes.center)
    np.testing.assert_array_equal(a.scene.ground.classes, b.scene.ground.classes)
    assert a.scene.boxes.center.shape != c.scene.boxes.center.shape or not np.array_equal(
        a.scene.boxes.center, c.scene.boxes.center
    )


def test_invalid_configs_raise_config_errors():
    with pytest.raises(ConfigError):
        SimConfig(lidar=LidarConfig(fov_up_deg=-30.0))
    with pytest.raises(ConfigError):
        build_world(SimConfig(drive=DriveConfig(route=("loop-ccw", "fly"))))
    with pytest.raises(ConfigError):
        build_world(SimConfig(drive=DriveConfig(speed_mps=0.0)))


def test_culling_is_exact(monkeypatch):
    """Casting with the footprint culling gives exactly what testing every ray against every
    primitive gives."""
    import sgpr_logs.simulation.lidar as lidar_mod

    world = build_world(SimConfig(seed=9, lidar=LidarConfig(beams=16, columns=256)))
    idx = np.array([0, len(world.drive.scan_index) // 2])
    culled = [p for _, p in sweeps(world, idx)]

    def everything(o, R, cxy, rxy, z0, z1, elev, ncol, corners=None):
        n = len(cxy)
        return np.zeros(n, np.int64), np.full(n, len(elev)), np.zeros(n, np.int64), np.full(n, ncol)

    monkeypatch.setattr(lidar_mod, "_spans", everything)
    brute = [p for _, p in sweeps(world, idx)]
    for a, b in zip(culled, brute, strict=True):
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.labels, b.labels)
