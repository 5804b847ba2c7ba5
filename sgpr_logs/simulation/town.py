"""A procedural town: a grid of streets with varied cross-sections and blocks of several styles
(residential, commercial, park, industrial), filled with the static objects of every SG-PR node
class. Layout numbers follow ordinary streets: 6-7 m carriageways, 2.2 m parking lanes, 2-3.5 m
sidewalks, cars 4-5 m long every 5-7 m, street trees every 8-16 m, light poles every 25-45 m.

Some blocks repeat another block's layout, so similar-looking places exist (hard negatives): up
to a quarter of the blocks copy the layout seed of another block of the same town (the towns the
shipped model was trained on), and repeats beyond that share are designs of a small fixed library
(`block_library.py`) that recur within and across towns with the same footprints and furniture."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.block_library import LIBRARY
from sgpr_logs.simulation.scene import Scene
from sgpr_logs.simulation.town_blocks import (
    Side,
    block_sides,
    commercial_side,
    furnish_street_side,
    industrial_side,
    park_block,
    residential_side,
)
from sgpr_logs.simulation.town_objects import Builder, Painter

BLOCK_STYLES = ("residential", "commercial", "park", "industrial")
MIN_BLOCK_M = 20.0
MAX_BLOCK_M = 300.0  # 7 x 6 streets of 300 m blocks: a 2 x 1.7 km town, about 55 M raster cells
MAX_RASTER_CELLS = 80e6
# Repeats up to this share of the blocks copy a block of the same town (as every town did before
# the library existed, so default towns are unchanged); beyond it they take a library design.
TOWN_COPY_SHARE = 0.25


@dataclass(frozen=True)
class TownConfig:
    """Size and character of the town. Streets are numbered 0..n-1; the route uses inner ones."""

    streets_x: int = 7  # north-south streets
    streets_y: int = 6  # east-west streets
    block_min_m: float = 70.0
    block_max_m: float = 125.0
    style_weights: tuple[float, float, float, float] = (0.5, 0.25, 0.1, 0.15)
    repeated_block_share: float = 0.25  # blocks that repeat a layout (`simulate --aliasing`)
    parked_occupancy: tuple[float, float] = (0.5, 0.9)
    change_share: float = 0.3  # parked vehicles that appear, vanish or move during the drive
    raster_resolution_m: float = 0.25
    margin_m: float = 90.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.repeated_block_share <= 1.0:
            raise ConfigError(
                f"repeated block share {self.repeated_block_share:g} is not a share in 0..1",
                option="--aliasing",
            )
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
    block_designs: np.ndarray  # (nx-1, ny-1) index into block_library.LIBRARY, -1: none

    @property
    def repeated_share(self) -> float:
        """Share of blocks that repeat a layout: library designs, and town blocks beyond the first
        with their layout seed."""
        lib = self.block_designs >= 0
        own = self.block_templates[~lib]
        return float((lib.sum() + own.size - np.unique(own).size) / self.block_designs.size)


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
    painter = Painter(lo, hi, cfg.raster_resolution_m)
    b = Builder()

    nbx, nby = cfg.streets_x - 1, cfg.streets_y - 1
    styles = rng.choice(
        len(BLOCK_STYLES), size=(nbx, nby), p=np.array(cfg.style_weights) / sum(cfg.style_weights)
    )
    templates = rng.integers(0, 2**31, size=(nbx, nby))
    designs = np.full((nbx, nby), -1)
    lib_rng = np.random.default_rng([seed, 102])  # its own stream: default towns stay as they were
    flat = [(i, j) for i in range(nbx) for j in range(nby)]
    copied_from: dict[tuple[int, int], tuple[int, int]] = {}
    for i, j in flat:
        u = rng.random()
        if u < min(cfg.repeated_block_share, TOWN_COPY_SHARE):
            oi, oj = flat[rng.integers(len(flat))]
            styles[i, j], templates[i, j], designs[i, j] = styles[oi, oj], templates[oi, oj], designs[oi, oj]
            copied_from[i, j] = (oi, oj)
        elif u < cfg.repeated_block_share:
            designs[i, j] = lib_rng.integers(len(LIBRARY))
            styles[i, j] = LIBRARY[designs[i, j]].style
            templates[i, j] = LIBRARY[designs[i, j]].layout_seed
    for (i, j), src in copied_from.items():  # a copy of a block that later took a design builds it
        if designs[src] >= 0:
            designs[i, j], styles[i, j], templates[i, j] = designs[src], styles[src], templates[src]

    # Outside the street grid: open land with scattered trees.
    for _ in range(int((hi - lo).prod() / 2500)):
        q = rng.uniform(lo, hi)
        inside = (xs[0] - 10 < q[0] < xs[-1] + 10) and (ys[0] - 10 < q[1] < ys[-1] + 10)
        if not inside:
            b.tree(rng, float(q[0]), float(q[1]))

    for i, j in flat:
        brng = np.random.default_rng([int(templates[i, j]), 7])
        design = LIBRARY[designs[i, j]] if designs[i, j] >= 0 else None
        # A library design lays out each side from its own stream, so a block of another size keeps
        # the same footprints from each corner; town copies draw all sides from one stream.
        side_rngs = [np.random.default_rng([design.layout_seed, 7, k]) if design else brng for k in range(4)]
        x0, x1 = xs[i] + sx[i].outer, xs[i + 1] - sx[i + 1].outer
        y0, y1 = ys[j] + sy[j].outer, ys[j + 1] - sy[j + 1].outer
        sides = block_sides(x0, y0, x1, y1, sx[i], sx[i + 1], sy[j], sy[j + 1])
        style = BLOCK_STYLES[styles[i, j]]
        # block interiors: gardens, or paved courtyards and car parks
        paved = style == "industrial" or (style != "park" and brng.random() < 0.5)
        painter.rect(x0, y0, x1, y1, sc.PARKING if paved else sc.TERRAIN, 0.15)
        if style == "park":
            park_block(b, painter, brng, x0, y0, x1, y1, sides)
            drives: list[list[tuple]] = [[] for _ in sides]
        else:
            fill = {
                "residential": residential_side,
                "commercial": commercial_side,
                "industrial": industrial_side,
            }[style]
            drives = []
            for k, s in enumerate(sides):
                depth_max = ((x1 - x0) if k % 2 else (y1 - y0)) / 2 - 1.0
                if k % 2:  # east/west sides skip the corners taken by the south/north sides
                    cut = min(16.0, 0.3 * s.length)
                    s = Side(s.origin + s.along * cut, s.along, s.inward, s.length - 2 * cut, s.street)
                drives.append(fill(b, painter, side_rngs[k], s, depth_max) if s.length > 12 else [])
                sides[k] = s
            if style == "residential":  # back gardens
                for _ in range(brng.integers(1, 5)):
                    mx, my = min(15.0, (x1 - x0) / 2), min(15.0, (y1 - y0) / 2)
                    b.tree(brng, float(brng.uniform(x0 + mx, x1 - mx)), float(brng.uniform(y0 + my, y1 - my)))
        for k, s in enumerate(sides):
            if design is not None:  # the design's tree row and parking; the street's cross-section
                st = replace(s.street, tree_spacing=design.tree_spacing, occupancy=design.occupancy)
                s = Side(s.origin, s.along, s.inward, s.length, st)
            if s.length > 4.0:
                furnish_street_side(b, painter, side_rngs[k], s, cfg, drives[k])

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
    return Town(scene, xs, ys, sx, sy, styles, templates, designs)
