"""A small fixed library of block designs that recur in several places of one town and across
towns, as standard house types and chain-store rows do in real cities: the same building
footprints, fences, hedges, tree rows and parking-slot spacing wherever the design is built, so
look-alike streets differ only in movable objects (and the sensor's label noise)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LIBRARY_SEED = 0x5A11A5  # fixed: the designs are the same in every town and every run
# Styles of the designs, indices into town.BLOCK_STYLES (residential, commercial, industrial):
# parks are random tree stands and do not make recognisable look-alikes.
LIBRARY_STYLES = (0, 0, 0, 1, 1, 3)


@dataclass(frozen=True)
class BlockDesign:
    """One library design: the block style, the seed of its layout and the street furniture on
    its sides (tree spacing, 0 for none; share of parking slots taken)."""

    style: int
    layout_seed: int
    tree_spacing: float
    occupancy: float


def design_library() -> tuple[BlockDesign, ...]:
    """The library (the same designs on every call)."""
    rng = np.random.default_rng([LIBRARY_SEED, 505])
    return tuple(
        BlockDesign(
            style=style,
            layout_seed=int(rng.integers(0, 2**31)),
            tree_spacing=float(rng.uniform(8.0, 15.0)) if rng.random() < 0.7 else 0.0,
            occupancy=float(rng.uniform(0.5, 0.9)),
        )
        for style in LIBRARY_STYLES
    )


LIBRARY = design_library()
