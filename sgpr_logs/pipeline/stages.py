"""The other modules' entry points the pipeline calls (`Stages`), the protocols of what they
exchange (the real classes satisfy them; tests inject fakes that do too), the progress protocol
and the per-stage timer."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, cast, runtime_checkable

import numpy as np

from sgpr_logs.config import DetectConfig, GraphConfig, ReadOptions
from sgpr_logs.keyframes import ScanFilter
from sgpr_logs.records import NodeGraph, PosedScan

if TYPE_CHECKING:
    from sgpr_logs.label_maps import LabelMap
    from sgpr_logs.reader.containers import TopicInfo
    from sgpr_logs.reader.log import Log
    from sgpr_logs.reader.topic_roles import TopicRoles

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


# -- what the stages exchange: the real classes satisfy these, and so must a test's fakes -------


@runtime_checkable
class ScanLog(Protocol):
    """An open log (`reader.Log`): its topic roles and index, read by `posed_scans`."""

    @property
    def roles(self) -> TopicRoles: ...
    def topics(self) -> dict[str, TopicInfo]: ...
    def close(self) -> None: ...


@runtime_checkable
class GraphBuilder(Protocol):
    """(xyz, labels) of one cloud -> its graph; picklable, so graph workers can be handed it."""

    def __call__(self, xyz: np.ndarray, labels: np.ndarray, /) -> NodeGraph: ...


@runtime_checkable
class PlaceModel(Protocol):
    """The network (`model.SGPRModel`): graph embeddings, then scores between embeddings."""

    @property
    def source(self) -> str: ...
    def embed_graphs(self, graphs: Sequence[NodeGraph], batch: int = 64) -> np.ndarray: ...
    def score_matrix(
        self, e_q: np.ndarray, e_d: np.ndarray, block: int = 1024, order: str | None = None
    ) -> np.ndarray: ...


# -- the stages of other modules (the defaults of `Stages`) --------------------------------------


def open_log(path: Path, read: ReadOptions) -> ScanLog:
    from sgpr_logs.reader import open_log as open_reader_log

    return open_reader_log(path, read)


def posed_scans(log_: ScanLog, keep: ScanFilter) -> Iterator[PosedScan]:
    """`sync.posed_scans` of the log `open_log` gave: a reader `Log` (a test that fakes the log
    replaces this stage with it)."""
    from sgpr_logs.sync import posed_scans as sync_posed_scans

    return sync_posed_scans(cast("Log", log_), keep)


def keyframe_filter(cfg: DetectConfig) -> ScanFilter:
    """The keyframer of `cfg`'s spacing as a `ScanFilter`."""
    from sgpr_logs.keyframes import KeyframeFilter, Keyframer

    return KeyframeFilter(Keyframer(cfg.keyframes))


def graph_builder(cfg: DetectConfig) -> GraphBuilder:
    from sgpr_logs.label_maps import LabelMap

    return SemanticGraphBuilder(cfg.graph, LabelMap.resolve(cfg.graph.label_map))


@dataclass(frozen=True)
class SemanticGraphBuilder:
    """`semantic_graph.build_graph` with a graph config and a label map (a module-level class, so
    that it pickles by name and small: a graph worker is handed it with each cloud)."""

    config: GraphConfig
    label_map: LabelMap

    def __call__(self, xyz: np.ndarray, labels: np.ndarray, /) -> NodeGraph:
        from sgpr_logs.semantic_graph import build_graph

        return build_graph(xyz, labels, self.config, label_map=self.label_map)


def load_model(cfg: DetectConfig) -> PlaceModel:
    from sgpr_logs.model import SGPRModel

    return SGPRModel.load(cfg.model.weights)


@dataclass
class Stages:
    """The other modules' entry points the pipeline calls; tests replace them with fakes that
    satisfy the same protocols."""

    open_log: Callable[[Path, ReadOptions], ScanLog] = open_log
    posed_scans: Callable[[ScanLog, ScanFilter], Iterator[PosedScan]] = posed_scans
    keyframer: Callable[[DetectConfig], ScanFilter] = keyframe_filter
    build_graph: Callable[[DetectConfig], GraphBuilder] = graph_builder
    load_model: Callable[[DetectConfig], PlaceModel] = load_model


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
