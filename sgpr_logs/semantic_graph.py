"""Labelled scan -> semantic graph: per-class Euclidean clustering, one node per cluster.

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
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from sgpr_logs.config import GraphConfig
from sgpr_logs.config.constants import NUM_NODE_CLASSES
from sgpr_logs.errors import LabelError
from sgpr_logs.label_maps import LabelMap

_CELL = 1.0 / math.sqrt(3.0)  # cell edge in tolerance units: a cell's diagonal is exactly 1
_GROUND_SAMPLE = 4096  # ground points used for the plane (seeded subsample)
_KEY_BOUND = 2.0**62  # packed int64 keys stay below this; larger extents take slower exact paths


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SemanticGraph:
    """Nodes of one scan: class (0..11), centroid (m, sensor frame) and point count.

    `ground_height` is the z of the ground plane under the sensor (at x = y = 0) in the sensor
    frame, nan when unknown; `gravity_rotation` rotates sensor-frame vectors into a frame whose z
    axis is the ground normal (identity when unknown). `stamp_ns` and `pose` (4x4) are optional
    and used by the authors' JSON format; the pipeline keeps them beside the graph.
    """

    classes: np.ndarray  # (K,) int64
    centroids: np.ndarray  # (K, 3) float32
    point_counts: np.ndarray  # (K,) int64; 0 when unknown (graphs read from the authors' files)
    ground_height: float = float("nan")
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    stamp_ns: int | None = None
    pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        classes = np.asarray(self.classes).reshape(-1)
        if classes.size and (
            classes.dtype.kind not in "iu" or classes.min() < 0 or classes.max() >= NUM_NODE_CLASSES
        ):
            raise ValueError(f"node classes must be integers in 0..{NUM_NODE_CLASSES - 1}")
        centroids = np.asarray(self.centroids, dtype=np.float32).reshape(-1, 3)
        counts = np.asarray(self.point_counts).reshape(-1)
        if len(centroids) != len(classes) or len(counts) != len(classes):
            raise ValueError(
                f"{len(classes)} classes, {len(centroids)} centroids and {len(counts)} point counts differ"
            )
        if not np.isfinite(centroids).all():
            raise ValueError("node centroids must be finite")
        rotation = np.asarray(self.gravity_rotation, dtype=np.float64)
        if rotation.shape != (3, 3):
            raise ValueError(f"gravity_rotation must be 3x3, got {rotation.shape}")
        object.__setattr__(self, "classes", _frozen(classes.astype(np.int64)))
        object.__setattr__(self, "centroids", _frozen(centroids))
        object.__setattr__(self, "point_counts", _frozen(counts.astype(np.int64)))
        object.__setattr__(self, "ground_height", float(self.ground_height))
        object.__setattr__(self, "gravity_rotation", _frozen(rotation))
        if self.stamp_ns is not None:
            object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        if self.pose is not None:
            pose = np.asarray(self.pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"pose must be 4x4, got {pose.shape}")
            object.__setattr__(self, "pose", _frozen(pose))

    @property
    def num_nodes(self) -> int:
        return int(self.classes.shape[0])

    def __len__(self) -> int:
        return self.num_nodes

    def class_counts(self) -> np.ndarray:
        """(12,) number of nodes per class."""
        return np.bincount(self.classes, minlength=NUM_NODE_CLASSES)

    def aligned_centroids(self) -> np.ndarray:
        """(K, 3) float32 centroids in the gravity-aligned frame, z = height above the ground plane.

        Without a ground estimate the rotation is applied and z stays relative to the sensor.
        """
        aligned = self.centroids.astype(np.float64) @ self.gravity_rotation.T
        if np.isfinite(self.ground_height):
            aligned[:, 2] -= self.gravity_rotation[2, 2] * self.ground_height
        return aligned.astype(np.float32)

    def with_meta(self, *, stamp_ns: int | None = None, pose: np.ndarray | None = None) -> SemanticGraph:
        """A copy carrying a stamp and a pose (for the authors' file format)."""
        return replace(self, stamp_ns=stamp_ns, pose=pose)

    @staticmethod
    def empty() -> SemanticGraph:
        return SemanticGraph(np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.int64))


_DEFAULT_CONFIG = GraphConfig()
_DEFAULT_MAP: LabelMap | None = None


def _default_map() -> LabelMap:
    global _DEFAULT_MAP
    if _DEFAULT_MAP is None:
        _DEFAULT_MAP = LabelMap.semantickitti()
    return _DEFAULT_MAP


