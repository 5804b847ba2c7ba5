"""A procedural town: a grid of streets with varied cross-sections and blocks of several styles
(residential, commercial, park, industrial), filled with the static objects of every SG-PR node
class. Layout numbers follow ordinary streets: 6-7 m carriageways, 2.2 m parking lanes, 2-3.5 m
sidewalks, cars 4-5 m long every 5-7 m, street trees every 8-16 m, light poles every 25-45 m.

Some blocks reuse another block's layout seed, so similar-looking places exist (hard negatives)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.scene import Boxes, Cylinders, Ellipsoids, GroundRaster, Scene

BLOCK_STYLES = ("residential", "commercial", "park", "industrial")
MIN_BLOCK_M = 20.0
MAX_BLOCK_M = 300.0  # 7 x 6 streets of 300 m blocks: a 2 x 1.7 km town, about 55 M raster cells
MAX_RASTER_CELLS = 80e6


@dataclass(frozen=True)
class TownConfig:
    """Size and character of the town. Streets are numbered 0..n-1; the route uses inner ones."""

    streets_x: int = 7  # north-south streets
    streets_y: int = 6  # east-west streets
    block_min_m: float = 70.0
    block_max_m: float = 125.0
    style_weights: tuple[float, float, float, float] = (0.5, 0.25, 0.1, 0.15)
    repeated_block_share: float = 0.25  # blocks that copy another block's layout seed
    parked_occupancy: tuple[float, float] = (0.5, 0.9)
    change_share: float = 0.3  # parked vehicles that appear, vanish or move during the drive
    raster_resolution_m: float = 0.25
    margin_m: float = 90.0

    def __post_init__(self) -> None:
        # Bounded up front: the ground raster grows with the square of the town's extent.
        if not MIN_BLOCK_M <= self.block_min_m <= self.block_max_m <= MAX_BLOCK_M:
            raise ConfigError(
                f"block size {self.block_min_m:g}-{self.block_max_m:g} m: "
                f"need {MIN_BLOCK_M:g} <= MIN <= MAX <= {MAX_BLOCK_M:g}",
                option="--block-size",
            )
        if self.streets_x < 4 or self.streets_y < 4:
            raise ConfigError("the town needs at least 4 x 4 streets", option="TownConfig.streets_x/_y")
        if not self.raster_resolution_m > 0 or not self.margin_m >= 0:
            raise ConfigError("raster resolution must be positive and the margin not negative")
        extent = np.array([self.streets_x - 1, self.streets_y - 1]) * self.block_max_m + 2 * self.margin_m
        cells = float(np.prod(np.ceil(extent / self.raster_resolution_m)))
        if cells > MAX_RASTER_CELLS:
            raise ConfigError(
                f"the town would need a ground raster of {cells:.3g} cells (at most {MAX_RASTER_CELLS:.3g})",
                option="--block-size",
            )


@dataclass(frozen=True)
class Street:
    """Cross-section of one street, distances from its centre line."""

    axis: int  # 0: runs along y (x = const), 1: runs along x (y = const)
    coord: float
    half_road: float  # travel lanes
    parking: float  # parking lane width each side (0: none, cars park on the road edge rarely)
    verge: float  # grass strip between curb and sidewalk
    sidewalk: float
    tree_spacing: float  # 0: no street trees
    occupancy: float  # share of parking slots taken

    @property
    def curb(self) -> float:
        return self.half_road + self.parking

    @property
    def outer(self) -> float:
        return self.curb + self.verge + self.sidewalk


@dataclass
class Town:
    """The scene plus the street graph the drive plans on."""

    scene: Scene
    xs: np.ndarray  # x of north-south streets
    ys: np.ndarray  # y of east-west streets
    streets_x: list[Street]
    streets_y: list[Street]
    block_styles: np.ndarray  # (nx-1, ny-1) index into BLOCK_STYLES
    block_templates: np.ndarray  # (nx-1, ny-1) layout seed used


@dataclass
class _Builder:
    """Accumulates primitives as rows; turned into arrays once."""

    boxes: list[tuple] = field(default_factory=list)
    cyl: list[tuple] = field(default_factory=list)
    ell: list[tuple] = field(default_factory=list)
    next_instance: int = 1

    def instance(self) -> int:
        self.next_instance += 1
        return (self.next_instance - 1) % 65535 + 1

    def box(self, cx, cy, z0, sx, sy, sz, yaw, cls, inst=0, present=(0.0, 2.0)) -> None:
        self.boxes.append(
            (
                cx,
                cy,
                z0 + sz / 2,
                sx / 2,
                sy / 2,
                sz / 2,
                yaw,
                int(sc.make_label(cls, inst)),
                present[0],
                present[1],
            )
        )

    def cylinder(self, x, y, z0, z1, r, cls, inst=0) -> None:
        self.cyl.append((x, y, z0, z1, r, int(sc.make_label(cls, inst))))

    def ellipsoid(self, x, y, z, rx, ry, rz, cls) -> None:
        self.ell.append((x, y, z, rx, ry, rz, int(sc.make_label(cls))))

    def tree(self, rng, x, y, scale=1.0) -> None:
        trunk_r = rng.uniform(0.15, 0.32) * scale
        base = rng.uniform(1.1, 2.6) * scale
        rxy = rng.uniform(2.0, 4.0) * scale
        rz = rng.uniform(1.8, 3.2) * scale
        self.cylinder(x, y, 0.0, base + rz * 0.6, trunk_r, sc.TRUNK)
        self.ellipsoid(
            x + rng.normal(0, 0.2),
            y + rng.normal(0, 0.2),
            base + rz * 0.9,
            rxy,
            rxy * rng.uniform(0.85, 1.15),
            rz,
            sc.VEGETATION,
        )

    def bush(self, rng, x, y) -> None:
        r = rng.uniform(0.7, 1.8)
        self.ellipsoid(x, y, r * 0.55, r, r * rng.uniform(0.7, 1.3), r * rng.uniform(0.5, 0.9), sc.VEGETATION)

    def vehicle(self, rng, x, y, yaw, kind: str, present=(0.0, 2.0), moving: bool = False) -> None:
        inst = self.instance()
        if kind == "car":
            L, W, H = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
            cls = sc.MOVING_CAR if moving else sc.CAR
            body_h = H * 0.55
            self.box(x, y, 0.28, L, W, body_h - 0.28 + 0.3, yaw, cls, inst, present)
            c, s = np.cos(yaw), np.sin(yaw)
            off = rng.uniform(-0.3, 0.1) * L
            self.box(
                x + c * off,
                y + s * off,
                body_h + 0.3,
                L * 0.55,
                W * 0.9,
                H - body_h - 0.3 + 0.05,
                yaw,
                cls,
                inst,
                present,
            )
        elif kind == "truck":
            L, W, H = rng.uniform(6.5, 9.5), rng.uniform(2.3, 2.5), rng.uniform(2.8, 3.6)
            c, s = np.cos(yaw), np.sin(yaw)
            cls = sc.MOVING_TRUCK if moving else sc.TRUCK
            self.box(x - c * 1.1, y - s * 1.1, 0.45, L - 2.2, W, H - 0.45, yaw, cls, inst, present)
            self.box(x + c * (L / 2 - 1.0), y + s * (L / 2 - 1.0), 0.45, 2.0, W, 2.4, yaw, cls, inst, present)
        else:  # other-vehicle: vans, trailers, caravans
            L, W, H = rng.uniform(4.8, 6.5), rng.uniform(1.9, 2.2), rng.uniform(2.0, 2.7)
            cls = sc.MOVING_OTHER_VEHICLE if moving else sc.OTHER_VEHICLE
            self.box(x, y, 0.3, L, W, H - 0.3, yaw, cls, inst, present)

    def pole(self, x, y, h, r=0.1) -> None:
        self.cylinder(x, y, 0.0, h, r, sc.POLE)

    def sign(self, rng, x, y, yaw) -> None:
        h = rng.uniform(2.6, 3.2)
        self.cylinder(x, y, 0.0, h, 0.04, sc.POLE)
        self.box(x, y, h - 0.7, 0.06, rng.uniform(0.6, 0.9), 0.7, yaw, sc.TRAFFIC_SIGN)

    def to_scene(self, ground: GroundRaster) -> Scene:
        b = np.array(self.boxes, dtype=np.float64).reshape(-1, 10)
        c = np.array(self.cyl, dtype=np.float64).reshape(-1, 6)
        e = np.array(self.ell, dtype=np.float64).reshape(-1, 7)
        boxes = Boxes(
            b[:, 0:3].copy(), b[:, 3:6].copy(), b[:, 6].copy(), b[:, 7].astype(np.uint32), b[:, 8:10].copy()
        )
        cyl = Cylinders(c[:, 0:2].copy(), c[:, 2:4].copy(), c[:, 4].copy(), c[:, 5].astype(np.uint32))
        ell = Ellipsoids(e[:, 0:3].copy(), e[:, 3:6].copy(), e[:, 6].astype(np.uint32))
        return Scene(boxes, cyl, ell, ground)


class _Painter:
    """Paints ground classes into the raster with rectangles (axis-aligned or along a side)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, res: float) -> None:
        self.origin = lo
        self.res = res
        w, h = np.ceil((hi - lo) / res).astype(int)
        self.cls = np.full((h, w), sc.TERRAIN, np.uint16)
        self.height = np.full((h, w), 0.12, np.float32)

    def rect(self, x0, y0, x1, y1, cls, height) -> None:
        i0, j0 = np.floor((np.array([min(x0, x1), min(y0, y1)]) - self.origin) / self.res).astype(int)
        i1, j1 = np.ceil((np.array([max(x0, x1), max(y0, y1)]) - self.origin) / self.res).astype(int)
        h, w = self.cls.shape
        i0, i1 = np.clip([i0, i1], 0, w)
        j0, j1 = np.clip([j0, j1], 0, h)
        self.cls[j0:j1, i0:i1] = cls
        self.height[j0:j1, i0:i1] = height

    def raster(self) -> GroundRaster:
        return GroundRaster(self.origin.astype(np.float64), self.res, self.cls, self.height)


