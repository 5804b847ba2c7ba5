"""`detect()`: read -> posed scans -> keyframes -> graphs -> embeddings -> scores -> candidates ->
geometric check -> outputs -> evaluation.

Streaming with bounded memory: a cloud lives only until its keyframe's graph is built; per keyframe
only its graph (at most 100 nodes), its 32-d embedding, pose and stamp are kept, and pairs are
scored in blocks of query rows, so memory grows with the number of keyframes times the block size,
never with the points.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import platform
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from sgpr_logs.config import DetectConfig, field_names, load_config
from sgpr_logs.detector import (
    STATUS_ACCEPTED,
    Matches,
    candidate_rows,
    decide,
    eligible_mask,
    iter_blocks,
    merge_top_k,
    rerank_by_geometry,
    select_candidates,
    top_k_block,
    travelled_distance,
    verified_confidence,
)
from sgpr_logs.errors import ConfigError, LabelError, PoseError, SgprError, printable
from sgpr_logs.transforms import matrices_to_quats, poses_from, poses_to_tq, relative_pose
from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, GT_COLUMNS, KEYFRAME_COLUMNS

log = logging.getLogger(__name__)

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


def _real_posed_scans(log_, keep: Callable[[int, np.ndarray, int], bool] | None = None) -> Iterator[Any]:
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


# -- results ------------------------------------------------------------------------------------


@dataclass
class Keyframes:
    """What is kept per keyframe: never the cloud."""

    stamps_ns: list[int] = field(default_factory=list)
    scan_index: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    gt_poses: list[np.ndarray | None] = field(default_factory=list)
    graphs: list[Any] = field(default_factory=list)
    points: list[int] = field(default_factory=list)
    embeddings: list[np.ndarray] = field(default_factory=list)
    usable: np.ndarray | None = None  # (N,) bool: graphs with nodes, the only ones matched
    gt_name: str | None = None  # the log's ground truth (topic or file), None when it has none
    gt_source: dict | None = None  # which ground truth, in which frame (ground_truth.describe_source)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def has_gt(self) -> bool:
        return len(self) > 0 and all(g is not None for g in self.gt_poses)

    def frame(self) -> pd.DataFrame:
        poses = np.asarray(self.poses).reshape(-1, 4, 4)
        df = pd.DataFrame(
            {
                "index": np.arange(len(self), dtype=np.int64),
                "stamp_ns": np.asarray(self.stamps_ns, dtype=np.int64),
                "scan_index": np.asarray(self.scan_index, dtype=np.int64),
            }
        )
        for name, value in zip(KEYFRAME_COLUMNS[3:10], _pose_columns(poses), strict=True):
            df[name] = value
        df["nodes"] = np.asarray([len(g.classes) for g in self.graphs], dtype=np.int64)
        df["points"] = np.asarray(self.points, dtype=np.int64)
        if self.has_gt:
            for name, value in zip(GT_COLUMNS, _pose_columns(np.asarray(self.gt_poses)), strict=True):
                df[name] = value
        return df


def _pose_columns(poses: np.ndarray) -> list[np.ndarray]:
    t, q = poses_to_tq(poses)
    return [t[:, 0], t[:, 1], t[:, 2], q[:, 0], q[:, 1], q[:, 2], q[:, 3]]


def _pose_matrices(df: pd.DataFrame, prefix: str = "") -> np.ndarray:
    return poses_from(
        df[[f"{prefix}{c}" for c in "xyz"]].to_numpy(float),
        df[[f"{prefix}q{c}" for c in "xyzw"]].to_numpy(float),
    )


@dataclass
class DetectionResult:
    candidates: pd.DataFrame
    keyframes: pd.DataFrame
    summary: dict
    output_dir: Path | None
    files: list[Path]
    evaluation: dict | None


class _Timer:
    def __init__(self) -> None:
        self.seconds = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0


# -- configuration --------------------------------------------------------------------------------


def resolve_config(
    config: DetectConfig | str | Path | dict | None, overrides: dict[str, Any]
) -> DetectConfig:
    """A DetectConfig from a config object / file / mapping plus keyword overrides.

    Overrides named like a DetectConfig field set it; any other name is taken as a reader option
    (`cloud_topic`, `gt_file`, ...) and goes into `read`.
    """
    from sgpr_logs.config import config_from_mapping, reader_option_names

    if config is None:
        cfg = DetectConfig()
    elif isinstance(config, DetectConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = config_from_mapping(config)
    else:
        cfg = load_config(config)
    names = field_names()
    direct = {k: v for k, v in overrides.items() if k in names and k != "read"}
    read = {k: v for k, v in overrides.items() if k not in names}
    allowed = reader_option_names()
    if allowed is not None:
        for key in read:
            if key not in allowed:
                raise ConfigError(
                    f"unknown option {key!r}",
                    option=f"a DetectConfig field or one of: {', '.join(sorted(allowed))}",
                )
    if "read" in overrides:
        read = {**overrides["read"], **read}
    cfg = cfg.replace(**direct) if direct else cfg
    if read:
        cfg = cfg.replace(read={**cfg.read, **{k: v for k, v in read.items() if v is not None}})
    return cfg


def default_output_dir(path: Path) -> Path:
    """`<log stem>.sgpr/` beside the log (for a bag folder, beside the folder)."""
    path = Path(path)
    return path.parent / f"{path.stem if path.is_file() else path.name}.sgpr"


def input_mcap_path(path: Path) -> Path:
    """The MCAP file `--with-input` copies: the log itself, or the single .mcap of a ROS 2 bag folder."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".mcap":
        return path
    if path.is_dir():
        found = sorted(path.glob("*.mcap"))
        if len(found) == 1:
            return found[0]
    raise ConfigError(
        "--with-input copies MCAP logs only; this log is not one MCAP file "
        "(convert it first, e.g. `rosbags-convert`, or drop the option)",
        path=path,
        option="--with-input",
    )


