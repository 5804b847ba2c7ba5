"""Checks of what a log gave before its keyframes are matched: stamps, motion, empty graphs.

Each of these used to pass silently and give nonsense (no keyframe, one keyframe, hundreds of
"loops" between graphs without nodes); each is now an error or a warning naming the cause and the
option that fixes it. The pipeline feeds `Motion` every placed scan (before decoding) and
`label_sample` each keyframe's labels, then calls `check_keyframes` once, after the last one.

Rules:
- every placed cloud has the same stamp (2 or more): error (`--stamp-source`);
- the pose never moves (2 or more clouds, less than STILL_M and STILL_RAD from the first pose):
  error (`--pose-topic` / `--pose-file`);
- fewer than 2 keyframes: error (spacing options);
- graphs without nodes: never matched (see `usable`); more than EMPTY_GRAPH_ERROR_SHARE of the
  keyframes: error saying how many sampled labels map to no node class and which values were
  most common (`--label-map` / `--label-field`); fewer: one warning with the count.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sgpr_logs.errors import LabelError, PoseError, SgprError
from sgpr_logs.transforms import angle_between_rad

if TYPE_CHECKING:
    from sgpr_logs.reader.topic_roles import TopicRoles

log = logging.getLogger(__name__)

STILL_M = 1e-3  # the pose never gets this far from the first one: it does not move
STILL_RAD = 1e-3  # nor turns this much (0.06 deg)
EMPTY_GRAPH_ERROR_SHARE = 0.5  # more than this share of keyframes without nodes is an error
LABEL_SAMPLE = 256  # labels kept per keyframe for the diagnosis (evenly spaced)
MAX_SAMPLED_KEYFRAMES = 4096  # keyframes whose samples are kept (4 MB at most)


class Motion:
    """What keyframing saw of the placed scans: their count, whether all stamps are equal, and how
    far the pose got from the first one (translation, rotation angle)."""

    def __init__(self) -> None:
        self.count = 0
        self.first_stamp_ns: int | None = None
        self.same_stamp = True
        self._first: np.ndarray | None = None
        self.max_distance_m = 0.0
        self.max_angle_rad = 0.0

    def observe(self, stamp_ns: int, pose: np.ndarray) -> None:
        self.count += 1
        pose = np.asarray(pose, dtype=np.float64)
        if self._first is None:
            self.first_stamp_ns = int(stamp_ns)
            self._first = pose.copy()
            return
        self.same_stamp = self.same_stamp and int(stamp_ns) == self.first_stamp_ns
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            return
        step = pose[:3, 3] - self._first[:3, 3]
        self.max_distance_m = max(self.max_distance_m, float(np.sqrt(step @ step)))
        self.max_angle_rad = max(self.max_angle_rad, angle_between_rad(self._first[:3, :3], pose[:3, :3]))

    @property
    def still(self) -> bool:
        return self.max_distance_m < STILL_M and self.max_angle_rad < STILL_RAD


def label_sample(labels: np.ndarray | None) -> np.ndarray:
    """At most LABEL_SAMPLE raw labels of a scan, evenly spaced (kept beside its keyframe)."""
    if labels is None or len(labels) == 0:
        return np.zeros(0, dtype=np.uint32)
    step = max(1, len(labels) // LABEL_SAMPLE)
    return np.array(labels[::step][:LABEL_SAMPLE], dtype=np.uint32)


@dataclass
class Context:
    """Where the keyframes came from, for the messages."""

    path: Path
    cloud_topic: str
    pose_source: str = "the pose source"
    pose_option: str = "--pose-topic or --pose-file"
    stamp_source: str = "header"
    label_map: str | None = None
    label_field: str = "label"
    keyframe_options: dict[str, Any] = field(default_factory=dict)


def pose_description(roles: TopicRoles) -> tuple[str, str]:
    """(what gives the poses, the option that chooses it) from a log's topic roles."""
    if roles.pose_source == "topic" and roles.pose_topic:
        return roles.pose_topic, "--pose-topic"
    if roles.pose_source == "tf":
        return f"TF ({', '.join(roles.tf_topics or ('/tf',))})", "--pose-topic"
    if roles.pose_source == "file" and roles.pose_file:
        return f"the pose file {roles.pose_file}", "--pose-file"
    return "the pose source", "--pose-topic or --pose-file"