def _street(rng: np.random.Generator, axis: int, coord: float, cfg: TownConfig) -> Street:
    parking = 2.2 if rng.random() < 0.8 else 0.0
    return Street(
        axis=axis,
        coord=coord,
        half_road=float(rng.choice([2.75, 3.0, 3.25])),
        parking=parking,
        verge=float(rng.choice([0.0, 0.0, 0.0, 0.0, 1.2])),
        sidewalk=float(rng.uniform(2.5, 4.5)),
        tree_spacing=float(rng.uniform(8.0, 15.0)) if rng.random() < 0.65 else 0.0,
        occupancy=float(rng.uniform(*cfg.parked_occupancy)) * (1.0 if parking else 0.6),
    )


@dataclass(frozen=True)
class _Side:
    """One block side facing a street: corner origin, unit direction along it, inward normal."""

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float
    street: Street

    def at(self, u: float, v: float) -> tuple[float, float]:
        p = self.origin + self.along * u + self.inward * v
        return float(p[0]), float(p[1])

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.along[1], self.along[0]))

    def rect(self, painter: _Painter, u0, u1, v0, v1, cls, height) -> None:
        ax, ay = self.at(u0, v0)
        bx, by = self.at(u1, v1)
        painter.rect(ax, ay, bx, by, cls, height)