# -- stages ---------------------------------------------------------------------------------------


def _collect_keyframes(
    path: Path, cfg: DetectConfig, stages: Stages, model, timer: _Timer, progress: Progress
) -> tuple[Keyframes, str, str]:
    """Stream the log once; keep graph, embedding, pose and stamp per keyframe, then check what
    the log gave (`keyframe_checks`: stamps, motion, empty graphs)."""
    from sgpr_logs import keyframe_checks as checks

    with timer("read"):
        the_log = stages.open_log(path, cfg.read)
    total = _scan_count(the_log)
    cloud_topic = _role(the_log, "cloud_topic") or "the cloud topic"
    motion = checks.Motion()
    label_samples: list[np.ndarray] = []
    fixed_frame = "map"
    is_kf = stages.keyframer(cfg)
    graph_of = stages.build_graph(cfg)
    kfs = Keyframes()
    pending: list[Any] = []

    import inspect

    # One network batch per flush: larger batches embed about twice as fast as the default 64.
    batch_kw = {"batch": EMBED_BATCH} if "batch" in inspect.signature(model.embed_graphs).parameters else {}

    def flush() -> None:
        if pending:
            with timer("embed"):
                kfs.embeddings.append(np.asarray(model.embed_graphs(pending, **batch_kw), dtype=np.float32))
            pending.clear()

    # Graphs are built by `workers` processes while this one reads; results are taken in keyframe
    # order, and at most `max_inflight` clouds wait at any time.
    pool, submit = _graph_pool(graph_of, cfg.workers)
    max_inflight = INFLIGHT_PER_WORKER * cfg.workers
    inflight: deque = deque()

    def collect(limit: int) -> None:
        while len(inflight) > limit:
            (stamp, scan_index, pose, gt_pose, points, sample), job = inflight.popleft()
            graph, seconds = job if pool is None else job.result()
            timer.seconds["graphs"] += seconds
            kfs.stamps_ns.append(stamp)
            kfs.scan_index.append(scan_index)
            kfs.poses.append(pose)
            kfs.gt_poses.append(gt_pose)
            kfs.graphs.append(graph)
            kfs.points.append(points)
            if len(label_samples) < checks.MAX_SAMPLED_KEYFRAMES:
                label_samples.append(sample)
            pending.append(graph)
            if len(pending) >= EMBED_BATCH:
                flush()

    progress.start("read", total)
    n_scans = 0

    def keep(stamp_ns: int, pose: np.ndarray, index: int) -> bool:
        """Asked for every placed scan, before its points are decoded."""
        nonlocal n_scans
        n_scans += 1
        progress.advance("read")
        t0 = time.perf_counter()
        motion.observe(stamp_ns, pose)
        kept = is_kf(stamp_ns, pose, index)
        timer.seconds["keyframes"] += time.perf_counter() - t0
        return kept

    keep.retract = getattr(is_kf, "retract", lambda: None)  # type: ignore[attr-defined]

    try:
        scans = _named_pose_errors(stages.posed_scans(the_log, keep), path, cloud_topic)
        while True:
            with timer("read"):
                ps = next(scans, None)
            if ps is None:
                break
            if not kfs.stamps_ns and not inflight:
                fixed_frame = str(ps.extras.get("fixed_frame") or _role(the_log, "fixed_frame") or "map")
            scan = ps.scan
            kfs.gt_source = ps.extras.get("ground_truth", kfs.gt_source)
            if scan.labels is None:
                raise LabelError(
                    "the clouds carry no per-point labels",
                    path=path,
                    topic=scan.topic or cloud_topic,
                    option="--label-field or --label-topic",
                )
            record = (
                int(scan.stamp_ns),
                int(scan.index),
                np.asarray(ps.pose, dtype=np.float64),
                None if ps.gt_pose is None else np.asarray(ps.gt_pose, dtype=np.float64),
                int(scan.num_points),
                checks.label_sample(scan.labels),
            )
            if pool is None:
                inflight.append((record, _timed_graph(graph_of, scan.xyz, scan.labels)))
            else:
                inflight.append((record, submit(scan.xyz, scan.labels)))
            del ps, scan  # the cloud lives on only in the graph builder's queue
            collect(max_inflight)
        collect(0)
        flush()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        progress.finish("read")
        close = getattr(the_log, "close", None)
        if close is not None:
            close()
    if n_scans == 0:
        raise PoseError(
            "no scan could be given a pose",
            path=path,
            topic=cloud_topic,
            option="--pose-topic or --pose-file",
        )
    roles = _role_object(the_log)
    pose_source, pose_option = checks.pose_description(roles)
    ctx = checks.Context(
        path,
        cloud_topic,
        pose_source,
        pose_option,
        str(cfg.read.get("stamp_source", "header")),
        cfg.label_map,
        str(cfg.read.get("label_field", "label")),
        {
            "--keyframe-distance": cfg.keyframe_distance_m,
            "--keyframe-angle": cfg.keyframe_angle_deg,
            "--keyframe-time": cfg.keyframe_time_s,
        },
    )
    checks.check_motion(motion, len(kfs), ctx)
    kfs.usable = checks.check_graphs(np.asarray([len(g.classes) for g in kfs.graphs]), label_samples, ctx)
    kfs.gt_name = _gt_description(roles)
    return kfs, fixed_frame, cloud_topic