def check_motion(motion: Motion, n_keyframes: int, ctx: Context) -> None:
    """Raise for stamps that are all equal, a pose that never moves, or fewer than 2 keyframes."""
    n = motion.count
    if n >= 2 and motion.same_stamp:
        other = "log" if ctx.stamp_source == "header" else "header"
        raise PoseError(
            f"all {n} clouds have the same stamp ({motion.first_stamp_ns} ns): their poses cannot "
            f"differ and the time window excludes every pair; the {ctx.stamp_source} stamps are "
            f"not set per cloud",
            path=ctx.path,
            topic=ctx.cloud_topic,
            option=f"--stamp-source {other}",
        )
    if n >= 2 and motion.still:
        raise PoseError(
            f"the pose from {ctx.pose_source} never moves: {n} clouds, {n_keyframes} keyframe"
            f"{'' if n_keyframes == 1 else 's'} (moved {motion.max_distance_m:.3g} m, turned "
            f"{np.degrees(motion.max_angle_rad):.3g} deg); is {ctx.pose_option.split(' or ')[0]} "
            "the odometry?",
            path=ctx.path,
            topic=ctx.cloud_topic,
            option=ctx.pose_option,
        )
    if n_keyframes < 2:
        spacing = ", ".join(f"{k} {v:g}" for k, v in ctx.keyframe_options.items() if v is not None)
        raise PoseError(
            f"the log gives {n_keyframes} keyframe{'' if n_keyframes == 1 else 's'} from {n} placed "
            f"cloud{'' if n == 1 else 's'} (the pose moves {motion.max_distance_m:.3g} m, turns "
            f"{np.degrees(motion.max_angle_rad):.3g} deg); loop detection needs at least 2"
            + (f" (spacing: {spacing})" if spacing else ""),
            path=ctx.path,
            topic=ctx.cloud_topic,
            option="--keyframe-distance, --keyframe-angle or --keyframe-time",
        )


def usable(node_counts: np.ndarray) -> np.ndarray:
    """(N,) bool: the keyframes whose graph has nodes, the only ones scored into candidates."""
    return np.asarray(node_counts, dtype=np.int64) > 0


def check_graphs(node_counts: np.ndarray, samples: list[np.ndarray], ctx: Context) -> np.ndarray:
    """The usable mask; an error when most graphs have no nodes, a warning when some have none."""
    counts = np.asarray(node_counts, dtype=np.int64)
    ok = usable(counts)
    n, empty = len(counts), int(np.count_nonzero(~ok))
    if empty == 0:
        return ok
    why = _label_diagnosis(samples, ctx)
    if empty > EMPTY_GRAPH_ERROR_SHARE * n:
        raise LabelError(
            f"{empty} of {n} keyframe graphs have no nodes: {why}",
            path=ctx.path,
            topic=ctx.cloud_topic,
            option="--label-map or --label-field",
        )
    log.warning(
        "%s: %d of %d keyframe graphs have no nodes; they are never matched (%s) (check --label-map "
        "or --label-field if this is many)",
        ctx.path,
        empty,
        n,
        why,
    )
    return ok


def _label_diagnosis(samples: list[np.ndarray], ctx: Context) -> str:
    """Which share of the sampled labels maps to no node class, and the most common such values."""
    from sgpr_logs.label_maps import LabelMap

    labels = np.concatenate(samples) if samples else np.zeros(0, dtype=np.uint32)
    try:
        label_map = LabelMap.resolve(ctx.label_map)
    except SgprError:  # the run got this far with it; a message must not fail on it
        return "their labels could not be checked against the label map"
    if len(labels) == 0:
        return "the clouds carry no labels"
    unmapped = label_map.node_classes(labels) < 0
    share = float(np.mean(unmapped))
    text = (
        f"{share:.1%} of the labels (of {len(labels)} sampled) map to no node class of label map "
        f"{label_map.name}"
    )
    if unmapped.any():
        values, counts = np.unique(labels[unmapped], return_counts=True)
        top = np.argsort(-counts, kind="stable")[:3]
        common = ", ".join(
            f"{int(values[i])} (0x{int(values[i]):08X}) {counts[i] / len(labels):.1%}" for i in top
        )
        text += f"; most common: {common}"
        swapped = label_map.node_classes(labels.byteswap()) >= 0
        if float(np.mean(swapped)) > 1.0 - share + 0.25:
            text += "; byte-swapped they would map: is the cloud's is_bigendian flag wrong?"
    elif share == 0.0:
        text += " (the labels map, so the clusters are too small: are the clouds very sparse?)"
    return text + f" (label field {ctx.label_field!r})"