def _block_sides(x0, y0, x1, y1, sx0, sx1, sy0, sy1) -> list[_Side]:
    """Sides of block [x0,x1]x[y0,y1]; each runs counter-clockwise with the block on its left."""
    return [
        _Side(np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0, sy0),  # south
        _Side(np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0, sx1),  # east
        _Side(np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0, sy1),  # north
        _Side(np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), y1 - y0, sx0),  # west
    ]


def _change_span(rng: np.random.Generator, share: float) -> list[tuple[float, float]]:
    """Presence spans (fractions of the drive) of one parking slot's vehicle(s)."""
    if rng.random() >= share:
        return [(0.0, 2.0)]
    a = float(rng.uniform(0.1, 0.9))
    mode = rng.integers(3)
    if mode == 0:
        return [(a, 2.0)]  # appears
    if mode == 1:
        return [(0.0, a)]  # vanishes
    return [(0.0, a), (a, 2.0)]  # moves (second one shifted)


def _furnish_street_side(
    b: _Builder, p: _Painter, rng, side: _Side, cfg: TownConfig, driveways: list[tuple[float, float]]
) -> None:
    """Street trees, light poles, signs, parked vehicles, bins and people along one block side."""
    st = side.street
    curb_v = -(st.verge + st.sidewalk)  # v of the curb line (block edge is v = 0)
    L = side.length
    # Street trees in the verge, at the sidewalk's curb edge, or in pits between parking bays
    # (then no car parks there).
    lane_v = -(st.verge + st.sidewalk) - (st.parking / 2 if st.parking else 1.1)
    in_lane = st.parking > 0 and rng.random() < 0.5
    blocked = list(driveways)
    if st.tree_spacing > 0:
        u = rng.uniform(2.0, st.tree_spacing)
        while u < L - 2.0:
            if not any(d0 - 1.0 < u < d1 + 1.0 for d0, d1 in driveways):
                v = lane_v if in_lane else curb_v + (st.verge / 2 if st.verge else 0.7)
                b.tree(rng, *side.at(u + rng.normal(0, 0.2), v))
                if in_lane:
                    blocked.append((u - 0.6, u + 0.6))
            u += st.tree_spacing * rng.uniform(0.8, 1.25)
    # Light poles at the curb.
    u = rng.uniform(3.0, 20.0)
    while u < L - 3.0:
        b.pole(*side.at(u, curb_v + 0.35), rng.uniform(5.5, 8.5), rng.uniform(0.08, 0.13))
        u += rng.uniform(18.0, 35.0)
    # Signs near the corners.
    for u in (rng.uniform(1.5, 6.0), L - rng.uniform(1.5, 6.0)):
        if rng.random() < 0.35:
            b.sign(rng, *side.at(u, curb_v + 0.4), side.yaw + rng.normal(0, 0.3))
    # Bins and other objects on the sidewalk, people walking.
    for _ in range(rng.poisson(L / 60.0)):
        x, y = side.at(rng.uniform(0, L), -rng.uniform(0.3, st.sidewalk - 0.3))
        b.box(x, y, 0.12, 0.6, 0.6, rng.uniform(0.9, 1.2), side.yaw, sc.OTHER_OBJECT)
    for _ in range(rng.poisson(L / 80.0)):
        x, y = side.at(rng.uniform(0, L), -rng.uniform(0.3, st.sidewalk - 0.3))
        b.cylinder(x, y, 0.12, rng.uniform(1.55, 1.9), 0.25, sc.PERSON, b.instance())
    # Parked vehicles along the curb, in the parking lane or on the road edge.
    u = rng.uniform(4.0, 9.0)
    while u < L - 6.0:
        kind = rng.choice(["car", "truck", "other"], p=[0.978, 0.01, 0.012])
        length = {"car": 4.6, "truck": 8.5, "other": 5.8}[kind]
        centre = u + length / 2
        clear = not any(
            d0 - 1.0 < centre + length / 2 and centre - length / 2 < d1 + 1.0 for d0, d1 in blocked
        )
        if clear and rng.random() < st.occupancy:
            spans = _change_span(rng, cfg.change_share)
            for k, span in enumerate(spans):
                du = rng.uniform(1.5, 4.0) * (1 if k else 0)
                x, y = side.at(centre + du, lane_v + rng.normal(0, 0.12))
                yaw = side.yaw + rng.normal(0, 0.03) + (np.pi if rng.random() < 0.5 else 0.0)
                b.vehicle(rng, x, y, yaw, kind, present=span)
        elif clear and rng.random() < cfg.change_share * 0.3:
            x, y = side.at(centre, lane_v)
            b.vehicle(rng, x, y, side.yaw, "car", present=(float(rng.uniform(0.1, 0.9)), 2.0))
        u += length + rng.uniform(0.5, 1.8)


