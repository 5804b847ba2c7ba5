"""Graph -> network input: 100 x 3 centroids and 100 x 12 one-hot classes, zero padded.

Padding nodes keep a zero centroid and an all-zero one-hot and are not masked: the authors'
network was trained (and their reference scores were computed) with the padding nodes taking part
in the kNN and the attention pooling.

Coordinate modes:
- "raw": centroids as given, metres in the sensor frame (the authors' layout, for their weights).
- "gravity": centroids rotated into the gravity-aligned frame (`graph.gravity_rotation`) with z
  taken relative to the ground under the sensor (`graph.ground_height`), so a change of sensor
  height or mounting tilt does not move every node.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from sgpr_logs.config.constants import COORDINATE_MODES
from sgpr_logs.config.constants import CoordinateMode as Coordinates
from sgpr_logs.errors import ModelError
from sgpr_logs.model.network import MAX_NODES, NUM_CLASSES
from sgpr_logs.records import NodeGraph

log = logging.getLogger(__name__)


def node_coordinates(graph: NodeGraph, coordinates: Coordinates) -> np.ndarray:
    """(K, 3) float32 node positions in the chosen coordinate mode."""
    centroids = np.asarray(graph.centroids, dtype=np.float64).reshape(-1, 3)
    if coordinates == "raw":
        return centroids.astype(np.float32)
    if coordinates != "gravity":
        raise ModelError(f"unknown coordinate mode {coordinates!r}; expected one of {COORDINATE_MODES}")
    rotation = np.asarray(graph.gravity_rotation, dtype=np.float64)
    aligned = centroids @ rotation.T
    ground = float(graph.ground_height)
    if np.isfinite(ground):
        # The ground point under the sensor, (0, 0, ground) in the sensor frame, in the aligned frame.
        aligned[:, 2] -= rotation[2, 2] * ground
    return aligned.astype(np.float32)


def select_nodes(graph: NodeGraph, max_nodes: int = MAX_NODES) -> np.ndarray:
    """Indices of the nodes fed to the network: all of them, or the `max_nodes` largest.

    The authors subsample at random past 100 nodes; keeping the nodes with most points (stable
    order) is deterministic and keeps the structure that is most repeatable between visits.
    """
    k = len(graph.classes)
    if k <= max_nodes:
        return np.arange(k)
    counts = np.asarray(graph.point_counts, dtype=np.int64)
    keep = np.argsort(-counts, kind="stable")[:max_nodes]
    return np.sort(keep)


def graph_arrays(
    graph: NodeGraph, coordinates: Coordinates = "raw", max_nodes: int = MAX_NODES
) -> tuple[np.ndarray, np.ndarray]:
    """One graph -> (max_nodes, 3) float32 positions and (max_nodes, 12) float32 one-hot."""
    classes = np.asarray(graph.classes, dtype=np.int64).reshape(-1)
    xyz = node_coordinates(graph, coordinates)
    if len(xyz) != len(classes):
        raise ModelError(f"graph has {len(classes)} classes but {len(xyz)} centroids")
    if classes.size and (classes.min() < 0 or classes.max() >= NUM_CLASSES):
        raise ModelError(
            f"node classes must lie in 0..{NUM_CLASSES - 1}, got {classes.min()}..{classes.max()}"
        )
    keep = select_nodes(graph, max_nodes)
    positions = np.zeros((max_nodes, 3), dtype=np.float32)
    onehot = np.zeros((max_nodes, NUM_CLASSES), dtype=np.float32)
    positions[: len(keep)] = xyz[keep]
    onehot[np.arange(len(keep)), classes[keep]] = 1.0
    return positions, onehot


def batch_arrays(
    graphs: Sequence[NodeGraph], coordinates: Coordinates = "raw", max_nodes: int = MAX_NODES
) -> tuple[np.ndarray, np.ndarray]:
    """Graphs -> (B, max_nodes, 3) positions and (B, max_nodes, 12) one-hot."""
    xyz = np.zeros((len(graphs), max_nodes, 3), dtype=np.float32)
    onehot = np.zeros((len(graphs), max_nodes, NUM_CLASSES), dtype=np.float32)
    for i, graph in enumerate(graphs):
        xyz[i], onehot[i] = graph_arrays(graph, coordinates, max_nodes)
    return xyz, onehot
