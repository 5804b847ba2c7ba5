"""The drive: a route over the street grid that revisits one loop several times (once the other way
round) between long excursions, driven in the right-hand lane with a curvature-limited speed
profile; drifting odometry; and moving vehicles on the road.

The route is planned on intersections, so revisits follow the same lanes as earlier visits; the
reverse visit drives the opposite lane, 2 x `lane_offset_m` to the side."""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation.scene import Boxes
from sgpr_logs.simulation.town import Town
from sgpr_logs.simulation.town_objects import Builder

ROUTE_PARTS = ("loop-ccw", "loop-cw", "excursion", "detour")
# Loop, long excursion, the loop the other way round twice (a reverse and a same-direction
# revisit within 2 km), excursion, ..., repeated until the drive is long enough.
DEFAULT_ROUTE = (
    "loop-ccw",
    "excursion",
    "loop-cw",
    "loop-cw",
    "excursion",
    "loop-ccw",
    "excursion",
    "loop-cw",
)


@dataclass(frozen=True)
class DriveConfig:
    """Route, speed, odometry drift and traffic."""

    length_m: float = 2000.0
    route: tuple[str, ...] | None = None  # parts driven once in order (None: DEFAULT_ROUTE repeated)
    speed_mps: float = 9.0
    lane_offset_m: float = 1.2  # right of the street centre line
    loop_blocks: tuple[int, int] = (1, 1)  # size of the revisited loop in blocks
    excursion_edges: tuple[int, int] = (3, 7)  # street segments per excursion before heading back
    turn_radius_m: float = 7.0
    lateral_accel: float = 2.0  # m/s^2, caps the speed in turns
    odom_yaw_bias: float = 1e-4  # rad per metre (typical size; sign and +-25 % vary): the main drift
    odom_yaw_walk: float = 4e-4  # rad per sqrt(metre)
    odom_scale_error: float = 0.004  # std of the wheel-odometry scale error
    pose_rate_hz: float = 10.0
    oncoming_per_km: float = 8.0
    leading_share: float = 0.25  # share of the drive with a vehicle ahead in the lane
    start_ns: int = 1_600_000_000_000_000_000

    def __post_init__(self) -> None:
        w, h = self.loop_blocks
        if w < 1 or h < 1:
            raise ConfigError(f"loop size {w}x{h}: need at least 1x1 blocks", option="--loop-blocks")


@dataclass
class Route:
    """The planned route: intersection sequence and which loop traversal each part is."""

    nodes: list[tuple[int, int]]
    parts: list[tuple[str, int, int]]  # (kind, first node index, last node index): loop-cw/loop-ccw/excursion


