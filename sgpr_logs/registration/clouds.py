"""Verification clouds: per keyframe a small voxel-downsampled cloud kept for registration.

A scan is read once and dropped (the log streams), so what registration later needs must be kept
per keyframe: a few thousand float32 points (about 60 KB), within a memory budget; the rest is
spilled to `.npy` files and read back on demand. small_gicp cannot take covariances from numpy, so
its prepared form (points, per-point covariances, KD-tree) is rebuilt from the points when a
registration needs it and kept in a small LRU cache: a shortlist shares its query, and neighbouring
queries share most of their matches.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import small_gicp

from sgpr_logs.registration.options import RegistrationOptions

log = logging.getLogger(__name__)

MAX_COARSENING = 4  # grid coarsenings tried before a seeded random thinning takes over
THINNING_SEED = 0
# Bytes one prepared point costs: small_gicp's point (4 doubles) and covariance (16 doubles), the
# KD-tree's index and nodes, and our float64 copy; measured by benchmarks/bench_registration.py
# (RSS growth over 200 prepared KITTI keyframes) and rounded up.
PREPARED_BYTES_PER_POINT = 256
DEFAULT_MEMORY_BUDGET = 256 * 2**20  # float32 clouds kept in memory: ~4000 KITTI keyframes
DEFAULT_PREPARED_BUDGET = 64 * 2**20  # prepared clouds cached: ~50 keyframes of 5000 points


def build_cloud(xyz: np.ndarray, options: RegistrationOptions | None = None) -> np.ndarray:
    """A keyframe's verification cloud, float32 (n, 3) in the sensor frame: non-finite points
    dropped, averaged on a `voxel_m` grid; over `max_points` the grid is coarsened (regular
    spacing keeps the overlap measure honest), and only if that fails thinned with a fixed seed.
    Single-threaded on purpose: small_gicp's threaded voxel grid varies run to run."""
    opts = options or RegistrationOptions()
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (n, 3) or wider, got shape {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :3])
    finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])  # 20x faster than isfinite().all(axis=1)
    if not finite.all():
        pts = pts[finite]
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    voxel = opts.voxel_m
    fine = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(pts), voxel, 1).points()[:, :3]
    down = fine
    for _ in range(MAX_COARSENING):
        if len(down) <= opts.max_points:
            break
        voxel *= 1.02 * math.sqrt(len(down) / opts.max_points)  # surface points scale as 1/voxel^2
        # Coarser grids average the fine grid's points, not the scan's: 10x fewer to sort.
        down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(fine), voxel, 1).points()[:, :3]
    if len(down) > opts.max_points:
        keep = np.random.default_rng(THINNING_SEED).choice(len(down), opts.max_points, replace=False)
        down = down[np.sort(keep)]
    return np.ascontiguousarray(down, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """A cloud as small_gicp registers it: points with GICP covariances and a KD-tree."""

    points: np.ndarray  # float64 (n, 3)
    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree

    @property
    def nbytes(self) -> int:
        return len(self.points) * PREPARED_BYTES_PER_POINT


def prepare(points: np.ndarray, options: RegistrationOptions, num_threads: int = 1) -> PreparedCloud:
    """Covariances from each point's `covariance_neighbors` nearest points (small_gicp regularises
    them to a plane: eigenvalues 1e-3, 1, 1 m^2) and the KD-tree GICP searches."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    cloud = small_gicp.PointCloud(pts)
    tree = small_gicp.KdTree(cloud, num_threads)
    small_gicp.estimate_covariances(cloud, tree, options.covariance_neighbors, num_threads)
    return PreparedCloud(pts, cloud, tree)


@dataclass(frozen=True)
class CloudStats:
    """What the store holds, measured: `bytes_per_keyframe` is the mean float32 cloud size."""

    keyframes: int
    in_memory: int
    spilled: int
    memory_bytes: int
    spilled_bytes: int
    bytes_per_keyframe: float
    points_per_keyframe: float
    prepared_cached: int
    prepared_bytes: int


class VerificationClouds:
    """Keyframe index -> verification cloud, in memory up to `memory_budget_bytes`, then spilled.

    Deterministic: the clouds that fit when they are added stay in memory, every later one is
    written to `spill_dir/<index>.npy` (float32, exact on reload); nothing moves afterwards, so
    which clouds sit where depends only on the order they were added. Without `spill_dir` every
    cloud stays in memory (short logs, tests). `prepared` keeps small_gicp's form of the most
    recently used clouds within `prepared_budget_bytes`.
    """

    def __init__(
        self,
        spill_dir: str | Path | None = None,
        *,
        memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET,
        prepared_budget_bytes: int = DEFAULT_PREPARED_BUDGET,
        options: RegistrationOptions | None = None,
    ) -> None:
        if memory_budget_bytes < 0 or prepared_budget_bytes < 0:
            raise ValueError("memory budgets must not be negative")
        self.options = options or RegistrationOptions()
        self.spill_dir = None if spill_dir is None else Path(spill_dir)
        self.memory_budget_bytes = memory_budget_bytes
        self.prepared_budget_bytes = prepared_budget_bytes
        self._memory: dict[int, np.ndarray] = {}
        self._spilled: dict[int, tuple[Path, int]] = {}  # index -> (file, bytes)
        self._memory_bytes = 0
        self._points = 0
        self._prepared: OrderedDict[tuple[int, int], PreparedCloud] = OrderedDict()
        self._prepared_bytes = 0

    def __len__(self) -> int:
        return len(self._memory) + len(self._spilled)

    def __contains__(self, index: object) -> bool:
        return index in self._memory or index in self._spilled

    def keys(self) -> list[int]:
        return sorted([*self._memory, *self._spilled])

    def add(self, index: int, xyz: np.ndarray) -> np.ndarray:
        """Build keyframe `index`'s cloud from its sensor-frame points and store it."""
        cloud = build_cloud(xyz, self.options)
        self.put(index, cloud)
        return cloud

    def put(self, index: int, cloud: np.ndarray) -> None:
        """Store a cloud built by `build_cloud` (float32 (n, 3))."""
        index = int(index)
        if index in self:
            raise ValueError(f"keyframe {index} already has a verification cloud")
        cloud = np.ascontiguousarray(cloud, dtype=np.float32).reshape(-1, 3)
        self._points += len(cloud)
        fits = self._memory_bytes + cloud.nbytes <= self.memory_budget_bytes
        if self.spill_dir is None or fits:
            self._memory[index] = cloud
            self._memory_bytes += cloud.nbytes
            return
        self.spill_dir.mkdir(parents=True, exist_ok=True)
        path = self.spill_dir / f"{index:08d}.npy"
        np.save(path, cloud, allow_pickle=False)
        self._spilled[index] = (path, cloud.nbytes)

    def get(self, index: int) -> np.ndarray:
        """Keyframe `index`'s cloud, float32 (n, 3), read back from its file when spilled."""
        index = int(index)
        if index in self._memory:
            return self._memory[index]
        if index not in self._spilled:
            raise KeyError(f"keyframe {index} has no verification cloud")
        cloud = np.load(self._spilled[index][0], allow_pickle=False)
        return np.ascontiguousarray(cloud, dtype=np.float32).reshape(-1, 3)

    def prepared(self, index: int, num_threads: int = 1) -> PreparedCloud:
        """small_gicp's form of keyframe `index`'s cloud, from the LRU cache or built now. Keyed by
        thread count too: the KD-tree is built with it, and results must not depend on the cache."""
        key = (int(index), int(num_threads))
        hit = self._prepared.get(key)
        if hit is not None:
            self._prepared.move_to_end(key)
            return hit
        prepared = prepare(self.get(index), self.options, num_threads)
        self._prepared[key] = prepared
        self._prepared_bytes += prepared.nbytes
        while self._prepared_bytes > self.prepared_budget_bytes and len(self._prepared) > 1:
            _, old = self._prepared.popitem(last=False)
            self._prepared_bytes -= old.nbytes
        return prepared

    def clear_prepared(self) -> None:
        """Drop the cached small_gicp clouds (between blocks, or before forking workers)."""
        self._prepared.clear()
        self._prepared_bytes = 0

    def remove_spilled(self) -> None:
        """Delete the spill files (the results folder should not keep them) and forget them."""
        for path, _ in self._spilled.values():
            path.unlink(missing_ok=True)
        self._spilled.clear()
        self._prepared = OrderedDict((k, v) for k, v in self._prepared.items() if k[0] in self._memory)
        self._prepared_bytes = sum(v.nbytes for v in self._prepared.values())

    def stats(self) -> CloudStats:
        n = len(self)
        spilled_bytes = sum(b for _, b in self._spilled.values())
        return CloudStats(
            keyframes=n,
            in_memory=len(self._memory),
            spilled=len(self._spilled),
            memory_bytes=self._memory_bytes,
            spilled_bytes=spilled_bytes,
            bytes_per_keyframe=(self._memory_bytes + spilled_bytes) / n if n else 0.0,
            points_per_keyframe=self._points / n if n else 0.0,
            prepared_cached=len(self._prepared),
            prepared_bytes=self._prepared_bytes,
        )
