"""Keyframe collection: stream the log once, keep a graph, an embedding, the pose and the stamp
per keyframe (`Keyframes`), then check what the log gave (`keyframe_checks`)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sgpr_logs import keyframe_checks as checks
from sgpr_logs.config import DetectConfig
from sgpr_logs.errors import PoseError
from sgpr_logs.pipeline import workers
from sgpr_logs.pipeline.keyframes import Keyframes
from sgpr_logs.pipeline.stages import EMBED_BATCH, PlaceModel, Progress, ScanLog, Stages, Timer
from sgpr_logs.records import NodeGraph, PosedScan

if TYPE_CHECKING:
    from sgpr_logs.reader.topic_roles import TopicRoles
    from sgpr_logs.registration import VerificationClouds


def collect_keyframes(
    path: Path,
    cfg: DetectConfig,
    stages: Stages,
    model: PlaceModel,
    timer: Timer,
    progress: Progress,
    clouds: VerificationClouds | None = None,
) -> tuple[Keyframes, str, str]:
    """(keyframes, fixed frame, cloud topic) of the log at `path`; with `clouds` each keyframe's
    verification cloud is built into it while its scan is decoded (registration)."""
    with timer("read"):
        the_log = stages.open_log(path, cfg.read)
    roles = the_log.roles
    cloud_topic = roles.cloud_topic
    collector = KeyframeCollector(cfg, stages, model, timer, progress, clouds)
    try:
        progress.start("read", _scan_count(the_log))
        fixed_frame = collector.stream(the_log, path, cloud_topic)
    finally:
        progress.finish("read")
        the_log.close()
    if collector.n_scans == 0:
        raise PoseError(
            "no scan could be given a pose",
            path=path,
            topic=cloud_topic,
            option="--pose-topic or --pose-file",
        )
    kfs = collector.kfs
    pose_source, pose_option = checks.pose_description(roles)
    ctx = checks.Context(
        path,
        cloud_topic,
        pose_source,
        pose_option,
        cfg.read.stamp_source,
        cfg.graph.label_map,
        cfg.read.label_field,
        {
            "--keyframe-distance": cfg.keyframes.distance_m,
            "--keyframe-angle": cfg.keyframes.angle_deg,
            "--keyframe-time": cfg.keyframes.time_s,
        },
    )
    checks.check_motion(collector.motion, len(kfs), ctx)
    graph_nodes = np.asarray([len(g.classes) for g in kfs.graphs])
    kfs.usable = checks.check_graphs(graph_nodes, collector.label_samples, ctx)
    kfs.gt_name = _gt_description(roles)
    return kfs, fixed_frame, cloud_topic


class KeyframeCollector:
    """The streaming state of one read: the keyframe filter `posed_scans` asks (`__call__`,
    `retract`), the clouds waiting for their graphs, the graphs waiting for their embedding.

    Graphs are built by `cfg.workers` processes while this one reads (`workers.GraphPool`); results
    are taken in keyframe order, and at most `INFLIGHT_PER_WORKER * workers` clouds wait at a time.
    """

    def __init__(
        self,
        cfg: DetectConfig,
        stages: Stages,
        model: PlaceModel,
        timer: Timer,
        progress: Progress,
        clouds: VerificationClouds | None = None,
    ) -> None:
        self.cfg, self.stages, self.model, self.timer, self.progress = cfg, stages, model, timer, progress
        self.clouds = clouds
        self.n_kept = 0  # keyframes read so far: the index of the next one
        self.kfs = Keyframes()
        self.motion = checks.Motion()
        self.label_samples: list[np.ndarray] = []
        self.n_scans = 0
        self.is_kf = stages.keyframer(cfg)
        self.graph_of = stages.build_graph(cfg)
        self.pending: list[NodeGraph] = []  # graphs not embedded yet
        self.inflight: deque = deque()  # (record, graph job) in keyframe order
        self.pool: workers.GraphPool | None = None

    def __call__(self, stamp_ns: int, pose: np.ndarray, index: int) -> bool:
        """Asked for every placed scan, before its points are decoded: is it a keyframe?"""
        self.n_scans += 1
        self.progress.advance("read")
        t0 = time.perf_counter()
        self.motion.observe(stamp_ns, pose)
        kept = self.is_kf(stamp_ns, pose, index)
        self.timer.seconds["keyframes"] += time.perf_counter() - t0
        return kept

    def retract(self) -> None:
        """The last kept scan's cloud turned out empty: it is no keyframe after all."""
        self.is_kf.retract()

    def stream(self, the_log: ScanLog, path: Path, cloud_topic: str) -> str:
        """Read every scan, keep the keyframes; the log's fixed frame."""
        from sgpr_logs.label_maps import scan_labels

        fixed_frame = "map"
        self.pool = pool = workers.GraphPool(self.graph_of, self.cfg.workers)
        max_inflight = workers.INFLIGHT_PER_WORKER * self.cfg.workers
        try:
            scans = _named_pose_errors(self.stages.posed_scans(the_log, self), path, cloud_topic)
            while True:
                with self.timer("read"):
                    ps = next(scans, None)
                if ps is None:
                    break
                if not self.kfs.stamps_ns and not self.inflight:
                    fixed_frame = str(ps.extras.get("fixed_frame") or "map")
                scan = ps.scan
                self.kfs.gt_source = ps.extras.get("ground_truth", self.kfs.gt_source)
                labels = scan_labels(scan, path, cloud_topic)
                record = (
                    int(scan.stamp_ns),
                    int(scan.index),
                    np.asarray(ps.pose, dtype=np.float64),
                    None if ps.gt_pose is None else np.asarray(ps.gt_pose, dtype=np.float64),
                    int(scan.num_points),
                    checks.label_sample(labels),
                )
                self.inflight.append((record, pool.submit(scan.xyz, labels)))
                if self.clouds is not None:  # while the points are decoded: they are not kept
                    with self.timer("clouds"):
                        self.clouds.add(self.n_kept, scan.xyz)
                self.n_kept += 1
                del ps, scan, labels  # the cloud lives on only in the graph builder's queue
                self._take(max_inflight)
            self._take(0)
            self._flush()
        finally:
            pool.shutdown()
        return fixed_frame

    def _take(self, limit: int) -> None:
        """Keep the oldest keyframes whose graphs are built until at most `limit` wait."""
        kfs = self.kfs
        while len(self.inflight) > limit:
            (stamp, scan_index, pose, gt_pose, points, sample), job = self.inflight.popleft()
            assert self.pool is not None
            graph, seconds = self.pool.result(job)
            self.timer.seconds["graphs"] += seconds
            kfs.stamps_ns.append(stamp)
            kfs.scan_index.append(scan_index)
            kfs.poses.append(pose)
            kfs.gt_poses.append(gt_pose)
            kfs.graphs.append(graph)
            kfs.points.append(points)
            if len(self.label_samples) < checks.MAX_SAMPLED_KEYFRAMES:
                self.label_samples.append(sample)
            self.pending.append(graph)
            if len(self.pending) >= EMBED_BATCH:
                self._flush()

    def _flush(self) -> None:
        if self.pending:
            with self.timer("embed"):
                # One network batch per flush: larger batches embed about twice as fast as 64.
                E = self.model.embed_graphs(self.pending, batch=EMBED_BATCH)
                self.kfs.embeddings.append(np.asarray(E, dtype=np.float32))
            self.pending.clear()


def _named_pose_errors(scans: Iterator[PosedScan], path: Path, cloud_topic: str) -> Iterator[PosedScan]:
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


def _scan_count(the_log: ScanLog) -> int | None:
    """The cloud topic's message count from the log's index; None where the index counts nothing
    (an MCAP summary without per-channel counts): the bar then just counts."""
    info = the_log.topics().get(the_log.roles.cloud_topic)
    return info.count if info is not None and info.count > 0 else None


def _gt_description(roles: TopicRoles) -> str | None:
    """The ground truth the log's roles name ("/gt/odom", "the file gt.txt"), None for none."""
    if roles.gt_source == "topic":
        return roles.gt_topic or "the ground-truth topic"
    if roles.gt_source == "file":
        return f"the file {roles.gt_file}"
    return None