def _no_evaluation_reason(gt_source: str | None, n_gt: int, n: int) -> str:
    if gt_source is None and n_gt == 0:
        return "no ground truth in the log: pass --gt-topic or --gt-file for the evaluation report"
    where = gt_source or "the ground truth"
    return (
        f"no evaluation: {where} covers {n_gt} of the {n} keyframes; pass a --gt-file (or --gt-topic) "
        "that covers the whole drive"
    )


def _timed_graph(graph_of, xyz: np.ndarray, labels: np.ndarray) -> tuple[Any, float]:
    t0 = time.perf_counter()
    graph = graph_of(xyz, labels)
    return graph, time.perf_counter() - t0


# Clouds handed to each graph worker ahead of the results taken back: room for the reader to run
# on while the workers catch up (each holds its xyz and labels, about 2 MB at 120k points).
INFLIGHT_PER_WORKER = 2
_worker_graph_of: Callable | None = None  # the builder, in a graph worker process
GRAPH_WORKER_NICENESS = 5


def _quiet_worker() -> None:
    """Ctrl-C is the parent's to handle: a worker dying of it would print its own traceback."""
    import contextlib
    import signal

    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _can_fork() -> bool:
    """Fork only on Linux: macOS lists it but its system libraries are unsafe after a fork, and
    spawned workers would re-import the caller's script (an unguarded one would never end)."""
    import sys
    from multiprocessing import get_all_start_methods

    return sys.platform.startswith("linux") and "fork" in get_all_start_methods()


def _init_graph_worker(graph_of: Callable) -> None:
    import contextlib
    import os

    global _worker_graph_of
    _worker_graph_of = graph_of
    _quiet_worker()
    # The reader feeds the workers: when the cores are short it should be the one that runs.
    with contextlib.suppress(AttributeError, OSError):
        os.nice(GRAPH_WORKER_NICENESS)


def _worker_graph(xyz: np.ndarray, labels: np.ndarray) -> tuple[Any, float]:
    assert _worker_graph_of is not None
    return _timed_graph(_worker_graph_of, xyz, labels)


def _graph_pool(graph_of: Callable, workers: int):
    """(pool, submit(xyz, labels) -> future) for building graphs beside the reading, or (None, None).

    Processes, not threads: building a graph is many medium-sized numpy calls, and in threads
    they wait for the GIL behind the reader (first 90 s of the bench drive, 2 cores: 2 threads
    no faster than 1). The workers are forked at once, before the reader starts its threads, so
    they copy a quiet process and never re-import the caller's script. Where fork is not safe
    (not Linux), and for a builder that cannot be sent to a process (a test's closure): threads.
    """
    if workers <= 1:
        return None, None
    from multiprocessing import get_context
    from multiprocessing.reduction import ForkingPickler

    try:
        ForkingPickler.dumps(graph_of)
        processes = _can_fork()
    except Exception:  # a local function: threads share it
        processes = False
    if not processes:
        pool = ThreadPoolExecutor(workers, thread_name_prefix="graphs")
        return pool, lambda xyz, labels: pool.submit(_timed_graph, graph_of, xyz, labels)
    from concurrent.futures import ProcessPoolExecutor

    procs = ProcessPoolExecutor(
        workers, mp_context=get_context("fork"), initializer=_init_graph_worker, initargs=(graph_of,)
    )
    for job in [procs.submit(int, 0) for _ in range(workers)]:  # start them now
        job.result()
    return procs, lambda xyz, labels: procs.submit(_worker_graph, xyz, labels)


