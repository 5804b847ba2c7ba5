"""The input log's records for `--with-input`, read as far as the file allows.

A whole MCAP is read through its summary (messages in log-time order, as before). A damaged one
(truncated, a bad length, a corrupt chunk) cannot be: then the records are read in file order up to
the damage, with CRCs checked and every length bounded by the file size, and a warning says how
many messages the copy holds. Whatever happens, the copy is a valid MCAP and never a traceback.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _describe(exc: Exception) -> str:
    if type(exc).__name__ == "EndOfFile":
        return "it ends inside a record"
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class InputRecords:
    """Schemas, channels, messages, metadata and attachments of one MCAP file, damage tolerated."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        self._size = os.fstat(self._file.fileno()).st_size
        self._trailing: list[tuple[str, Any]] = []
        self.messages_read = 0
        self.damage: str | None = None
        self._reader = None
        try:
            from mcap.reader import make_reader

            reader = make_reader(self._file, validate_crcs=True)
            reader.get_summary()  # a truncated file fails here: footer or summary unreadable
            self._leading: list[tuple[str, Any]] = [("metadata", m) for m in reader.iter_metadata()]
            self._leading += [("attachment", a) for a in reader.iter_attachments()]
            self._reader = reader
        except Exception as exc:  # any failure of a damaged file: read it linearly
            self._leading = []
            self.damage = _describe(exc)

    def leading(self) -> list[tuple[str, Any]]:
        """Metadata and attachments known before the messages (all of them, for a whole file)."""
        return self._leading

    def trailing(self) -> list[tuple[str, Any]]:
        """Metadata and attachments met while reading a damaged file linearly (after its messages)."""
        return self._trailing

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        """(schema or None, channel, message) up to the end or the damage."""
        it = self._linear() if self._reader is None else self._reader.iter_messages(log_time_order=True)
        try:
            for item in it:
                self.messages_read += 1
                yield item
        except Exception as exc:  # damage found midway: keep what was read
            self.damage = _describe(exc)
        if self.damage is not None:
            log.warning(
                "%s: the log is damaged (%s); the --with-input copy holds the %d messages read before "
                "the damage",
                self.path,
                " ".join(self.damage.split())[:200],
                self.messages_read,
            )

    def _linear(self) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.records import Attachment, Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        self._file.seek(0)
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        stream = StreamReader(self._file, validate_crcs=True, record_size_limit=max(self._size, 1))
        for record in stream.records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is not None:  # a message before its channel is not copyable
                    yield schemas.get(channel.schema_id), channel, record
            elif isinstance(record, Metadata):
                self._trailing.append(("metadata", record))
            elif isinstance(record, Attachment):
                self._trailing.append(("attachment", record))

    def close(self) -> None:
        self._file.close()
