"""Keyframe graphs of one log with their ground-truth positions: the unit of training data.

Decoding clouds and clustering is far slower than an epoch, so each log's graphs are cached once
as one `.npz` (plain arrays, read with `allow_pickle=False`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sgpr_logs.errors import ModelError

CACHE_VERSION = 1

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CachedGraph:
    """The fields of a semantic graph that the model reads."""

    classes: np.ndarray
    centroids: np.ndarray
    point_counts: np.ndarray
    ground_height: float = float("nan")
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))


@dataclass
class KeyframeSet:
    """Keyframes of one log: graphs, stamps and ground-truth positions (world frame, metres)."""

    name: str
    stamps_ns: np.ndarray  # (M,) int64
    positions: np.ndarray  # (M, 3) float64
    graphs: Sequence[Any]

    def __len__(self) -> int:
        return len(self.graphs)

    def planar_distances(self) -> np.ndarray:
        """(M, M) planar distance between keyframes (x, y of the ground-truth poses)."""
        xy = self.positions[:, :2]
        return np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)


def save_keyframe_set(path: str | Path, ks: KeyframeSet) -> None:
    """One `.npz` per log, written to a temporary name then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sizes = np.array([len(g.classes) for g in ks.graphs], dtype=np.int64)
    empty3 = np.zeros((0, 3), np.float32)
    arrays = {
        "version": np.array(CACHE_VERSION),
        "name": np.array(ks.name),
        "stamps_ns": np.asarray(ks.stamps_ns, dtype=np.int64),
        "positions": np.asarray(ks.positions, dtype=np.float64).reshape(-1, 3),
        "sizes": sizes,
        "classes": np.concatenate(
            [np.asarray(g.classes, np.int64) for g in ks.graphs] or [np.zeros(0, np.int64)]
        ),
        "centroids": np.concatenate(
            [np.asarray(g.centroids, np.float32).reshape(-1, 3) for g in ks.graphs] or [empty3]
        ),
        "point_counts": np.concatenate(
            [np.asarray(g.point_counts, np.int64) for g in ks.graphs] or [np.zeros(0, np.int64)]
        ),
        "ground_height": np.array([float(g.ground_height) for g in ks.graphs], dtype=np.float64),
        "gravity_rotation": np.array(
            [np.asarray(g.gravity_rotation, np.float64) for g in ks.graphs], dtype=np.float64
        ).reshape(-1, 3, 3),
    }
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]  # keys are array names, never allow_pickle
    tmp.replace(path)


def load_keyframe_set(path: str | Path) -> KeyframeSet:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != CACHE_VERSION:
                raise ModelError(f"graph cache version {int(z['version'])} is not {CACHE_VERSION}", path=path)
            offsets = np.concatenate([[0], np.cumsum(z["sizes"])])
            classes, centroids, counts = z["classes"], z["centroids"], z["point_counts"]
            graphs = [
                CachedGraph(
                    classes[a:b],
                    centroids[a:b],
                    counts[a:b],
                    float(z["ground_height"][i]),
                    z["gravity_rotation"][i],
                )
                for i, (a, b) in enumerate(itertools.pairwise(offsets))
            ]
            return KeyframeSet(str(z["name"]), z["stamps_ns"].copy(), z["positions"].copy(), graphs)
    except (OSError, KeyError, ValueError) as exc:
        raise ModelError(f"unreadable graph cache ({exc})", path=path, option="--cache-dir") from exc


def keyframe_set_from_log(
    path: str | Path,
    keyframe_distance_m: float = 1.0,
    read: dict[str, Any] | None = None,
    on_keyframe: Callable[[int], None] | None = None,
) -> KeyframeSet:
    """Stream a log once: keyframes (pose-driven, as `detect` picks them), their graphs and
    ground-truth positions. Training needs ground truth; a log without it is a `PoseError`."""
    from sgpr_logs.errors import PoseError
    from sgpr_logs.keyframes import KeyframeConfig, KeyframeFilter, Keyframer
    from sgpr_logs.reader import ReadOptions, open_log
    from sgpr_logs.semantic_graph import build_graph
    from sgpr_logs.sync import posed_scans

    path = Path(path)
    the_log = open_log(path, ReadOptions(**(read or {})))
    # Keyframing before decoding: the clouds between keyframes are never decoded.
    keep = KeyframeFilter(Keyframer(KeyframeConfig(distance_m=keyframe_distance_m)))
    stamps, positions, graphs = [], [], []
    try:
        for ps in posed_scans(the_log, keep):
            if ps.gt_pose is None:
                raise PoseError(
                    "training needs ground-truth poses", path=path, option="--gt-topic or --gt-file"
                )
            graphs.append(build_graph(ps.scan.xyz, ps.scan.labels))
            stamps.append(int(ps.scan.stamp_ns))
            positions.append(np.asarray(ps.gt_pose, dtype=np.float64)[:3, 3])
            if on_keyframe is not None:
                on_keyframe(len(graphs))
    finally:
        the_log.close()
    return KeyframeSet(
        path.stem, np.asarray(stamps, dtype=np.int64), np.asarray(positions).reshape(-1, 3), graphs
    )


def cache_path(
    cache_dir: str | Path, path: str | Path, keyframe_distance_m: float, read: dict[str, Any]
) -> Path:
    """Cache file of a log: keyed by its name, size, mtime and the keyframe / reader options."""
    path = Path(path)
    st = path.stat()
    key = json.dumps(
        [path.resolve().as_posix(), st.st_size, st.st_mtime_ns, keyframe_distance_m, read], default=str
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(cache_dir) / f"{path.stem}.{digest}.graphs.npz"


def load_or_build(
    path: str | Path,
    cache_dir: str | Path | None,
    keyframe_distance_m: float = 1.0,
    read: dict[str, Any] | None = None,
    on_keyframe: Callable[[int], None] | None = None,
) -> KeyframeSet:
    """The keyframe set of a log, from the cache when it is there."""
    read = read or {}
    if cache_dir is None:
        return keyframe_set_from_log(path, keyframe_distance_m, read, on_keyframe)
    cached = cache_path(cache_dir, path, keyframe_distance_m, read)
    if cached.is_file():
        log.info("graphs of %s from %s", path, cached)
        return load_keyframe_set(cached)
    ks = keyframe_set_from_log(path, keyframe_distance_m, read, on_keyframe)
    save_keyframe_set(cached, ks)
    return ks
