"""Segmenter-like label corruption: what a network such as RangeNet++ gets wrong.

Two kinds of error, half each: boundary bleeding (a point takes the label of a range-image
neighbour across an object edge, as a projection-based segmenter smears edges) and class
confusions in patches (a whole stretch of points read as a plausible other class: car <-> truck,
vegetation <-> terrain, sidewalk <-> road, building <-> fence, trunk <-> pole, ...). Small classes
are hit harder than large ones, as in real segmenters. `rate` is the share of points changed."""

from __future__ import annotations

import numpy as np

from sgpr_logs.simulation import scene as sc

# class -> classes it is confused with (raw SemanticKITTI ids)
CONFUSIONS: dict[int, tuple[int, ...]] = {
    sc.CAR: (sc.TRUCK, sc.OTHER_VEHICLE, sc.BUILDING),
    sc.MOVING_CAR: (sc.CAR, sc.TRUCK),
    sc.MOVING_TRUCK: (sc.TRUCK, sc.MOVING_CAR),
    sc.MOVING_OTHER_VEHICLE: (sc.OTHER_VEHICLE, sc.MOVING_CAR),
    sc.TRUCK: (sc.CAR, sc.OTHER_VEHICLE, sc.BUILDING),
    sc.OTHER_VEHICLE: (sc.CAR, sc.TRUCK),
    sc.ROAD: (sc.PARKING, sc.SIDEWALK),
    sc.PARKING: (sc.ROAD, sc.SIDEWALK, sc.OTHER_GROUND),
    sc.SIDEWALK: (sc.ROAD, sc.TERRAIN, sc.PARKING, sc.OTHER_GROUND),
    sc.OTHER_GROUND: (sc.SIDEWALK, sc.TERRAIN, sc.ROAD),
    sc.BUILDING: (sc.FENCE, sc.VEGETATION, sc.OTHER_STRUCTURE),
    sc.FENCE: (sc.BUILDING, sc.VEGETATION),
    sc.VEGETATION: (sc.TERRAIN, sc.TRUNK, sc.BUILDING, sc.FENCE),
    sc.TRUNK: (sc.VEGETATION, sc.POLE),
    sc.TERRAIN: (sc.VEGETATION, sc.SIDEWALK),
    sc.POLE: (sc.TRUNK, sc.TRAFFIC_SIGN, sc.BUILDING),
    sc.TRAFFIC_SIGN: (sc.POLE, sc.BUILDING),
    sc.PERSON: (sc.POLE, sc.TRUNK),
    sc.OTHER_OBJECT: (sc.POLE, sc.BUILDING, sc.VEGETATION),
}


def _confusion_table() -> tuple[np.ndarray, np.ndarray]:
    width = max(len(v) for v in CONFUSIONS.values())
    table = np.zeros((65536, width), np.uint32)
    count = np.zeros(65536, np.int64)
    for k, v in CONFUSIONS.items():
        table[k, : len(v)] = v
        count[k] = len(v)
    return table, count


_TABLE, _COUNT = _confusion_table()


def corrupt_labels(
    labels: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    beams: int,
    columns: int,
    rate: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """A copy of `labels` with round(rate * N) of them changed (bleeding, then patch confusions)."""
    if not 0.0 <= rate <= 1.0:
        from sgpr_logs.errors import ConfigError

        raise ConfigError(f"label noise {rate} is not a share in 0..1", option="--label-noise")
    out = labels.copy()
    n = labels.shape[0]
    target = round(rate * n)
    if target == 0 or n == 0:
        return out
    cls = labels & 0xFFFF
    image = np.full((beams, columns), -1, np.int64)
    image[row, col] = np.arange(n)
    changed = np.zeros(n, bool)

    # 1. Boundary bleeding: take a neighbour's label within 2 columns or 1 beam.
    offsets = [(0, 1), (0, -1), (0, 2), (0, -2), (1, 0), (-1, 0)]
    neighbour = np.full(n, -1, np.int64)
    order = rng.permutation(len(offsets))
    for k in order:
        dr, dc = offsets[k]
        rr = np.clip(row + dr, 0, beams - 1)
        nb = image[rr, (col + dc) % columns]
        ok = (nb >= 0) & (neighbour < 0)
        ok[ok] &= cls[nb[ok]] != cls[ok]
        neighbour[ok] = nb[ok]
    edge = np.flatnonzero(neighbour >= 0)
    k_bleed = min(edge.size, target // 2)
    pick = rng.choice(edge, size=k_bleed, replace=False) if k_bleed else np.zeros(0, np.int64)
    out[pick] = labels[neighbour[pick]]
    changed[pick] = True

    # 2. Patch confusions: seeds weighted towards small classes, grown to range-image patches.
    remaining = target - k_bleed
    if remaining > 0:
        counts = np.bincount(cls, minlength=65536).astype(np.float64)
        weight = np.where(_COUNT[cls] > 0, 1.0 / np.sqrt(counts[cls]), 0.0)
        weight[changed] = 0.0
        if weight.sum() > 0:
            cand = np.zeros(n, bool)
            new_label = np.zeros(n, np.uint32)
            n_seeds = max(1, remaining // 12)
            seeds = rng.choice(
                n, size=min(n_seeds, int((weight > 0).sum())), replace=False, p=weight / weight.sum()
            )
            for dr in (-1, 0, 1):
                for dc in range(-3, 4):
                    nb = image[np.clip(row[seeds] + dr, 0, beams - 1), (col[seeds] + dc) % columns]
                    ok = nb >= 0
                    s_ok, nb = seeds[ok], nb[ok]
                    same = cls[nb] == cls[s_ok]
                    s_ok, nb = s_ok[same], nb[same]
                    to = _TABLE[cls[s_ok], (s_ok * 7919) % np.maximum(_COUNT[cls[s_ok]], 1)]
                    cand[nb] = True
                    new_label[nb] = to
            cand &= ~changed
            pool = np.flatnonzero(cand)
            if pool.size < remaining:  # patches too few: confuse single points too
                extra = np.flatnonzero(~changed & ~cand & (_COUNT[cls] > 0))
                extra = rng.choice(extra, size=min(extra.size, remaining - pool.size), replace=False)
                new_label[extra] = _TABLE[
                    cls[extra], rng.integers(0, 1 << 30, extra.size) % _COUNT[cls[extra]]
                ]
                pool = np.concatenate([pool, extra])
            take = rng.choice(pool, size=min(pool.size, remaining), replace=False)
            out[take] = new_label[take]  # confused points lose their instance id
    return out