def _named_pose_errors(scans, path: Path, cloud_topic: str) -> Iterator[Any]:
    """Pose errors name the cloud topic whose scans could not be placed, when they name no topic."""
    try:
        yield from scans
    except PoseError as exc:
        if exc.topic or (exc.path and Path(exc.path) != path):  # or about a pose / gt file: as it is
            raise
        if exc.option in ("--gt-file", "--gt-frame", "--gt-topic", "--pose-file", "--pose-frame"):
            # A pose or ground-truth file's fault (named with its line): not the clouds'.
            raise PoseError(exc.message, path=exc.path or path, option=exc.option) from None
        raise PoseError(
            f"its clouds cannot be placed: {exc.message}",
            path=exc.path or path,
            topic=cloud_topic,
            option=exc.option or "--pose-topic or --pose-file",
        ) from None


def _scan_count(the_log) -> int | None:
    try:
        topics = the_log.topics()
        return int(topics[the_log.roles.cloud_topic].count)
    except Exception:  # a fake or an unindexed log: no total, the bar just counts
        return None


def _role_object(the_log):
    try:
        return the_log.roles
    except Exception:  # a fake log, or roles that failed: the messages then stay generic
        return None


def _gt_description(roles) -> str | None:
    """The ground truth the log's roles name ("/gt/odom", "the file gt.txt"), None for none."""
    source = getattr(roles, "gt_source", None)
    if source == "topic":
        return getattr(roles, "gt_topic", None) or "the ground-truth topic"
    if source == "file":
        return f"the file {getattr(roles, 'gt_file', '')}"
    return None


def _role(the_log, name: str) -> str | None:
    try:
        return getattr(the_log.roles, name, None)
    except Exception:
        return None


COL_BLOCK = 2048  # database columns per scored block: memory per block stays fixed as drives grow


