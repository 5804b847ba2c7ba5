"""The pose of the LiDAR at each scan stamp: pose streams, TF chains and static extrinsics.

The log is read once: pose and TF samples are kept in growing arrays (about 60 bytes a sample)
while each cloud waits, undecoded, until the pose streams have passed its stamp. A pose is
interpolated between its two neighbouring samples (linear translation, slerp rotation); a scan
outside a stream's time range by more than `ReadOptions.pose_tolerance_s` is skipped with a
warning, never extrapolated.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import partial

import numpy as np

from sgpr_logs.errors import CloudError, PoseError
from sgpr_logs.records import PosedScan, PoseSample, Scan
from sgpr_logs.transforms import interpolate_pose, invert, pose_matrix

log = logging.getLogger(__name__)


class PoseTrack:
    """One transform parent <- child over time (a single static sample is valid at all times).

    Samples may be appended while a log streams by (`append`); the track answers `at` for the
    samples it holds so far. Interpolation is between the two neighbouring samples (linear
    translation; rotation the same slerp as scipy's `Slerp` on that interval), so appending never
    rebuilds anything but the arrays' tail.
    """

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
        allow_empty: bool = False,
    ) -> None:
        self.parent, self.child, self.static, self.source = parent, child, static, source
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        values = np.empty((stamps.size, 7), dtype=np.float64)
        values[:, :3] = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        values[:, 3:] = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        self._stamps, self._values, self._n = stamps.copy(), values, stamps.size
        self._unsorted = True
        self._settle()
        if self._n == 0 and not allow_empty:
            raise PoseError(f"no samples for {parent} -> {child}", topic=source or None)

    @classmethod
    def empty(cls, parent: str, child: str, *, source: str = "") -> PoseTrack:
        """A track to `append` to."""
        return cls(
            parent, child, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), source=source, allow_empty=True
        )

    def append(self, stamp_ns: int, translation, quaternion_xyzw, *, static: bool = False) -> None:
        n = self._n
        last = int(self._stamps[n - 1]) if n else None
        if last is not None and stamp_ns == last and not self._unsorted:
            n -= 1  # a repeated stamp: the sample written last wins
        elif last is not None and stamp_ns < last:
            self._unsorted = True  # out of order: sorted once, when next asked
        if n >= self._stamps.size:
            grow = max(16, 2 * self._stamps.size)
            self._stamps = np.resize(self._stamps, grow)
            self._values = np.resize(self._values, (grow, 7))
        self._stamps[n] = stamp_ns
        self._values[n, :3] = translation
        self._values[n, 3:] = quaternion_xyzw
        self._n = n + 1
        self.static = self.static or static

    def _settle(self) -> None:
        """Sort by stamp; of repeated stamps keep the sample written last (Slerp needs strict order).
        In place, keeping the arrays' room, so samples arriving out of order now and then cost one
        nearly-sorted sort each time the track is next asked, not a copy per sample."""
        if not self._unsorted:
            return
        stamps = self._stamps[: self._n]
        order = np.argsort(stamps, kind="stable")
        sorted_stamps = stamps[order]
        last_of_run = np.ones(sorted_stamps.shape[0], dtype=bool)
        last_of_run[:-1] = sorted_stamps[1:] != sorted_stamps[:-1]
        idx = order[last_of_run]
        n = idx.size
        self._values[:n] = self._values[: self._n][idx]
        self._stamps[:n] = stamps[idx]
        self._n = n
        self._unsorted = False

    @property
    def stamps(self) -> np.ndarray:
        self._settle()
        return self._stamps[: self._n]

    @property
    def translations(self) -> np.ndarray:
        self._settle()
        return self._values[: self._n, :3]

    @property
    def quaternions(self) -> np.ndarray:
        self._settle()
        return self._values[: self._n, 3:]

    @property
    def start_ns(self) -> int:
        return int(self.stamps[0])

    @property
    def end_ns(self) -> int:
        if self._unsorted:  # the newest stamp, without sorting for it
            return int(self._stamps[: self._n].max())
        return int(self._stamps[self._n - 1])

    def __len__(self) -> int:
        self._settle()
        return self._n

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """T_parent_child at the stamp; None when outside the range by more than the tolerance."""
        stamps = self.stamps
        if stamps.size == 0:
            return None
        v = self._values
        if self.static:
            return pose_matrix(v[self._n - 1, :3], v[self._n - 1, 3:])
        if stamp_ns <= stamps[0]:
            if stamps[0] - stamp_ns > tolerance_ns:
                return None
            return pose_matrix(v[0, :3], v[0, 3:])
        if stamp_ns >= stamps[-1]:
            if stamp_ns - stamps[-1] > tolerance_ns:
                return None
            return pose_matrix(v[self._n - 1, :3], v[self._n - 1, 3:])
        i = int(np.searchsorted(stamps, stamp_ns, side="right"))
        t_a, t_b = stamps[i - 1], stamps[i]
        w = float(stamp_ns - t_a) / float(t_b - t_a)
        return interpolate_pose(v[i - 1, :3], v[i - 1, 3:], v[i, :3], v[i, 3:], w)


def _add_sample(track: PoseTrack, s: PoseSample) -> None:
    track.append(int(s.stamp_ns), s.translation, s.rotation_xyzw, static=s.is_static)
    track.source = track.source or s.topic


class TfTree:
    """TF frames as a tree (each child has one parent); transforms between any two connected frames.

    Built whole (`from_samples`) or grown while a log streams by (`add`, then `settle` at the end,
    which settles two-parent conflicts with the final sample counts and warns once)."""

    def __init__(self, tracks: Iterable[PoseTrack] = ()) -> None:
        self._tracks: dict[tuple[str, str], PoseTrack] = {}
        for tr in tracks:
            self._tracks[(tr.parent, tr.child)] = tr
        self.edges: dict[str, PoseTrack] = {}
        self._link(warn=True)

    def _link(self, warn: bool) -> None:
        self.edges = {}
        for tr in self._tracks.values():
            prev = self.edges.get(tr.child)
            if prev is not None and prev.parent != tr.parent:
                keep = tr if len(tr) > len(prev) else prev
                if warn:
                    log.warning(
                        "TF frame %s has two parents (%s, %s); using %s",
                        tr.child,
                        prev.parent,
                        tr.parent,
                        keep.parent,
                    )
                tr = keep
            self.edges[tr.child] = tr

    def add(self, s: PoseSample) -> None:
        if not s.parent_frame or not s.child_frame or s.parent_frame == s.child_frame:
            return
        key = (s.parent_frame, s.child_frame)
        track = self._tracks.get(key)
        if track is None:
            track = self._tracks[key] = PoseTrack.empty(*key)
            _add_sample(track, s)
            self._link(warn=False)
        else:
            _add_sample(track, s)

    def settle(self) -> None:
        self._link(warn=True)

    @classmethod
    def from_samples(cls, samples: Iterable[PoseSample]) -> TfTree:
        tree = cls()
        for s in samples:
            tree.add(s)
        tree.settle()
        return tree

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

    def links(self, a: str, b: str) -> list[PoseTrack]:
        """The TF edges on the chain between two connected frames (none when a == b)."""
        if a == b:
            return []
        up_a, up_b = self.path_to_root(a), self.path_to_root(b)
        common = next(f for f in up_b if f in set(up_a))
        return [self.edges[c] for c in up_a[: up_a.index(common)] + up_b[: up_b.index(common)]]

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
    file_frame: str = ""  # a pose file in this frame of the TF (--gt-frame): its poses @ extrinsic
    frame_option: str = ""  # the option that names file_frame

    def __post_init__(self) -> None:
        self._warned: set[str] = set()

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
        if self.file_frame:  # declared by the user: no silent identity
            known = ", ".join(sorted(self.tf.frames)) or "none"
            where = (
                "is not in the log's TF" if body not in self.tf.frames else f"has no TF chain to {frame!r}"
            )
            raise PoseError(
                f"the frame {body!r} of the {self.name} {where} "
                f"(frames: {known}; the cloud frame is {frame!r})",
                option=self.frame_option,
            )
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
            if not self.file_frame:
                return self.by_index[scan.index]
            T_frame_lidar = self._extrinsic(self.file_frame, scan.frame_id, scan.stamp_ns)
            return None if T_frame_lidar is None else self.by_index[scan.index] @ T_frame_lidar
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


class _TopicTrack:
    """A pose topic's samples as they arrive: one track whatever its frames (the frames of its
    latest sample name it; several frames are warned about at the end)."""

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.track: PoseTrack | None = None
        self.frames: set[tuple[str, str]] = set()

    def add(self, s: PoseSample) -> None:
        if self.track is None:
            self.track = PoseTrack.empty(s.parent_frame, s.child_frame, source=self.topic)
        self.track.parent, self.track.child = s.parent_frame, s.child_frame
        self.frames.add((s.parent_frame, s.child_frame))
        _add_sample(self.track, s)

    def warn_if_mixed(self) -> None:
        if len(self.frames) > 1:
            parents = sorted({p for p, _ in self.frames})
            children = sorted({c for _, c in self.frames})
            log.warning("%s: samples in several frames (%s -> %s); using all", self.topic, parents, children)


def _file_source(
    path: str, name: str, tf: TfTree, tol_ns: int, option: str, frame: str | None = None
) -> _PoseSource:
    """A TUM / KITTI file's poses: of the LiDAR itself, or of `frame` (then times the extrinsic
    frame -> cloud frame from the log's TF; a frame TF does not link is an error)."""
    from sgpr_logs.reader.pose_files import read_pose_file

    table = read_pose_file(path, option=option)
    frame = (frame or "").lstrip("/")
    frame_option = option.replace("-file", "-frame")
    if table.stamps_ns is None:
        mats = np.stack(
            [pose_matrix(t, q) for t, q in zip(table.translations, table.quaternions, strict=True)]
        )
        return _PoseSource(
            name,
            "file",
            None,
            tf,
            tol_ns,
            by_index=mats,
            of_lidar=not frame,
            file_frame=frame,
            frame_option=frame_option,
        )
    track = PoseTrack("file", frame, table.stamps_ns, table.translations, table.quaternions, source=str(path))
    return _PoseSource(
        name, "file", track, tf, tol_ns, of_lidar=not frame, file_frame=frame, frame_option=frame_option
    )


