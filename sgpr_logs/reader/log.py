"""`open_log`: a log file with its topic roles, streaming scans and pose samples."""

from __future__ import annotations

import contextlib
import logging
from collections import OrderedDict
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sgpr_logs.config import ReadOptions
from sgpr_logs.config.constants import DEFAULT_LABEL_FIELD
from sgpr_logs.errors import LabelError, MessageDecodeError, SgprError, TopicError
from sgpr_logs.reader.cloud_notes import CloudNotes
from sgpr_logs.reader.containers import Container, RawMessage, TopicInfo, open_container
from sgpr_logs.reader.pointcloud2 import (
    decode_label_cloud,
    decode_pointcloud2,
    header_stamp_ns,
    point_count,
)
from sgpr_logs.reader.pose_messages import pose_samples
from sgpr_logs.reader.topic_roles import TopicRoles, resolve_roles
from sgpr_logs.records import PoseSample, Scan

log = logging.getLogger(__name__)

LABEL_WINDOW = 8  # clouds (or label clouds) held while waiting for their partner


@dataclass(frozen=True)
class CloudMessage:
    """A cloud read but not yet decoded into points: its header is enough to place it in time and
    space, so clouds that will not be used need never be decoded (`Log.scan_of`)."""

    raw: RawMessage
    msg: object
    index: int
    stamp_ns: int
    frame_id: str
    num_points: int  # width x height, before non-finite rows are dropped

    @property
    def topic(self) -> str:
        return self.raw.topic


