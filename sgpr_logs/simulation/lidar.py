"""A rotating multi-beam LiDAR cast against the scene primitives.

Why it is fast: each primitive is culled by distance, then bounded by a cone (its bounding sphere
seen from the sensor), which maps to a rectangle of (beam, column) cells of the range image. Only
those rays are tested against that primitive, so the work is the primitives' angular footprints,
not rays x primitives. All tests (slabs for boxes, quadratics for cylinders and ellipsoids, one
ground plane) run as flat numpy arrays over the (ray, primitive) pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.scene import Boxes, Scene


@dataclass(frozen=True)
class LidarConfig:
    """Sensor model. Defaults: a 64-beam spinning LiDAR like an HDL-64E at 10 Hz."""

    beams: int = 64
    columns: int = 2048
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    max_range_m: float = 80.0
    min_range_m: float = 2.5
    range_noise_m: float = 0.02
    dropout: float = 0.02  # share of returns lost at random
    occlusion_deg: float = 0.0  # blocked azimuth sector centred behind the sensor (mount, roof box)
    rate_hz: float = 10.0
    quantize_m: float = 0.0  # round coordinates to this step (0: off); a power of two compresses best

    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, lowest first."""
        return np.deg2rad(np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams))

    def azimuths(self) -> np.ndarray:
        """Column azimuths in radians, -pi..pi, centred in their cells."""
        return -np.pi + (np.arange(self.columns) + 0.5) * (2 * np.pi / self.columns)


# Reflectance per raw class id: a rough mean for 905 nm; intensity also falls with incidence.
_REFLECTANCE = {
    sc.ROAD: 0.18,
    sc.PARKING: 0.2,
    sc.SIDEWALK: 0.3,
    sc.OTHER_GROUND: 0.28,
    sc.TERRAIN: 0.35,
    sc.BUILDING: 0.4,
    sc.FENCE: 0.35,
    sc.VEGETATION: 0.45,
    sc.TRUNK: 0.3,
    sc.POLE: 0.45,
    sc.TRAFFIC_SIGN: 0.9,
    sc.CAR: 0.3,
    sc.MOVING_CAR: 0.3,
    sc.TRUCK: 0.35,
    sc.OTHER_VEHICLE: 0.35,
    sc.PERSON: 0.25,
    sc.OTHER_OBJECT: 0.3,
}
_REFL_LUT = np.full(65536, 0.3, np.float32)
for _k, _v in _REFLECTANCE.items():
    _REFL_LUT[_k] = _v


@dataclass(frozen=True)
class ScanPoints:
    """One sweep: points in the sensor frame and where they sit in the range image."""

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    labels: np.ndarray  # (N,) uint32
    row: np.ndarray  # (N,) beam index
    col: np.ndarray  # (N,) column index


def _spans(
    center_l: np.ndarray, radius: np.ndarray, elev: np.ndarray, ncol: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Range-image rectangles (row0, nrows, col0, ncols) that cover each bounding sphere."""
    d = np.linalg.norm(center_l, axis=1)
    inside = d <= radius * 1.02 + 0.05
    half = np.arcsin(np.clip(radius / np.maximum(d, 1e-6), 0.0, 1.0))
    az = np.arctan2(center_l[:, 1], center_l[:, 0])
    el = np.arcsin(np.clip(center_l[:, 2] / np.maximum(d, 1e-6), -1.0, 1.0))
    step = 2 * np.pi / ncol
    c0 = np.floor((az - half + np.pi) / step).astype(np.int64)
    c1 = np.floor((az + half + np.pi) / step).astype(np.int64)
    nc = np.minimum(c1 - c0 + 1, ncol)
    r0 = np.searchsorted(elev, el - half, side="left")
    r1 = np.searchsorted(elev, el + half, side="right")
    c0[inside], nc[inside] = 0, ncol
    r0[inside], r1[inside] = 0, elev.shape[0]
    return r0, r1 - r0, c0, nc


def _pairs(r0, nr, c0, nc, ncol: int, nbeam: int, col_ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (primitive, ray) pairs of the rectangles; ray index = column * beams + row."""
    n = nr * nc
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prim = np.repeat(np.arange(n.shape[0]), n)
    start = np.cumsum(n) - n
    local = np.arange(total) - start[prim]
    ncp = nc[prim]
    row = r0[prim] + local // ncp
    col = (c0[prim] + local % ncp) % ncol
    keep = col_ok[col]
    return prim[keep], (col * nbeam + row)[keep]


def _hit_boxes(b: Boxes, o: np.ndarray, dirs: np.ndarray, prim: np.ndarray, ray: np.ndarray):
    cy, sy = np.cos(b.yaw), np.sin(b.yaw)
    rel = o[None, :] - b.center
    ox = cy * rel[:, 0] + sy * rel[:, 1]
    oy = -sy * rel[:, 0] + cy * rel[:, 1]
    oz = rel[:, 2]
    d = dirs[ray]
    c, s = cy[prim], sy[prim]
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    dz = d[:, 2]
    h = b.half[prim]
    tn = np.full(ray.shape[0], -np.inf)
    tf = np.full(ray.shape[0], np.inf)
    axis_n = np.zeros(ray.shape[0], np.int8)
    for k, (oo, dd) in enumerate(((ox[prim], dx), (oy[prim], dy), (oz[prim], dz))):
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(dd) < 1e-12, 1e-12, dd)
        t1 = (-h[:, k] - oo) * inv
        t2 = (h[:, k] - oo) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        better = lo > tn
        axis_n[better] = k
        tn = np.maximum(tn, lo)
        tf = np.minimum(tf, hi)
    hit = (tn <= tf) & (tn > 0)
    dd = np.stack([dx, dy, dz], axis=1)
    cosi = np.abs(dd[np.arange(ray.shape[0]), axis_n])
    return hit, tn, cosi


