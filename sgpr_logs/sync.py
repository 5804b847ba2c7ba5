"""The pose of the LiDAR at each scan stamp: pose streams, TF chains and static extrinsics.

Pose and TF samples are small, so one pass gathers them into arrays (about 60 bytes a sample);
clouds are then streamed one at a time. A pose is interpolated between its two neighbouring
samples (linear translation, scipy Slerp rotation); a scan outside a stream's time range by more
than `ReadOptions.pose_tolerance_s` is skipped with a warning, never extrapolated.
"""

from __future__ import annotations

import logging
from array import array
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from sgpr_logs.errors import PoseError
from sgpr_logs.records import PosedScan, PoseSample, Scan

log = logging.getLogger(__name__)


def _matrix(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    m[:3, 3] = translation
    return m


def invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


class PoseTrack:
    """One transform parent <- child over time (a single static sample is valid at all times)."""

    def __init__(
        self,
        parent: str,
        child: str,
        stamps_ns: np.ndarray,
        translations: np.ndarray,
        quaternions: np.ndarray,
        *,
        static: bool = False,
        source: str = "",
    ) -> None:
        from scipy.spatial.transform import Rotation, Slerp

        order = np.argsort(stamps_ns, kind="stable")
        stamps = np.asarray(stamps_ns, dtype=np.int64)[order]
        # Slerp needs strictly increasing times: of repeated stamps keep the last sample written.
        last_of_run = np.ones(stamps.shape[0], dtype=bool)
        last_of_run[:-1] = stamps[1:] != stamps[:-1]
        idx = order[last_of_run]
        self.parent, self.child, self.static, self.source = parent, child, static, source
        self.stamps = stamps[last_of_run]
        self.translations = np.asarray(translations, dtype=np.float64)[idx]
        self.quaternions = np.asarray(quaternions, dtype=np.float64)[idx]
        if self.stamps.size == 0:
            raise PoseError(f"no samples for {parent} -> {child}", topic=source or None)
        self._t0 = int(self.stamps[0])
        self._slerp = None
        if self.stamps.size > 1 and not static:
            seconds = (self.stamps - self._t0) * 1e-9
            self._slerp = Slerp(seconds, Rotation.from_quat(self.quaternions))

    @property
    def start_ns(self) -> int:
        return int(self.stamps[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps[-1])

    def __len__(self) -> int:
        return int(self.stamps.size)

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """T_parent_child at the stamp; None when outside the range by more than the tolerance."""
        if self.static:
            return _matrix(self.translations[-1], self.quaternions[-1])
        if stamp_ns <= self.stamps[0]:
            if self.stamps[0] - stamp_ns > tolerance_ns:
                return None
            return _matrix(self.translations[0], self.quaternions[0])
        if stamp_ns >= self.stamps[-1]:
            if stamp_ns - self.stamps[-1] > tolerance_ns:
                return None
            return _matrix(self.translations[-1], self.quaternions[-1])
        i = int(np.searchsorted(self.stamps, stamp_ns, side="right"))
        t_a, t_b = self.stamps[i - 1], self.stamps[i]
        w = float(stamp_ns - t_a) / float(t_b - t_a)
        T = np.eye(4)
        T[:3, 3] = (1.0 - w) * self.translations[i - 1] + w * self.translations[i]
        assert self._slerp is not None
        T[:3, :3] = self._slerp((stamp_ns - self._t0) * 1e-9).as_matrix()
        return T


class _EdgeSamples:
    """Compact accumulation of one edge's samples while a log streams by."""

    def __init__(self) -> None:
        self.stamps = array("q")
        self.values = array("d")
        self.static = False
        self.source = ""

    def add(self, s: PoseSample) -> None:
        self.stamps.append(int(s.stamp_ns))
        self.values.extend((*s.translation.tolist(), *s.rotation_xyzw.tolist()))
        self.static = self.static or s.is_static
        self.source = self.source or s.topic

    def track(self, parent: str, child: str) -> PoseTrack:
        v = np.frombuffer(self.values, dtype=np.float64).reshape(-1, 7)
        stamps = np.frombuffer(self.stamps, dtype=np.int64)
        return PoseTrack(parent, child, stamps, v[:, :3], v[:, 3:], static=self.static, source=self.source)


class TfTree:
    """TF frames as a tree (each child has one parent); transforms between any two connected frames."""

    def __init__(self, tracks: Iterable[PoseTrack]) -> None:
        self.edges: dict[str, PoseTrack] = {}
        for tr in tracks:
            prev = self.edges.get(tr.child)
            if prev is not None and prev.parent != tr.parent:
                keep = tr if len(tr) > len(prev) else prev
                log.warning(
                    "TF frame %s has two parents (%s, %s); using %s",
                    tr.child,
                    prev.parent,
                    tr.parent,
                    keep.parent,
                )
                tr = keep
            self.edges[tr.child] = tr

    @classmethod
    def from_samples(cls, samples: Iterable[PoseSample]) -> TfTree:
        acc: dict[tuple[str, str], _EdgeSamples] = {}
        for s in samples:
            if not s.parent_frame or not s.child_frame or s.parent_frame == s.child_frame:
                continue
            acc.setdefault((s.parent_frame, s.child_frame), _EdgeSamples()).add(s)
        return cls(e.track(p, c) for (p, c), e in acc.items())

    @property
    def frames(self) -> set[str]:
        return set(self.edges) | {t.parent for t in self.edges.values()}

    def path_to_root(self, frame: str) -> list[str]:
        out = [frame]
        while out[-1] in self.edges:
            nxt = self.edges[out[-1]].parent
            if nxt in out:
                raise PoseError(f"TF frames form a cycle through {nxt}")
            out.append(nxt)
        return out

    def root_of(self, frame: str) -> str:
        return self.path_to_root(frame)[-1]

    def _up(self, chain: list[str], stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        """T_top_bottom along chain [bottom, ..., top]."""
        T = np.eye(4)
        for child in chain[:-1]:
            step = self.edges[child].at(stamp_ns, tol_ns)
            if step is None:
                return None
            T = step @ T
        return T

    def connected(self, a: str, b: str) -> bool:
        return self.root_of(a) == self.root_of(b)

    def transform(self, target: str, source: str, stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        """T_target_source at the stamp; None when a link is out of its time range.

        Raises PoseError when the frames are not connected."""
        if target == source:
            return np.eye(4)
        up_s = self.path_to_root(source)
        up_t = self.path_to_root(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise PoseError(f"TF has no chain between {target} and {source}")
        T_c_s = self._up(up_s[: up_s.index(common) + 1], stamp_ns, tol_ns)
        T_c_t = self._up(up_t[: up_t.index(common) + 1], stamp_ns, tol_ns)
        if T_c_s is None or T_c_t is None:
            return None
        return invert(T_c_t) @ T_c_s

    def chain_range(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps at which every dynamic link between the frames has samples."""
        links = [f for f in self.path_to_root(source) if f in self.edges]
        links += [f for f in self.path_to_root(target) if f in self.edges]
        dyn = [self.edges[f] for f in set(links) if not self.edges[f].static]
        if not dyn:
            return None
        return max(t.start_ns for t in dyn), min(t.end_ns for t in dyn)


@dataclass
class _PoseSource:
    """Pose of the LiDAR frame for a scan: a stream (or TF chain) times the extrinsic."""

    name: str
    fixed_frame: str
    track: PoseTrack | None  # None: the TF chain alone
    tf: TfTree
    tol_ns: int
    by_index: np.ndarray | None = None  # KITTI: (M, 4, 4) per scan index
    of_lidar: bool = False  # a pose file: the poses are the LiDAR's own, no extrinsic

    def __post_init__(self) -> None:
        self._warned: set[str] = set()
        self.skipped = 0

    def _extrinsic(self, body: str, frame: str, stamp_ns: int) -> np.ndarray | None:
        """T_body_frame from TF; identity (with one warning) when TF does not link them."""
        if body == frame or not frame:
            return np.eye(4)
        if not body:
            if "" not in self._warned:
                self._warned.add("")
                log.warning(
                    "%s names no child frame (PoseStamped); taking it as the pose of %s", self.name, frame
                )
            return np.eye(4)
        if body in self.tf.frames and frame in self.tf.frames and self.tf.connected(body, frame):
            return self.tf.transform(body, frame, stamp_ns, self.tol_ns)
        key = f"{body}->{frame}"
        if key not in self._warned:
            self._warned.add(key)
            log.warning(
                "%s: TF does not link the pose frame %s to the cloud frame %s; taking the LiDAR at %s",
                self.name,
                body,
                frame,
                body,
            )
        return np.eye(4)

    def pose(self, scan: Scan) -> np.ndarray | None:
        if self.by_index is not None:
            if scan.index >= self.by_index.shape[0]:
                return None
            return self.by_index[scan.index]
        if self.track is None:
            return self.tf.transform(self.fixed_frame, scan.frame_id, scan.stamp_ns, self.tol_ns)
        T_fixed_body = self.track.at(scan.stamp_ns, self.tol_ns)
        if T_fixed_body is None or self.of_lidar:
            return T_fixed_body
        T_body_lidar = self._extrinsic(self.track.child, scan.frame_id, scan.stamp_ns)
        if T_body_lidar is None:
            return None
        return T_fixed_body @ T_body_lidar

    def range_text(self, scan: Scan) -> str:
        if self.by_index is not None:
            return f"scan indices 0..{self.by_index.shape[0] - 1}"
        if self.track is not None:
            return f"[{self.track.start_ns}, {self.track.end_ns}] ns"
        span = self.tf.chain_range(self.fixed_frame, scan.frame_id)
        return "the TF chain's range" if span is None else f"[{span[0]}, {span[1]}] ns"


def _track_from_samples(samples: list[PoseSample], topic: str) -> PoseTrack:
    parents = {s.parent_frame for s in samples}
    children = {s.child_frame for s in samples}
    if len(parents) > 1 or len(children) > 1:
        log.warning(
            "%s: samples in several frames (%s -> %s); using all", topic, sorted(parents), sorted(children)
        )
    acc = _EdgeSamples()
    for s in samples:
        acc.add(s)
    return acc.track(samples[-1].parent_frame, samples[-1].child_frame)


def _file_source(path: str, name: str, tf: TfTree, tol_ns: int, option: str) -> _PoseSource:
    from sgpr_logs.reader.pose_files import read_pose_file

    table = read_pose_file(path, option=option)
    if table.stamps_ns is None:
        mats = np.stack([_matrix(t, q) for t, q in zip(table.translations, table.quaternions, strict=True)])
        return _PoseSource(name, "file", None, tf, tol_ns, by_index=mats)
    track = PoseTrack("file", "", table.stamps_ns, table.translations, table.quaternions, source=str(path))
    return _PoseSource(name, "file", track, tf, tol_ns, of_lidar=True)


def _topic_source(topic: str, samples: list[PoseSample], tf: TfTree, tol_ns: int, log_path, option: str):
    if not samples:
        raise PoseError("the pose topic has no valid pose samples", path=log_path, topic=topic, option=option)
    track = _track_from_samples(samples, topic)
    return _PoseSource(topic, track.parent, track, tf, tol_ns)


def pose_sources(log_) -> tuple[_PoseSource, _PoseSource | None]:
    """The pose and ground-truth sources of a log, from one pass over its pose and TF topics."""
    roles = log_.roles
    tol_ns = round(log_.options.pose_tolerance_s * 1e9)
    topics = set(roles.tf_topics)
    if roles.pose_source == "topic" and roles.pose_topic:
        topics.add(roles.pose_topic)
    if roles.gt_source == "topic" and roles.gt_topic:
        topics.add(roles.gt_topic)
    by_topic: dict[str, list[PoseSample]] = {t: [] for t in topics}
    tf_samples: list[PoseSample] = []
    pose_topics = {roles.pose_topic, roles.gt_topic} - {None}
    for s in log_.pose_samples(sorted(topics)) if topics else ():
        if s.topic in pose_topics:
            by_topic[s.topic].append(s)
        else:
            tf_samples.append(s)
    tf = TfTree.from_samples(tf_samples)

    if roles.pose_source == "none":
        raise PoseError(
            "the log has no pose topic and no TF", path=log_.path, option="--pose-topic or --pose-file"
        )
    if roles.pose_source == "file":
        pose = _file_source(roles.pose_file, "pose file", tf, tol_ns, "--pose-file")
    elif roles.pose_source == "topic":
        pose = _topic_source(
            roles.pose_topic, by_topic[roles.pose_topic], tf, tol_ns, log_.path, "--pose-topic"
        )
    else:
        frame = log_.cloud_frame()
        if not frame or frame not in tf.frames:
            known = ", ".join(sorted(tf.frames)) or "none"
            raise PoseError(
                f"the cloud frame {frame!r} is not in the TF tree (frames: {known})",
                path=log_.path,
                option="--pose-topic",
            )
        pose = _PoseSource("TF", tf.root_of(frame), None, tf, tol_ns)

    gt: _PoseSource | None = None
    if roles.gt_source == "file":
        gt = _file_source(roles.gt_file, "gt file", tf, tol_ns, "--gt-file")
    elif roles.gt_source == "topic":
        gt = _topic_source(roles.gt_topic, by_topic[roles.gt_topic], tf, tol_ns, log_.path, "--gt-topic")
    return pose, gt


def posed_scans(log_) -> Iterator[PosedScan]:
    """Scans with `pose` = T_fixed_lidar (fixed frame of the pose role) and `gt_pose` =
    T_world_lidar of the ground truth (or None). Scans without a pose, and empty clouds, are
    skipped with a warning."""
    pose_src, gt_src = pose_sources(log_)
    skipped_pose = skipped_empty = missing_gt = 0
    first_skip: str | None = None
    for scan in log_.scans():
        if scan.num_points == 0:
            skipped_empty += 1
            continue
        pose = pose_src.pose(scan)
        if pose is None:
            skipped_pose += 1
            if first_skip is None:
                first_skip = f"scan {scan.index} at {scan.stamp_ns} ns is outside {pose_src.range_text(scan)}"
                log.warning("%s: %s of %s; skipped, not extrapolated", log_.path, first_skip, pose_src.name)
            continue
        gt_pose = None
        if gt_src is not None:
            gt_pose = gt_src.pose(scan)
            if gt_pose is None:
                missing_gt += 1
        extras = {"fixed_frame": pose_src.fixed_frame}
        if gt_src is not None:
            extras["gt_frame"] = gt_src.fixed_frame
        yield PosedScan(scan=scan, pose=pose, gt_pose=gt_pose, extras=extras)
    if skipped_pose:
        log.warning(
            "%s: %d scans skipped: outside the time range of %s", log_.path, skipped_pose, pose_src.name
        )
    if skipped_empty:
        log.warning("%s: %d empty clouds skipped", log_.path, skipped_empty)
    if missing_gt and gt_src is not None:
        log.warning("%s: %d scans have no ground-truth pose (outside %s)", log_.path, missing_gt, gt_src.name)
