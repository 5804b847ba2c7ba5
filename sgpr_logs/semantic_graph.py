"""Labelled scan -> semantic graph: one node per cluster of a class, ordered and capped.

The clustering is `sgpr_logs.graph.clustering` (exact Euclidean clustering, the result PCL's
`EuclideanClusterExtraction` gives the authors), the ground plane `sgpr_logs.graph.ground`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from sgpr_logs.config import GraphConfig
from sgpr_logs.config.constants import AUTHORS_MIN_POINTS, AUTHORS_TOLERANCE_M, NUM_NODE_CLASSES
from sgpr_logs.errors import LabelError
from sgpr_logs.graph.clustering import cluster_rows, euclidean_clusters, rows_of, sort_runs
from sgpr_logs.graph.ground import ground_plane, rotation_to_z
from sgpr_logs.label_maps import LabelMap

__all__ = [
    "AUTHORS_MIN_POINTS",
    "AUTHORS_TOLERANCE_M",
    "GraphConfig",
    "SemanticGraph",
    "build_graph",
    "estimate_ground",
    "euclidean_clusters",
    "node_order",
    "rotation_to_z",
]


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
    height, rotation = ground_plane(xyz, ground, config)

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
    rows = rows_of(xyz, idx)

    cluster = np.empty(len(idx), dtype=np.int64)
    tol = np.asarray(config.tolerance_m, dtype=np.float64)
    n_euclid = 0
    if n_e:
        cluster[:n_e] = cluster_rows(rows[:, :n_e], cls[:n_e], tol)
        n_euclid = int(cluster[:n_e].max()) + 1
    if len(i_idx):  # one cluster per (class, instance id), numbered in that order
        key = (cls[n_e:] << 32) | inst.astype(np.int64)
        order, first = sort_runs(key, float(NUM_NODE_CLASSES) * 2.0**32)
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


def estimate_ground(ground_xyz: np.ndarray, config: GraphConfig | None = None) -> tuple[float, np.ndarray]:
    """(ground_height, gravity_rotation) from ground-labelled points (N, 3); (nan, identity) if unknown.

    A plane is fitted to the ground points within `ground_radius_m` (horizontal) of the sensor:
    RANSAC over seeded point triples, then least squares (smallest principal axis) on the inliers,
    twice, all on a seeded subsample of at most 4096 points. Planes tilted more than
    `ground_max_tilt_deg` are rejected.
    """
    xyz = np.asarray(ground_xyz).reshape(-1, 3)
    config = _DEFAULT_CONFIG if config is None else config
    return ground_plane(xyz, np.ones(len(xyz), dtype=bool), config)
