"""The posed-scan stream: clouds held, undecoded, until their poses are known, then placed."""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterator
from functools import partial
from typing import TYPE_CHECKING

from sgpr_logs.errors import CloudError
from sgpr_logs.keyframes import ScanFilter
from sgpr_logs.records import PosedScan, PoseSample, Scan
from sgpr_logs.sync.sources import CloudHead, PoseInputs

if TYPE_CHECKING:
    from sgpr_logs.reader.log import CloudMessage, Log

log = logging.getLogger(__name__)


# Clouds held, undecoded, while their pose samples are still to come: at most this many, spanning
# at most this long (each holds its message, a few MB, alive).
PENDING_CLOUDS = 50
PENDING_SECONDS = 2.0


class _Placer:
    """Gives clouds their pose as they are released, counting what it skips."""

    def __init__(self, log_: Log, inputs: PoseInputs, keep: ScanFilter | None) -> None:
        self.log_, self.inputs, self.keep = log_, inputs, keep
        self.skipped_pose = self.skipped_empty = self.missing_gt = self.posed = 0
        self.clouds = self.yielded = 0
        self.topic = ""
        self.first_skip: str | None = None
        self.frame = ""

    def place(self, head: CloudHead, decode: Callable[[], Scan | None]) -> Iterator[PosedScan]:
        """`head`: stamp_ns, frame_id, index and num_points of a cloud; `decode` gives its Scan."""
        self.frame = self.frame or head.frame_id
        self.topic = self.topic or head.topic
        self.clouds += 1
        if head.num_points == 0:
            self.skipped_empty += 1
            return
        pose_src = self.inputs.pose_source(head.frame_id)
        pose = None if pose_src is None else pose_src.pose(head)
        if pose is None:
            self.skipped_pose += 1
            if self.first_skip is None:
                where = "the pose source's range" if pose_src is None else pose_src.range_text(head)
                name = "the pose source" if pose_src is None else pose_src.name
                self.first_skip = f"scan {head.index} at {head.stamp_ns} ns is outside {where}"
                log.warning("%s: %s of %s; skipped, not extrapolated", self.log_.path, self.first_skip, name)
            return
        self.posed += 1
        gt_src = self.inputs.gt_source()
        gt_pose = None
        if gt_src is not None:
            gt_pose = gt_src.pose(head)
            self.missing_gt += gt_pose is None
        if self.keep is not None and not self.keep(int(head.stamp_ns), pose, int(head.index)):
            return
        scan = decode()
        if scan is None or scan.num_points == 0:
            self.skipped_empty += scan is not None
            if self.keep is not None:  # kept on its pose, but there is nothing to keep
                self.keep.retract()
            return
        extras = {"fixed_frame": pose_src.fixed_frame}  # type: ignore[union-attr]
        if gt_src is not None:
            from sgpr_logs.ground_truth import describe_source

            extras["gt_frame"] = gt_src.fixed_frame
            extras["ground_truth"] = describe_source(gt_src, head.frame_id)
        self.yielded += 1
        yield PosedScan(scan=scan, pose=pose, gt_pose=gt_pose, extras=extras)

    def finish(self) -> None:
        path = self.log_.path
        if self.posed == 0:
            self.inputs.pose_source(self.frame, final=True)  # the reason, when there is one
        if self.inputs.roles.gt_source == "topic":
            self.inputs.gt_source(final=True)
        if self.yielded == 0 and self.skipped_empty and not self.skipped_pose:
            from sgpr_logs.reader.pointcloud2 import MAX_COORD_M

            raise CloudError(
                f"none of the {self.clouds} clouds holds a valid point: all points of all clouds "
                f"are NaN, inf or farther than {MAX_COORD_M:g} m (or the clouds have width x height 0); "
                "nothing to build graphs from; is --cloud-topic the LiDAR's cloud (fields x, y, z)?",
                path=path,
                topic=self.topic or None,
                option="--cloud-topic",
            )
        pose_src = self.inputs.pose_source(self.frame)
        if self.skipped_pose:
            name = pose_src.name if pose_src is not None else "the pose source"
            log.warning("%s: %d scans skipped: outside the time range of %s", path, self.skipped_pose, name)
        if self.skipped_empty:
            log.warning(
                "%s: %d empty clouds skipped (no point, or every point NaN, inf or out of range)",
                path,
                self.skipped_empty,
            )
        gt_src = self.inputs.gt_source()
        if self.missing_gt and gt_src is not None:
            log.warning(
                "%s: %d scans have no ground-truth pose (outside %s)", path, self.missing_gt, gt_src.name
            )


