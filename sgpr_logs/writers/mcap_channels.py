"""loops.mcap: the detection results as Foxglove-viewable channels, in one fixed frame.

Channels (all JSON-encoded, each with a JSON schema):
- `/sgpr/loop_candidates` (`sgpr_logs.LoopCandidate`): one message per candidate row, at the
  query keyframe's stamp; the fields of loop_candidates.csv (those empty there left out), and the
  two keyframes' positions and stamps as {sec, nsec}.
- `/sgpr/keyframe_poses` (`foxglove.PosesInFrame`): every keyframe pose, one message at the first
  keyframe stamp so the whole route shows from the start of playback.
- `/sgpr/scene` (`foxglove.SceneUpdate`): per keyframe its graph's nodes as spheres coloured by
  class (entity `graph`, replaced at each keyframe), and each accepted loop as a line with a label
  (entity `loop/<query>/<match>`, kept).
- `/sgpr/evaluation` (`sgpr_logs.EvaluationSummary`): the evaluation summary, when there is one
  (evaluation/summary.json less its nulls; the schema lists this run's fields).
The run's configuration and versions are an MCAP metadata record named `sgpr-logs`.

The schemas are in the form Foxglove's and Lichtblick's parser accepts (see json_schemas.py): the
foxglove.* ones are the official files, our own give every field one type.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd

from sgpr_logs.transforms import matrices_to_quats
from sgpr_logs.writers.atomic_files import atomic_write
from sgpr_logs.writers.json_schemas import candidate_schema, foxglove_schema, schema_of, without_nulls

log = logging.getLogger(__name__)

TOPIC_CANDIDATES = "/sgpr/loop_candidates"
TOPIC_POSES = "/sgpr/keyframe_poses"
TOPIC_SCENE = "/sgpr/scene"
TOPIC_EVALUATION = "/sgpr/evaluation"
METADATA_NAME = "sgpr-logs"

# Colours (r, g, b) of the 12 node classes, in NODE_CLASS_NAMES order (SemanticKITTI-like palette).
CLASS_COLORS = np.array(
    [
        [0.39, 0.59, 0.96],
        [0.31, 0.12, 0.71],
        [0.0, 0.0, 1.0],
        [0.29, 0.0, 0.29],
        [0.69, 0.0, 0.29],
        [1.0, 0.78, 0.0],
        [1.0, 0.47, 0.2],
        [0.0, 0.69, 0.0],
        [0.53, 0.24, 0.0],
        [0.59, 0.94, 0.31],
        [1.0, 0.94, 0.59],
        [1.0, 0.0, 0.0],
    ]
)


def _time(stamp_ns: int) -> dict:
    stamp_ns = int(stamp_ns)
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _r(x: float, nd: int = 6) -> float | None:
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _pose(T: np.ndarray) -> dict:
    q = matrices_to_quats(T[:3, :3], positive_w=False)
    return {
        "position": {"x": _r(T[0, 3]), "y": _r(T[1, 3]), "z": _r(T[2, 3])},
        "orientation": {"x": _r(q[0], 9), "y": _r(q[1], 9), "z": _r(q[2], 9), "w": _r(q[3], 9)},
    }


_IDENTITY_POSE = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}


def _entity(stamp_ns: int, frame_id: str, eid: str, **prims: Any) -> dict:
    e = {
        "timestamp": _time(stamp_ns),
        "frame_id": frame_id,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    e.update(prims)
    return e


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _candidate_message(row: dict, frame_id: str, poses: np.ndarray) -> dict:
    """The schema's fields of one candidate row; an empty one (NaN, no estimate) is left out."""
    msg: dict[str, Any] = {}
    for k, spec in candidate_schema()["properties"].items():
        v = row.get(k)
        if v is None or (not isinstance(v, str) and pd.isna(v)):
            continue
        kind = spec["type"]
        if kind == "integer":
            msg[k] = int(v)
        elif kind == "boolean":
            msg[k] = bool(v)
        elif kind == "string":
            msg[k] = str(v)
        elif kind == "number" and math.isfinite(float(v)):
            msg[k] = round(float(v), 9)
    q, m = int(row["query_index"]), int(row["match_index"])
    msg["query_stamp"] = _time(row["query_stamp_ns"])
    msg["match_stamp"] = _time(row["match_stamp_ns"])
    msg["frame_id"] = frame_id
    msg["query_position"] = dict(zip("xyz", (_r(c) for c in poses[q, :3, 3]), strict=True))
    msg["match_position"] = dict(zip("xyz", (_r(c) for c in poses[m, :3, 3]), strict=True))
    return msg


