"""Where a scan's pose comes from: a pose topic, a pose file or the TF chain, times the extrinsic."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from sgpr_logs.errors import PoseError
from sgpr_logs.records import PoseSample
from sgpr_logs.sync.tf_tree import TfTree
from sgpr_logs.sync.track import PoseTrack, add_sample
from sgpr_logs.transforms import pose_matrix

if TYPE_CHECKING:
    from sgpr_logs.reader.log import Log

log = logging.getLogger(__name__)


class CloudHead(Protocol):
    """What placing a cloud reads of it before its points are decoded: the reader's
    `CloudMessage` (the one-pass stream) or a decoded `Scan` (a label topic's pairing)."""

    @property
    def stamp_ns(self) -> int: ...
    @property
    def frame_id(self) -> str: ...
    @property
    def index(self) -> int: ...
    @property
    def num_points(self) -> int: ...
    @property
    def topic(self) -> str: ...


@dataclass
class PoseSource:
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

    def pose(self, scan: CloudHead) -> np.ndarray | None:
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

    def range_text(self, scan: CloudHead) -> str:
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
        add_sample(self.track, s)

    def warn_if_mixed(self) -> None:
        if len(self.frames) > 1:
            parents = sorted({p for p, _ in self.frames})
            children = sorted({c for _, c in self.frames})
            log.warning("%s: samples in several frames (%s -> %s); using all", self.topic, parents, children)


_FILE_NAMES = {"pose": "pose file", "gt": "ground-truth file"}


def _file_source(role: str, path: str | None, tf: TfTree, tol_ns: int, frame: str | None) -> PoseSource:
    """A TUM / KITTI file's poses (`role` "pose" or "gt"): of the LiDAR itself, or of `frame`
    (then times the extrinsic frame -> cloud frame from the log's TF; a frame TF does not link
    is an error)."""
    from sgpr_logs.reader.pose_files import read_pose_file

    assert path is not None  # the roles name a file for a "file" source
    option = f"--{role}-file"
    name = f"{_FILE_NAMES[role]} {path}"
    table = read_pose_file(path, option=option)
    frame = (frame or "").lstrip("/")
    frame_option = f"--{role}-frame"
    if table.stamps_ns is None:
        mats = np.stack(
            [pose_matrix(t, q) for t, q in zip(table.translations, table.quaternions, strict=True)]
        )
        return PoseSource(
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
    return PoseSource(
        name, "file", track, tf, tol_ns, of_lidar=not frame, file_frame=frame, frame_option=frame_option
    )


class PoseInputs:
    """The pose role and ground truth of a log, from its pose and TF samples as they stream by.

    A source is built once its samples exist (`final=False` answers None before that); with
    `final=True`, after the last sample, a source that cannot exist is a PoseError naming the
    option that fixes it."""

    def __init__(self, log_: Log) -> None:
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
        self._pose: PoseSource | None = None
        self._gt: PoseSource | None = None
        options = log_.options
        for role, frame, source in (
            ("pose", options.pose_frame, roles.pose_source),
            ("gt", options.gt_frame, roles.gt_source),
        ):
            if frame and source != "file":
                raise PoseError(
                    f"--{role}-frame {frame} names the frame of a --{role}-file, and there is none "
                    "(a pose topic carries its own frames)",
                    path=log_.path,
                    option=f"--{role}-file, or drop --{role}-frame",
                )
        if roles.pose_source == "file":
            self._pose = _file_source("pose", roles.pose_file, self.tf, self.tol_ns, options.pose_frame)
        if roles.gt_source == "file":
            self._gt = _file_source("gt", roles.gt_file, self.tf, self.tol_ns, options.gt_frame)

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

    def _topic(self, topic: str | None, final: bool, option: str) -> PoseSource | None:
        assert topic is not None  # the roles name the topic of a "topic" source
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
        return PoseSource(topic, track.parent, track, self.tf, self.tol_ns)

    def pose_source(self, frame: str, final: bool = False) -> PoseSource | None:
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
                self._pose = PoseSource("TF", "", None, self.tf, self.tol_ns)
            self._pose.fixed_frame = self.tf.root_of(frame)  # a later map -> odom link moves the root
        elif self._pose is None:
            self._pose = self._topic(roles.pose_topic, final, "--pose-topic")
        elif self._pose.track is not None and roles.pose_source == "topic":
            self._pose.fixed_frame = self._pose.track.parent
        return self._pose

    def gt_source(self, final: bool = False) -> PoseSource | None:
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
        assert self.roles.pose_topic is not None  # the roles name the topic of a "topic" source
        track = self.tracks[self.roles.pose_topic].track
        assert track is not None  # the loop above returned False for a topic without samples
        body = track.child
        return self._linked(body, frame, stamp_ns)

    def _linked(self, body: str, frame: str, stamp_ns: int) -> bool:
        """TF links body and frame with samples past the stamp on every moving link."""
        if not body or not frame or body == frame:
            return True
        tf = self.tf
        if not (body in tf.frames and frame in tf.frames and tf.connected(body, frame)):
            return False
        return all(e.static or e.end_ns >= stamp_ns for e in tf.links(body, frame))
