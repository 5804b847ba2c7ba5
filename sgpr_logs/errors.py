"""Typed errors raised by library code; only the CLI turns them into messages and exit codes."""

from __future__ import annotations

from pathlib import Path


def printable(text: str | Path) -> str:
    """`text` safe to print or encode as UTF-8 anywhere: a file name that is not UTF-8 reaches
    Python with its bytes as lone surrogates (b'drive\\xff.mcap' is 'drive\\udcff.mcap'), which a
    strict UTF-8 stream refuses; here those bytes read as escapes, 'drive\\xff.mcap'."""
    try:
        return str(text).encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a lone surrogate that is no escaped byte
        return str(text).encode("utf-8", "backslashreplace").decode("utf-8")


class SgprError(Exception):
    """Base of every error that is the user's input, not a bug: the CLI prints it on one line."""

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        topic: str | None = None,
        option: str | None = None,
    ) -> None:
        self.message = message
        self.path = None if path is None else str(path)
        self.topic = topic
        self.option = option
        super().__init__(self.one_line())

    def one_line(self) -> str:
        parts = []
        if self.path:
            parts.append(printable(self.path))
        if self.topic:
            parts.append(f"topic {self.topic}")
        where = ": ".join(parts)
        text = f"{where}: {self.message}" if where else self.message
        if self.option:
            text += f" (use {self.option})"
        return printable(" ".join(text.split()))


class LogReadError(SgprError):
    """The log cannot be opened or read (missing, not a bag, unreadable)."""


class TopicError(SgprError):
    """A topic role is missing, ambiguous or names a topic that is not in the log."""


class MessageDecodeError(SgprError):
    """A message cannot be decoded (unknown type, inconsistent PointCloud2 layout)."""


class PoseError(SgprError):
    """Poses are missing, do not cover the scans, or a TF chain cannot be resolved."""


class CloudError(SgprError):
    """The clouds hold no usable points (all NaN, out of range, or empty)."""


class LabelError(SgprError):
    """Labels are missing or do not match the cloud (count, stamp, field type)."""


class ConfigError(SgprError):
    """A configuration file or option is invalid."""


class ModelError(SgprError):
    """Weights cannot be loaded or do not fit the network."""


class ResultsError(SgprError):
    """A results folder is not one, is incomplete, or holds a damaged file."""
