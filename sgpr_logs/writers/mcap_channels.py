"""loops.mcap: the detection results as Foxglove-viewable channels, in one fixed frame.

Channels (all JSON-encoded, each with a JSON schema):
- `/sgpr/loop_candidates` (`sgpr_logs.LoopCandidate`): one message per candidate row, at the
  query keyframe's stamp; the same fields as loop_candidates.csv.
- `/sgpr/keyframe_poses` (`foxglove.PosesInFrame`): every keyframe pose, one message at the first
  keyframe stamp so the whole route shows from the start of playback.
- `/sgpr/scene` (`foxglove.SceneUpdate`): per keyframe its graph's nodes as spheres coloured by
  class (entity `graph`, replaced at each keyframe), and each accepted loop as a line with a label
  (entity `loop/<query>/<match>`, kept).
- `/sgpr/evaluation` (`sgpr_logs.EvaluationSummary`): the evaluation summary, when there is one.
The run's configuration and versions are an MCAP metadata record named `sgpr-logs`.

The Foxglove schemas below are written from the schema reference at docs.foxglove.dev
(foxglove.PosesInFrame, foxglove.SceneUpdate and the types they use); enums are integers.
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pandas as pd

from sgpr_logs.writers.atomic_files import atomic_write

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

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_TIME = {"type": "object", "title": "time", "properties": {"sec": _INT, "nsec": _INT}}
_DURATION = {"type": "object", "title": "duration", "properties": {"sec": _INT, "nsec": _INT}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_POINT3 = {"type": "object", "title": "foxglove.Point3", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {
    "type": "object",
    "title": "foxglove.Quaternion",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {
    "type": "object",
    "title": "foxglove.Color",
    "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM},
}


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


POSES_IN_FRAME_SCHEMA = {
    "title": "foxglove.PosesInFrame",
    "description": "An array of timestamped poses for an object or reference frame in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": _array(_POSE)},
}

_SPHERE = {
    "type": "object",
    "title": "foxglove.SpherePrimitive",
    "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
}
_LINE = {
    "type": "object",
    "title": "foxglove.LinePrimitive",
    "properties": {
        "type": {
            "title": "foxglove.LineType",
            "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
            "oneOf": [
                {"title": "LINE_STRIP", "const": 0},
                {"title": "LINE_LOOP", "const": 1},
                {"title": "LINE_LIST", "const": 2},
            ],
        },
        "pose": _POSE,
        "thickness": _NUM,
        "scale_invariant": {"type": "boolean"},
        "points": _array(_POINT3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _array(_INT),
    },
}
_TEXT = {
    "type": "object",
    "title": "foxglove.TextPrimitive",
    "properties": {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": _NUM,
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
}
_KEYVALUE = {
    "type": "object",
    "title": "foxglove.KeyValuePair",
    "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
}
_ENTITY = {
    "type": "object",
    "title": "foxglove.SceneEntity",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_KEYVALUE),
        "arrows": _array({"type": "object"}),
        "cubes": _array({"type": "object"}),
        "spheres": _array(_SPHERE),
        "cylinders": _array({"type": "object"}),
        "lines": _array(_LINE),
        "triangles": _array({"type": "object"}),
        "texts": _array(_TEXT),
        "models": _array({"type": "object"}),
    },
}
_DELETION = {
    "type": "object",
    "title": "foxglove.SceneEntityDeletion",
    "properties": {
        "timestamp": _TIME,
        "type": {
            "title": "foxglove.SceneEntityDeletionType",
            "description": "0 MATCHING_ID, 1 ALL",
            "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
        },
        "id": {"type": "string"},
    },
}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {"deletions": _array(_DELETION), "entities": _array(_ENTITY)},
}

_NULLABLE_NUM = {"type": ["number", "null"]}
CANDIDATE_SCHEMA = {
    "title": "sgpr_logs.LoopCandidate",
    "description": "A loop-closure candidate: the match keyframe for a query keyframe, its score and, when "
    "estimated, the relative pose of the match in the query frame (p_query = T p_match)",
    "type": "object",
    "properties": {
        "query_index": _INT,
        "query_stamp_ns": _INT,
        "match_index": _INT,
        "match_stamp_ns": _INT,
        "score": _NUM,
        "accepted": {"type": "boolean"},
        "rank": _INT,
        "status": {"type": "string"},
        "x": _NULLABLE_NUM,
        "y": _NULLABLE_NUM,
        "z": _NULLABLE_NUM,
        "qx": _NULLABLE_NUM,
        "qy": _NULLABLE_NUM,
        "qz": _NULLABLE_NUM,
        "qw": _NULLABLE_NUM,
        "inliers": {"type": ["integer", "null"]},
        "residual": _NULLABLE_NUM,
        "frame_id": {"type": "string"},
        "query_position": _POINT3,
        "match_position": _POINT3,
    },
    "required": ["query_index", "query_stamp_ns", "match_index", "match_stamp_ns", "score", "accepted"],
}
EVALUATION_SCHEMA = {
    "title": "sgpr_logs.EvaluationSummary",
    "description": "Evaluation of the run against ground truth (see evaluation/summary.json)",
    "type": "object",
}


def _time(stamp_ns: int) -> dict:
    stamp_ns = int(stamp_ns)
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _r(x: float, nd: int = 6) -> float | None:
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _pose(T: np.ndarray) -> dict:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat()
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


def _json_safe(obj: Any) -> Any:
    """Plain JSON values: NaN / inf become null, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(float(obj)) else None
    return obj if obj is None or isinstance(obj, str) else str(obj)


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _candidate_message(row: dict, frame_id: str, poses: np.ndarray) -> dict:
    msg = {}
    for k, v in row.items():
        if k in ("query_index", "match_index", "query_stamp_ns", "match_stamp_ns", "rank"):
            msg[k] = int(v)
        elif k == "accepted":
            msg[k] = bool(v)
        elif k == "status":
            msg[k] = str(v)
        elif k == "inliers":
            msg[k] = None if pd.isna(v) else int(v)
        else:
            msg[k] = _r(v, 9)
    q, m = int(row["query_index"]), int(row["match_index"])
    msg["frame_id"] = frame_id
    msg["query_position"] = dict(zip("xyz", (_r(c) for c in poses[q, :3, 3]), strict=True))
    msg["match_position"] = dict(zip("xyz", (_r(c) for c in poses[m, :3, 3]), strict=True))
    return msg