@dataclass
class Path:
    """Dense lane centre line of the route: xy (M, 2), arc length s (M,), heading (M,)."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.column_stack([x, y]), np.interp(s, self.s, self.heading)


def _neighbours(node: tuple[int, int], lo: tuple[int, int], hi: tuple[int, int]) -> list[tuple[int, int]]:
    i, j = node
    out = [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)]
    return [(a, b) for a, b in out if lo[0] <= a <= hi[0] and lo[1] <= b <= hi[1]]


def _grid_dist(node: tuple[int, int], ring: list) -> int:
    return min(abs(node[0] - r[0]) + abs(node[1] - r[1]) for r in ring)


def _edge(a, b) -> tuple:
    return (a, b) if a <= b else (b, a)


def _return_path(start, prev, goal, banned_last, lo, hi, visited, length) -> list:
    """Cheapest path start -> goal without U-turns, not arriving from `banned_last`; visited edges
    cost 5x so excursions come back through new streets where they can."""
    heap = [(0.0, 0, start, prev, (start,))]
    seen: set = set()
    tie = 0
    while heap:
        cost, _, node, frm, path = heapq.heappop(heap)
        if node == goal and len(path) > 1 and frm != banned_last:
            return list(path)
        if (node, frm) in seen:
            continue
        seen.add((node, frm))
        for nb in _neighbours(node, lo, hi):
            if nb == frm:
                continue
            w = length(node, nb) * (5.0 if _edge(node, nb) in visited else 1.0)
            tie += 1
            heapq.heappush(heap, (cost + w, tie, nb, node, (*path, nb)))
    raise ConfigError("the street grid is too small to plan the route", option="--loop-blocks or --route")


def _detour(ring: list, prev, nxt: str | None, lo, hi, rng: np.random.Generator) -> list:
    """Once round a block next to the loop's start corner, back to it, so that the next loop part
    can leave without a U-turn (how a drive turns round to revisit the loop the other way)."""
    i, j = ring[0]
    leave = {"loop-ccw": ring[1], "loop-cw": ring[-1]}.get(nxt or "")
    options = []
    for di, dj in ((-1, -1), (0, -1), (-1, 0), (0, 0)):
        a, b = i + di, j + dj
        block = [(a, b), (a + 1, b), (a + 1, b + 1), (a, b + 1)]
        if not all(lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] for x, y in block):
            continue
        r = block.index((i, j))
        ccw = block[r:] + block[:r]
        for seq in (ccw, [ccw[0], *ccw[:0:-1]]):
            if set(seq) == set(ring):
                continue
            if seq[1] != prev and seq[-1] != leave:
                shares_edge = len(set(seq) & set(ring)) >= 2
                options.append((not shares_edge, [*seq[1:], seq[0]]))
    if not options:
        raise ConfigError("no block beside the loop to turn round on", option="--route")
    best = [seq for far, seq in options if far == min(f for f, _ in options)]  # prefer a shared street
    return best[int(rng.integers(len(best)))]


def plan_route(town: Town, cfg: DriveConfig, rng: np.random.Generator) -> Route:
    """Loop (clockwise), excursion, loop, excursion, loop counter-clockwise, ... until long enough."""
    nx, ny = len(town.xs), len(town.ys)
    lo, hi = (1, 1), (nx - 2, ny - 2)
    w, h = cfg.loop_blocks
    if hi[0] - lo[0] < w or hi[1] - lo[1] < h:
        raise ConfigError(
            f"the town is too small for a {w}x{h} loop (at most {hi[0] - lo[0]}x{hi[1] - lo[1]} blocks)",
            option="--loop-blocks",
        )

    def length(a, b) -> float:
        return float(abs(town.xs[a[0]] - town.xs[b[0]]) + abs(town.ys[a[1]] - town.ys[b[1]]))

    i0 = int(rng.integers(lo[0], hi[0] - w + 1))
    j0 = int(rng.integers(lo[1], hi[1] - h + 1))
    ring = (
        [(i0 + k, j0) for k in range(w)]
        + [(i0 + w, j0 + k) for k in range(h)]
        + [(i0 + w - k, j0 + h) for k in range(w)]
        + [(i0, j0 + h - k) for k in range(h)]
    )
    ccw = ring  # counter-clockwise seen from above (x east, y north)
    cw = [ring[0], *ring[:0:-1]]
    nodes: list = [ring[0]]
    parts: list = []
    visited: set = set()
    total = 0.0
    pattern = list(cfg.route or DEFAULT_ROUTE)
    unknown = sorted(set(pattern) - set(ROUTE_PARTS))
    if unknown:
        raise ConfigError(f"unknown route parts {unknown}; use {', '.join(ROUTE_PARTS)}", option="--route")
    k = 0
    while total < cfg.length_m and (cfg.route is None or k < len(pattern)):
        kind = pattern[k % len(pattern)]
        k += 1
        start = len(nodes) - 1
        prev = nodes[-2] if len(nodes) > 1 else None
        nxt = pattern[k % len(pattern)] if (cfg.route is None or k < len(pattern)) else None
        if kind.startswith("loop"):
            seq = [*(ccw if kind == "loop-ccw" else cw)[1:], ring[0]]
            if seq[0] == prev:  # would be a U-turn: go the other way this time
                seq = [*(cw if kind == "loop-ccw" else ccw)[1:], ring[0]]
                kind = "loop-cw" if kind == "loop-ccw" else "loop-ccw"
        elif kind == "detour":
            seq = _detour(ring, prev, nxt, (0, 0), (nx - 1, ny - 1), rng)  # outer streets allowed
        else:
            here, frm = nodes[-1], prev
            walk = []
            steps = int(rng.integers(*cfg.excursion_edges))
            for step in range(steps):
                options = [nb for nb in _neighbours(here, lo, hi) if nb != frm]
                fresh = [nb for nb in options if _edge(here, nb) not in visited and nb not in ring]
                pick = fresh or options
                if step < steps // 2:  # head away from the loop first: long stretches without revisit
                    far = [nb for nb in pick if _grid_dist(nb, ring) > _grid_dist(here, ring)]
                    pick = far or pick
                nb = pick[int(rng.integers(len(pick)))]
                walk.append(nb)
                frm, here = here, nb
            # the next loop leaves ring[0] towards ring[1] or ring[-1]; do not arrive from there
            banned = ring[1] if nxt == "loop-ccw" else ring[-1]
            back = _return_path(here, frm, ring[0], banned, lo, hi, visited, length)
            seq = walk + back[1:]
        for a, b in zip([nodes[-1], *seq[:-1]], seq, strict=False):
            visited.add(_edge(a, b))
            total += length(a, b)
        nodes.extend(seq)
        parts.append((kind, start, len(nodes) - 1))
    return Route(nodes, parts)


def lane_path(town: Town, route: Route, cfg: DriveConfig) -> Path:
    """Right-hand lane line of the route with rounded corners, sampled every 0.25 m."""
    P = np.array([[town.xs[i], town.ys[j]] for i, j in route.nodes], dtype=np.float64)
    keep = np.ones(len(P), bool)
    keep[1:] = np.any(np.diff(P, axis=0) != 0, axis=1)
    P = P[keep]
    u = np.diff(P, axis=0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    n = np.column_stack([u[:, 1], -u[:, 0]])  # right normal
    lane = cfg.lane_offset_m
    corners = [P[0] + lane * n[0]]
    pieces: list[np.ndarray] = []
    for k in range(1, len(P) - 1):
        u1, u2 = u[k - 1], u[k]
        cosang = float(np.clip(u1 @ u2, -1.0, 1.0))
        if cosang > 0.999:
            continue
        C = P[k] + lane * (n[k - 1] + n[k]) / (1.0 + n[k - 1] @ n[k])
        theta = np.arccos(cosang)
        td = cfg.turn_radius_m * np.tan(theta / 2)
        a, bpt = C - u1 * td, C + u2 * td
        pieces.append(np.linspace(corners[-1], a, max(2, int(np.hypot(*(a - corners[-1])) / 0.25) + 1)))
        cross = u1[0] * u2[1] - u1[1] * u2[0]
        centre = a + cfg.turn_radius_m * (
            np.array([-u1[1], u1[0]]) if cross > 0 else np.array([u1[1], -u1[0]])
        )
        a0 = np.arctan2(*(a - centre)[::-1])
        a1 = np.arctan2(*(bpt - centre)[::-1])
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        m = max(3, int(abs(da) * cfg.turn_radius_m / 0.25))
        ang = a0 + da * np.linspace(0, 1, m)
        pieces.append(centre + cfg.turn_radius_m * np.column_stack([np.cos(ang), np.sin(ang)]))
        corners.append(bpt)
    end = P[-1] + lane * n[-1]
    pieces.append(np.linspace(corners[-1], end, max(2, int(np.hypot(*(end - corners[-1])) / 0.25) + 1)))
    xy = np.concatenate(pieces)
    step = np.hypot(*np.diff(xy, axis=0).T)
    xy = xy[np.concatenate([[True], step > 1e-6])]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    d = np.gradient(xy, s, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return Path(xy, s, heading)


def speed_profile(path: Path, cfg: DriveConfig) -> np.ndarray:
    """Time (s) at each path sample: cruise speed, slower in turns, limited acceleration."""
    kappa = np.abs(np.gradient(path.heading, path.s))
    v = np.minimum(cfg.speed_mps, np.sqrt(cfg.lateral_accel / np.maximum(kappa, 1e-6)))
    v = np.maximum(v, 1.0)
    ds = np.diff(path.s)
    acc = 1.2
    for k in range(1, len(v)):  # accelerate forward
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * acc * ds[k - 1]))
    for k in range(len(v) - 2, -1, -1):  # brake backward
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * acc * ds[k]))
    return np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[1:] + v[:-1])))])


def planar_pose(xy: np.ndarray, yaw: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from planar position, yaw and small roll / pitch."""
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
    T[:, :2, 3] = xy
    return T


