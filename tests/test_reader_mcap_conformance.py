"""The MCAP conformance suite (../shared/data/mcap-conformance, skipped where absent): every variant
reads as its JSON says, at the record level (schemas, channels, messages with their times, sequence
and bytes, in file order), from the summary, and through the container (topics, counts, messages)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from sgpr_logs.reader.containers import normalize_msgtype, open_container
from sgpr_logs.reader.mcap_container import McapContainer
from sgpr_logs.reader.mcap_records import (
    ChannelRecord,
    DataEndRecord,
    MessageRecord,
    SchemaRecord,
    scan_records,
)
from sgpr_logs.reader.mcap_summary import read_summary

SUITE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mcap-conformance"
VARIANTS = sorted(SUITE.glob("*/*.mcap")) if SUITE.is_dir() else []


def _fields(rec: dict) -> dict:
    return dict(rec["fields"])


def _expected(rec: dict) -> tuple:
    """A JSON record as the tuple our records compare to (the fields our reader exposes)."""
    f = _fields(rec)
    if rec["type"] == "Schema":
        return ("Schema", int(f["id"]), f["name"], f["encoding"], bytes(int(b) for b in f["data"]))
    if rec["type"] == "Channel":
        return ("Channel", int(f["id"]), int(f["schema_id"]), f["topic"], f["message_encoding"])
    return (
        "Message",
        int(f["channel_id"]),
        int(f["log_time"]),
        int(f["publish_time"]),
        int(f["sequence"]),
        bytes(int(b) for b in f["data"]),
    )


def _read(rec) -> tuple:
    if isinstance(rec, SchemaRecord):
        return ("Schema", rec.id, rec.name, rec.encoding, bytes(rec.data))
    if isinstance(rec, ChannelRecord):
        return ("Channel", rec.id, rec.schema_id, rec.topic, rec.message_encoding)
    assert isinstance(rec, MessageRecord)
    return ("Message", rec.channel_id, rec.log_time, rec.publish_time, rec.sequence, bytes(rec.data))


def _split(records: list[dict]) -> tuple[list[dict], list[dict]]:
    """The records of the data section and those of the summary (after DataEnd)."""
    end = next(i for i, r in enumerate(records) if r["type"] == "DataEnd")
    return records[:end], records[end + 1 :]


@pytest.fixture(params=VARIANTS or [None], ids=lambda p: p.stem if p else "absent")
def variant(request) -> tuple[Path, list[dict]]:
    if request.param is None:
        pytest.skip(f"MCAP conformance suite not found at {SUITE}")
    path: Path = request.param
    return path, json.loads(path.with_suffix(".json").read_text())["records"]


KINDS = ("Schema", "Channel", "Message")


def test_records_in_file_order_match_the_json(variant) -> None:
    path, records = variant
    data, summary = _split(records)
    want = [_expected(r) for r in data if r["type"] in KINDS]
    with path.open("rb") as fh:
        got = list(scan_records(fh, verify_crc=True))
    ends = [i for i, r in enumerate(got) if isinstance(r, DataEndRecord)]
    assert len(ends) == 1
    assert [_read(r) for r in got[: ends[0]]] == want
    # After DataEnd the scanner sees the summary's repeated definitions, and nothing else.
    assert [_read(r) for r in got[ends[0] + 1 :]] == [
        _expected(r) for r in summary if r["type"] in ("Schema", "Channel")
    ]


def test_summary_matches_the_json(variant) -> None:
    path, records = variant
    _, summary_json = _split(records)
    with path.open("rb") as fh:
        summary = read_summary(fh, verify_crc=True)
    if not any(r["type"] != "Footer" for r in summary_json):
        assert summary is None or (summary.statistics is None and not summary.channels)
        return
    assert summary is not None
    assert sorted(_read(s) for s in summary.schemas.values()) == sorted(
        _expected(r) for r in summary_json if r["type"] == "Schema"
    )
    assert sorted(_read(c) for c in summary.channels.values()) == sorted(
        _expected(r) for r in summary_json if r["type"] == "Channel"
    )
    stats = [_fields(r) for r in summary_json if r["type"] == "Statistics"]
    if not stats:
        assert summary.statistics is None
        return
    s = summary.statistics
    assert s is not None
    assert s.message_count == int(stats[0]["message_count"])
    assert (s.start_ns, s.end_ns) == (int(stats[0]["message_start_time"]), int(stats[0]["message_end_time"]))
    assert s.channel_message_counts == {int(k): int(v) for k, v in stats[0]["channel_message_counts"].items()}
    assert len(summary.chunk_indexes) == sum(r["type"] == "ChunkIndex" for r in summary_json)


def test_container_topics_and_messages_match_the_json(variant, caplog, monkeypatch) -> None:
    path, records = variant
    features = json.loads(path.with_suffix(".json").read_text())["meta"]["variant"]["features"]
    if "st" in features:  # statistics: topics and counts come from the summary, never a counting pass

        def no_counting(self, f):
            raise AssertionError(f"{f}: counted messages though the file has statistics")

        monkeypatch.setattr(McapContainer, "_counting_pass", no_counting)
    data, _ = _split(records)
    schemas = {int(_fields(r)["id"]): _fields(r)["name"] for r in data if r["type"] == "Schema"}
    channels = {int(_fields(r)["id"]): _fields(r) for r in data if r["type"] == "Channel"}
    messages = [_fields(r) for r in data if r["type"] == "Message"]
    want_topics: dict[str, tuple[str, int]] = {}
    for cid, ch in channels.items():
        msgtype = normalize_msgtype(schemas.get(int(ch["schema_id"]), ""))
        n = sum(int(m["channel_id"]) == cid for m in messages)
        want_topics[ch["topic"]] = (msgtype, want_topics.get(ch["topic"], ("", 0))[1] + n)
    want_messages = [
        (channels[int(m["channel_id"])]["topic"], int(m["log_time"]), bytes(int(b) for b in m["data"]))
        for m in messages
    ]
    with caplog.at_level(logging.WARNING):
        container = open_container(path)
        topics = container.topics()
        got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in container.messages(topics)]
    assert {t: (i.msgtype, i.count) for t, i in topics.items()} == want_topics
    assert got == want_messages
    times = [t for _, t, _ in want_messages]
    assert container.time_range() == ((min(times), max(times)) if times else (None, None))
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], "a valid file gave a warning"
