"""Which container a path is, and the small interface every container offers to the reader.

A container yields raw messages of chosen topics in file order and decodes them into rosbags
message objects, so the rest of the reader sees one message model whatever the file format.
"""

from __future__ import annotations

import logging
import os
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from sgpr_logs.errors import LogReadError

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0"


@dataclass(frozen=True)
class TopicInfo:
    """A topic as the container index (or a counting pass) describes it."""

    name: str
    msgtype: str  # rosbags style, e.g. "sensor_msgs/msg/PointCloud2"
    count: int
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float | None:
        """Mean message rate over the topic's own span; None with fewer than two messages."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)


@dataclass(frozen=True)
class RawMessage:
    """One serialised message; `decode()` of its container turns it into a message object."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview
    encoding: str  # "cdr" or "ros1"


class Container(Protocol):
    """What the reader needs from a log file format."""

    kind: str
    path: Path

    def topics(self) -> dict[str, TopicInfo]: ...

    def time_range(self) -> tuple[int | None, int | None]: ...

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]: ...

    def decode(self, raw: RawMessage) -> object: ...


def normalize_msgtype(name: str) -> str:
    """`pkg/Type` (ROS 1 style) and `pkg/msg/Type` both become `pkg/msg/Type`."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


_NOT_REGULAR = (
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a directory"),
)


def require_regular_file(path: Path) -> None:
    """Refuse what is not a regular file before opening it: opening a FIFO blocks until someone
    writes to it, and a device or directory is no log. Symbolic links to files are followed."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise LogReadError(f"cannot read the file ({exc.strerror or exc})", path=path) from None
    if stat.S_ISREG(mode):
        return
    what = next((name for test, name in _NOT_REGULAR if test(mode)), "not a regular file")
    raise LogReadError(
        f"is {what}, not a log file: pass a .mcap or .bag file, or a ROS 2 bag folder", path=path
    )


def _sniff(path: Path) -> bytes:
    require_regular_file(path)
    try:
        with path.open("rb") as f:
            return f.read(16)
    except OSError as exc:
        raise LogReadError(f"cannot read the file: {exc.strerror or exc}", path=path) from None


def _ros2_folder(path: Path, verify_crc: bool) -> Container:
    import yaml

    meta_path = path / "metadata.yaml"
    require_regular_file(meta_path)
    try:
        meta = yaml.safe_load(meta_path.read_text())
        info = meta["rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", ""))
        files = [path / p for p in info.get("relative_file_paths", [])]
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise LogReadError(f"unreadable ROS 2 metadata.yaml ({exc})", path=meta_path) from None
    if storage == "mcap" or (files and all(f.suffix == ".mcap" for f in files)):
        from sgpr_logs.reader.mcap_container import McapContainer

        present = [f for f in files if f.exists()]
        if not present:
            raise LogReadError("ROS 2 bag folder lists no .mcap file that exists", path=path)
        for f in present:
            require_regular_file(f)
        return McapContainer(present, kind="ros2 bag (mcap)", path=path, verify_crc=verify_crc)
    from sgpr_logs.reader.rosbags_container import RosbagsContainer

    for f in files:
        if f.exists():
            require_regular_file(f)
    return RosbagsContainer(path, kind=f"ros2 bag ({storage or 'sqlite3'})")


def open_container(path: str | Path, verify_crc: bool = False) -> Container:
    """The container for a ROS 1 `.bag`, a ROS 2 bag folder (or its metadata.yaml / .db3), or an `.mcap`."""
    p = Path(path).expanduser()
    if not p.exists():
        raise LogReadError("no such file or directory", path=p)
    if p.is_dir():  # a ROS 2 bag folder; every other path must be a regular file (checked on opening)
        if (p / "metadata.yaml").exists():  # not a regular file: refused there, not taken for no bag
            return _ros2_folder(p, verify_crc)
        inside = sorted(x.name for x in p.iterdir() if x.suffix in {".mcap", ".bag", ".db3"})
        hint = f"; it holds {', '.join(inside[:5])}: pass one of those files" if inside else ""
        raise LogReadError(f"directory is not a ROS 2 bag (no metadata.yaml){hint}", path=p)
    if p.name == "metadata.yaml" or (p.suffix == ".db3" and (p.parent / "metadata.yaml").is_file()):
        return _ros2_folder(p.parent, verify_crc)
    head = _sniff(p)
    if head.startswith(MCAP_MAGIC):
        from sgpr_logs.reader.mcap_container import McapContainer

        return McapContainer([p], kind="mcap", path=p, verify_crc=verify_crc)
    if head.startswith(ROS1_MAGIC):
        if p.suffix != ".bag":
            raise LogReadError("a ROS 1 bag must have the .bag suffix to be opened", path=p)
        from sgpr_logs.reader.ros1_linear import Ros1LinearContainer
        from sgpr_logs.reader.rosbags_container import RosbagsContainer

        try:
            return RosbagsContainer(p, kind="ros1 bag")
        except LogReadError as exc:
            log.warning("%s: %s; reading the bag linearly instead", p, exc.message)
            return Ros1LinearContainer(p)
    if p.suffix == ".db3":
        raise LogReadError("a .db3 file needs the metadata.yaml of its ROS 2 bag folder beside it", path=p)
    if not head:
        raise LogReadError("the file is empty", path=p)
    raise LogReadError("not a ROS 1 bag, ROS 2 bag or MCAP file (unknown magic bytes)", path=p)