class _PoseInputs:
    """The pose role and ground truth of a log, from its pose and TF samples as they stream by.

    A source is built once its samples exist (`final=False` answers None before that); with
    `final=True`, after the last sample, a source that cannot exist is a PoseError naming the
    option that fixes it."""

    def __init__(self, log_) -> None:
        self.log_ = log_
        self.roles = roles = log_.roles
        self.tol_ns = round(log_.options.pose_tolerance_s * 1e9)
        if roles.pose_source == "none":
            raise PoseError(
                "the log has no pose topic and no TF", path=log_.path, option="--pose-topic or --pose-file"
            )
        self.tf = TfTree()
        self.tracks: dict[str, _TopicTrack] = {}
        if roles.pose_source == "topic" and roles.pose_topic:
            self.tracks[roles.pose_topic] = _TopicTrack(roles.pose_topic)
        if roles.gt_source == "topic" and roles.gt_topic:
            self.tracks[roles.gt_topic] = _TopicTrack(roles.gt_topic)
        self.topics = sorted(set(roles.tf_topics) | set(self.tracks))
        self._pose: _PoseSource | None = None
        self._gt: _PoseSource | None = None
        pose_frame = getattr(log_.options, "pose_frame", None)
        gt_frame = getattr(log_.options, "gt_frame", None)
        for role, frame, source in (
            ("pose", pose_frame, roles.pose_source),
            ("gt", gt_frame, roles.gt_source),
        ):
            if frame and source != "file":
                raise PoseError(
                    f"--{role}-frame {frame} names the frame of a --{role}-file, and there is none "
                    "(a pose topic carries its own frames)",
                    path=log_.path,
                    option=f"--{role}-file, or drop --{role}-frame",
                )
        if roles.pose_source == "file":
            self._pose = _file_source(
                roles.pose_file,
                f"pose file {roles.pose_file}",
                self.tf,
                self.tol_ns,
                "--pose-file",
                pose_frame,
            )
        if roles.gt_source == "file":
            self._gt = _file_source(
                roles.gt_file,
                f"ground-truth file {roles.gt_file}",
                self.tf,
                self.tol_ns,
                "--gt-file",
                gt_frame,
            )

    def add(self, s: PoseSample) -> None:
        track = self.tracks.get(s.topic)
        if track is not None:
            track.add(s)
        else:
            self.tf.add(s)

    def finish(self) -> None:
        """The last sample is in: settle TF conflicts and warn (once) about mixed frames."""
        self.tf.settle()
        for track in self.tracks.values():
            track.warn_if_mixed()

    def _topic(self, topic: str, final: bool, option: str) -> _PoseSource | None:
        track = self.tracks[topic].track
        if track is None:
            if final:
                raise PoseError(
                    "the pose topic has no valid pose samples",
                    path=self.log_.path,
                    topic=topic,
                    option=option,
                )
            return None
        return _PoseSource(topic, track.parent, track, self.tf, self.tol_ns)

    def pose_source(self, frame: str, final: bool = False) -> _PoseSource | None:
        roles = self.roles
        if roles.pose_source == "tf":
            if not frame or frame not in self.tf.frames:
                if final:
                    known = ", ".join(sorted(self.tf.frames)) or "none"
                    raise PoseError(
                        f"the cloud frame {frame!r} is not in the TF tree (frames: {known})",
                        path=self.log_.path,
                        option="--pose-topic",
                    )
                return None
            if self._pose is None:
                self._pose = _PoseSource("TF", "", None, self.tf, self.tol_ns)
            self._pose.fixed_frame = self.tf.root_of(frame)  # a later map -> odom link moves the root
        elif self._pose is None:
            self._pose = self._topic(roles.pose_topic, final, "--pose-topic")
        elif self._pose.track is not None and roles.pose_source == "topic":
            self._pose.fixed_frame = self._pose.track.parent
        return self._pose

    def gt_source(self, final: bool = False) -> _PoseSource | None:
        if self._gt is None and self.roles.gt_source == "topic":
            self._gt = self._topic(self.roles.gt_topic, final, "--gt-topic")
        return self._gt

    def covers(self, stamp_ns: int, frame: str) -> bool:
        """Whether every stream a scan at this stamp needs has samples past it, so that its pose
        is what the whole log gives: the pose and ground-truth topics, and each moving link of
        the extrinsic (a missing link is not covered: it may come later, as a late /tf_static)."""
        for t in self.tracks.values():
            if t.track is None or t.track.end_ns < stamp_ns:
                return False
        for src in (self._pose, self._gt):  # a pose / ground-truth file in another frame
            if src is not None and src.file_frame and not self._linked(src.file_frame, frame, stamp_ns):
                return False
        if self.roles.pose_source != "topic":
            return self.roles.pose_source == "file"
        body = self.tracks[self.roles.pose_topic].track.child  # type: ignore[union-attr]
        return self._linked(body, frame, stamp_ns)

    def _linked(self, body: str, frame: str, stamp_ns: int) -> bool:
        """TF links body and frame with samples past the stamp on every moving link."""
        if not body or not frame or body == frame:
            return True
        tf = self.tf
        if not (body in tf.frames and frame in tf.frames and tf.connected(body, frame)):
            return False
        return all(e.static or e.end_ns >= stamp_ns for e in tf.links(body, frame))