def score_blocks(
    model, embeddings: np.ndarray, stamps_ns: np.ndarray, min_gap_s: float, block: int, order: str | None
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(rows, cols, S) per block of queries against the earlier keyframes at least `min_gap_s` older,
    in column chunks of COL_BLOCK (rows ascending, then columns)."""
    n = len(embeddings)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    kwargs = {} if order is None else {"order": order}
    for q0, q1 in iter_blocks(n, block):
        c1 = int(np.searchsorted(stamps, stamps[q1 - 1] - int(min_gap_s * 1e9), side="right"))
        c1 = min(c1, q1)
        rows = np.arange(q0, q1)
        for c0 in range(0, c1, COL_BLOCK):
            c_end = min(c1, c0 + COL_BLOCK)
            S = model.score_matrix(embeddings[q0:q1], embeddings[c0:c_end], **kwargs)
            yield rows, np.arange(c0, c_end), np.asarray(S, dtype=np.float32)


def _search(
    model,
    E: np.ndarray,
    stamps: np.ndarray,
    travelled: np.ndarray,
    cfg: DetectConfig,
    pairs=None,
    progress: Progress | None = None,
    k: int | None = None,
    usable: np.ndarray | None = None,
) -> Matches:
    """Top-k (default `cfg.top_k`) per query over all blocks; feeds the pair-protocol accumulator
    on the way. Keyframes not `usable` (graphs without nodes) are neither queries nor matches."""
    progress = progress or NoProgress()
    k = cfg.top_k if k is None else k
    gap = cfg.time_window_s if pairs is None else min(cfg.time_window_s, cfg.pair_time_gap_s)
    parts: list[Matches] = []
    row_parts: list[Matches] = []
    current = -1
    progress.start("score", len(E))
    for rows, cols, S in score_blocks(model, E, stamps, gap, cfg.block_size, cfg.score_order):
        if rows[0] != current and row_parts:
            parts.append(merge_top_k(row_parts, k))
            row_parts = []
        if rows[0] != current:
            progress.advance("score", len(rows))
            current = int(rows[0])
        mask = eligible_mask(rows, cols, stamps, travelled, cfg.time_window_s, cfg.distance_window_m)
        if usable is not None:
            mask &= usable[rows][:, None] & usable[cols][None, :]
        row_parts.append(top_k_block(rows, cols, S, mask, k))
        if pairs is not None:
            pairs.add_block(rows, cols, S)
    if row_parts:
        parts.append(merge_top_k(row_parts, k))
    progress.finish("score")
    return Matches.concat(parts)


def _geometry(rows: Matches, kfs: Keyframes, cfg: DetectConfig, progress: Progress, every_row: bool = False):
    """Geometric check of the rows above the threshold (`every_row`: of all rows), one batch per
    query (see geometry_check.estimate_relative_poses); outputs in row order."""
    n = len(rows.query)
    ok = np.zeros(n, dtype=bool)
    pose = np.full((n, 7), np.nan)
    inliers = np.full(n, -1, dtype=np.int64)
    residual = np.full(n, np.nan)
    todo = np.arange(n) if every_row else np.flatnonzero(rows.score >= cfg.threshold)
    if not cfg.geometry_check:
        return None, pose, inliers, residual
    progress.start("geometry", len(todo))
    todo = todo[np.argsort(rows.query[todo], kind="stable")]
    groups = np.split(todo, np.flatnonzero(np.diff(rows.query[todo])) + 1) if len(todo) else []
    T = np.full((n, 4, 4), np.nan)
    shortlists = [(int(rows.query[g[0]]), [int(m) for m in rows.match[g]]) for g in groups]
    for group, checked in zip(groups, _verify_shortlists(shortlists, kfs.graphs, cfg), strict=True):
        for i, r in zip(group, checked, strict=True):
            ok[i], inliers[i], T[i], residual[i] = r.ok, r.inliers, r.T_query_match, r.residual
        progress.advance("geometry", len(group))
    posed = np.isfinite(T).all(axis=(1, 2))
    residual[~posed] = np.nan
    if posed.any():
        quat = matrices_to_quats(T[posed, :3, :3])
        pose[posed] = np.c_[T[posed, :3, 3], quat]
    progress.finish("geometry")
    return ok, pose, inliers, residual


def geometry_options(cfg: DetectConfig) -> dict[str, Any]:
    """The geometric check's keyword options from a config (`geometry_check.estimate_relative_pose(s)`)."""
    return {
        "mode": cfg.geometry_mode,
        "inlier_m": cfg.geometry_inlier_m,
        "iterations": cfg.geometry_iterations,
        "min_inliers": cfg.geometry_min_inliers,
        "min_inlier_ratio": cfg.geometry_min_inlier_ratio,
        "max_offset_m": cfg.geometry_max_offset_m,
    }


def _verify_one(q: int, ms: list[int], graphs: list, cfg: DetectConfig) -> list:
    from sgpr_logs.geometry_check import estimate_relative_poses

    seeds = [(cfg.seed, q, m) for m in ms]
    return estimate_relative_poses(graphs[q], [graphs[m] for m in ms], seeds, **geometry_options(cfg))


_geometry_inputs: tuple[list, DetectConfig] | None = None  # in a forked geometry worker
GEOMETRY_TASK = 64  # queries per task handed to a geometry worker
GEOMETRY_MIN_PARALLEL = 256  # fewer queries are checked here: forking would cost more than it saves


def _init_geometry_worker(graphs: list, cfg: DetectConfig) -> None:
    global _geometry_inputs
    _geometry_inputs = (graphs, cfg)  # inherited through the fork, not pickled
    _quiet_worker()


def _verify_in_worker(shortlists: list[tuple[int, list[int]]]) -> list[list]:
    assert _geometry_inputs is not None
    graphs, cfg = _geometry_inputs
    return [_verify_one(q, ms, graphs, cfg) for q, ms in shortlists]


def _verify_shortlists(
    shortlists: list[tuple[int, list[int]]], graphs: list, cfg: DetectConfig
) -> Iterator[list]:
    """Each (query, matches) checked, results in order; on `cfg.workers` forked processes when
    there are many (they inherit the graphs, so a task is just indices). Every pair is seeded by
    (seed, query, match), so where a shortlist runs does not change its results."""
    if cfg.workers <= 1 or len(shortlists) < GEOMETRY_MIN_PARALLEL or not _can_fork():
        for q, ms in shortlists:
            yield _verify_one(q, ms, graphs, cfg)
        return
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    pool = ProcessPoolExecutor(
        cfg.workers, mp_context=get_context("fork"), initializer=_init_geometry_worker, initargs=(graphs, cfg)
    )
    try:
        tasks = [shortlists[i : i + GEOMETRY_TASK] for i in range(0, len(shortlists), GEOMETRY_TASK)]
        for job in [pool.submit(_verify_in_worker, t) for t in tasks]:
            yield from job.result()
    finally:  # on an error (or Ctrl-C) the tasks not started yet are dropped, not run
        pool.shutdown(wait=True, cancel_futures=True)


def _candidate_frame(
    table, stamps: np.ndarray, pose: np.ndarray, inliers: np.ndarray, residual: np.ndarray
) -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "query_index": table.query.astype(np.int64),
            "query_stamp_ns": stamps[table.query].astype(np.int64),
            "match_index": table.match.astype(np.int64),
            "match_stamp_ns": stamps[table.match].astype(np.int64),
            "score": table.score.astype(np.float64),
            "accepted": table.status == STATUS_ACCEPTED,
        }
    )
    for k, name in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
        df[name] = pose[:, k]
    df["inliers"] = pd.array(np.where(inliers >= 0, inliers, 0), dtype="Int64")
    df.loc[inliers < 0, "inliers"] = pd.NA
    df["residual"] = residual
    df["rank"] = table.rank.astype(np.int64)
    df["status"] = table.status.astype(str)
    return df[CANDIDATE_COLUMNS]


def versions() -> dict[str, str]:
    import mcap

    from sgpr_logs import __version__

    out = {
        "sgpr-logs": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pandas": pd.__version__,
        "mcap": getattr(mcap, "__version__", ""),
    }
    try:
        import torch

        out["torch"] = torch.__version__
    except ImportError:
        pass
    return out