def build_graph(
    xyz: np.ndarray,
    labels: np.ndarray | None,
    config: GraphConfig | None = None,
    label_map: LabelMap | None = None,
) -> SemanticGraph:
    """The semantic graph of one labelled scan (points in the sensor frame, raw labels)."""
    config = _DEFAULT_CONFIG if config is None else config
    label_map = _default_map() if label_map is None else label_map
    if labels is None:
        raise LabelError("semantic graphs need per-point labels", option="--label-topic or --label-field")
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise LabelError(f"points must be an (N, 3) array, got shape {xyz.shape}")
    labels = np.asarray(labels).reshape(-1) if np.ndim(labels) else np.asarray(labels)
    if labels.ndim != 1 or len(labels) != len(xyz):
        raise LabelError(
            f"{labels.size} labels for {len(xyz)} points", option="--label-topic or --label-field"
        )
    if not xyz.flags.c_contiguous:  # e.g. the xyz columns of KITTI's (N, 4): np.take would copy it twice
        xyz = np.ascontiguousarray(xyz[:, :3])
    raw_class, instance = label_map.split(labels)
    node = np.take(label_map.node_table, raw_class)
    ground = np.take(label_map.ground_table, raw_class)
    if not np.isfinite(xyz[:, :3]).all():  # Scan rows are finite already; other arrays may not be
        finite = np.isfinite(xyz[:, :3]).all(axis=1)
        node = np.where(finite, node, -1)
        ground &= finite
    height, rotation = _ground_plane(xyz, ground, config)

    idx = np.flatnonzero(node >= 0)
    if idx.size == 0:
        return replace(SemanticGraph.empty(), ground_height=height, gravity_rotation=rotation)
    cls = np.take(node, idx).astype(np.int64)
    inst = np.take(instance, idx)

    # Classes split by instance: those listed whose points carry at least one instance id here.
    has_id = inst != 0
    split = np.zeros(NUM_NODE_CLASSES, dtype=bool)
    split[list(config.instance_classes)] = True
    split &= np.bincount(np.compress(has_id, cls), minlength=NUM_NODE_CLASSES) > 0
    by_instance = np.take(split, cls) & has_id
    # Points clustered by distance first, then those split by instance, each in scan order (so
    # every cluster's centroid sums its points in scan order).
    i_idx = np.flatnonzero(by_instance)
    n_e = len(idx) - len(i_idx)
    if len(i_idx):
        e_idx = np.flatnonzero(~by_instance)
        inst = np.take(inst, i_idx)
        perm = np.concatenate([e_idx, i_idx])
        idx, cls = np.take(idx, perm), np.take(cls, perm)
    rows = _rows(xyz, idx)

    cluster = np.empty(len(idx), dtype=np.int64)
    tol = np.asarray(config.tolerance_m, dtype=np.float64)
    n_euclid = 0
    if n_e:
        cluster[:n_e] = _euclidean_clusters(rows[:, :n_e], cls[:n_e], tol)
        n_euclid = int(cluster[:n_e].max()) + 1
    if len(i_idx):  # one cluster per (class, instance id), numbered in that order
        key = (cls[n_e:] << 32) | inst.astype(np.int64)
        order, first = _sort_runs(key, float(NUM_NODE_CLASSES) * 2.0**32)
        runs = np.diff(np.append(first, len(order)))
        cluster[n_e + order] = np.repeat(np.arange(n_euclid, n_euclid + len(first)), runs)

    n_clusters = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=n_clusters)
    cluster_class = np.zeros(n_clusters, dtype=np.int64)
    cluster_class[cluster] = cls
    from_instance = np.arange(n_clusters) >= n_euclid
    min_points = np.asarray(config.min_points, dtype=np.int64)[cluster_class]
    min_points[from_instance] = config.min_instance_points
    keep = counts >= min_points
    if config.max_points is not None:
        keep &= from_instance | (counts <= config.max_points)
    sums = np.stack([np.bincount(cluster, weights=row, minlength=n_clusters) for row in rows], axis=1)
    kept = np.flatnonzero(keep)
    centroids = sums[kept] / counts[kept, None]
    classes, counts = cluster_class[kept], counts[kept]
    order = node_order(classes, centroids, counts, config.max_nodes)
    return SemanticGraph(classes[order], centroids[order].astype(np.float32), counts[order], height, rotation)


