"""Exact per-class Euclidean clustering, the step of `build_graph` that finds the nodes.

Clustering is exact Euclidean clustering (single linkage: two points of a class are joined when
they lie within the class tolerance, clusters are the connected components), the result PCL's
`EuclideanClusterExtraction` gives the authors, computed without a per-point search:

1. Every class is scaled by 1 / tolerance, so all classes share tolerance 1, and the classes' cells
   are moved apart so that they never touch. One pass then clusters all classes at once.
2. Points are hashed into cells of edge 1/sqrt(3): any two points of a cell lie within 1, so a cell
   is joined whole. Points within 1 of each other lie in cells at most 2 apart on each axis.
3. Candidate cell pairs are those within 2 cells on every axis (neighbour cell columns looked up
   by key, no tree). Pairs whose representative points lie within 1 are joined at once; that
   covers every pair whose point boxes lie wholly within 1 of each other.
4. Only the other pairs that still link different components and whose point boxes come within
   1 need points: of each such pair (a few percent), the points within 1 of the partner cell's box
   are compared with each other, all pairs in one vectorised batch. Components come from an
   array union-find (hooking onto the smallest root, then pointer jumping), not a sparse matrix.

No approximation is made: the result depends neither on the grid origin nor on the point order,
so rotating a scan rotates the centroids and changes nothing else. Vehicles are split by their
instance ids instead when the labels carry them (the authors keep instances of more than 20
points); points of such a class without an instance id (0) are clustered as above.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

_CELL = 1.0 / math.sqrt(3.0)  # cell edge in tolerance units: a cell's diagonal is exactly 1
_KEY_BOUND = 2.0**62  # packed int64 keys stay below this; larger extents take slower exact paths


def rows_of(xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(3, len(idx)) C-contiguous float64 rows of the points `idx` of the (N, >= 3) array `xyz`.

    The clustering works on rows: numpy reduces and gathers (np.take / np.compress) rows of a
    C-contiguous array many times faster than columns of an (N, 3) array. Gathering the points
    first and transposing only those is cheaper than transposing the whole scan.
    """
    return np.take(xyz, idx, axis=0)[:, :3].T.astype(np.float64, order="C")


