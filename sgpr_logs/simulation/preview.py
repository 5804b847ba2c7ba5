"""Bird's-eye preview: one sweep coloured by class, and the route over the town with its revisits
(same direction and reverse) marked, to check a configuration at a glance."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgpr_logs.simulation import scene as sc

# SemanticKITTI colours (RGB) of the classes the simulator writes
COLORS = {
    sc.CAR: (100, 150, 245),
    sc.MOVING_CAR: (100, 150, 245),
    sc.TRUCK: (80, 30, 180),
    sc.OTHER_VEHICLE: (255, 0, 0),
    sc.PERSON: (255, 30, 30),
    sc.ROAD: (255, 0, 255),
    sc.PARKING: (255, 150, 255),
    sc.SIDEWALK: (75, 0, 75),
    sc.OTHER_GROUND: (175, 0, 75),
    sc.BUILDING: (255, 200, 0),
    sc.FENCE: (255, 120, 50),
    sc.VEGETATION: (0, 175, 0),
    sc.TRUNK: (135, 60, 0),
    sc.TERRAIN: (150, 240, 80),
    sc.POLE: (255, 240, 150),
    sc.TRAFFIC_SIGN: (255, 0, 0),
    sc.OTHER_OBJECT: (50, 255, 255),
}
NAMES = {
    sc.CAR: "car",
    sc.MOVING_CAR: "moving car",
    sc.TRUCK: "truck",
    sc.OTHER_VEHICLE: "other-vehicle",
    sc.PERSON: "person",
    sc.ROAD: "road",
    sc.PARKING: "parking",
    sc.SIDEWALK: "sidewalk",
    sc.OTHER_GROUND: "other-ground",
    sc.BUILDING: "building",
    sc.FENCE: "fence",
    sc.VEGETATION: "vegetation",
    sc.TRUNK: "trunk",
    sc.TERRAIN: "terrain",
    sc.POLE: "pole",
    sc.TRAFFIC_SIGN: "traffic-sign",
    sc.OTHER_OBJECT: "other-object",
}


def revisits(
    positions: np.ndarray,
    headings: np.ndarray,
    stamps_s: np.ndarray,
    radius: float = 3.0,
    min_gap_s: float = 30.0,
) -> tuple[np.ndarray, np.ndarray]:
    """For each scan, whether an earlier scan (at least `min_gap_s` before) lies within `radius`
    metres, and whether the nearest such one faced the opposite way (reverse revisit)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(positions[:, :2])
    revisit = np.zeros(len(positions), bool)
    reverse = np.zeros(len(positions), bool)
    for i, nbrs in enumerate(tree.query_ball_point(positions[:, :2], radius)):
        old = [j for j in nbrs if stamps_s[j] < stamps_s[i] - min_gap_s]
        if old:
            revisit[i] = True
            j = min(old, key=lambda j: np.hypot(*(positions[j, :2] - positions[i, :2])))
            reverse[i] = np.cos(headings[i] - headings[j]) < 0
    return revisit, reverse


def render_preview(config, path: str | Path, scan: int | None = None) -> None:
    """Write the preview PNG for `config` (a SimConfig); `scan` defaults to the first reverse revisit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sgpr_logs.simulation.simulator import build_world, sweeps

    world = build_world(config)
    poses = world.scan_poses()
    pos = poses[:, :3, 3]
    heading = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    stamps = (world.scan_stamps_ns - world.scan_stamps_ns[0]) / 1e9
    rev, back = revisits(pos, heading, stamps)
    if scan is None:
        cand = np.flatnonzero(back)
        scan = int(cand[len(cand) // 2]) if cand.size else len(pos) // 2
    scan = int(np.clip(scan, 0, len(pos) - 1))
    _, pts = next(sweeps(world, np.array([scan])))

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(16, 8), dpi=100)
    cls = pts.labels & 0xFFFF
    rgb = np.array([COLORS.get(int(c), (128, 128, 128)) for c in range(max(COLORS) + 1)], float) / 255
    colors = rgb[np.minimum(cls, len(rgb) - 1)]
    lim = 50.0
    inside = (np.abs(pts.xyz[:, 0]) < lim) & (np.abs(pts.xyz[:, 1]) < lim)
    order = np.argsort(pts.xyz[inside, 2])
    ax1.scatter(
        pts.xyz[inside, 0][order], pts.xyz[inside, 1][order], c=colors[inside][order], s=0.3, linewidths=0
    )
    ax1.set_aspect("equal")
    ax1.set_xlim(-lim, lim)
    ax1.set_ylim(-lim, lim)
    ax1.set_facecolor("white")
    ax1.set_title(f"scan {scan}: {pts.xyz.shape[0]} points, lidar frame (x forward)")
    present = sorted({int(c) for c in np.unique(cls)} & set(NAMES))
    for c in present:
        ax1.scatter([], [], c=[rgb[c]], s=20, label=NAMES[c])
    ax1.legend(loc="upper left", fontsize=7, markerscale=1.5, framealpha=0.8)

    b = world.town.scene.boxes
    static = (b.label & 0xFFFF) == sc.BUILDING
    for cx, cy, hx, hy, yaw in zip(
        b.center[static, 0],
        b.center[static, 1],
        b.half[static, 0],
        b.half[static, 1],
        b.yaw[static],
        strict=False,
    ):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        xy = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
        ax2.fill(xy[:, 0], xy[:, 1], color="0.85", lw=0)
    sca = ax2.scatter(pos[:, 0], pos[:, 1], c=stamps, cmap="viridis", s=2)
    ax2.scatter(
        pos[rev & ~back, 0],
        pos[rev & ~back, 1],
        s=10,
        facecolors="none",
        edgecolors="tab:blue",
        linewidths=0.6,
        label=f"revisit, same direction ({int((rev & ~back).sum())} scans)",
    )
    ax2.scatter(
        pos[back, 0],
        pos[back, 1],
        s=10,
        marker="x",
        c="tab:red",
        linewidths=0.6,
        label=f"revisit, reverse ({int(back.sum())} scans)",
    )
    ax2.plot(pos[scan, 0], pos[scan, 1], "k*", ms=14, label=f"scan {scan}")
    ax2.set_aspect("equal")
    ax2.legend(loc="upper left", fontsize=8)
    ax2.set_title(f"route {world.drive.pose_s[-1]:.0f} m, {len(pos)} scans; buildings grey")
    fig.colorbar(sca, ax=ax2, label="time (s)", shrink=0.7)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)
