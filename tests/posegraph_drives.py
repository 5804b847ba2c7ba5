"""Pose graphs of simulated drives for the posegraph tests and benchmarks/bench_optimize.py: the
simulator's ground truth and drifting odometry at keyframes a metre apart (no rays cast), true
loops from the ground truth with small measurement noise, and wrong loops injected on purpose
(look-alike places: two keyframes far apart with a measurement that says they are one place)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from sgpr_logs.posegraph.results_graph import Edge
from sgpr_logs.simulation import DriveConfig, SimConfig, build_world
from sgpr_logs.simulation.simulator import T_BASE_LIDAR
from sgpr_logs.transforms import poses_to_tq, relative_pose
from sgpr_logs.writers.g2o import LOOP_INFORMATION, ODOMETRY_INFORMATION


@dataclass(frozen=True)
class Drive:
    stamps_ns: np.ndarray
    gt: np.ndarray  # (N, 4, 4) map <- lidar
    odom: np.ndarray  # (N, 4, 4) odom <- lidar, drifting
    travelled_m: np.ndarray  # (N,)

    def drift(self, min_m: float = 100.0) -> float:
        """Largest position error of the odometry relative to the start, per metre travelled."""
        e = relative_pose(self.odom[0], self.odom)[:, :3, 3] - relative_pose(self.gt[0], self.gt)[:, :3, 3]
        far = self.travelled_m >= min_m
        return float((np.linalg.norm(e, axis=1)[far] / self.travelled_m[far]).max())


def simulated_drive(
    seed: int, length_m: float, keyframe_m: float = 1.0, route: tuple[str, ...] | None = None, **drive
) -> Drive:
    """Keyframes every `keyframe_m` of the simulator's drive (its odometry drifts about 2 %)."""
    cfg = SimConfig(seed=seed, drive=DriveConfig(length_m=length_m, route=route, **drive))
    d = build_world(cfg).drive
    s = d.pose_s[d.scan_index]
    keep = np.unique(np.searchsorted(s, np.arange(0.0, s[-1], keyframe_m)))
    p = d.scan_index[keep]
    return Drive(
        d.pose_stamps_ns[p], d.T_map_base[p] @ T_BASE_LIDAR, d.T_odom_base[p] @ T_BASE_LIDAR, s[keep]
    )


def odometry_edges(drive: Drive) -> list[Edge]:
    rel = relative_pose(drive.odom[:-1], drive.odom[1:])
    return [Edge(k, k + 1, rel[k], ODOMETRY_INFORMATION) for k in range(len(rel))]


def true_loop_pairs(
    drive: Drive, min_gap_s: float = 30.0, radius_m: float = 3.0, every: int = 5
) -> list[tuple[int, int]]:
    """(query, match): for every `every`-th revisiting keyframe, its nearest earlier keyframe at
    least `min_gap_s` back within `radius_m` (planar, ground truth)."""
    xy = drive.gt[:, :2, 3]
    t = drive.stamps_ns * 1e-9
    pairs = []
    for q in range(len(xy)):
        earlier = np.flatnonzero(t < t[q] - min_gap_s)
        if not len(earlier):
            continue
        dist = np.linalg.norm(xy[earlier] - xy[q], axis=1)
        if dist.min() <= radius_m:
            pairs.append((q, int(earlier[dist.argmin()])))
    return pairs[::every]


def _noise(rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    N = np.eye(4)
    N[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.radians(sigma_deg), 3)).as_matrix()
    N[:3, 3] = rng.normal(0.0, sigma_m, 3)
    return N


def true_loops(drive: Drive, pairs, rng: np.random.Generator, sigma_m=0.05, sigma_deg=0.2) -> list[Edge]:
    """Loop edges with the true relative pose and registration-sized noise."""
    return [
        Edge(
            q, m, relative_pose(drive.gt[q], drive.gt[m]) @ _noise(rng, sigma_m, sigma_deg), LOOP_INFORMATION
        )
        for q, m in pairs
    ]


def wrong_loops(drive: Drive, count: int, rng: np.random.Generator, min_apart_m: float = 20.0) -> list[Edge]:
    """`count` loops between keyframes at least `min_apart_m` apart (and 30 s), each measured as a
    revisit would be: the match within a few metres of the query and a small turn."""
    xy = drive.gt[:, :2, 3]
    t = drive.stamps_ns * 1e-9
    out: list[Edge] = []
    while len(out) < count:
        q, m = sorted(rng.integers(0, len(xy), 2).tolist(), reverse=True)
        if t[q] - t[m] < 30.0 or np.linalg.norm(xy[q] - xy[m]) < min_apart_m:
            continue
        T = np.eye(4)
        yaw = rng.uniform(-0.5, 0.5)
        T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        T[:2, 3] = rng.uniform(-3.0, 3.0, 2)
        out.append(Edge(q, m, T, LOOP_INFORMATION))
    return out


def write_results_folder(
    out: Path,
    drive: Drive,
    loops: list[Edge],
    *,
    odometry_information: np.ndarray = ODOMETRY_INFORMATION,
    loop_information: np.ndarray = LOOP_INFORMATION,
    with_gt: bool = True,
) -> Path:
    """A detect results folder of the drive, as the project's writers write one (the files
    `optimize` reads, keyframes_gt.tum with ground truth, a manifest); loops as accepted rows."""
    from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, write_candidates, write_keyframes
    from sgpr_logs.writers.g2o import write_g2o
    from sgpr_logs.writers.results_dir import stage_results
    from sgpr_logs.writers.trajectory import write_keyframe_trajectories

    n = len(drive.odom)
    kf = pd.DataFrame({"index": np.arange(n), "stamp_ns": drive.stamps_ns, "scan_index": np.arange(n)})
    t, q = poses_to_tq(drive.odom)
    for k, c in enumerate("xyz"):
        kf[c] = t[:, k]
    for k, c in enumerate(("qx", "qy", "qz", "qw")):
        kf[c] = q[:, k]
    kf["nodes"], kf["points"] = 30, 1000
    if with_gt:
        tg, qg = poses_to_tq(drive.gt)
        for k, c in enumerate(("gt_x", "gt_y", "gt_z")):
            kf[c] = tg[:, k]
        for k, c in enumerate(("gt_qx", "gt_qy", "gt_qz", "gt_qw")):
            kf[c] = qg[:, k]
    rows = []
    for e in loops:
        lt, lq = poses_to_tq(e.T_ij[None])
        rows.append(
            [
                e.i,
                drive.stamps_ns[e.i],
                e.j,
                drive.stamps_ns[e.j],
                0.9,
                True,
                *lt[0],
                *lq[0],
                8,
                0.1,
                0,
                "accepted",
            ]
        )
    cands = pd.DataFrame(rows, columns=CANDIDATE_COLUMNS)
    cands["inliers"] = cands["inliers"].astype("Int64")
    with stage_results(out, "detect") as staged:
        write_keyframes(staged.path / "keyframes.csv", kf)
        write_keyframe_trajectories(staged.path, kf)
        write_candidates(staged.path / "loop_candidates.csv", cands)
        # the poses as keyframes.csv holds them (its digits), as detect's writer gets them
        from sgpr_logs.transforms import poses_from

        poses = poses_from(kf[["x", "y", "z"]].to_numpy(float), kf[["qx", "qy", "qz", "qw"]].to_numpy(float))
        write_g2o(
            staged.path / "posegraph.g2o",
            poses,
            [(e.i, e.j, e.T_ij) for e in loops],
            odometry_information,
            loop_information,
        )
        return staged.commit()