def euclidean_clusters(points: np.ndarray, groups: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """Exact Euclidean clustering of each group (class) with its own tolerance; (N,) cluster ids.

    `tolerance[g]` is the distance (m) within which two points of group `g` are joined. Cluster ids
    run 0..M-1 and never mix groups. See the module docstring for the method. Arrays are handled
    as (3, N) rows, since numpy reduces contiguous rows much faster than (N, 3) columns.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return cluster_rows(np.ascontiguousarray(points.T), np.asarray(groups, np.int64), tolerance)


def cluster_rows(rows: np.ndarray, groups: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """`euclidean_clusters` of (3, N) float64 rows (each row contiguous)."""
    n = rows.shape[1]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    scaled = rows * np.take(1.0 / tolerance, groups)
    scaled -= scaled.min(axis=1)[:, None]
    cells = np.empty(scaled.shape, dtype=np.int64)
    np.multiply(scaled, 1.0 / _CELL, out=cells, casting="unsafe")  # >= 0: truncation is floor
    cells[0] += groups * (int(cells[0].max()) + 8)  # classes side by side, never within reach

    order, first = _sort_cells(cells)
    n_cells = len(first)
    first_point = np.take(order, first)
    rep = np.take(scaled, first_point, axis=1)  # a representative point of each cell

    # Cells whose representatives lie within 1 are joined at once. This covers every pair whose
    # boxes lie wholly within 1 of each other (then so do the representatives, rounding included).
    a, b = _cell_pairs(np.take(cells, first_point, axis=1))
    joined = sq_norm(np.take(rep, a, axis=1) - np.take(rep, b, axis=1)) <= 1.0
    label = _components(n_cells, np.compress(joined, a), np.compress(joined, b))
    # The other pairs matter only where they still link different components and their point
    # boxes come within 1; those few are decided point by point.
    ua, ub = np.compress(~joined, a), np.compress(~joined, b)
    open_pair = np.take(label, ua) != np.take(label, ub)
    ua, ub = np.compress(open_pair, ua), np.compress(open_pair, ub)
    counts = np.diff(np.append(first, n))
    if len(ua):
        # low and high corner of the points of each cell of these pairs (the others are not read)
        box = np.empty((6, n_cells))
        in_pair = np.zeros(n_cells, dtype=bool)
        in_pair[ua] = True
        in_pair[ub] = True
        used = np.flatnonzero(in_pair)
        size = np.take(counts, used)
        pts = np.take(scaled, np.take(order, _ranges(np.take(first, used), size)), axis=1)
        starts = np.cumsum(size) - size
        box[0:3, used] = np.minimum.reduceat(pts, starts, axis=1)
        box[3:6, used] = np.maximum.reduceat(pts, starts, axis=1)
        box_a, box_b = np.take(box, ua, axis=1), np.take(box, ub, axis=1)
        gap = np.maximum(box_a[0:3] - box_b[3:6], box_b[0:3] - box_a[3:6])
        np.maximum(gap, 0.0, out=gap)
        near = sq_norm(gap) <= 1.0
        ua, ub = np.compress(near, ua), np.compress(near, ub)
    if len(ua):
        linked = _pairs_within_one(ua, ub, first, counts, order, scaled, box)
        if linked.any():
            label = _components(n_cells, np.compress(linked, ua), np.compress(linked, ub), label)

    is_root = label == np.arange(n_cells)
    ids = np.cumsum(is_root) - 1  # components numbered by their smallest cell
    out = np.empty(n, dtype=np.int64)
    out[order] = np.repeat(np.take(ids, label), counts)
    return out


def _sort_cells(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order, first): points sorted by cell, and the sorted position where each cell starts."""
    dims = cells.max(axis=1) + 1
    volume = float(dims[0]) * float(dims[1]) * float(dims[2])
    if volume < _KEY_BOUND:
        key = cells[0] * dims[1]
        key += cells[1]
        key *= dims[2]
        key += cells[2]
        return sort_runs(key, volume)
    # points spread over kilometres at a small tolerance: sort the cell rows instead
    order = np.lexsort((cells[2], cells[1], cells[0]))
    sc = np.take(cells, order, axis=1)
    return order, _run_starts((sc[:, 1:] != sc[:, :-1]).any(axis=0))


def sort_runs(key: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """(order, first): a sort of the (N,) int64 keys in [0, bound), where each run of one key starts.

    Key and position are packed into one int64 where they fit: a plain (SIMD) sort of those is
    about twice as fast as an argsort. Equal keys may come in any order.
    """
    n = len(key)
    bits = max(n - 1, 1).bit_length()
    if bound * 2.0**bits < _KEY_BOUND:
        packed = key << bits
        packed |= np.arange(n)
        packed.sort()
        order = packed & ((1 << bits) - 1)
        packed >>= bits
    else:
        order = np.argsort(key)
        packed = np.take(key, order)
    return order, _run_starts(packed[1:] != packed[:-1])


def _run_starts(changed: np.ndarray) -> np.ndarray:
    """[0, i + 1 for each i where changed[i]]: where the runs of a sorted sequence start."""
    first = np.flatnonzero(changed)
    first += 1
    return np.concatenate([np.zeros(1, dtype=first.dtype), first])


# Neighbour columns (dx, dy) of a cell column, forward half: each unordered pair of columns once.
_FORWARD_COLUMNS = ((0, 1), (0, 2), *((dx, dy) for dx in (1, 2) for dy in range(-2, 3)))


def _cell_pairs(cell_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b), a < b: pairs of cells within 2 of each other on every axis.

    `cell_xyz` is (3, cells) integer, sorted by (x, y, z) and without repeats. Cells are grouped
    in columns (x, y): neighbour columns are looked up by key, and of each pair of neighbour
    columns the cell pairs within 2 in z are kept; in a column only the next two cells can be.
    """
    n = cell_xyz.shape[1]
    stride = int(cell_xyz[1].max()) + 3  # y + dy never wraps into another x
    if (float(cell_xyz[0].max()) + 3.0) * stride >= _KEY_BOUND:
        pairs = cKDTree(cell_xyz.T.astype(np.float64)).query_pairs(2.0, p=np.inf, output_type="ndarray")
        return np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    col = cell_xyz[0] * stride + cell_xyz[1]  # non-decreasing
    z = cell_xyz[2]
    same = col[1:] == col[:-1]
    starts = _run_starts(~same)
    sizes = np.diff(np.append(starts, n))
    keys = np.take(col, starts)
    wanted = (keys + np.array([dx * stride + dy for dx, dy in _FORWARD_COLUMNS])[:, None]).ravel()
    found = np.searchsorted(keys, wanted)
    np.minimum(found, len(keys) - 1, out=found)
    hit = np.take(keys, found) == wanted
    col_a = np.compress(hit, np.tile(np.arange(len(keys)), len(_FORWARD_COLUMNS)))
    col_b = np.compress(hit, found)
    # every cell of column col_a[k] with every cell of column col_b[k]
    size_a = np.take(sizes, col_a)
    a = _ranges(np.take(starts, col_a), size_a)
    pair = np.repeat(np.arange(len(col_a)), size_a)
    size_b = np.take(np.take(sizes, col_b), pair)
    b = _ranges(np.take(np.take(starts, col_b), pair), size_b)
    a = np.repeat(a, size_b)
    close = np.abs(np.take(z, a) - np.take(z, b)) <= 2
    first = np.arange(n - 1)
    next1 = same & (z[1:] - z[:-1] <= 2)
    next2 = same[1:] & same[:-1] & (z[2:] - z[:-2] <= 2)
    a1, a2 = np.compress(next1, first), np.compress(next2, first[: n - 2])
    a = np.concatenate([a1, a2, np.compress(close, a)])
    b = np.concatenate([a1 + 1, a2 + 2, np.compress(close, b)])
    return a, b


def _ranges(starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """starts[0] .. starts[0] + sizes[0] - 1, then the same for the next, all concatenated."""
    ends = np.cumsum(sizes)
    total = int(ends[-1]) if len(ends) else 0
    return np.arange(total) - np.repeat(ends - sizes - starts, sizes)


def sq_norm(v: np.ndarray) -> np.ndarray:
    return v[0] * v[0] + v[1] * v[1] + v[2] * v[2]


_CROSS_CHUNK = 1 << 20  # point pairs compared at once (bounds the memory of the exact check)


def _pairs_within_one(
    ua: np.ndarray,
    ub: np.ndarray,
    first: np.ndarray,
    counts: np.ndarray,
    order: np.ndarray,
    q: np.ndarray,
    box: np.ndarray,
) -> np.ndarray:
    """(m,) bool: cells `ua[k]` and `ub[k]` hold two points within 1 of each other.

    Cell `c` holds the points `order[first[c]:first[c] + counts[c]]` of the (3, N) rows `q`;
    `box` is (6, cells), the low and high corners of each cell's points.

    Only points within 1 of the other cell's box can be such a pair, so all pairs of those
    (usually few) points are compared, in chunks of about `_CROSS_CHUNK` distances. Pairs are
    numbered 0..m-1 on the A side and m..2m-1 on the B side, so one pass finds both sides' points.
    """
    m = len(ua)
    cells, others = np.concatenate([ua, ub]), np.concatenate([ub, ua])
    reps = np.take(counts, cells)
    pair = np.repeat(np.arange(2 * m), reps)
    idx = np.take(order, _ranges(np.take(first, cells), reps))
    p = np.take(q, idx, axis=1)
    other_box = np.take(box, np.take(others, pair), axis=1)
    d = np.maximum(other_box[0:3] - p, p - other_box[3:6])
    np.maximum(d, 0.0, out=d)
    keep = sq_norm(d) <= 1.0
    idx, pair = np.compress(keep, idx), np.compress(keep, pair)
    side_b = pair >= m
    ia, pa = np.compress(~side_b, idx), np.compress(~side_b, pair)
    ib = np.compress(side_b, idx)
    nb = np.bincount(np.compress(side_b, pair) - m, minlength=m)
    start_b = np.cumsum(nb) - nb
    linked = np.zeros(m, dtype=bool)
    # each A-side point is compared with every B-side point of its pair
    per_point = np.take(nb, pa)
    ends = np.cumsum(per_point)
    lo_point = 0
    while lo_point < len(ia):
        hi_point = int(
            np.searchsorted(ends, ends[lo_point] - per_point[lo_point] + _CROSS_CHUNK, side="right")
        )
        hi_point = max(hi_point, lo_point + 1)
        reps = per_point[lo_point:hi_point]
        a_local = np.repeat(np.arange(lo_point, hi_point), reps)
        within = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
        b_local = np.take(start_b, np.take(pa, a_local)) + within
        d = np.take(q, np.take(ia, a_local), axis=1) - np.take(q, np.take(ib, b_local), axis=1)
        hit = sq_norm(d) <= 1.0
        linked[np.take(pa, np.compress(hit, a_local))] = True
        lo_point = hi_point
    return linked


def _components(n: int, a: np.ndarray, b: np.ndarray, label: np.ndarray | None = None) -> np.ndarray:
    """(n,) the smallest node of each node's component, for edges (a, b) (starting from `label`).

    Union by hooking every root onto the smallest root it is linked to, then path halving until
    every node points at its root; a few rounds of a handful of array passes, no per-edge Python.
    """
    label = np.arange(n) if label is None else label.copy()
    while len(a):
        la, lb = np.take(label, a), np.take(label, b)
        hi = np.maximum(la, lb)
        np.minimum(la, lb, out=la)
        link = la != hi
        if not link.any():
            break
        np.minimum.at(label, np.compress(link, hi), np.compress(link, la))
        while True:
            up = np.take(label, label)
            if np.array_equal(up, label):
                break
            label = up
        a, b = np.compress(link, a), np.compress(link, b)
    return label