def _graph_entity(stamp_ns: int, frame_id: str, pose: np.ndarray, graph: Any, sphere_m: float) -> dict:
    classes = np.asarray(graph.classes, dtype=np.int64)
    world = np.asarray(graph.centroids, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]
    spheres = []
    for c, p in zip(classes, world, strict=True):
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
    return _entity(stamp_ns, frame_id, "graph", spheres=spheres)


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
    """(log_time_ns, topic, JSON payload) in time order."""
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
    for i, stamp in enumerate(stamps):
        entities = [_graph_entity(int(stamp), frame_id, poses[i], graphs[i], sphere_m)]
        for row in by_query.get(i, []):
            yield int(stamp), TOPIC_CANDIDATES, _dumps(_candidate_message(row, frame_id, poses))
            if bool(row["accepted"]):
                entities.append(_loop_entity(int(stamp), frame_id, row, poses))
        yield int(stamp), TOPIC_SCENE, _dumps({"deletions": [], "entities": entities})
    if summary is not None:
        yield int(stamps[-1]), TOPIC_EVALUATION, _dumps(_json_safe(summary))


_SCHEMAS = {
    TOPIC_CANDIDATES: ("sgpr_logs.LoopCandidate", CANDIDATE_SCHEMA),
    TOPIC_POSES: ("foxglove.PosesInFrame", POSES_IN_FRAME_SCHEMA),
    TOPIC_SCENE: ("foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA),
    TOPIC_EVALUATION: ("sgpr_logs.EvaluationSummary", EVALUATION_SCHEMA),
}


def _register_ours(writer) -> dict[str, int]:
    ids = {}
    for topic, (name, schema) in _SCHEMAS.items():
        sid = writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        ids[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    return ids


def _write(
    stream: BinaryIO,
    messages: Iterator[tuple[int, str, bytes]],
    metadata: dict[str, str],
    input_mcap: Path | None,
) -> None:
    from mcap.writer import Writer

    from sgpr_logs import __version__

    writer = Writer(stream)
    writer.start(profile="", library=f"sgpr-logs/{__version__}")
    ours = _register_ours(writer)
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
            {k: str(v) for k, v in metadata.items()},
            None if input_mcap is None else Path(input_mcap),
        )
    return Path(path)
