"""Which topic plays which role (cloud, labels, pose, ground truth), found from types and names.

Rules (docs/internals.md): the cloud topic is the only PointCloud2 (or JSON foxglove.PointCloud)
topic; the pose topic is the only Odometry / PoseStamped / PoseWithCovarianceStamped topic whose
name does not look like ground truth, else TF; a pose topic whose name looks like ground truth is
the gt role. Anything ambiguous is a one-line TopicError listing the candidates and the option
that settles it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from sgpr_logs.errors import TopicError
from sgpr_logs.reader.containers import TopicInfo
from sgpr_logs.reader.foxglove_pointcloud import FOXGLOVE_POINTCLOUD
from sgpr_logs.reader.pose_messages import POINTCLOUD2, POSE_TYPES, TF_MESSAGE, TF_TOPICS

CLOUD_TYPES = (POINTCLOUD2, FOXGLOVE_POINTCLOUD)  # both decode to the same Scan

_GT_WORDS = re.compile(r"ground_?truth|groundtruth", re.IGNORECASE)


@dataclass(frozen=True)
class TopicRoles:
    """The chosen topics; `pose_source` is "topic", "tf", "file" or "none" (gt: "topic", "file", "none")."""

    cloud_topic: str
    label_topic: str | None
    label_field: str
    pose_source: str
    pose_topic: str | None
    tf_topics: tuple[str, ...]
    gt_source: str
    gt_topic: str | None
    pose_file: str | None = None
    gt_file: str | None = None


def looks_like_ground_truth(topic: str) -> bool:
    """`ground_truth`, `groundtruth` anywhere, or `gt` as a word (`/gt/odom`, `/odom_gt`)."""
    if _GT_WORDS.search(topic):
        return True
    return "gt" in re.split(r"[^a-z0-9]+", topic.lower())


def describe(topics: list[TopicInfo]) -> str:
    return ", ".join(
        f"{t.name} ({t.msgtype.replace('/msg/', '/')}, {t.count})"
        for t in sorted(topics, key=lambda t: t.name)
    )


def _counts_known(topics: dict[str, TopicInfo]) -> bool:
    """False when the index counts nothing at all (an MCAP summary without per-channel counts):
    then a count of 0 says nothing and no topic is taken for empty."""
    return any(t.count > 0 for t in topics.values())


def _require(
    topics: dict[str, TopicInfo], name: str, option: str, types: tuple[str, ...], what: str
) -> TopicInfo:
    info = topics.get(name)
    if info is None:
        same = [t for t in topics.values() if t.msgtype in types]
        listed = f"; {what} topics: {describe(same)}" if same else f"; the log has no {what} topic"
        raise TopicError(f"not in the log{listed}", topic=name, option=option)
    if info.msgtype not in types:
        allowed = ", ".join(t.replace("/msg/", "/") for t in types)
        raise TopicError(f"is {info.msgtype.replace('/msg/', '/')}, not {allowed}", topic=name, option=option)
    if info.count == 0 and _counts_known(topics):
        same = [t for t in topics.values() if t.msgtype in types and t.count > 0]
        listed = f"; {what} topics with messages: {describe(same)}" if same else ""
        raise TopicError(f"has no messages in this log{listed}", topic=name, option=option)
    return info


def _tf_with_sibling(topics: dict[str, TopicInfo], name: str) -> tuple[str, ...]:
    """A named TF topic and its `tf` / `tf_static` sibling in the same namespace, if the log has it
    (`/robot1/tf` with `/robot1/tf_static`); the global /tf, /tf_static are another tree then."""
    ns, _, leaf = name.rstrip("/").rpartition("/")
    other = {"tf": "tf_static", "tf_static": "tf"}.get(leaf)
    sibling = f"{ns}/{other}" if other else None
    found = sibling is not None and sibling in topics and topics[sibling].msgtype == TF_MESSAGE
    names = {name, sibling} if found and sibling is not None else {name}
    return tuple(sorted(names, key=lambda t: t.endswith("tf_static")))


def resolve_roles(topics: dict[str, TopicInfo], opts, require_cloud: bool = True) -> TopicRoles:
    """Roles from the log's topics and the user's ReadOptions (explicit choices always win).

    With `require_cloud=False` a missing or ambiguous cloud leaves `cloud_topic` "" (for `info`)."""
    # Topics without messages (`ros2 bag record -a` records every advertised topic) play no role
    # unless named; a named empty topic is an error in `_require`.
    known = _counts_known(topics)
    full = {n: t for n, t in topics.items() if t.count > 0 or not known}
    clouds = [t for t in full.values() if t.msgtype in CLOUD_TYPES]
    if opts.label_topic:
        _require(topics, opts.label_topic, "--label-topic", CLOUD_TYPES, "PointCloud2")
    if opts.cloud_topic:
        cloud = _require(topics, opts.cloud_topic, "--cloud-topic", CLOUD_TYPES, "PointCloud2").name
    else:
        candidates = [t for t in clouds if t.name != opts.label_topic]
        if not require_cloud and len(candidates) != 1:
            candidates = [TopicInfo("", POINTCLOUD2, 0)]
        if not candidates:
            others = describe(list(topics.values())) or "none"
            empty = [t for t in topics.values() if t.msgtype in CLOUD_TYPES and t.name != opts.label_topic]
            what = "no PointCloud2 topic with messages" if empty else "no PointCloud2 topic"
            raise TopicError(f"{what} in the log (topics: {others})", option="--cloud-topic")
        if len(candidates) > 1:
            raise TopicError(
                f"{len(candidates)} PointCloud2 topics, pick the cloud: {describe(candidates)}",
                option="--cloud-topic",
            )
        cloud = candidates[0].name
    if opts.label_topic == cloud:
        raise TopicError(
            "is the cloud topic; a label topic must be a second topic", topic=cloud, option="--label-topic"
        )

    tf_topics = tuple(t for t in TF_TOPICS if t in full and full[t].msgtype == TF_MESSAGE)
    pose_like = [t for t in full.values() if t.msgtype in POSE_TYPES]
    gt_like = [t for t in pose_like if looks_like_ground_truth(t.name)]

    if opts.gt_file:
        gt_source, gt_topic = "file", None
    elif opts.gt_topic:
        gt_source = "topic"
        gt_topic = _require(topics, opts.gt_topic, "--gt-topic", POSE_TYPES, "pose").name
    elif len(gt_like) == 1:
        gt_source, gt_topic = "topic", gt_like[0].name
    elif len(gt_like) > 1:
        raise TopicError(
            f"{len(gt_like)} ground-truth-like pose topics: {describe(gt_like)}", option="--gt-topic"
        )
    else:
        gt_source, gt_topic = "none", None

    if opts.pose_file:
        pose_source, pose_topic = "file", None
    elif opts.pose_topic:
        if opts.pose_topic in tf_topics:
            pose_source, pose_topic = "tf", None
        else:
            pose_source = "topic"
            pose_topic = _require(
                topics, opts.pose_topic, "--pose-topic", (*POSE_TYPES, TF_MESSAGE), "pose"
            ).name
            if topics[pose_topic].msgtype == TF_MESSAGE:  # a namespaced TF topic: /robot1/tf
                tf_topics = _tf_with_sibling(topics, pose_topic)
                pose_source, pose_topic = "tf", None
    else:
        odo = [t for t in pose_like if not looks_like_ground_truth(t.name) and t.name != gt_topic]
        if len(odo) == 1:
            pose_source, pose_topic = "topic", odo[0].name
        elif len(odo) > 1:
            raise TopicError(f"{len(odo)} pose topics, pick one: {describe(odo)}", option="--pose-topic")
        elif tf_topics:
            pose_source, pose_topic = "tf", None
        elif gt_topic is not None:
            pose_source, pose_topic = "topic", gt_topic  # only ground truth: use it for keyframing too
        else:
            pose_source, pose_topic = "none", None
    return TopicRoles(
        cloud_topic=cloud,
        label_topic=opts.label_topic,
        label_field=opts.label_field,
        pose_source=pose_source,
        pose_topic=pose_topic,
        tf_topics=tf_topics,
        gt_source=gt_source,
        gt_topic=gt_topic,
        pose_file=str(opts.pose_file) if opts.pose_file else None,
        gt_file=str(opts.gt_file) if opts.gt_file else None,
    )