def odometry(
    xy: np.ndarray, yaw: np.ndarray, cfg: DriveConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Dead-reckoned planar pose (odom frame starts at the first pose): a per-drive scale error
    and yaw bias plus a yaw random walk, so the error grows like real wheel/IMU odometry."""
    scale = 1.0 + rng.normal(0.0, cfg.odom_scale_error)
    bias = cfg.odom_yaw_bias * rng.uniform(0.75, 1.25) * rng.choice([-1.0, 1.0])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    d = np.diff(xy, axis=0)
    fwd = c * d[:, 0] + s * d[:, 1]  # body-frame increments
    lat = -s * d[:, 0] + c * d[:, 1]
    dist = np.hypot(fwd, lat)
    dyaw = np.diff(yaw) + bias * dist + rng.normal(0.0, 1.0, dist.shape) * cfg.odom_yaw_walk * np.sqrt(dist)
    oyaw = np.concatenate([[0.0], np.cumsum(dyaw)])
    co, so = np.cos(oyaw[:-1]), np.sin(oyaw[:-1])
    ox = np.concatenate([[0.0], np.cumsum(scale * (co * fwd - so * lat))])
    oy = np.concatenate([[0.0], np.cumsum(scale * (so * fwd + co * lat))])
    return np.column_stack([ox, oy]), oyaw


@dataclass
class _Mover:
    template: Boxes  # boxes in the vehicle frame
    s0: float
    speed: float  # along the path; negative for oncoming
    side: float  # lateral offset in lanes (0: ego lane, 2: opposite lane)
    t_on: float
    t_off: float
    lead: bool


class Traffic:
    """Vehicles moving along the route's streets: oncoming ones in the opposite lane and
    occasional ones ahead in the ego lane; they occlude parts of the view."""

    def __init__(self, path: Path, times: np.ndarray, cfg: DriveConfig, rng: np.random.Generator) -> None:
        self.path, self.times, self.cfg = path, times, cfg
        self.movers: list[_Mover] = []
        b = Builder(next_instance=60000)
        total = float(path.s[-1])
        duration = float(times[-1])
        n_on = rng.poisson(cfg.oncoming_per_km * total / 1000.0 * 1.5)
        for _ in range(n_on):
            self.movers.append(
                self._mover(
                    b,
                    rng,
                    float(rng.uniform(0, total * 1.3)),
                    -rng.uniform(6.0, 12.0),
                    2.0,
                    0.0,
                    duration,
                    False,
                )
            )
        t = 0.0
        while t < duration:
            t += rng.exponential(60.0)
            span = rng.uniform(10.0, 60.0)
            if rng.random() < cfg.leading_share * 2:
                self.movers.append(
                    self._mover(b, rng, float(rng.uniform(12.0, 35.0)), 0.0, 0.0, t, t + span, True)
                )
            t += span

    @staticmethod
    def _mover(b: Builder, rng, s0, speed, side, t_on, t_off, lead) -> _Mover:
        start = len(b.boxes)
        kind = str(rng.choice(["car", "truck", "other"], p=[0.91, 0.05, 0.04]))
        b.vehicle(rng, 0.0, 0.0, 0.0, kind, moving=True)
        rows = np.array(b.boxes[start:], dtype=np.float64)
        tpl = Boxes(rows[:, 0:3], rows[:, 3:6], rows[:, 6], rows[:, 7].astype(np.uint32), rows[:, 8:10])
        return _Mover(tpl, s0, speed, side, t_on, t_off, lead)

    def boxes_at(self, t: float, s_ego: float) -> Boxes:
        """The moving vehicles' boxes at drive time `t` (s)."""
        parts = []
        total = float(self.path.s[-1])
        for m in self.movers:
            if not (m.t_on <= t < m.t_off):
                continue
            s = s_ego + m.s0 if m.lead else m.s0 + m.speed * t
            if not (0.0 <= s <= total):
                continue
            xy, hd = self.path.at(np.array([s]))
            left = np.array([-np.sin(hd[0]), np.cos(hd[0])])
            pos = xy[0] + left * m.side * self.cfg.lane_offset_m
            yaw = hd[0] + (np.pi if m.speed < 0 else 0.0)
            c, sn = np.cos(yaw), np.sin(yaw)
            ctr = m.template.center
            world = np.column_stack(
                [pos[0] + c * ctr[:, 0] - sn * ctr[:, 1], pos[1] + sn * ctr[:, 0] + c * ctr[:, 1], ctr[:, 2]]
            )
            parts.append(
                Boxes(
                    world,
                    m.template.half,
                    m.template.yaw + yaw,
                    m.template.label,
                    np.tile([0.0, 2.0], (len(ctr), 1)),
                )
            )
        return Boxes.concat(parts)


@dataclass
class Drive:
    """Everything timed: pose stream (ground truth and odometry) and the scan instants."""

    route: Route
    path: Path
    pose_stamps_ns: np.ndarray  # (P,) int64
    T_map_base: np.ndarray  # (P, 4, 4)
    T_odom_base: np.ndarray  # (P, 4, 4)
    pose_s: np.ndarray  # (P,) arc length at each pose
    scan_index: np.ndarray  # (S,) index into the pose stream of each scan
    duration_s: float
    traffic: Traffic


def plan_drive(town: Town, cfg: DriveConfig, rate_hz: float, seed: int) -> Drive:
    """Route, timing, poses and traffic for one drive (deterministic in `seed`)."""
    if cfg.length_m <= 0 or cfg.speed_mps <= 0 or rate_hz <= 0:
        raise ConfigError(
            "drive length, speed and scan rate must be positive", option="--length / --speed / --rate"
        )
    rng = np.random.default_rng([seed, 202])
    route = plan_route(town, cfg, rng)
    path = lane_path(town, route, cfg)
    t_path = speed_profile(path, cfg)
    # cut the path at the requested length
    end = min(cfg.length_m, float(path.s[-1]))
    duration = float(np.interp(end, path.s, t_path))
    scan_ns = np.round(np.arange(0.0, duration, 1.0 / rate_hz) * 1e9).astype(np.int64)
    pose_ns = np.round(np.arange(0.0, duration, 1.0 / cfg.pose_rate_hz) * 1e9).astype(np.int64)
    stamps = np.union1d(scan_ns, pose_ns)
    t = stamps / 1e9
    s = np.interp(t, t_path, path.s)
    xy, yaw = path.at(s)
    roll = np.deg2rad(0.25) * np.sin(0.31 * t + rng.uniform(0, 6.3)) + np.deg2rad(0.1) * np.sin(1.7 * t)
    pitch = np.deg2rad(0.3) * np.sin(0.23 * t + rng.uniform(0, 6.3)) + np.deg2rad(0.1) * np.sin(2.3 * t)
    T_map_base = planar_pose(xy, yaw, roll, pitch)
    oxy, oyaw = odometry(xy, yaw, cfg, rng)
    T_odom_base = planar_pose(oxy, oyaw, roll, pitch)
    traffic = Traffic(path, t, cfg, rng)
    return Drive(
        route,
        path,
        stamps + cfg.start_ns,
        T_map_base,
        T_odom_base,
        s,
        np.searchsorted(stamps, scan_ns),
        duration,
        traffic,
    )
