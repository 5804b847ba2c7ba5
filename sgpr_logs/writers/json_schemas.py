"""JSON schemas of loops.mcap's channels, in the form Foxglove's and Lichtblick's schema parser accepts.

That parser turns a schema into message types and rejects the whole channel on anything it cannot
type: every property needs exactly one JSON type (no `["number", "null"]`), every object its
`properties`, every array its `items`. So the `foxglove.*` schemas are the official files as
published (data/foxglove_schemas, source and version in its NOTICE), written into the MCAP byte for
byte, and our own `sgpr_logs.*` schemas give each field one type; a value that is missing (NaN, no
estimate) is left out of the message rather than written as null.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

_INT = {"type": "integer"}
_NUM = {"type": "number"}
# The time shape of the official schemas: a JSON viewer reads integers as doubles, so a stamp in ns
# (1.6e18) loses its last bits there; sec / nsec keep it exact.
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}


@cache
def foxglove_schema(name: str) -> bytes:
    """The official JSON schema of `foxglove.<name>` (e.g. "SceneUpdate"), the published file's bytes."""
    return (resources.files("sgpr_logs") / "data" / "foxglove_schemas" / f"{name}.json").read_bytes()


def _field(kind: dict, description: str) -> dict:
    return {**kind, "description": description}


@cache
def candidate_schema() -> dict:
    """sgpr_logs.LoopCandidate: a loop_candidates.csv row; the pose fields only where estimated."""
    point = json.loads(foxglove_schema("Point3"))
    pose = "relative pose of the match in the query frame (p_query = T p_match); absent without an estimate"
    props = {
        "query_index": _field(_INT, "keyframe index of the query (keyframes.csv `index`)"),
        "query_stamp_ns": _field(_INT, "stamp of the query keyframe, ns"),
        "query_stamp": _field(_TIME, "the same stamp as sec / nsec (exact in a JSON viewer)"),
        "match_index": _field(_INT, "keyframe index of the match"),
        "match_stamp_ns": _field(_INT, "stamp of the match keyframe, ns"),
        "match_stamp": _field(_TIME, "the same stamp as sec / nsec"),
        "score": _field(_NUM, "the pair's SG-PR score in [0, 1]"),
        "accepted": _field({"type": "boolean"}, "accepted as a loop closure"),
        **{k: _field(_NUM, f"{k}: {pose}") for k in ("x", "y", "z", "qx", "qy", "qz", "qw")},
        "inliers": _field(_INT, "inlier graph nodes of the geometric check; absent where it did not run"),
        "residual": _field(_NUM, "RMS distance (m) of the inlier node pairs; absent as inliers"),
        "rank": _field(_INT, "rank of the match among the query's candidates, 0 = best"),
        "status": _field({"type": "string"}, "accepted, below_threshold, geometry_rejected or suppressed"),
        "frame_id": _field({"type": "string"}, "fixed frame of the positions"),
        "query_position": point,
        "match_position": point,
    }
    return {
        "title": "sgpr_logs.LoopCandidate",
        "description": "A loop-closure candidate: the match keyframe for a query keyframe, its score and, "
        "when estimated, the relative pose of the match in the query frame",
        "type": "object",
        "properties": props,
        "required": [
            "query_index",
            "query_stamp_ns",
            "query_stamp",
            "match_index",
            "match_stamp_ns",
            "match_stamp",
            "score",
            "accepted",
            "rank",
            "status",
            "frame_id",
            "query_position",
            "match_position",
        ],
    }


def without_nulls(value: Any) -> Any:
    """Plain JSON values with every null, NaN and infinity left out (numpy scalars become numbers);
    so is a field holding an empty list, whose items have no type a schema could give."""
    if isinstance(value, dict):
        out = {str(k): without_nulls(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not None and v != []}
    if isinstance(value, (list, tuple)):
        return [without_nulls(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # numpy scalar
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def schema_of(value: Any, path: str = "") -> dict:
    """The JSON schema of a null-free JSON value, one type per property (for the evaluation summary,
    whose blocks depend on the run). Raises ValueError for what the viewer cannot type: an empty or
    mixed list, a list of lists, a null."""
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return dict(_INT)
    if isinstance(value, float):
        return dict(_NUM)
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        return {
            "type": "object",
            "properties": {k: schema_of(v, f"{path}.{k}") for k, v in value.items()},
            "required": list(value),
        }
    if isinstance(value, list) and value and not isinstance(value[0], list):
        kinds = [schema_of(v, f"{path}[]") for v in value]
        if all(k["type"] in ("integer", "number") for k in kinds):
            kinds = [dict(_NUM) if any(k["type"] == "number" for k in kinds) else dict(_INT)]
        if any(k != kinds[0] for k in kinds):
            raise ValueError(f"{path or 'value'}: list items of different shapes have no single JSON type")
        return {"type": "array", "items": kinds[0]}
    raise ValueError(f"{path or 'value'}: {type(value).__name__} {value!r:.40} has no JSON schema type")