def posed_scans(log_: Log, keep: ScanFilter | None = None) -> Iterator[PosedScan]:
    """Scans with `pose` = T_fixed_lidar (fixed frame of the pose role) and `gt_pose` =
    T_world_lidar of the ground truth (or None). Scans without a pose, and empty clouds, are
    skipped with a warning.

    `keep(stamp_ns, pose, index)`, when given, is asked for every placed cloud in order before its
    points are decoded; only the clouds it keeps are decoded and yielded (keyframing this way
    skips decoding the others). A kept cloud that decodes empty or not at all is handed back
    through `keep.retract()` (a keyframer takes the keyframe back).

    The log is read once: clouds wait, undecoded, until the pose streams have samples past their
    stamp (at most PENDING_CLOUDS of them, over at most PENDING_SECONDS). A log whose clouds must
    be paired with a label topic is read twice instead (poses first), as is one posed by a TF
    chain.
    """
    inputs = PoseInputs(log_)
    placer = _Placer(log_, inputs, keep)
    roles = log_.roles
    if roles.label_topic or roles.pose_source == "tf":
        # A label topic needs its pairing; a TF chain can gain links (a new root) at any time.
        yield from _two_passes(log_, placer, 0)
        return
    pending: deque[CloudMessage] = deque()
    span_ns = round(PENDING_SECONDS * 1e9)
    again_from: int | None = None
    items = log_.cloud_and_pose_stream(inputs.topics)
    try:
        for item in items:
            if isinstance(item, PoseSample):
                inputs.add(item)
            else:
                pending.append(item)
            while pending:
                head = pending[0]
                if inputs.covers(head.stamp_ns, head.frame_id):
                    pending.popleft()
                    yield from placer.place(head, partial(log_.scan_of, head))
                elif len(pending) > PENDING_CLOUDS or pending[-1].stamp_ns - head.stamp_ns > span_ns:
                    again_from = head.index
                    break
                else:
                    break
            if again_from is not None:
                break
    finally:
        items.close()
    if again_from is None:
        inputs.finish()
        while pending:  # the end of the log: these have every sample there is
            head = pending.popleft()
            yield from placer.place(head, partial(log_.scan_of, head))
        placer.finish()
        return
    log.info(
        "%s: the poses of cloud %d did not come within %d clouds or %.1f s (a late /tf_static, or "
        "a lagging or missing pose stream); reading the poses first, then the clouds from it on",
        log_.path,
        again_from,
        PENDING_CLOUDS,
        PENDING_SECONDS,
    )
    pending.clear()
    placer.inputs = PoseInputs(log_)
    yield from _two_passes(log_, placer, again_from)


def _given(scan: Scan) -> Scan:
    """`decode` of a scan already decoded."""
    return scan


def _two_passes(log_: Log, placer: _Placer, first_index: int) -> Iterator[PosedScan]:
    """Every pose sample first, then the clouds from `first_index` on (a label topic's pairing
    needs `scans()`; otherwise undecoded clouds, so `keep` still spares decoding)."""
    inputs = placer.inputs
    for s in log_.pose_samples(inputs.topics) if inputs.topics else ():
        inputs.add(s)
    inputs.finish()
    inputs.pose_source(log_.cloud_frame() or "", final=True)
    inputs.gt_source(final=True)
    if log_.roles.label_topic:
        for scan in log_.scans():
            if scan.index >= first_index:
                yield from placer.place(scan, partial(_given, scan))
    else:
        for cloud in log_.cloud_and_pose_stream([]):  # no pose topics: clouds only
            if not isinstance(cloud, PoseSample) and cloud.index >= first_index:
                yield from placer.place(cloud, partial(log_.scan_of, cloud))
    placer.finish()