def _residential_side(b: _Builder, p: _Painter, rng, side: _Side, depth_max: float) -> list[tuple]:
    """Detached houses set back behind front yards, with gaps, driveways, fences, bushes."""
    driveways = []
    st = side.street
    u = rng.uniform(0.0, 6.0)
    while u < side.length - 10.0:
        lot = rng.uniform(12.0, 22.0)
        gap = rng.uniform(2.5, 6.0)
        w = min(lot - gap, side.length - u - 2.0)
        setback = rng.uniform(1.5, 5.5)
        depth = min(rng.uniform(9.0, 14.0), depth_max - setback)
        if w > 6.0 and depth > 5.0:
            x, y = side.at(u + gap / 2 + w / 2, setback + depth / 2)
            b.box(x, y, 0.0, w, depth, rng.uniform(6.0, 13.0), side.yaw, sc.BUILDING)
        if rng.random() < 0.45:  # paved front yard
            side.rect(p, u, u + lot, 0.0, setback, sc.SIDEWALK, 0.12)
        has_drive = rng.random() < 0.6
        if has_drive:
            d0 = u + gap / 2 - 3.4 if rng.random() < 0.5 else u + gap / 2 + w + 0.2
            d0 = float(np.clip(d0, 0.5, side.length - 4.0))
            driveways.append((d0, d0 + 3.2))
            side.rect(p, d0, d0 + 3.2, -(st.verge + st.sidewalk), setback + 3.0, sc.ROAD, 0.05)
        style = rng.random()
        if style < 0.12:  # front fence with a gate
            fu0, fu1 = u, u + lot
            if has_drive:
                d0, d1 = driveways[-1]
                segs = [(fu0, min(d0, fu1)), (max(d1, fu0), fu1)]
            else:
                segs = [(fu0, fu0 + lot * 0.45), (fu0 + lot * 0.45 + 1.2, fu1)]
            h = rng.uniform(0.9, 1.7)
            for s0, s1 in segs:
                if s1 - s0 > 1.0:
                    x, y = side.at((s0 + s1) / 2, 0.4)
                    b.box(x, y, 0.12, s1 - s0, 0.08, h, side.yaw, sc.FENCE)
        elif style < 0.75:  # hedge along the front, cut at the driveway
            span = lot * rng.uniform(0.5, 0.8)
            x, y = side.at(u + lot - span / 2 - 0.5, rng.uniform(0.6, 1.2))
            b.box(x, y, 0.12, span, rng.uniform(0.7, 1.3), rng.uniform(1.0, 2.3), side.yaw, sc.VEGETATION)
        if rng.random() < 0.15:  # side fence between lots
            x, y = side.at(u + lot, setback / 2 + depth / 2)
            b.box(x, y, 0.12, 0.08, setback + depth, rng.uniform(1.2, 1.9), side.yaw, sc.FENCE)
        for _ in range(rng.integers(1, 5)):
            b.bush(rng, *side.at(u + rng.uniform(1.0, lot - 1.0), rng.uniform(1.0, max(1.2, setback - 1.0))))
        if rng.random() < 0.45:
            b.tree(rng, *side.at(u + rng.uniform(1.0, lot - 1.0), rng.uniform(1.5, setback + 0.5)))
        if rng.random() < 0.4:  # car in the driveway or yard
            d0, d1 = driveways[-1] if has_drive else (u + 1.0, u + 3.0)
            b.vehicle(
                rng, *side.at((d0 + d1) / 2, setback + rng.uniform(-1.0, 1.0)), side.yaw + np.pi / 2, "car"
            )
        u += lot
    return driveways