def run_detection(
    path: str | Path,
    config: DetectConfig | str | Path | dict | None = None,
    output_dir: str | Path | None = None,
    *,
    write: bool = True,
    progress: Progress | None = None,
    stages: Stages | None = None,
    **overrides: Any,
) -> DetectionResult:
    """The whole run; `detect` returns only its candidate table.

    With `write`, the results folder is checked and staged before any work and swapped in whole at
    the end (`writers.results_dir`): an error or interrupt anywhere leaves the previous results.
    """
    from sgpr_logs.writers.results_dir import detect_inputs, stage_results

    path = Path(path)
    cfg = resolve_config(config, overrides)
    if not path.exists():
        raise SgprError("log not found", path=path)
    out_dir = Path(output_dir) if output_dir is not None else default_output_dir(path)
    input_mcap = input_mcap_path(path) if cfg.with_input else None
    if not write:
        return _run_detection(path, cfg, out_dir, None, input_mcap, progress, stages)
    target = out_dir if output_dir is None else output_dir  # "" is refused there, not taken as "."
    with stage_results(target, "detect", detect_inputs(path, cfg, config), "-o/--output") as staged:
        result = _run_detection(path, cfg, out_dir, staged.path, input_mcap, progress, stages)
        staged.commit()
    result.files = [out_dir / f.relative_to(staged.path) for f in result.files]
    return result


def _run_detection(
    path: Path,
    cfg: DetectConfig,
    out_dir: Path,
    stage_dir: Path | None,
    input_mcap: Path | None,
    progress: Progress | None,
    stages: Stages | None,
) -> DetectionResult:
    """`run_detection` once the output is staged: files go to `stage_dir` (None: nothing written)."""
    from sgpr_logs.config import dump_config
    from sgpr_logs.evaluation import PairAccumulator, Window, evaluate, headline_f1

    progress = progress or NoProgress()
    stages = stages or Stages()
    timer = _Timer()
    write = stage_dir is not None

    with timer("model"):
        model = stages.load_model(cfg)
    kfs, fixed_frame, cloud_topic = _collect_keyframes(path, cfg, stages, model, timer, progress)
    n = len(kfs)
    stamps = np.asarray(kfs.stamps_ns, dtype=np.int64)
    if n and np.any(np.diff(stamps) < 0):
        raise SgprError(
            "keyframe stamps go backwards", path=path, topic=cloud_topic, option="--stamp-source log"
        )
    poses = np.asarray(kfs.poses).reshape(-1, 4, 4)
    E = np.concatenate(kfs.embeddings) if kfs.embeddings else np.zeros((0, 32), dtype=np.float32)
    travelled = travelled_distance(poses[:, :3, 3])
    window = Window(
        cfg.time_window_s,
        cfg.distance_window_m,
        cfg.revisit_radius_m,
        cfg.negative_radius_m,
        cfg.pair_time_gap_s,
    )
    gt = np.asarray(kfs.gt_poses) if kfs.has_gt else None
    n_gt = sum(g is not None for g in kfs.gt_poses)
    if 0 < n_gt < n:
        log.warning(
            "%s: ground truth covers %d of %d keyframes; no evaluation (use --gt-file)", path, n_gt, n
        )
    pairs = PairAccumulator(gt[:, :3, 3], stamps, window) if gt is not None else None

    # Retrieval then verification: SG-PR shortlists `verify_top_k` places per query, the geometric
    # check re-ranks them (see detector.rerank_by_geometry), the best `top_k` are candidates.
    verify = cfg.geometry_check and cfg.verify_top_k > 0
    with timer("score"):
        k = max(cfg.top_k, cfg.verify_top_k) if verify else cfg.top_k
        matches = _search(model, E, stamps, travelled, cfg, pairs, progress, k=k, usable=kfs.usable)
    sgpr_best = matches.best_per_query(n)
    verified_best = None
    with timer("geometry"):
        if verify:
            geo = _geometry(matches, kfs, cfg, progress, every_row=True)
            idx, rank = rerank_by_geometry(matches, geo[0], geo[2], cfg.top_k)
            ranked = matches.take(idx, rank)
            ok_r, pose_r, inliers_r, residual_r = (a[idx] for a in geo)
            best_v, _ = ranked.best_per_query(n)
            conf = np.full(n, np.nan)
            top = ranked.rank == 0
            conf[ranked.query[top]] = verified_confidence(ranked.score[top], ok_r[top], inliers_r[top])
            verified_best = (best_v, conf)
            sel = candidate_rows(ranked, cfg.threshold, cfg.all_queries)
            rows = ranked.take(sel)
            ok, pose, inliers, residual = ok_r[sel], pose_r[sel], inliers_r[sel], residual_r[sel]
        else:
            rows = select_candidates(matches, cfg.threshold, cfg.all_queries)
            ok, pose, inliers, residual = _geometry(rows, kfs, cfg, progress)
        table = decide(rows, cfg.threshold, travelled, cfg.nms_radius_m, ok)
    candidates = _candidate_frame(table, stamps, pose, inliers, residual)
    if gt is None:  # why there is no evaluation, for the CLI to say (and API users to read)
        candidates.attrs["no_evaluation"] = _no_evaluation_reason(kfs.gt_name, n_gt, n)
    keyframes = kfs.frame()
    if verified_best is not None:
        # Each query's best match after the check, so `evaluate` can redo the verified protocol.
        keyframes["verified_match"] = verified_best[0].astype(np.int64)
        keyframes["verified_confidence"] = verified_best[1]

    evaluation = None
    report = None
    if gt is not None:
        with timer("evaluate"):
            best, best_score = sgpr_best
            report = evaluate(
                best,
                best_score,
                gt,
                stamps,
                travelled,
                window,
                pairs=pairs,
                candidates=candidates,
                threshold=cfg.threshold,
                cover_m=max(cfg.nms_radius_m, 1.0),
                verified=verified_best,
            )
            evaluation = report.summary
            evaluation["ground_truth"] = kfs.gt_source

    files: list[Path] = []
    if stage_dir is not None:
        with timer("write"):
            files = _write_outputs(
                stage_dir,
                cfg,
                candidates,
                keyframes,
                kfs,
                E,
                poses,
                stamps,
                fixed_frame,
                evaluation,
                input_mcap,
                path,
                model,
                dump_config(cfg),
            )
        if report is not None:
            with timer("evaluate"):
                files += report.write(stage_dir / "evaluation", cfg.threshold)

    summary = {
        "log": printable(path),
        "output_dir": str(out_dir) if write else None,
        "keyframes": n,
        "candidates": len(candidates),
        "accepted": int(candidates["accepted"].sum()),
        "seconds": {k: round(v, 3) for k, v in timer.seconds.items()},
        "f1_max": None if evaluation is None else headline_f1(evaluation),
        "log_duration_s": float((stamps[-1] - stamps[0]) * 1e-9) if n else 0.0,
        "ground_truth": kfs.gt_source,
    }
    if stage_dir is not None:
        from sgpr_logs.writers.results_dir import write_json

        files.append(write_json(stage_dir / "run.json", {**summary, "versions": versions()}))
    candidates.attrs["summary"] = summary
    return DetectionResult(candidates, keyframes, summary, out_dir if write else None, files, evaluation)


