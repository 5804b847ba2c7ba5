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

from sgpr_logs.errors import ConfigError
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

    def __post_init__(self) -> None:
        if not self.range_noise_m >= 0:
            raise ConfigError(f"range noise {self.range_noise_m} m is negative", option="--range-noise")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout {self.dropout} is not a share in [0, 1)", option="--dropout")
        if not 0 <= self.occlusion_deg < 360:
            raise ConfigError(
                f"occlusion {self.occlusion_deg} deg is not in [0, 360)", option="--occlusion-deg"
            )
        if not self.quantize_m >= 0:
            raise ConfigError(f"quantize step {self.quantize_m} m is negative", option="--quantize")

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
    o: np.ndarray,
    R: np.ndarray,
    cxy: np.ndarray,
    rxy: np.ndarray,
    z0: np.ndarray,
    z1: np.ndarray,
    elev: np.ndarray,
    ncol: int,
    corners: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Range-image rectangles (row0, nrows, col0, ncols) covering each primitive: its footprint
    (a circle of radius `rxy`, or box `corners` (P, 4, 2)) between heights z0 and z1 (map frame).

    Azimuths come from the footprint, elevations from the height range at the nearest and
    farthest footprint distance; both are padded by the sensor's tilt from vertical."""
    yaw = np.arctan2(R[1, 0], R[0, 0])
    tilt = float(np.arccos(np.clip(R[2, 2], -1.0, 1.0))) + 1e-3
    step = 2 * np.pi / ncol
    dx, dy = cxy[:, 0] - o[0], cxy[:, 1] - o[1]
    d = np.hypot(dx, dy)
    az_c = np.arctan2(dy, dx)
    if corners is None:
        half = np.arcsin(np.clip(rxy / np.maximum(d, 1e-6), 0.0, 1.0))
        lo, hi = -half, half
    else:
        ang = np.arctan2(corners[..., 1] - o[1], corners[..., 0] - o[0]) - az_c[:, None]
        ang = (ang + np.pi) % (2 * np.pi) - np.pi
        lo, hi = ang.min(axis=1), ang.max(axis=1)
    inside = d <= rxy + 0.3
    pad = tilt + step
    c0 = np.floor((az_c + lo - yaw - pad + np.pi) / step).astype(np.int64)
    c1 = np.floor((az_c + hi - yaw + pad + np.pi) / step).astype(np.int64)
    nc = np.minimum(c1 - c0 + 1, ncol)
    dmin = np.maximum(d - rxy, 0.05)
    dmax = d + rxy
    h0, h1 = z0 - o[2], z1 - o[2]
    el_hi = np.arctan2(h1, np.where(h1 > 0, dmin, dmax)) + tilt
    el_lo = np.arctan2(h0, np.where(h0 < 0, dmin, dmax)) - tilt
    r0 = np.searchsorted(elev, el_lo, side="left")
    r1 = np.searchsorted(elev, el_hi, side="right")
    c0[inside], nc[inside] = 0, ncol
    return r0, r1 - r0, c0, nc


def _times(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v @ M for (N, 3) rows and a 3x3 matrix, written out: numpy's matmul hands this shape to
    BLAS, which is many times slower here (thread start-up) than three fused multiply-adds."""
    out = np.empty_like(v)
    for j in range(3):
        out[:, j] = v[:, 0] * M[0, j] + v[:, 1] * M[1, j] + v[:, 2] * M[2, j]
    return out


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
        self.row_major = np.arange(cfg.columns * cfg.beams).reshape(cfg.columns, cfg.beams).T.ravel()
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
        nray = int(self.dirs.shape[0])  # an int, so rng.random(nray) types as an array
        dirs_map = _times(self.dirs, R.T)
        reach = cfg.max_range_m
        best_t = np.full(nray, np.inf)
        best_label = np.zeros(nray, np.uint32)
        best_cos = np.ones(nray)
        foliage = rng.random(nray)
        foliage_cos = rng.random(nray)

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
            cy_, sy_ = np.cos(bx.yaw), np.sin(bx.yaw)
            ex = np.array([1.0, 1.0, -1.0, -1.0])[None, :] * bx.half[:, :1]
            ey = np.array([1.0, -1.0, 1.0, -1.0])[None, :] * bx.half[:, 1:2]
            corners = np.stack(
                [
                    bx.center[:, :1] + cy_[:, None] * ex - sy_[:, None] * ey,
                    bx.center[:, 1:2] + sy_[:, None] * ex + cy_[:, None] * ey,
                ],
                axis=-1,
            )
            spans = _spans(
                o,
                R,
                bx.center[:, :2],
                np.hypot(bx.half[:, 0], bx.half[:, 1]),
                bx.center[:, 2] - bx.half[:, 2],
                bx.center[:, 2] + bx.half[:, 2],
                self.elev,
                cfg.columns,
                corners,
            )
            prim, ray = _pairs(*spans, cfg.columns, cfg.beams, self.col_ok)
            hit, t, cosi = _hit_boxes(bx, o, dirs_map, prim, ray)
            consider(ray[hit], t[hit], bx.label[prim[hit]], cosi[hit])

        cy = scene.cylinders
        if len(cy):
            near = np.hypot(cy.xy[:, 0] - o[0], cy.xy[:, 1] - o[1]) < reach + cy.r
            idx = np.flatnonzero(near)
            if idx.size:
                xy, z, r = cy.xy[idx], cy.z[idx], cy.r[idx]
                spans = _spans(o, R, xy, r, z[:, 0], z[:, 1], self.elev, cfg.columns)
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
                rxy = rad[:, :2].max(axis=1)
                spans = _spans(
                    o, R, c[:, :2], rxy, c[:, 2] - rad[:, 2], c[:, 2] + rad[:, 2], self.elev, cfg.columns
                )
                prim, ray = _pairs(*spans, cfg.columns, cfg.beams, self.col_ok)
                inv_r = 1.0 / rad[prim]
                ok, t = _hit_quadric((o[None, :] - c[prim]) * inv_r, dirs_map[ray] * inv_r)
                # foliage is porous: some rays pass through a canopy (per ray and canopy, drawn
                # per ray so the draw does not depend on how many pairs the culling kept)
                ok &= (foliage[ray] + 0.618034 * idx[prim]) % 1.0 > 0.15
                cosi = 0.3 + 0.7 * foliage_cos[ray[ok]]
                consider(ray[ok], t[ok], el.label[idx[prim[ok]]], cosi)

        # Ground plane z = 0 with a class raster; raised cells only shift the point up.
        dz = dirs_map[:, 2]
        down = dz < -1e-6
        tg = np.where(down, -o[2] / np.where(down, dz, -1.0), np.inf)
        ground = tg < best_t
        best_t = np.where(ground, tg, best_t)
        valid = self.col_ok[np.arange(nray) // cfg.beams] & (best_t <= reach) & (best_t >= cfg.min_range_m)
        valid &= rng.random(nray) >= cfg.dropout
        # ring by ring (row-major), as organised clouds are laid out; compresses better too
        rays = self.row_major[valid[self.row_major]]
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
        xyz = _times(p_map - o, R)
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