def _commercial_side(b: _Builder, p: _Painter, rng, side: _Side, depth_max: float) -> list[tuple]:
    """Facades close to the sidewalk, sometimes touching, sometimes with alleys; paved fronts."""
    driveways = []
    st = side.street
    setback = rng.uniform(0.5, 3.0)
    ground = sc.OTHER_GROUND if rng.random() < 0.3 else sc.SIDEWALK
    side.rect(p, 0, side.length, 0, setback, ground, 0.12)
    u = rng.uniform(0.0, 4.0)
    while u < side.length - 8.0:
        w = min(rng.uniform(10.0, 32.0), side.length - u - 1.0)
        depth = min(rng.uniform(12.0, 25.0), depth_max - setback)
        if w > 5.0 and depth > 5.0:
            x, y = side.at(u + w / 2, setback + depth / 2)
            b.box(x, y, 0.0, w, depth, rng.uniform(7.0, 22.0), side.yaw, sc.BUILDING)
        gap = 0.0 if rng.random() < 0.45 else rng.uniform(3.0, 7.0)
        if gap > 4.0 and rng.random() < 0.6:
            driveways.append((u + w + 0.3, u + w + gap - 0.3))
            side.rect(
                p, u + w + 0.3, u + w + gap - 0.3, -(st.verge + st.sidewalk), setback + 10.0, sc.ROAD, 0.05
            )
        if rng.random() < 0.2:
            b.tree(rng, *side.at(u + rng.uniform(0, w), setback * 0.5), scale=0.8)
        u += w + gap
    return driveways