def _write_outputs(
    out_dir: Path,  # the staged folder
    cfg: DetectConfig,
    candidates: pd.DataFrame,
    keyframes: pd.DataFrame,
    kfs: Keyframes,
    E: np.ndarray,
    poses: np.ndarray,
    stamps: np.ndarray,
    fixed_frame: str,
    evaluation: dict | None,
    input_mcap: Path | None,
    path: Path,
    model,
    config_text: str,
) -> list[Path]:
    from sgpr_logs.writers.atomic_files import atomic_write
    from sgpr_logs.writers.csv_tables import write_candidates, write_keyframes
    from sgpr_logs.writers.g2o import write_g2o
    from sgpr_logs.writers.trajectory import write_keyframe_trajectories

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    with atomic_write(out_dir / "config.yaml", "w") as f:
        f.write(config_text)
    files.append(out_dir / "config.yaml")
    files.append(write_candidates(out_dir / "loop_candidates.csv", candidates))
    files.append(write_keyframes(out_dir / "keyframes.csv", keyframes))
    files += write_keyframe_trajectories(out_dir, keyframes)  # keyframes.tum, keyframes_gt.tum
    with atomic_write(out_dir / "embeddings.npy", "wb") as f:
        np.save(f, E, allow_pickle=False)
    files.append(out_dir / "embeddings.npy")
    acc = candidates[candidates["accepted"]]
    loops = []
    for q, m, *vals in acc[["query_index", "match_index", "x", "y", "z", "qx", "qy", "qz", "qw"]].itertuples(
        index=False
    ):
        if np.isfinite(vals).all():
            T = _pose_matrices(pd.DataFrame([vals], columns=["x", "y", "z", "qx", "qy", "qz", "qw"]))[0]
        else:  # no geometric estimate: the odometry's relative pose is the best guess
            T = relative_pose(poses[q], poses[m])
        loops.append((int(q), int(m), T))
    files.append(write_g2o(out_dir / "posegraph.g2o", poses, loops))
    if cfg.write_mcap or input_mcap is not None:
        from sgpr_logs.writers.mcap_channels import write_loops_mcap

        metadata = {
            "config": config_text,
            "versions": json.dumps(versions(), sort_keys=True),
            "input": printable(path),
            "model": str(getattr(model, "source", "") or cfg.weights or "default"),
            "frame_id": fixed_frame,
        }
        common: dict[str, Any] = dict(
            frame_id=fixed_frame,
            stamps_ns=stamps,
            poses=poses,
            graphs=kfs.graphs,
            candidates=candidates,
            metadata=metadata,
            summary=evaluation,
        )
        if cfg.write_mcap:
            files.append(write_loops_mcap(out_dir / "loops.mcap", **common))
        if input_mcap is not None:
            files.append(
                write_loops_mcap(
                    out_dir / f"{input_mcap.stem}.with_loops.mcap", input_mcap=input_mcap, **common
                )
            )
    return files


