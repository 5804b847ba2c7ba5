"""The other modules' entry points the pipeline calls (`Stages`, tests pass small fakes), the
progress protocol and the per-stage timer."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from sgpr_logs.config import DetectConfig

if TYPE_CHECKING:
    from sgpr_logs.sync import KeepFilter

EMBED_BATCH = 256
STAGES = ("model", "read", "keyframes", "graphs", "embed", "score", "geometry", "write", "evaluate")


class Progress(Protocol):
    """What the pipeline reports while it works (the CLI draws rich bars; the default is silent)."""

    def start(self, stage: str, total: int | None = None) -> None: ...
    def advance(self, stage: str, n: int = 1) -> None: ...
    def finish(self, stage: str) -> None: ...


class NoProgress:
    def start(self, stage: str, total: int | None = None) -> None:
        pass

    def advance(self, stage: str, n: int = 1) -> None:
        pass

    def finish(self, stage: str) -> None:
        pass


# -- the stages of other modules, replaceable for tests -----------------------------------------


def _real_open_log(path: Path, read: dict[str, Any]):
    from sgpr_logs.reader import ReadOptions, open_log

    return open_log(path, ReadOptions(**read))


def _real_posed_scans(log_, keep: KeepFilter | None = None) -> Iterator[Any]:
    from sgpr_logs.sync import posed_scans

    return posed_scans(log_, keep)


def _real_keyframer(cfg: DetectConfig) -> Callable[[int, np.ndarray, int], bool]:
    """A predicate over (stamp_ns, pose, scan index): True for the scans that become keyframes,
    asked before a cloud is decoded, so the others never are."""
    from sgpr_logs.keyframes import KeyframeConfig, Keyframer

    names = {f.name for f in dataclasses.fields(KeyframeConfig)}
    wanted = {
        "distance_m": cfg.keyframe_distance_m,
        "angle_deg": cfg.keyframe_angle_deg,
        "time_s": cfg.keyframe_time_s,
    }
    kwargs = {k: v for k, v in wanted.items() if v is not None and k in names}
    return _KeyframeFilter(Keyframer(KeyframeConfig(**kwargs)))


class _KeyframeFilter:
    """keep(stamp_ns, pose, index) for `posed_scans`, with `retract` for a cloud that turns out empty."""

    def __init__(self, keyframer) -> None:
        self.keyframer = keyframer

    def __call__(self, stamp_ns: int, pose: np.ndarray, index: int) -> bool:
        return self.keyframer.accept(stamp_ns, pose, index) is not None

    def retract(self) -> None:
        self.keyframer.retract()


def _real_build_graph(cfg: DetectConfig) -> Callable[[np.ndarray, np.ndarray], Any]:
    from sgpr_logs.label_maps import LabelMap
    from sgpr_logs.semantic_graph import GraphConfig

    # A partial of a module-level function, so that worker processes can be handed it.
    return functools.partial(_build_graph_with, GraphConfig(), LabelMap.resolve(cfg.label_map))


def _build_graph_with(gcfg, label_map, xyz: np.ndarray, labels: np.ndarray):
    from sgpr_logs.semantic_graph import build_graph

    return build_graph(xyz, labels, gcfg, label_map=label_map)


def _real_load_model(cfg: DetectConfig):
    from sgpr_logs.model import SGPRModel

    return SGPRModel.load(cfg.weights)


@dataclass
class Stages:
    """The other modules' entry points the pipeline calls (tests pass small fakes)."""

    open_log: Callable[[Path, dict[str, Any]], Any] = _real_open_log
    posed_scans: Callable[..., Iterator[Any]] = _real_posed_scans  # (log, keep) -> kept posed scans
    keyframer: Callable[[DetectConfig], Callable[[int, np.ndarray, int], bool]] = _real_keyframer
    build_graph: Callable[[DetectConfig], Callable[[np.ndarray, np.ndarray], Any]] = _real_build_graph
    load_model: Callable[[DetectConfig], Any] = _real_load_model


class Timer:
    """Seconds per stage (`with timer("score"): ...`), the summary's `seconds`."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0
