"""Rewrite an MCAP log with the official `mcap` writer and chosen writer options (test helper)."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def rewrite_mcap(src: Path, dst: Path, rename: dict[str, str] | None = None, **options) -> Path:
    """Every schema, channel and message of `src`, in file order, written to `dst` with `options`
    (Writer keyword arguments such as repeat_channels=False, repeat_schemas=False); `rename` maps
    topic names (two channels may then share one)."""
    rename = rename or {}
    options.setdefault("compression", CompressionType.ZSTD)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with src.open("rb") as fin, dst.open("wb") as fout:
        writer = Writer(fout, **options)
        writer.start(profile="ros2", library="sgpr-logs tests")
        for schema, channel, message in make_reader(fin).iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    rename.get(channel.topic, channel.topic),
                    channel.message_encoding,
                    schema_ids.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(
                channel_ids[channel.id],
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
        writer.finish()
    return dst