def _industrial_side(b: _Builder, p: _Painter, rng, side: _Side, depth_max: float) -> list[tuple]:
    """Large halls behind fenced yards with trucks and trailers."""
    driveways = []
    st = side.street
    u = rng.uniform(0.0, 6.0)
    while u < side.length - 15.0:
        w = min(rng.uniform(25.0, 55.0), side.length - u - 2.0)
        yard = rng.uniform(6.0, 14.0)
        depth = min(rng.uniform(15.0, 30.0), depth_max - yard)
        side.rect(p, u, u + w, 0.0, yard, sc.PARKING, 0.05)
        if depth > 6.0:
            x, y = side.at(u + w / 2, yard + depth / 2)
            b.box(x, y, 0.0, w - 2.0, depth, rng.uniform(6.0, 12.0), side.yaw, sc.BUILDING)
        gate = u + rng.uniform(2.0, max(2.5, w - 8.0))
        driveways.append((gate, gate + 6.0))
        side.rect(p, gate, gate + 6.0, -(st.verge + st.sidewalk), 0.0, sc.ROAD, 0.05)
        h = rng.uniform(1.6, 2.2)
        for s0, s1 in ((u, gate), (gate + 6.0, u + w)):
            if s1 - s0 > 1.0:
                x, y = side.at((s0 + s1) / 2, 0.3)
                b.box(x, y, 0.0, s1 - s0, 0.06, h, side.yaw, sc.FENCE)
        for _ in range(rng.integers(0, 3)):
            kind = rng.choice(["truck", "other", "car"], p=[0.3, 0.15, 0.55])
            b.vehicle(
                rng,
                *side.at(u + rng.uniform(4.0, w - 4.0), yard * rng.uniform(0.35, 0.65)),
                side.yaw,
                str(kind),
            )
        u += w + rng.uniform(4.0, 10.0)
    return driveways


