"""The simulator as a library: a seeded town, a drive through it and LiDAR sweeps along it,
either streamed in-process (`simulate_scans`) or written as a log (`simulate`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation.drive import Drive, DriveConfig, plan_drive
from sgpr_logs.simulation.label_noise import corrupt_labels
from sgpr_logs.simulation.lidar import Lidar, LidarConfig, ScanPoints
from sgpr_logs.simulation.town import Town, TownConfig, build_town


def _extrinsic() -> np.ndarray:
    """base_link -> lidar: 1.73 m up (as KITTI's Velodyne above the road), 0.27 m forward, a
    small yaw and pitch of mounting error, so a reader that ignores /tf_static is visibly wrong."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [1.5, 0.4, 0.0], degrees=True).as_matrix()
    T[:3, 3] = [0.27, 0.0, 1.73]
    return T


T_BASE_LIDAR = _extrinsic()


@dataclass(frozen=True)
class SimConfig:
    """One simulated drive. `seed` drives everything; `town_seed` (default: `seed`) the town alone,
    so several drives can share a town."""

    seed: int = 0
    town_seed: int | None = None
    town: TownConfig = field(default_factory=TownConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    label_noise: float = 0.0  # share of points given a wrong label (0..1); ~0.3 is RangeNet++-like

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ConfigError(f"seed {self.seed} is negative", option="--seed")
        if self.town_seed is not None and self.town_seed < 0:
            raise ConfigError(f"town seed {self.town_seed} is negative", option="--town-seed")
        if not 0.0 <= self.label_noise <= 1.0:
            raise ConfigError(
                f"label noise {self.label_noise} is not a share in 0..1", option="--label-noise"
            )
        lc = self.lidar
        if lc.beams < 2 or lc.columns < 16 or lc.fov_up_deg <= lc.fov_down_deg or lc.max_range_m <= 0:
            raise ConfigError(
                "invalid LiDAR geometry", option="--beams / --columns / --fov-up / --fov-down / --max-range"
            )


class SimScan(NamedTuple):
    """One sweep for in-process use: stamp, points in the lidar frame, raw labels, ground-truth
    pose map <- lidar and odometry pose odom <- lidar."""

    stamp_ns: int
    xyz: np.ndarray  # (N, 3) float32
    labels: np.ndarray  # (N,) uint32
    T_map_lidar: np.ndarray  # (4, 4)
    T_odom_lidar: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class SimSummary:
    """What `simulate` wrote."""

    path: Path
    scans: int
    points: int
    duration_s: float
    length_m: float


@dataclass
class World:
    """The town and the drive of one configuration (what preview and tests inspect)."""

    config: SimConfig
    town: Town
    drive: Drive

    @property
    def scan_stamps_ns(self) -> np.ndarray:
        return self.drive.pose_stamps_ns[self.drive.scan_index]

    def scan_poses(self) -> np.ndarray:
        """Ground-truth map <- lidar at each scan, (S, 4, 4)."""
        return self.drive.T_map_base[self.drive.scan_index] @ T_BASE_LIDAR


def build_world(config: SimConfig) -> World:
    """Town and drive, without casting any ray."""
    town_seed = config.seed if config.town_seed is None else config.town_seed
    town = build_town(town_seed, config.town)
    drive = plan_drive(town, config.drive, config.lidar.rate_hz, config.seed)
    return World(config, town, drive)


def sweeps(world: World, indices: np.ndarray | None = None) -> Iterator[tuple[int, ScanPoints]]:
    """Cast the sweeps (all, or the given scan indices); each sweep's noise has its own seed, so a
    sweep is the same whether cast alone or in sequence."""
    cfg, drive = world.config, world.drive
    lidar = Lidar(cfg.lidar)
    n = drive.scan_index.shape[0]
    for k in range(n) if indices is None else indices:
        p = drive.scan_index[k]
        t = (drive.pose_stamps_ns[p] - drive.pose_stamps_ns[0]) / 1e9
        T_map_lidar = drive.T_map_base[p] @ T_BASE_LIDAR
        rng = np.random.default_rng([cfg.seed, 303, int(k)])
        extra = drive.traffic.boxes_at(t, float(drive.pose_s[p]))
        pts = lidar.cast(world.town.scene, T_map_lidar, t / max(drive.duration_s, 1e-9), rng, extra)
        if cfg.label_noise > 0:
            noisy = corrupt_labels(
                pts.labels,
                pts.row,
                pts.col,
                cfg.lidar.beams,
                cfg.lidar.columns,
                cfg.label_noise,
                np.random.default_rng([cfg.seed, 404, int(k)]),
            )
            pts = ScanPoints(pts.xyz, pts.intensity, noisy, pts.row, pts.col)
        yield int(k), pts


def simulate_scans(config: SimConfig) -> Iterator[SimScan]:
    """Stream the drive's sweeps in time order without writing a file."""
    world = build_world(config)
    d = world.drive
    for k, pts in sweeps(world):
        p = d.scan_index[k]
        yield SimScan(
            int(d.pose_stamps_ns[p]),
            pts.xyz,
            pts.labels,
            d.T_map_base[p] @ T_BASE_LIDAR,
            d.T_odom_base[p] @ T_BASE_LIDAR,
        )


def _twists(T: np.ndarray, stamps_ns: np.ndarray) -> np.ndarray:
    """Body-frame linear and angular velocity (P, 6) by finite differences."""
    out = np.zeros((T.shape[0], 6))
    if T.shape[0] < 2:
        return out
    dt = np.diff(stamps_ns) / 1e9
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    out[:-1, :3] = rel[:, :3, 3] / dt[:, None]
    out[:-1, 3:] = Rotation.from_matrix(rel[:, :3, :3]).as_rotvec() / dt[:, None]
    out[-1] = out[-2]
    return out


def simulate(
    config: SimConfig, output: str | Path, fmt: str = "mcap", zstd_level: int | None = None
) -> SimSummary:
    """Write the drive as a log (`fmt` "mcap": ROS 2 MCAP, "bag": ROS 1 bag) with the topics in
    docs/internals.md "Simulator logs". Same config, same bytes."""
    from sgpr_logs.simulation import log_writer as lw

    world = build_world(config)
    d = world.drive
    stamps = d.pose_stamps_ns
    tw_gt = _twists(d.T_map_base, stamps)
    tw_odom = _twists(d.T_odom_base, stamps)
    scan_at = {int(p): k for k, p in enumerate(d.scan_index)}
    cast = sweeps(world)
    points = 0
    with lw.LogWriter(output, fmt, zstd_level=zstd_level) as w:
        m = w.msgs
        w.write(
            lw.TF_STATIC_TOPIC,
            int(stamps[0]),
            m.tf(int(stamps[0]), lw.BASE_FRAME, lw.LIDAR_FRAME, T_BASE_LIDAR, lw.TF_STATIC_TOPIC),
        )
        for p, stamp in enumerate(stamps.tolist()):
            w.write(
                lw.GT_TOPIC,
                stamp,
                m.odometry(stamp, lw.MAP_FRAME, lw.BASE_FRAME, d.T_map_base[p], tw_gt[p], 0.0, lw.GT_TOPIC),
            )
            w.write(
                lw.ODOM_TOPIC,
                stamp,
                m.odometry(
                    stamp, lw.ODOM_FRAME, lw.BASE_FRAME, d.T_odom_base[p], tw_odom[p], 0.05, lw.ODOM_TOPIC
                ),
            )
            w.write(
                lw.TF_TOPIC, stamp, m.tf(stamp, lw.ODOM_FRAME, lw.BASE_FRAME, d.T_odom_base[p], lw.TF_TOPIC)
            )
            if p in scan_at:
                k, pts = next(cast)
                assert k == scan_at[p]
                points += pts.xyz.shape[0]
                w.write(
                    lw.CLOUD_TOPIC, stamp, m.cloud(stamp, pts.xyz, pts.intensity, pts.labels, lw.CLOUD_TOPIC)
                )
    length = float(d.pose_s[-1] - d.pose_s[0]) if d.pose_s.size else 0.0
    return SimSummary(Path(output), int(d.scan_index.shape[0]), points, d.duration_s, length)