# Clouds held, undecoded, while their pose samples are still to come: at most this many, spanning
# at most this long (each holds its message, a few MB, alive).
PENDING_CLOUDS = 50
PENDING_SECONDS = 2.0


class _Placer:
    """Gives clouds their pose as they are released, counting what it skips."""

    def __init__(self, log_, inputs: _PoseInputs, keep: Keep | None) -> None:
        self.log_, self.inputs, self.keep = log_, inputs, keep
        self.skipped_pose = self.skipped_empty = self.missing_gt = self.posed = 0
        self.clouds = self.yielded = 0
        self.topic = ""
        self.first_skip: str | None = None
        self.frame = ""

    def place(self, head, decode: Callable[[], Scan | None]) -> Iterator[PosedScan]:
        """`head`: stamp_ns, frame_id, index and num_points of a cloud; `decode` gives its Scan."""
        self.frame = self.frame or head.frame_id
        self.topic = (
            self.topic or getattr(head, "topic", "") or getattr(getattr(head, "raw", None), "topic", "")
        )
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
            retract = getattr(self.keep, "retract", None)
            if retract is not None:  # kept on its pose, but there is nothing to keep
                retract()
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


Keep = Callable[[int, np.ndarray, int], bool]


def posed_scans(log_, keep: Keep | None = None) -> Iterator[PosedScan]:
    """Scans with `pose` = T_fixed_lidar (fixed frame of the pose role) and `gt_pose` =
    T_world_lidar of the ground truth (or None). Scans without a pose, and empty clouds, are
    skipped with a warning.

    `keep(stamp_ns, pose, index)`, when given, is asked for every placed cloud in order before its
    points are decoded; only the clouds it keeps are decoded and yielded (keyframing this way
    skips decoding the others). A kept cloud that decodes empty or not at all is handed back
    through `keep.retract()` when `keep` has one (a keyframer takes the keyframe back).

    The log is read once: clouds wait, undecoded, until the pose streams have samples past their
    stamp (at most PENDING_CLOUDS of them, over at most PENDING_SECONDS). A log whose clouds must
    be paired with a label topic is read twice instead (poses first), as is any reader without
    the interleaved stream.
    """
    inputs = _PoseInputs(log_)
    placer = _Placer(log_, inputs, keep)
    stream = getattr(log_, "cloud_and_pose_stream", None)
    roles = log_.roles
    if stream is None or getattr(roles, "label_topic", None) or roles.pose_source == "tf":
        # A label topic needs its pairing; a TF chain can gain links (a new root) at any time.
        yield from _two_passes(log_, placer, 0)
        return
    pending: deque = deque()
    span_ns = round(PENDING_SECONDS * 1e9)
    again_from: int | None = None
    items = stream(inputs.topics)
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
    placer.inputs = _PoseInputs(log_)
    yield from _two_passes(log_, placer, again_from)


def _given(scan: Scan) -> Scan:
    """`decode` of a scan already decoded."""
    return scan


def _two_passes(log_, placer: _Placer, first_index: int) -> Iterator[PosedScan]:
    """Every pose sample first, then the clouds from `first_index` on (a label topic's pairing
    needs `scans()`; otherwise undecoded clouds, so `keep` still spares decoding)."""
    inputs = placer.inputs
    for s in log_.pose_samples(inputs.topics) if inputs.topics else ():
        inputs.add(s)
    inputs.finish()
    inputs.pose_source(log_.cloud_frame() or "", final=True)
    inputs.gt_source(final=True)
    stream = getattr(log_, "cloud_and_pose_stream", None)
    if stream is None or getattr(log_.roles, "label_topic", None):
        for scan in log_.scans():
            if scan.index >= first_index:
                yield from placer.place(scan, partial(_given, scan))
    else:
        for cloud in stream([]):
            if cloud.index >= first_index:
                yield from placer.place(cloud, partial(log_.scan_of, cloud))
    placer.finish()
