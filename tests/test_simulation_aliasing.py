"""Look-alike streets: the share of repeated blocks (`simulate --aliasing`), the block library."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from sgpr_logs.errors import ConfigError
from sgpr_logs.simulation import scene as sc
from sgpr_logs.simulation.block_library import LIBRARY, design_library
from sgpr_logs.simulation.town import TownConfig, build_town


def small(share: float) -> TownConfig:
    return TownConfig(streets_x=5, streets_y=5, repeated_block_share=share)


def test_no_repeats_at_zero():
    for seed in range(3):
        t = build_town(seed, small(0.0))
        assert t.repeated_share == 0.0
        assert (t.block_designs == -1).all()
        assert np.unique(t.block_templates).size == t.block_templates.size


def test_half_repeats_at_half_from_the_town_and_the_library():
    towns = [build_town(seed, small(0.5)) for seed in range(8)]
    shares = [t.repeated_share for t in towns]
    assert 0.38 <= float(np.mean(shares)) <= 0.6, shares
    lib = np.mean([(t.block_designs >= 0).mean() for t in towns])
    assert 0.15 <= lib <= 0.35  # about half of the repeats are library designs
    assert np.mean([build_town(seed, small(0.25)).repeated_share for seed in range(8)]) < np.mean(shares)


def test_default_share_takes_no_library_design():
    for seed in range(3):
        assert (build_town(seed, small(0.25)).block_designs == -1).all()


def test_library_is_fixed_and_designs_recur_across_towns():
    assert design_library() == LIBRARY and len(LIBRARY) >= 4
    a, b = build_town(0, small(1.0)), build_town(1, small(1.0))
    common = set(a.block_designs.ravel().tolist()) & set(b.block_designs.ravel().tolist()) - {-1}
    residential = [d for d in common if LIBRARY[d].style == 0]
    assert residential, "seeds 0 and 1 share no residential design"
    d = residential[0]

    def south_side_houses(t) -> list[np.ndarray]:
        """Along-street centres of the first three houses on the south side of each block with d."""
        out = []
        for i, j in np.argwhere(t.block_designs == d):
            x0 = t.xs[i] + t.streets_x[i].outer
            y0 = t.ys[j] + t.streets_y[j].outer
            length = t.xs[i + 1] - t.streets_x[i + 1].outer - x0
            bx = t.scene.boxes
            rel = bx.center[(bx.label & 0xFFFF) == sc.BUILDING, :2] - [x0, y0]
            near = (rel[:, 1] > 0) & (rel[:, 1] < 20) & (rel[:, 0] > 0) & (rel[:, 0] < length)
            out.append(np.sort(rel[near, 0])[:3])
        return out

    houses = south_side_houses(a) + south_side_houses(b)
    assert len(houses) >= 2 and houses[0].size == 3
    for h in houses[1:]:  # blocks of other sizes in two towns: the same footprints from the corner
        np.testing.assert_allclose(h, houses[0], atol=1e-6)


def test_default_town_is_unchanged():
    """Figures of the default town of seed 5 (5 x 5 streets) from the code before the library."""
    t = build_town(5, TownConfig(streets_x=5, streets_y=5))
    h = hashlib.sha256(
        t.block_templates.astype(np.int64).tobytes() + t.block_styles.astype(np.int64).tobytes()
    )
    assert h.hexdigest()[:16] == "4a67ade50527feea"
    s = t.scene
    assert (len(s.boxes), len(s.cylinders), len(s.ellipsoids)) == (1414, 841, 1001)
    np.testing.assert_allclose(s.boxes.center.sum(axis=0), [299437.227, 294324.989, 2082.068], atol=0.01)
    np.testing.assert_allclose(s.cylinders.xy.sum(), 353463.807, atol=0.01)
    np.testing.assert_allclose(s.ellipsoids.center.sum(), 402191.22, atol=0.01)
    counts = np.bincount(s.ground.classes.ravel(), minlength=73)
    np.testing.assert_allclose(
        counts[[40, 44, 48, 49, 72]], [648091, 1037723, 661508, 28933, 3465058], rtol=1e-4
    )


def test_default_block_layouts_are_unchanged():
    """Styles and layout seeds of the default towns of seeds 0-5 (5 x 5 streets), before the library."""
    h = hashlib.sha256()
    for seed in range(6):
        t = build_town(seed, TownConfig(streets_x=5, streets_y=5))
        h.update(t.block_templates.astype(np.int64).tobytes() + t.block_styles.astype(np.int64).tobytes())
    assert h.hexdigest()[:16] == "e633923aea212b5b"


@pytest.mark.parametrize("share", [-0.1, 1.5, float("nan")])
def test_share_outside_0_1_is_a_config_error(share):
    with pytest.raises(ConfigError, match=r"0\.\.1") as exc:
        TownConfig(repeated_block_share=share)
    assert exc.value.option == "--aliasing"