def detect(
    path: str | Path,
    config: DetectConfig | str | Path | dict | None = None,
    output_dir: str | Path | None = None,
    **overrides: Any,
) -> pd.DataFrame:
    """Loop-closure candidates of a log as a DataFrame (columns as loop_candidates.csv).

    `config` is a DetectConfig, a YAML / TOML path or a mapping; keyword overrides set DetectConfig
    fields (`threshold=0.8`) or reader options (`gt_file="gt.txt"`). Outputs are written to
    `output_dir` (default `<log stem>.sgpr/` beside the log) unless `write=False`. The run's summary
    (keyframes, timings, F1-max) is in `df.attrs["summary"]`.
    """
    return run_detection(path, config, output_dir, **overrides).candidates


# -- evaluate an existing results folder ---------------------------------------------------------


def evaluate_results(
    results_dir: str | Path,
    gt_file: str | Path | None = None,
    model=None,
    write: bool = True,
    *,
    gt_frame: str | None = None,
    log: str | Path | None = None,
) -> dict:
    """Re-evaluate a results folder (keyframes.csv, embeddings.npy, config.yaml) without detection.

    Ground truth from `gt_file` (poses of `gt_frame`, taken to the LiDAR by the TF of `log`,
    default the run's log), else the gt_* columns that detect wrote into keyframes.csv. The
    verified protocol uses the best verified match per keyframe that detect wrote there.
    """
    from sgpr_logs import ground_truth
    from sgpr_logs.evaluation import PairAccumulator, Window, evaluate
    from sgpr_logs.writers.csv_tables import read_candidates

    d = Path(results_dir)
    needed = ["keyframes.csv", "embeddings.npy", "config.yaml", "loop_candidates.csv"]
    missing = [n for n in needed if not (d / n).is_file()]
    if missing:
        raise SgprError(
            f"not a complete detect results folder (missing {', '.join(missing)})",
            path=d,
            option="RESULTS_DIR written by `sgpr-logs detect`",
        )
    if write:
        from sgpr_logs.writers.results_dir import check_output

        check_output(d, "detect", [gt_file], "RESULTS_DIR")  # before the work, and again at the end
    cfg = load_config(d / "config.yaml")
    keyframes = pd.read_csv(d / "keyframes.csv")
    if gt_file is not None and gt_frame is None and str(gt_file) == str(cfg.read.get("gt_file")):
        gt_frame = cfg.read.get("gt_frame")  # the run's own file: in the frame the run said
    if gt_frame and gt_file is None:
        raise ConfigError("--gt-frame names the frame of a --gt-file, and there is none", option="--gt-file")
    if gt_file is not None:
        gt, gt_info = ground_truth.file_ground_truth(
            Path(gt_file), keyframes, frame=gt_frame, results_dir=d, read=cfg.read, log=log
        )
    elif "gt_x" in keyframes.columns:
        gt, gt_info = _pose_matrices(keyframes, "gt_"), ground_truth.recorded_ground_truth(d)
    else:
        raise PoseError("no ground truth: the run had none", path=d, option="--gt-file")
    E = np.load(d / "embeddings.npy", allow_pickle=False)
    if len(E) != len(keyframes):
        raise SgprError("embeddings.npy and keyframes.csv disagree in length", path=d)
    stamps = keyframes["stamp_ns"].to_numpy(np.int64)
    travelled = travelled_distance(keyframes[["x", "y", "z"]].to_numpy(float))
    window = Window(
        cfg.time_window_s,
        cfg.distance_window_m,
        cfg.revisit_radius_m,
        cfg.negative_radius_m,
        cfg.pair_time_gap_s,
    )
    if model is None:
        model = _real_load_model(cfg)
    pairs = PairAccumulator(gt[:, :3, 3], stamps, window)
    usable = keyframes["nodes"].to_numpy() > 0 if "nodes" in keyframes.columns else None
    matches = _search(model, E, stamps, travelled, cfg, pairs, usable=usable)  # as detect searched
    best, best_score = matches.best_per_query(len(E))
    verified = None
    if {"verified_match", "verified_confidence"} <= set(keyframes.columns):
        verified = (
            keyframes["verified_match"].to_numpy(np.int64),
            keyframes["verified_confidence"].to_numpy(np.float64),
        )
    report = evaluate(
        best,
        best_score,
        gt,
        stamps,
        travelled,
        window,
        pairs=pairs,
        candidates=read_candidates(d / "loop_candidates.csv"),
        threshold=cfg.threshold,
        cover_m=max(cfg.nms_radius_m, 1.0),
        verified=verified,
    )
    report.summary["ground_truth"] = gt_info
    if write:
        from sgpr_logs.writers.results_dir import stage_results

        with stage_results(d, "detect", [gt_file], "RESULTS_DIR") as staged:
            staged.keep_from_final(lambda f: not f.startswith("evaluation/"))
            report.write(staged.path / "evaluation", cfg.threshold)
            staged.commit({"evaluated": {"gt_file": None if gt_file is None else str(gt_file)}})
    return report.summary
