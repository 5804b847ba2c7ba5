"""Scene primitives the LiDAR sees: oriented boxes, vertical cylinders, ellipsoids and a labelled
ground raster. Plain arrays, so ray casting can cull and test them in bulk."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# SemanticKITTI raw class ids used by the simulator.
ROAD, PARKING, SIDEWALK, OTHER_GROUND = 40, 44, 48, 49
CAR, BICYCLE, TRUCK, OTHER_VEHICLE, PERSON = 10, 11, 18, 20, 30
BUILDING, FENCE, OTHER_STRUCTURE = 50, 51, 52
VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN, OTHER_OBJECT = 70, 71, 72, 80, 81, 99
MOVING_CAR, MOVING_TRUCK, MOVING_OTHER_VEHICLE = 252, 258, 259


def make_label(class_id: int | np.ndarray, instance: int | np.ndarray = 0) -> np.ndarray:
    """SemanticKITTI raw label: class in the low 16 bits, instance in the high 16."""
    return (np.asarray(class_id, dtype=np.uint32) & 0xFFFF) | (np.asarray(instance, dtype=np.uint32) << 16)


@dataclass
class Boxes:
    """Boxes rotated about z: centre (B, 3), half sizes (B, 3), yaw (B,), raw label (B,).

    `present` is the span of the drive, as fractions [on, off) of its duration, in which the box
    exists: how parked vehicles appear, vanish and move between visits.
    """

    center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))
    present: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __len__(self) -> int:
        return int(self.yaw.shape[0])

    @property
    def radius(self) -> np.ndarray:
        return np.linalg.norm(self.half, axis=1)

    def select(self, mask: np.ndarray) -> Boxes:
        return Boxes(self.center[mask], self.half[mask], self.yaw[mask], self.label[mask], self.present[mask])

    @staticmethod
    def concat(parts: list[Boxes]) -> Boxes:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Boxes()
        return Boxes(
            np.concatenate([p.center for p in parts]),
            np.concatenate([p.half for p in parts]),
            np.concatenate([p.yaw for p in parts]),
            np.concatenate([p.label for p in parts]),
            np.concatenate([p.present for p in parts]),
        )


@dataclass
class Cylinders:
    """Vertical cylinders (trunks, poles): axis xy (C, 2), z range (C, 2), radius (C,), label (C,)."""

    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    z: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    r: np.ndarray = field(default_factory=lambda: np.zeros(0))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))

    def __len__(self) -> int:
        return int(self.r.shape[0])


@dataclass
class Ellipsoids:
    """Axis-aligned ellipsoids (canopies, bushes): centre (E, 3), radii (E, 3), label (E,)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))

    def __len__(self) -> int:
        return int(self.label.shape[0])


@dataclass
class GroundRaster:
    """The ground is the plane z = 0 with a class per cell (road, sidewalk, terrain, ...) and a
    small height offset per cell (raised sidewalks)."""

    origin: np.ndarray  # (2,) map xy of cell (0, 0)'s corner
    resolution: float
    classes: np.ndarray  # (H, W) uint16, row = y, column = x
    height: np.ndarray  # (H, W) float32

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Class and height under map points (N, 2); outside the raster is terrain at height 0."""
        ij = np.floor((xy - self.origin) / self.resolution).astype(np.int64)
        h, w = self.classes.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        cls = np.full(xy.shape[0], TERRAIN, np.uint16)
        z = np.zeros(xy.shape[0], np.float32)
        cls[inside] = self.classes[ij[inside, 1], ij[inside, 0]]
        z[inside] = self.height[ij[inside, 1], ij[inside, 0]]
        return cls, z


@dataclass
class Scene:
    """Everything static in the town plus the parked vehicles with their presence spans."""

    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids
    ground: GroundRaster