def _hit_quadric(oc: np.ndarray, d: np.ndarray, r2: float | np.ndarray = 1.0):
    """Nearest positive root of |oc + t d|^2 = r2 (vectors in a scaled frame)."""
    a = np.einsum("ij,ij->i", d, d)
    bq = 2 * np.einsum("ij,ij->i", oc, d)
    cq = np.einsum("ij,ij->i", oc, oc) - r2
    disc = bq * bq - 4 * a * cq
    ok = disc >= 0
    t = (-bq - np.sqrt(np.where(ok, disc, 0.0))) / (2 * a)
    return ok & (t > 0), t


class Lidar:
    """Casts one sweep at a pose; stateless apart from the precomputed ray directions."""

    def __init__(self, cfg: LidarConfig) -> None:
        self.cfg = cfg
        self.elev = cfg.elevations()
        az = cfg.azimuths()
        ce = np.cos(self.elev)
        # ray index = column * beams + row (column-major, as a spinning sensor fires)
        self.dirs = np.stack(
            [
                (np.cos(az)[:, None] * ce[None, :]).ravel(),
                (np.sin(az)[:, None] * ce[None, :]).ravel(),
                np.broadcast_to(np.sin(self.elev)[None, :], (cfg.columns, cfg.beams)).ravel(),
            ],
            axis=1,
        )
        back = np.abs(np.angle(np.exp(1j * (az - np.pi))))
        self.col_ok = back > np.deg2rad(cfg.occlusion_deg) / 2

    def cast(
        self,
        scene: Scene,
        T_map_lidar: np.ndarray,
        drive_frac: float,
        rng: np.random.Generator,
        extra_boxes: Boxes | None = None,
    ) -> ScanPoints:
        """Cast every ray from pose `T_map_lidar`; `drive_frac` (0..1) selects parked vehicles present."""
        cfg = self.cfg
        R = T_map_lidar[:3, :3]
        o = T_map_lidar[:3, 3]
        nray = self.dirs.shape[0]
        dirs_map = self.dirs @ R.T
        reach = cfg.max_range_m
        best_t = np.full(nray, np.inf)
        best_label = np.zeros(nray, np.uint32)
        best_cos = np.ones(nray)

        def consider(ray, t, label, cosi) -> None:
            np.minimum.at(best_t, ray, t)
            win = t <= best_t[ray]
            best_label[ray[win]] = label[win]
            best_cos[ray[win]] = cosi[win]

        # Boxes (static and parked, plus moving vehicles of this instant).
        b = scene.boxes
        boxes = b if extra_boxes is None else Boxes.concat([b, extra_boxes])
        near = (
            (np.hypot(boxes.center[:, 0] - o[0], boxes.center[:, 1] - o[1]) < reach + boxes.radius)
            & (boxes.present[:, 0] <= drive_frac)
            & (drive_frac < boxes.present[:, 1])
        )
        bx = boxes.select(near)
        if len(bx):
            spans = _spans((bx.center - o) @ R, bx.radius, self.elev, cfg.columns)
            prim, ray = _pairs(*spans, cfg.columns, cfg.beams, self.col_ok)
            hit, t, cosi = _hit_boxes(bx, o, dirs_map, prim, ray)
            consider(ray[hit], t[hit], bx.label[prim[hit]], cosi[hit])

        cy = scene.cylinders
        if len(cy):
            near = np.hypot(cy.xy[:, 0] - o[0], cy.xy[:, 1] - o[1]) < reach + cy.r
            idx = np.flatnonzero(near)
            if idx.size:
                xy, z, r = cy.xy[idx], cy.z[idx], cy.r[idx]
                half_h = (z[:, 1] - z[:, 0]) / 2
                centre = np.column_stack([xy, (z[:, 0] + z[:, 1]) / 2])
                spans = _spans((centre - o) @ R, np.hypot(r, half_h), self.elev, cfg.columns)
                prim, ray = _pairs(*spans, cfg.columns, cfg.beams, self.col_ok)
                d = dirs_map[ray]
                oc = np.column_stack([o[0] - xy[prim, 0], o[1] - xy[prim, 1]])
                ok, t = _hit_quadric(oc, d[:, :2], r[prim] ** 2)
                zz = o[2] + t * d[:, 2]
                ok &= (zz >= z[prim, 0]) & (zz <= z[prim, 1])
                cosi = np.full(int(ok.sum()), 0.8)
                consider(ray[ok], t[ok], cy.label[idx[prim[ok]]], cosi)

        el = scene.ellipsoids
        if len(el):
            rmax = el.radii.max(axis=1)
            near = np.hypot(el.center[:, 0] - o[0], el.center[:, 1] - o[1]) < reach + rmax
            idx = np.flatnonzero(near)
            if idx.size:
                c, rad = el.center[idx], el.radii[idx]
                spans = _spans((c - o) @ R, rmax[idx], self.elev, cfg.columns)
                prim, ray = _pairs(*spans, cfg.columns, cfg.beams, self.col_ok)
                inv_r = 1.0 / rad[prim]
                ok, t = _hit_quadric((o[None, :] - c[prim]) * inv_r, dirs_map[ray] * inv_r)
                # foliage is porous: some rays pass through the outer shell
                ok &= rng.random(ok.shape[0]) > 0.15
                cosi = rng.uniform(0.3, 1.0, int(ok.sum()))
                consider(ray[ok], t[ok], el.label[idx[prim[ok]]], cosi)

        # Ground plane z = 0 with a class raster; raised cells only shift the point up.
        dz = dirs_map[:, 2]
        down = dz < -1e-6
        tg = np.where(down, -o[2] / np.where(down, dz, -1.0), np.inf)
        ground = tg < best_t
        best_t = np.where(ground, tg, best_t)
        valid = self.col_ok[np.arange(nray) // cfg.beams] & (best_t <= reach) & (best_t >= cfg.min_range_m)
        valid &= rng.random(nray) >= cfg.dropout
        rays = np.flatnonzero(valid)
        # ring by ring (row-major), as organised clouds are laid out; compresses better too
        rays = rays[np.lexsort((rays // cfg.beams, rays % cfg.beams))]
        t = best_t[rays]
        d_map = dirs_map[rays]
        p_map = o[None, :] + t[:, None] * d_map
        g = ground[rays]
        gcls, gz = scene.ground.lookup(p_map[g, :2])
        p_map[g, 2] += gz
        labels = best_label[rays]
        labels[g] = gcls.astype(np.uint32)
        cosi = best_cos[rays]
        cosi[g] = np.abs(d_map[g, 2])
        # range noise along the ray
        p_map += d_map * rng.normal(0.0, cfg.range_noise_m, rays.shape[0])[:, None]
        xyz = (p_map - o) @ R
        if cfg.quantize_m > 0:
            xyz = np.round(xyz / cfg.quantize_m) * cfg.quantize_m
        refl = _REFL_LUT[labels & 0xFFFF]
        inten = refl * (0.35 + 0.65 * cosi) * np.exp(-t / 200.0) + rng.normal(0.0, 0.03, rays.shape[0])
        inten = (
            np.minimum(np.floor(np.clip(inten, 0.0, 1.0) * 256.0), 255.0) / 256.0
        )  # 8-bit, exact in float32
        return ScanPoints(
            xyz=xyz.astype(np.float32),
            intensity=inten.astype(np.float32),
            labels=labels,
            row=(rays % cfg.beams).astype(np.int32),
            col=(rays // cfg.beams).astype(np.int32),
        )