def _park_block(b: _Builder, p: _Painter, rng, x0, y0, x1, y1, sides: list[_Side]) -> None:
    """Trees (trunks and canopies), bushes, a perimeter fence with openings, paths."""
    p.rect(x0, y0, x1, y1, sc.TERRAIN, 0.12)
    cx = (x0 + x1) / 2
    p.rect(cx - 1.2, y0, cx + 1.2, y1, sc.OTHER_GROUND if rng.random() < 0.5 else sc.SIDEWALK, 0.12)
    n = int((x1 - x0) * (y1 - y0) / rng.uniform(70.0, 140.0))
    pts = np.column_stack([rng.uniform(x0 + 3, x1 - 3, n), rng.uniform(y0 + 3, y1 - 3, n)])
    keep: list[np.ndarray] = []
    for q in pts:
        if all(np.hypot(*(q - k)) > 6.0 for k in keep) and abs(q[0] - cx) > 3.0:
            keep.append(q)
            b.tree(rng, float(q[0]), float(q[1]), scale=rng.uniform(0.9, 1.3))
    for _ in range(int(n * 0.4)):
        b.bush(rng, float(rng.uniform(x0 + 1, x1 - 1)), float(rng.uniform(y0 + 1, y1 - 1)))
    if rng.random() < 0.3:
        h = rng.uniform(1.0, 1.8)
        for s in sides:
            u = 0.0
            while u < s.length - 2.0:
                seg = min(rng.uniform(12.0, 30.0), s.length - u)
                x, y = s.at(u + seg / 2, 0.5)
                b.box(x, y, 0.12, seg, 0.06, h, s.yaw, sc.FENCE)
                u += seg + rng.uniform(3.0, 6.0)


