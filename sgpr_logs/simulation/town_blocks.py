"""The block designs of the town by style (residential, commercial, industrial, park), street furniture."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.town_objects import Builder, Painter

if TYPE_CHECKING:
    from sgpr_logs.simulation.town import Street, TownConfig


@dataclass(frozen=True)
class Side:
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

    def rect(self, painter: Painter, u0, u1, v0, v1, cls, height) -> None:
        ax, ay = self.at(u0, v0)
        bx, by = self.at(u1, v1)
        painter.rect(ax, ay, bx, by, cls, height)


def block_sides(x0, y0, x1, y1, sx0, sx1, sy0, sy1) -> list[Side]:
    """Sides of block [x0,x1]x[y0,y1]; each runs counter-clockwise with the block on its left."""
    return [
        Side(np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0, sy0),  # south
        Side(np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0, sx1),  # east
        Side(np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0, sy1),  # north
        Side(np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), y1 - y0, sx0),  # west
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


def furnish_street_side(
    b: Builder, p: Painter, rng, side: Side, cfg: TownConfig, driveways: list[tuple[float, float]]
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


def residential_side(b: Builder, p: Painter, rng, side: Side, depth_max: float) -> list[tuple]:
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


def commercial_side(b: Builder, p: Painter, rng, side: Side, depth_max: float) -> list[tuple]:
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


def industrial_side(b: Builder, p: Painter, rng, side: Side, depth_max: float) -> list[tuple]:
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


def park_block(b: Builder, p: Painter, rng, x0, y0, x1, y1, sides: list[Side]) -> None:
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
