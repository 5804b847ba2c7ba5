"""The town's primitives gathered as they are placed (objects as rows, the ground as a raster)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.scene import Boxes, Cylinders, Ellipsoids, GroundRaster, Scene


@dataclass
class Builder:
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


class Painter:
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