class Log:
    """An open log. Iterate `scans()` (streamed, one cloud decoded at a time) or hand it to
    `sgpr_logs.sync.posed_scans`."""

    def __init__(self, container: Container, options: ReadOptions, strict: bool = True) -> None:
        self.container = container
        self.options = options
        self.path = container.path
        self._roles: TopicRoles | None = None
        self.partial_roles: TopicRoles | None = None
        self.role_error: TopicError | None = None
        try:
            self._roles = resolve_roles(container.topics(), options)
        except TopicError as exc:
            if strict or exc.topic is not None:  # a named topic that is wrong is always an error
                raise TopicError(exc.message, path=self.path, topic=exc.topic, option=exc.option) from None
            self.role_error = TopicError(exc.message, path=self.path, topic=exc.topic, option=exc.option)
            with contextlib.suppress(TopicError):  # the roles that do not need the failed one, for `info`
                self.partial_roles = resolve_roles(container.topics(), options, require_cloud=False)
        self._first_cloud: Any = None  # a decoded PointCloud2 (rosbags or foxglove message class)
        self._warned_zero = False
        self._decoded_any = False  # whether scan_of has decoded a cloud yet
        self._notes = CloudNotes(self.path)  # what decoding left out, warned once per topic

    # -- description -----------------------------------------------------------------------

    @property
    def roles(self) -> TopicRoles:
        if self._roles is None:
            assert self.role_error is not None
            raise self.role_error
        return self._roles

    @property
    def kind(self) -> str:
        return self.container.kind

    def topics(self) -> dict[str, TopicInfo]:
        return self.container.topics()

    def info(self):
        """A LogInfo: container, duration, topics with counts and rates, chosen roles, cloud fields."""
        from sgpr_logs.reader.log_info import build_info

        return build_info(self)

    def first_cloud(self):
        """The first message of the cloud topic, decoded (its layout and frame), or None."""
        if self._first_cloud is None:
            for raw in self.container.messages([self.roles.cloud_topic]):
                self._first_cloud = self.container.decode(raw)
                break
        return self._first_cloud

    def cloud_frame(self) -> str | None:
        msg = self.first_cloud()
        return None if msg is None else str(msg.header.frame_id).lstrip("/")

    # -- streams ---------------------------------------------------------------------------

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[RawMessage, object]]:
        """Decoded messages of the given topics, file order."""
        for raw in self.container.messages(topics):
            yield raw, self.container.decode(raw)

    def pose_samples(self, topics: Iterable[str]) -> Iterator[PoseSample]:
        """Pose samples of pose / TF topics, stamped by the configured stamp source."""
        samples_of = self._pose_sampler()
        for raw in self.container.messages(topics):
            yield from samples_of(raw, self.container.decode(raw))

    def _pose_sampler(self) -> Callable[[RawMessage, object], list[PoseSample]]:
        """(raw, decoded message) -> its pose samples, stamped by the configured stamp source;
        a topic with zero header stamps is warned about once per stream."""
        use_log = self.options.stamp_source == "log"
        types = self.topics()
        warned: set[str] = set()

        def zero_stamp(topic: str) -> None:
            if topic not in warned:
                warned.add(topic)
                log.warning("%s: %s has zero header stamps; using log time", self.path, topic)

        def samples_of(raw: RawMessage, msg) -> list[PoseSample]:
            msgtype = raw.msgtype or types[raw.topic].msgtype
            return pose_samples(msg, msgtype, raw.topic, raw.log_time_ns, use_log, zero_stamp)

        return samples_of

    def _stamp(self, msg, raw: RawMessage) -> int:
        if self.options.stamp_source == "log":
            return raw.log_time_ns
        stamp = header_stamp_ns(msg)
        if stamp == 0:
            if not self._warned_zero:
                self._warned_zero = True
                log.warning("%s: %s has zero header stamps; using log time", self.path, raw.topic)
            return raw.log_time_ns
        return stamp

    def scans(self) -> Iterator[Scan]:
        """Every cloud of the cloud topic, in log order, labels attached (field or label topic)."""
        roles = self.roles
        if roles.label_topic:
            yield from self._scans_with_label_topic(roles)
            return
        require = roles.label_field != DEFAULT_LABEL_FIELD
        for index, raw in enumerate(self.container.messages([roles.cloud_topic])):
            msg = self._decode_cloud(raw, index)
            if msg is None:
                continue
            scan = self._scan(raw, msg, index, require, None)
            if scan is not None:
                yield scan

    def cloud_and_pose_stream(
        self, pose_topics: Iterable[str]
    ) -> Generator[CloudMessage | PoseSample, None, None]:
        """One pass in file order over the cloud topic and the given pose / TF topics: pose samples,
        and clouds with their points left undecoded (labels from a field; a label topic needs the
        pairing of `scans`)."""
        roles = self.roles
        if roles.label_topic:
            raise SgprError("a label topic needs scans(), not this stream", topic=roles.label_topic)
        cloud_topic = roles.cloud_topic
        samples_of = self._pose_sampler()
        index = 0
        for raw in self.container.messages([cloud_topic, *pose_topics]):
            if raw.topic == cloud_topic:
                msg = self._decode_cloud(raw, index)
                if msg is not None:
                    frame = str(msg.header.frame_id).lstrip("/")
                    yield CloudMessage(raw, msg, index, self._stamp(msg, raw), frame, point_count(msg))
                index += 1
                continue
            try:
                msg = self.container.decode(raw)
            except MessageDecodeError as exc:
                log.warning("%s: %s message skipped: %s", self.path, raw.topic, exc.message)
                continue
            yield from samples_of(raw, msg)

    def scan_of(self, cloud: CloudMessage) -> Scan | None:
        """The points of a cloud from `cloud_and_pose_stream` (None: undecodable, with a warning).
        The first cloud decoded failing is an error, as the first cloud of `scans()` is: clouds
        skipped before it (no pose, not a keyframe) were never decoded."""
        require = self.roles.label_field != DEFAULT_LABEL_FIELD
        first = not self._decoded_any
        self._decoded_any = True
        return self._scan(cloud.raw, cloud.msg, cloud.index, require, None, first=first)

    def _decode_cloud(self, raw: RawMessage, index: int):
        """The decoded message, or None for an undecodable one after the first (a damaged log
        yields everything readable); the first cloud failing is an error."""
        try:
            return self.container.decode(raw)
        except MessageDecodeError as exc:
            if index == 0:
                raise MessageDecodeError(
                    exc.message, path=self.path, topic=raw.topic, option=exc.option
                ) from None
            log.warning("%s: %s message %d skipped: %s", self.path, raw.topic, index, exc.message)
            return None

    def _scan(
        self, raw: RawMessage, msg, index: int, require_label: bool, labels, first: bool | None = None
    ) -> Scan | None:
        try:
            cloud = decode_pointcloud2(msg, self.roles.label_field, require_label, labels)
        except (MessageDecodeError, LabelError) as exc:
            if (index == 0 if first is None else first) or isinstance(exc, LabelError):
                raise type(exc)(exc.message, path=self.path, topic=raw.topic, option=exc.option) from None
            log.warning("%s: %s message %d skipped: %s", self.path, raw.topic, index, exc.message)
            return None
        if cloud.dropped:
            log.debug("%s: cloud %d: dropped %d invalid points", raw.topic, index, cloud.dropped)
        self._notes.note(raw.topic, index, cloud)
        return Scan(
            stamp_ns=self._stamp(msg, raw),
            frame_id=cloud.frame_id,
            xyz=cloud.xyz,
            labels=cloud.labels,
            topic=raw.topic,
            index=index,
            log_time_ns=raw.log_time_ns,
        )

    def _scans_with_label_topic(self, roles: TopicRoles) -> Iterator[Scan]:
        """Clouds paired with label clouds of the same header stamp, streamed with a small window.

        A cloud whose label cloud does not come within the window (or by the end of the log) is
        dropped and counted, with one warning; only a log where no cloud matched is an error.
        A repeated stamp keeps the first message of that stamp."""
        cloud_topic, label_topic = roles.cloud_topic, roles.label_topic
        assert label_topic is not None
        # Arrival-ordered clouds, each waiting for labels; label clouds waiting for their cloud.
        clouds: OrderedDict[int, list] = OrderedDict()
        labels: OrderedDict[int, object] = OrderedDict()
        index = 0  # matched clouds
        seen = 0  # cloud messages read
        unmatched = 0  # label clouds that matched no cloud
        dropped: list[int] = []  # stamps of clouds without a label cloud
        repeated: dict[str, int] = {}

        def mismatch(stamp: int, why: str) -> LabelError:
            return LabelError(
                f"label topic {label_topic} does not match cloud topic {cloud_topic} "
                f"at stamp {stamp} ns: {why}",
                path=self.path,
                option="--label-topic",
            )

        def attach(entry: list, label_msg) -> None:
            msg = entry[1]
            lab = decode_label_cloud(label_msg, roles.label_field)
            if lab.shape[0] != point_count(msg):
                raise mismatch(header_stamp_ns(msg), f"{lab.shape[0]} labels for {point_count(msg)} points")
            entry[2] = lab

        def repeat(topic: str, stamp: int) -> None:
            if topic not in repeated:
                log.warning(
                    "%s: %s has more than one message with stamp %d ns; keeping the first",
                    self.path,
                    topic,
                    stamp,
                )
            repeated[topic] = repeated.get(topic, 0) + 1

        for raw in self.container.messages([cloud_topic, label_topic]):
            if raw.topic == cloud_topic:
                msg = self._decode_cloud(raw, seen)
                seen += 1
                if msg is None:
                    continue
                stamp = header_stamp_ns(msg)
                if stamp in clouds:
                    repeat(cloud_topic, stamp)
                    continue
                entry = [raw, msg, None]
                clouds[stamp] = entry
                if stamp in labels:
                    attach(entry, labels.pop(stamp))
            else:
                try:
                    msg = self.container.decode(raw)
                except MessageDecodeError as exc:
                    log.warning("%s: %s label cloud skipped: %s", self.path, raw.topic, exc.message)
                    continue
                stamp = header_stamp_ns(msg)
                if stamp in clouds and clouds[stamp][2] is None:
                    attach(clouds[stamp], msg)
                elif stamp in labels:
                    repeat(label_topic, stamp)
                else:
                    labels[stamp] = msg
            while clouds:
                first_stamp, first = next(iter(clouds.items()))
                if first[2] is None:
                    if len(clouds) <= LABEL_WINDOW and len(labels) <= LABEL_WINDOW:
                        break
                    clouds.popitem(last=False)
                    dropped.append(first_stamp)
                    continue
                clouds.popitem(last=False)
                scan = self._scan(first[0], first[1], index, False, first[2])
                index += 1
                if scan is not None:
                    yield scan
            while len(labels) > LABEL_WINDOW and not clouds:
                labels.popitem(last=False)
                unmatched += 1
        for stamp, (raw, msg, lab) in clouds.items():  # the end of the log: no more label clouds
            if lab is None:
                dropped.append(stamp)
                continue
            scan = self._scan(raw, msg, index, False, lab)
            index += 1
            if scan is not None:
                yield scan
        if dropped:
            if index == 0:
                raise mismatch(dropped[0], "no label cloud with this stamp (no cloud matched a label cloud)")
            log.warning(
                "%s: %d of %d clouds on %s dropped: no label cloud on %s with the same stamp "
                "(first at stamp %d ns)",
                self.path,
                len(dropped),
                index + len(dropped),
                cloud_topic,
                label_topic,
                dropped[0],
            )
        if labels or unmatched:
            log.warning(
                "%s: %d label clouds on %s matched no cloud", self.path, len(labels) + unmatched, label_topic
            )

    def close(self) -> None:
        closer = getattr(self.container, "close", None)
        if closer is not None:
            closer()

    def __enter__(self) -> Log:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_log(path: str | Path, options: ReadOptions | None = None, *, strict: bool = True) -> Log:
    """Open a log and choose its topic roles; raises LogReadError / TopicError.

    With `strict=False` an ambiguous role is kept in `log.role_error` (for `sgpr-logs info`).
    """
    options = options or ReadOptions()
    return Log(open_container(path, verify_crc=options.verify_crc), options, strict=strict)