def _graph_entity(
    stamp_ns: int, frame_id: str, pose: np.ndarray, graph: Any, sphere_m: float
) -> tuple[dict, int]:
    """The graph's nodes as spheres, and how many were left out for a non-finite position (the
    schema's numbers cannot be null)."""
    classes = np.asarray(graph.classes, dtype=np.int64)
    with np.errstate(over="ignore", invalid="ignore"):
        world = np.asarray(graph.centroids, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]
    finite = np.isfinite(world).all(axis=1)
    spheres = []
    for c, p in zip(classes[finite], world[finite], strict=True):
        r, g, b = CLASS_COLORS[int(c) % len(CLASS_COLORS)]
        spheres.append(
            {
                "pose": {
                    "position": {"x": _r(p[0]), "y": _r(p[1]), "z": _r(p[2])},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
                "size": {"x": sphere_m, "y": sphere_m, "z": sphere_m},
                "color": {"r": r, "g": g, "b": b, "a": 0.9},
            }
        )
    return _entity(stamp_ns, frame_id, "graph", spheres=spheres), int((~finite).sum())


def _loop_entity(stamp_ns: int, frame_id: str, row: dict, poses: np.ndarray) -> dict:
    q, m = int(row["query_index"]), int(row["match_index"])
    a, b = poses[q, :3, 3], poses[m, :3, 3]
    color = {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
    line = {
        "type": 0,
        "pose": _IDENTITY_POSE,
        "thickness": 0.3,
        "scale_invariant": False,
        "points": [
            {"x": _r(a[0]), "y": _r(a[1]), "z": _r(a[2])},
            {"x": _r(b[0]), "y": _r(b[1]), "z": _r(b[2])},
        ],
        "color": color,
        "colors": [],
        "indices": [],
    }
    mid = 0.5 * (a + b)
    text = {
        "pose": {
            "position": {"x": _r(mid[0]), "y": _r(mid[1]), "z": _r(mid[2] + 1.0)},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "billboard": True,
        "font_size": 12.0,
        "scale_invariant": True,
        "color": color,
        "text": f"{q} -> {m} ({float(row['score']):.3f})",
    }
    return _entity(stamp_ns, frame_id, f"loop/{q}/{m}", lines=[line], texts=[text])


def iter_result_messages(
    *,
    frame_id: str,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    graphs: Sequence[Any],
    candidates: pd.DataFrame,
    summary: dict | None = None,
    sphere_m: float = 0.8,
) -> Iterator[tuple[int, str, bytes]]:
    """(log_time_ns, topic, JSON payload) in time order; `summary` already without nulls."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps) == 0:
        return
    yield (
        int(stamps[0]),
        TOPIC_POSES,
        _dumps({"timestamp": _time(stamps[0]), "frame_id": frame_id, "poses": [_pose(T) for T in poses]}),
    )
    rows = candidates.to_dict("records")
    by_query: dict[int, list[dict]] = {}
    for row in rows:
        by_query.setdefault(int(row["query_index"]), []).append(row)
    skipped = 0
    for i, stamp in enumerate(stamps):
        graph, n_bad = _graph_entity(int(stamp), frame_id, poses[i], graphs[i], sphere_m)
        skipped += n_bad
        entities = [graph]
        for row in by_query.get(i, []):
            yield int(stamp), TOPIC_CANDIDATES, _dumps(_candidate_message(row, frame_id, poses))
            if bool(row["accepted"]):
                entities.append(_loop_entity(int(stamp), frame_id, row, poses))
        yield int(stamp), TOPIC_SCENE, _dumps({"deletions": [], "entities": entities})
    if skipped:
        log.warning(
            "loops.mcap: %d graph nodes with a non-finite position left out of %s (check the clouds' "
            "coordinates and the pose source)",
            skipped,
            TOPIC_SCENE,
        )
    if summary is not None:
        yield int(stamps[-1]), TOPIC_EVALUATION, _dumps(summary)


def _schemas(summary: dict | None) -> dict[str, tuple[str, bytes]]:
    """Topic: (schema name, schema bytes); the evaluation channel only with a summary."""
    out = {
        TOPIC_CANDIDATES: ("sgpr_logs.LoopCandidate", json.dumps(candidate_schema()).encode()),
        TOPIC_POSES: ("foxglove.PosesInFrame", foxglove_schema("PosesInFrame")),
        TOPIC_SCENE: ("foxglove.SceneUpdate", foxglove_schema("SceneUpdate")),
    }
    if summary is not None:
        schema = {
            "title": "sgpr_logs.EvaluationSummary",
            "description": "Evaluation against ground truth: evaluation/summary.json less its nulls",
            **schema_of(summary),
        }
        out[TOPIC_EVALUATION] = ("sgpr_logs.EvaluationSummary", json.dumps(schema).encode())
    return out


def _register_ours(writer, schemas: dict[str, tuple[str, bytes]]) -> dict[str, int]:
    ids = {}
    for topic, (name, data) in schemas.items():
        sid = writer.register_schema(name=name, encoding="jsonschema", data=data)
        ids[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    return ids


def _write(
    stream: IO[bytes],
    messages: Iterator[tuple[int, str, bytes]],
    schemas: dict[str, tuple[str, bytes]],
    metadata: dict[str, str],
    input_mcap: Path | None,
) -> None:
    from mcap.writer import Writer

    from sgpr_logs import __version__

    writer = Writer(stream)
    writer.start(profile="", library=f"sgpr-logs/{__version__}")
    ours = _register_ours(writer, schemas)
    seq = {topic: 0 for topic in ours}

    def tagged_ours():
        for t, topic, data in messages:
            yield t, 1, ("ours", topic, data)

    def add_extras(items) -> None:
        for what, r in items:
            if what == "metadata":
                writer.add_metadata(r.name, dict(r.metadata))
            else:
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)

    streams = [tagged_ours()]
    if input_mcap is not None:
        from sgpr_logs.writers.input_copy import InputRecords

        src = InputRecords(input_mcap)  # a damaged log: what is readable, and a warning
        add_extras(src.leading())
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}

        def tagged_input():
            for schema, channel, message in src.messages():
                if channel.id not in channel_ids:
                    sid = 0
                    if schema is not None:
                        if schema.id not in schema_ids:
                            schema_ids[schema.id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data
                            )
                        sid = schema_ids[schema.id]
                    channel_ids[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, sid, dict(channel.metadata)
                    )
                yield message.log_time, 0, ("input", channel_ids[channel.id], message)

        streams.insert(0, tagged_input())
    try:
        for t, _, item in heapq.merge(*streams, key=lambda x: (x[0], x[1])):
            if item[0] == "ours":
                _, topic, data = item
                writer.add_message(ours[topic], log_time=t, data=data, publish_time=t, sequence=seq[topic])
                seq[topic] += 1
            else:
                _, cid, m = item
                writer.add_message(
                    cid, log_time=m.log_time, data=m.data, publish_time=m.publish_time, sequence=m.sequence
                )
        if input_mcap is not None:
            add_extras(src.trailing())
        writer.add_metadata(METADATA_NAME, metadata)
        writer.finish()
    finally:
        if input_mcap is not None:
            src.close()


def write_loops_mcap(
    path: str | Path,
    *,
    frame_id: str,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    graphs: Sequence[Any],
    candidates: pd.DataFrame,
    metadata: dict[str, str],
    summary: dict | None = None,
    input_mcap: str | Path | None = None,
) -> Path:
    """Write the channels (and, with `input_mcap`, every record of that log first) atomically."""
    summary = None if summary is None else without_nulls(summary)
    messages = iter_result_messages(
        frame_id=frame_id,
        stamps_ns=stamps_ns,
        poses=poses,
        graphs=graphs,
        candidates=candidates,
        summary=summary,
    )
    with atomic_write(path, "wb") as f:
        _write(
            f,
            messages,
            _schemas(summary),
            {k: str(v) for k, v in metadata.items()},
            None if input_mcap is None else Path(input_mcap),
        )
    return Path(path)


def write_trajectories_mcap(
    path: str | Path,
    *,
    frame_id: str,
    stamps_ns: np.ndarray,
    trajectories: dict[str, np.ndarray],
    metadata: dict[str, str],
) -> Path:
    """Keyframe trajectories (topic: (N, 4, 4) poses) as `foxglove.PosesInFrame` channels, one
    message each at the first keyframe stamp like `/sgpr/keyframe_poses` (used by `optimize`)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    schemas = {topic: ("foxglove.PosesInFrame", foxglove_schema("PosesInFrame")) for topic in trajectories}
    messages = (
        (
            int(stamps[0]),
            topic,
            _dumps({"timestamp": _time(stamps[0]), "frame_id": frame_id, "poses": [_pose(T) for T in poses]}),
        )
        for topic, poses in trajectories.items()
    )
    with atomic_write(path, "wb") as f:
        _write(f, messages, schemas, {k: str(v) for k, v in metadata.items()}, None)
    return Path(path)