def build_town(seed: int, cfg: TownConfig | None = None) -> Town:
    """Generate the town for `seed` (the same seed and config give the same town)."""
    cfg = cfg or TownConfig()
    rng = np.random.default_rng([seed, 101])
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(cfg.block_min_m, cfg.block_max_m, cfg.streets_x - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(cfg.block_min_m, cfg.block_max_m, cfg.streets_y - 1))])
    sx = [_street(rng, 0, float(x), cfg) for x in xs]
    sy = [_street(rng, 1, float(y), cfg) for y in ys]
    lo = np.array([xs[0], ys[0]]) - cfg.margin_m
    hi = np.array([xs[-1], ys[-1]]) + cfg.margin_m
    painter = _Painter(lo, hi, cfg.raster_resolution_m)
    b = _Builder()

    nbx, nby = cfg.streets_x - 1, cfg.streets_y - 1
    styles = rng.choice(
        len(BLOCK_STYLES), size=(nbx, nby), p=np.array(cfg.style_weights) / sum(cfg.style_weights)
    )
    templates = rng.integers(0, 2**31, size=(nbx, nby))
    flat = [(i, j) for i in range(nbx) for j in range(nby)]
    for i, j in flat:
        if rng.random() < cfg.repeated_block_share:
            oi, oj = flat[rng.integers(len(flat))]
            styles[i, j], templates[i, j] = styles[oi, oj], templates[oi, oj]

    # Outside the street grid: open land with scattered trees.
    for _ in range(int((hi - lo).prod() / 2500)):
        q = rng.uniform(lo, hi)
        inside = (xs[0] - 10 < q[0] < xs[-1] + 10) and (ys[0] - 10 < q[1] < ys[-1] + 10)
        if not inside:
            b.tree(rng, float(q[0]), float(q[1]))

    for i, j in flat:
        brng = np.random.default_rng([int(templates[i, j]), 7])
        x0, x1 = xs[i] + sx[i].outer, xs[i + 1] - sx[i + 1].outer
        y0, y1 = ys[j] + sy[j].outer, ys[j + 1] - sy[j + 1].outer
        sides = _block_sides(x0, y0, x1, y1, sx[i], sx[i + 1], sy[j], sy[j + 1])
        style = BLOCK_STYLES[styles[i, j]]
        # block interiors: gardens, or paved courtyards and car parks
        paved = style == "industrial" or (style != "park" and brng.random() < 0.5)
        painter.rect(x0, y0, x1, y1, sc.PARKING if paved else sc.TERRAIN, 0.15)
        if style == "park":
            _park_block(b, painter, brng, x0, y0, x1, y1, sides)
            drives: list[list[tuple]] = [[] for _ in sides]
        else:
            fill = {
                "residential": _residential_side,
                "commercial": _commercial_side,
                "industrial": _industrial_side,
            }[style]
            drives = []
            for k, s in enumerate(sides):
                depth_max = ((x1 - x0) if k % 2 else (y1 - y0)) / 2 - 1.0
                if k % 2:  # east/west sides skip the corners taken by the south/north sides
                    cut = min(16.0, 0.3 * s.length)
                    s = _Side(s.origin + s.along * cut, s.along, s.inward, s.length - 2 * cut, s.street)
                drives.append(fill(b, painter, brng, s, depth_max) if s.length > 12 else [])
                sides[k] = s
            if style == "residential":  # back gardens
                for _ in range(brng.integers(1, 5)):
                    mx, my = min(15.0, (x1 - x0) / 2), min(15.0, (y1 - y0) / 2)
                    b.tree(brng, float(brng.uniform(x0 + mx, x1 - mx)), float(brng.uniform(y0 + my, y1 - my)))
        for k, s in enumerate(sides):
            if s.length > 4.0:
                _furnish_street_side(b, painter, brng, s, cfg, drives[k])

    # Sidewalks and verges of every street, then carriageways on top (they cut the sidewalks at
    # intersections), then the driveways painted before stay only where no road overwrote them.
    span_x = (lo[0], hi[0])
    span_y = (lo[1], hi[1])
    keep_cls = painter.cls.copy()
    keep_h = painter.height.copy()
    for st in sx + sy:
        for sgn in (-1.0, 1.0):
            a, c = st.coord + sgn * st.curb, st.coord + sgn * (st.curb + st.verge)
            d = st.coord + sgn * st.outer
            if st.axis == 0:
                painter.rect(a, span_y[0], c, span_y[1], sc.TERRAIN, 0.12)
                painter.rect(c, span_y[0], d, span_y[1], sc.SIDEWALK, 0.12)
            else:
                painter.rect(span_x[0], a, span_x[1], c, sc.TERRAIN, 0.12)
                painter.rect(span_x[0], c, span_x[1], d, sc.SIDEWALK, 0.12)
    driveway = keep_cls == sc.ROAD
    painter.cls[driveway] = keep_cls[driveway]
    painter.height[driveway] = keep_h[driveway]
    for st in sx + sy:
        if st.parking:
            if st.axis == 0:
                painter.rect(st.coord - st.curb, span_y[0], st.coord + st.curb, span_y[1], sc.PARKING, 0.0)
            else:
                painter.rect(span_x[0], st.coord - st.curb, span_x[1], st.coord + st.curb, sc.PARKING, 0.0)
    for st in sx + sy:
        if st.axis == 0:
            painter.rect(st.coord - st.half_road, span_y[0], st.coord + st.half_road, span_y[1], sc.ROAD, 0.0)
        else:
            painter.rect(span_x[0], st.coord - st.half_road, span_x[1], st.coord + st.half_road, sc.ROAD, 0.0)
    # Parking lanes across an intersection are road.
    for st in sx:
        for st2 in sy:
            painter.rect(
                st.coord - st.curb,
                st2.coord - st2.curb,
                st.coord + st.curb,
                st2.coord + st2.curb,
                sc.ROAD,
                0.0,
            )

    scene = b.to_scene(painter.raster())
    return Town(scene, xs, ys, sx, sy, styles, templates)
