"""Constants and lists of choices shared by the configuration and the modules it configures.

Each list of choices is defined once here, as a `Literal` (what validation checks) and the tuple of
its values (what the modules and the help texts name); the reader, the model and the graph builder
import them from here, so the configuration layer depends on none of them.
"""

from __future__ import annotations

from typing import Literal, get_args

# How the two pair orders of SG-PR's head are combined into one score.
PairOrder = Literal["forward", "reverse", "mean", "min", "max"]
PAIR_ORDERS: tuple[str, ...] = get_args(PairOrder)

# Geometric verification: planar (x, y, yaw) or full 3-D relative pose.
GeometryMode = Literal["2d", "3d"]
GEOMETRY_MODES: tuple[str, ...] = get_args(GeometryMode)

# Which time stamps scans and poses: message header stamps or the log's receive times.
StampSource = Literal["header", "log"]
STAMP_SOURCES: tuple[str, ...] = get_args(StampSource)

# Node coordinates the network sees: as measured, or rotated onto the ground plane.
CoordinateMode = Literal["raw", "gravity"]
COORDINATE_MODES: tuple[str, ...] = get_args(CoordinateMode)

DEFAULT_LABEL_FIELD = "label"

NODE_CLASS_NAMES: tuple[str, ...] = (
    "car",
    "truck",
    "other-vehicle",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
)
NUM_NODE_CLASSES = len(NODE_CLASS_NAMES)

# The SG-PR authors' clustering parameters, per node class (NODE_CLASS_NAMES order).
AUTHORS_TOLERANCE_M: tuple[float, ...] = (0.5, 0.5, 0.5, 2.0, 2.0, 2.0, 0.5, 2.0, 0.2, 2.0, 0.2, 0.2)
AUTHORS_MIN_POINTS: tuple[int, ...] = (100, 100, 100, 300, 300, 300, 100, 200, 50, 300, 100, 50)