def _rows(xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(3, len(idx)) C-contiguous float64 rows of the points `idx` of the (N, >= 3) array `xyz`.

    The clustering works on rows: numpy reduces and gathers (np.take / np.compress) rows of a
    C-contiguous array many times faster than columns of an (N, 3) array. Gathering the points
    first and transposing only those is cheaper than transposing the whole scan.
    """
    return np.take(xyz, idx, axis=0)[:, :3].T.astype(np.float64, order="C")


def node_order(classes: np.ndarray, centroids: np.ndarray, counts: np.ndarray, max_nodes: int) -> np.ndarray:
    """Indices of the nodes kept, in output order.

    Output order is the authors' (class, then larger clusters first), ties broken by distance to
    the sensor and then by the centroid, so equal input gives equal graphs. Past `max_nodes`, the
    clusters with most points are kept (ties: nearer first, then class).
    """
    dist = np.einsum("ij,ij->i", centroids, centroids)
    x, y, z = centroids.T
    if len(classes) > max_nodes:
        rank = np.lexsort((z, y, x, classes, dist, -counts))
        keep = rank[:max_nodes]
        sub = np.lexsort((z[keep], y[keep], x[keep], dist[keep], -counts[keep], classes[keep]))
        return keep[sub]
    return np.lexsort((z, y, x, dist, -counts, classes))


def euclidean_clusters(points: np.ndarray, groups: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """Exact Euclidean clustering of each group (class) with its own tolerance; (N,) cluster ids.

    `tolerance[g]` is the distance (m) within which two points of group `g` are joined. Cluster ids
    run 0..M-1 and never mix groups. See the module docstring for the method. Arrays are handled
    as (3, N) rows, since numpy reduces contiguous rows much faster than (N, 3) columns.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return _euclidean_clusters(np.ascontiguousarray(points.T), np.asarray(groups, np.int64), tolerance)


def _euclidean_clusters(rows: np.ndarray, groups: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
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
    joined = _sq_norm(np.take(rep, a, axis=1) - np.take(rep, b, axis=1)) <= 1.0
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
        near = _sq_norm(gap) <= 1.0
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
        return _sort_runs(key, volume)
    # points spread over kilometres at a small tolerance: sort the cell rows instead
    order = np.lexsort((cells[2], cells[1], cells[0]))
    sc = np.take(cells, order, axis=1)
    return order, _run_starts((sc[:, 1:] != sc[:, :-1]).any(axis=0))


def _sort_runs(key: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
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


def _sq_norm(v: np.ndarray) -> np.ndarray:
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
    keep = _sq_norm(d) <= 1.0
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
        hit = _sq_norm(d) <= 1.0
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


def estimate_ground(ground_xyz: np.ndarray, config: GraphConfig | None = None) -> tuple[float, np.ndarray]:
    """(ground_height, gravity_rotation) from ground-labelled points (N, 3); (nan, identity) if unknown.

    A plane is fitted to the ground points within `ground_radius_m` (horizontal) of the sensor:
    RANSAC over seeded point triples, then least squares (smallest principal axis) on the inliers,
    twice, all on a seeded subsample of at most 4096 points. Planes tilted more than
    `ground_max_tilt_deg` are rejected.
    """
    xyz = np.asarray(ground_xyz).reshape(-1, 3)
    config = _DEFAULT_CONFIG if config is None else config
    return _ground_plane(xyz, np.ones(len(xyz), dtype=bool), config)


def _ground_plane(xyz: np.ndarray, ground: np.ndarray, config: GraphConfig) -> tuple[float, np.ndarray]:
    """`estimate_ground` of the points of the (N, >= 3) array `xyz` where the (N,) mask `ground` is set."""
    identity = np.eye(3)
    x, y = xyz[:, 0], xyz[:, 1]
    near = np.flatnonzero((x * x + y * y <= config.ground_radius_m**2) & ground)
    if len(near) < max(config.ground_min_points, 3):
        return float("nan"), identity
    rng = np.random.default_rng(config.seed)
    if len(near) > _GROUND_SAMPLE:  # a seeded subsample is plenty for three plane parameters
        near = np.take(near, np.sort(rng.choice(len(near), size=_GROUND_SAMPLE, replace=False)))
    p = _rows(xyz, near)
    tri = p[:, rng.integers(0, p.shape[1], size=(3, 64))]  # (3 xyz, 3 corners, 64 hypotheses)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], axis=0)
    length = np.sqrt(_sq_norm(normals))
    min_nz = math.cos(math.radians(config.ground_max_tilt_deg))
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = normals / length * np.where(normals[2] < 0, -1.0, 1.0)
    upright = (length > 1e-9) & (normals[2] >= min_nz)
    if not upright.any():
        return float("nan"), identity
    normals, origin = normals[:, upright], tri[:, 0, upright]
    offsets = -(normals * origin).sum(axis=0)
    scored = p[:, :1024]  # hypotheses are scored on part of the (random) sample
    support = (np.abs(normals.T @ scored + offsets[:, None]) < config.ground_inlier_m).sum(axis=1)
    best = int(np.argmax(support))
    n, d = normals[:, best], offsets[best]
    for _ in range(2):
        inl = np.compress(np.abs(n @ p + d) < config.ground_inlier_m, p, axis=1)
        if inl.shape[1] < 3:
            break
        centre = inl.mean(axis=1)
        spread = inl - centre[:, None]
        cov = np.dot(spread, spread.T)  # np.cov(inl), without its argument handling
        cov *= 1.0 / (inl.shape[1] - 1)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0] * (1.0 if vecs[2, 0] >= 0 else -1.0)
        d = -float(n @ centre)
    if n[2] < min_nz:
        return float("nan"), identity
    return float(-d / n[2]), rotation_to_z(n)


def rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector `normal` (z > 0) onto +z (no turn about z)."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    v = np.array([n[1], -n[0], 0.0])  # n x z
    s2 = float(v @ v)
    if s2 < 1e-24:
        return np.eye(3)
    c = float(n[2])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / s2)
