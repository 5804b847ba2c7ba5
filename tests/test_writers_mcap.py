"""loops.mcap reads back with the mcap library: schemas, JSON messages, counts, metadata, --with-input."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
from mcap.reader import make_reader
from mcap.writer import Writer

from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, read_candidates, write_candidates
from sgpr_logs.writers.mcap_channels import (
    TOPIC_CANDIDATES,
    TOPIC_EVALUATION,
    TOPIC_POSES,
    TOPIC_SCENE,
    write_loops_mcap,
)


@dataclass(frozen=True)
class G:
    classes: np.ndarray
    centroids: np.ndarray


def _inputs(n: int = 12):
    rng = np.random.default_rng(0)
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 500_000_000
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 2.0
    graphs = [G(rng.integers(0, 12, 5), rng.normal(size=(5, 3)).astype(np.float32)) for _ in range(n)]
    cand = pd.DataFrame(
        {
            "query_index": [8, 9, 11],
            "query_stamp_ns": stamps[[8, 9, 11]],
            "match_index": [1, 2, 3],
            "match_stamp_ns": stamps[[1, 2, 3]],
            "score": [0.9, 0.8, 0.3],
            "accepted": [True, False, False],
            "x": [1.0, np.nan, np.nan],
            "y": [0.5, np.nan, np.nan],
            "z": [0.0, np.nan, np.nan],
            "qx": [0.0, np.nan, np.nan],
            "qy": [0.0, np.nan, np.nan],
            "qz": [0.0, np.nan, np.nan],
            "qw": [1.0, np.nan, np.nan],
            "inliers": pd.array([9, None, None], dtype="Int64"),
            "residual": [0.2, np.nan, np.nan],
            "rank": [0, 0, 0],
            "status": ["accepted", "suppressed", "below_threshold"],
        }
    )[CANDIDATE_COLUMNS]
    return stamps, poses, graphs, cand


def _read_all(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(s, c, m) for s, c, m in reader.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return summary, msgs, meta


def test_loops_mcap_reads_back(tmp_path) -> None:
    stamps, poses, graphs, cand = _inputs()
    csv = write_candidates(tmp_path / "loop_candidates.csv", cand)
    p = write_loops_mcap(
        tmp_path / "loops.mcap",
        frame_id="odom",
        stamps_ns=stamps,
        poses=poses,
        graphs=graphs,
        candidates=cand,
        metadata={"config": "threshold: 0.5\n"},
        summary={"retrieval": {"f1_max": 0.8, "precision_at_f1_max": float("nan")}},
    )
    summary, msgs, meta = _read_all(p)
    # Every schema passes the viewers' parser, every message validates (test_loops_mcap_schemas).
    from test_loops_mcap_schemas import check_loops_mcap

    assert check_loops_mcap(p)[TOPIC_CANDIDATES] == len(cand)
    # Every channel has a schema, every message is JSON.
    for ch in summary.channels.values():
        assert ch.schema_id != 0 and ch.schema_id in summary.schemas
        assert summary.schemas[ch.schema_id].encoding == "jsonschema" and ch.message_encoding == "json"
        json.loads(summary.schemas[ch.schema_id].data)
    by_topic: dict[str, list] = {}
    for schema, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append(
            (schema.name, json.loads(message.data), message.log_time)
        )
    assert {t: by_topic[t][0][0] for t in by_topic} == {
        TOPIC_CANDIDATES: "sgpr_logs.LoopCandidate",
        TOPIC_POSES: "foxglove.PosesInFrame",
        TOPIC_SCENE: "foxglove.SceneUpdate",
        TOPIC_EVALUATION: "sgpr_logs.EvaluationSummary",
    }
    # Candidate counts match the CSV, field by field for the leading columns.
    rows = read_candidates(csv)
    got = [m for _, m, _ in by_topic[TOPIC_CANDIDATES]]
    assert len(got) == len(rows)
    for m, r in zip(got, rows.itertuples(), strict=True):
        assert (m["query_index"], m["match_index"], m["accepted"]) == (
            r.query_index,
            r.match_index,
            r.accepted,
        )
        assert m["score"] == r.score and m["frame_id"] == "odom"
        assert m["query_stamp"]["sec"] * 1_000_000_000 + m["query_stamp"]["nsec"] == r.query_stamp_ns
    # Empty CSV fields are left out of the message (one JSON type per field, never null).
    assert "x" not in got[1] and "inliers" not in got[1] and got[0]["inliers"] == 9 and got[0]["x"] == 1.0
    # Poses: one PosesInFrame with every keyframe, in the fixed frame.
    ((_, poses_msg, t0),) = by_topic[TOPIC_POSES]
    assert t0 == stamps[0] and poses_msg["frame_id"] == "odom" and len(poses_msg["poses"]) == len(stamps)
    assert poses_msg["poses"][3]["position"]["x"] == 6.0
    assert set(poses_msg["timestamp"]) == {"sec", "nsec"}
    # Scene: one update per keyframe; the graph entity, and one loop line for the accepted candidate.
    scenes = [m for _, m, _ in by_topic[TOPIC_SCENE]]
    assert len(scenes) == len(stamps)
    ids = [e["id"] for s in scenes for e in s["entities"]]
    assert ids.count("graph") == len(stamps) and ids.count("loop/8/1") == 1 and len(ids) == len(stamps) + 1
    loop = next(e for s in scenes for e in s["entities"] if e["id"] == "loop/8/1")
    assert loop["frame_id"] == "odom" and len(loop["lines"][0]["points"]) == 2 and loop["texts"]
    assert len(scenes[0]["entities"][0]["spheres"]) == 5
    # The evaluation summary: NaN left out (valid JSON, no null).
    assert by_topic[TOPIC_EVALUATION][0][1]["retrieval"] == {"f1_max": 0.8}
    # Messages are in time order; the run's configuration is a metadata record.
    times = [m.log_time for _, _, m in msgs]
    assert times == sorted(times)
    assert meta["sgpr-logs"]["config"] == "threshold: 0.5\n"


def _input_log(path) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("demo.Msg", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/demo", "json", sid)
        for i in range(20):
            t = 1_000_000_000 + i * 300_000_000
            w.add_message(cid, log_time=t, data=json.dumps({"i": i}).encode(), publish_time=t)
        w.add_metadata("recorder", {"who": "test"})
        w.finish()


def test_with_input_copies_every_input_record(tmp_path) -> None:
    src = tmp_path / "drive.mcap"
    _input_log(src)
    before = src.read_bytes()
    stamps, poses, graphs, cand = _inputs()
    out = write_loops_mcap(
        tmp_path / "drive.with_loops.mcap",
        frame_id="map",
        stamps_ns=stamps,
        poses=poses,
        graphs=graphs,
        candidates=cand,
        metadata={"config": "x"},
        input_mcap=src,
    )
    assert src.read_bytes() == before
    _, msgs, meta = _read_all(out)
    demo = [json.loads(m.data)["i"] for _, c, m in msgs if c.topic == "/demo"]
    assert demo == list(range(20))
    assert sum(c.topic == TOPIC_CANDIDATES for _, c, _ in msgs) == len(cand)
    assert meta["recorder"] == {"who": "test"} and "sgpr-logs" in meta
    times = [m.log_time for _, _, m in msgs]
    assert times == sorted(times)
