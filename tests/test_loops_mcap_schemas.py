"""loops.mcap opens in Foxglove and Lichtblick: every channel's JSON schema passes their schema-to-type
parser, the foxglove.* schemas are the published files, and every message of a real run validates.

`foxglove_datatypes` walks a schema as `parseJsonSchema` does (packages/mcap-support/src/
parseJsonSchema.ts in foxglove/studio and in lichtblick-suite/lichtblick, the same function): the root
and every nested object need `"type": "object"` and a `properties` map; a property is either a `oneOf`
whose alternatives all have a number `const` (an enum), or has exactly one `type` among boolean, string
(no `contentEncoding` but `base64`), number, integer, object (walked in turn) and array, whose `items`
have one of boolean, string (no `contentEncoding`), number, integer or object. Anything else (a list of
types, `"null"`, no type, an array of arrays, bare `{"type": "object"}`) makes the viewer reject the
channel. Stricter than the viewer where the official schemas never go: an enum is a `oneOf` of
integer consts each with a `title` (the viewer names the constant after it), and no `enum` keyword.
parseChannel.ts beside it takes the schema record's name as the root type name and needs schema
encoding `jsonschema` for message encoding `json`; the check also wants the schema's `title` to match.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader

from sgpr_logs.writers.mcap_channels import (
    TOPIC_CANDIDATES,
    TOPIC_EVALUATION,
    TOPIC_POSES,
    TOPIC_SCENE,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLE_LOG = REPO_ROOT / "sample_logs" / "town.mcap"

# Git blob ids of schemas/jsonschema/<name> at tag sdk/v0.26.0 of the official foxglove-sdk repository
# (`git ls-tree sdk/v0.26.0 schemas/jsonschema/` there); the same ids are in the folder's NOTICE.
OFFICIAL_BLOBS = {
    "SceneUpdate.json": "4a3bd8092b2fde8f6b889eb6f6c5f6bab6275a41",
    "PosesInFrame.json": "51b8b0064fda85fc7e7983c368483d29cc777c11",
    "Point3.json": "a19f98c94f3ecbbfb4d00e1bc028c4d5d4f4605c",
    "LICENSE": "0aa593ea8c2888c2015f0aec7e6d6a1c42cfeba1",
}

_SCALARS = ("boolean", "string", "number", "integer")


class RejectedError(ValueError):
    """The viewer's parser would throw on this schema."""


def foxglove_datatypes(schema: Any, type_name: str) -> dict[str, list[str]]:
    """{type name: field names} as the viewer derives them, or RejectedError with the viewer's reason."""
    out: dict[str, list[str]] = {}
    _walk_object(schema, type_name, [], out)
    return out


def _walk_object(schema: Any, type_name: str, path: list[str], out: dict[str, list[str]]) -> None:
    where = ".".join(path) or type_name
    if not isinstance(schema, dict) or schema.get("type") != "object":
        got = schema.get("type") if isinstance(schema, dict) else schema
        raise RejectedError(f'{where}: expected "type": "object", got {json.dumps(got)}')
    props = schema.get("properties")
    if not isinstance(props, dict):  # Object.entries(undefined) throws in the viewer
        raise RejectedError(f"{where}: an object without properties")
    if "enum" in schema:
        raise RejectedError(f"{where}: enum")
    fields: list[str] = []
    for name, field in props.items():
        fpath = [*path, name]
        fwhere = ".".join(fpath)
        if not isinstance(field, dict):
            raise RejectedError(f"{fwhere}: not a schema")
        if "enum" in field:
            raise RejectedError(f"{fwhere}: enum (the official schemas use a oneOf of consts)")
        if "oneOf" in field:
            alts = field["oneOf"]
            ok = isinstance(alts, list) and alts
            ok = ok and all(
                isinstance(a, dict)
                and isinstance(a.get("const"), int)
                and not isinstance(a.get("const"), bool)
                and isinstance(a.get("title"), str)
                for a in alts
            )
            if not ok:
                raise RejectedError(f"{fwhere}: oneOf alternatives must have number values and titles")
            fields += [a["title"] for a in alts] + [name]
            continue
        kind = field.get("type")
        if kind in ("boolean", "number", "integer"):
            pass
        elif kind == "string":
            if field.get("contentEncoding", "base64") != "base64":
                raise RejectedError(f"{fwhere}: unsupported contentEncoding {field['contentEncoding']!r}")
        elif kind == "object":
            _walk_object(field, f"{type_name}.{name}", fpath, out)
        elif kind == "array":
            items = field.get("items")
            ikind = items.get("type") if isinstance(items, dict) else None
            if ikind == "object":
                _walk_object(items, f"{type_name}.{name}", fpath, out)
            elif ikind not in _SCALARS:
                raise RejectedError(f"{fwhere}: unsupported type {json.dumps(ikind)} for array item")
            elif ikind == "string" and "contentEncoding" in items:
                raise RejectedError(f"{fwhere}: contentEncoding for array item")
        else:
            raise RejectedError(f"{fwhere}: unsupported type {json.dumps(kind)}")
        fields.append(name)
    out[type_name] = fields


def _strict(schema: Any) -> Any:
    """A copy where no object takes properties its schema does not list (what the viewer can type)."""
    if isinstance(schema, list):
        return [_strict(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: _strict(v) for k, v in schema.items()}
    if out.get("type") == "object" and "properties" in out:
        out["additionalProperties"] = False
    return out


def _nulls(value: Any, path: str = "") -> list[str]:
    if value is None:
        return [path]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _nulls(v, f"{path}.{k}")]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _nulls(v, f"{path}[{i}]")]
    return []


def _embedded(name: str) -> bytes:
    return (resources.files("sgpr_logs") / "data" / "foxglove_schemas" / name).read_bytes()


def _git_blob_id(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def check_loops_mcap(path: Path) -> dict[str, int]:
    """Every channel's schema walks, foxglove.* ones are the embedded files, every message validates."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        validators = {}
        for cid, ch in summary.channels.items():
            schema_rec = summary.schemas[ch.schema_id]
            assert (schema_rec.encoding, ch.message_encoding) == ("jsonschema", "json"), ch.topic
            schema = json.loads(schema_rec.data)
            foxglove_datatypes(schema, schema_rec.name)
            assert schema["title"] == schema_rec.name
            if schema_rec.name.startswith("foxglove."):
                assert schema_rec.data == _embedded(schema_rec.name.removeprefix("foxglove.") + ".json")
            jsonschema.Draft202012Validator.check_schema(schema)
            validators[cid] = jsonschema.Draft202012Validator(_strict(schema))
        counts: dict[str, int] = {}
        for _, channel, message in reader.iter_messages():
            payload = json.loads(message.data)
            errors = [e.message for e in validators[channel.id].iter_errors(payload)]
            assert not errors, (channel.topic, errors[:3])
            assert not _nulls(payload), (channel.topic, _nulls(payload)[:5])
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


# -- the walker itself: it rejects what the viewer rejects ------------------------------------------


def _obj(**props: Any) -> dict:
    return {"type": "object", "properties": props}


@pytest.mark.parametrize(
    ("schema", "reason"),
    [
        (_obj(items={"type": "array", "items": {"type": "object"}}), "without properties"),
        (_obj(x={"type": ["number", "null"]}), 'unsupported type ["number", "null"]'),
        (_obj(x={"type": "null"}), 'unsupported type "null"'),
        (_obj(x={"description": "no type"}), "unsupported type null"),
        ({"type": "object", "title": "no properties"}, "without properties"),
        (_obj(x={"type": "array", "items": {"type": "array", "items": {"type": "number"}}}), '"array"'),
        (_obj(x={"type": "array", "items": {"type": ["number", "null"]}}), "array item"),
        (_obj(x={"type": "string", "contentEncoding": "hex"}), "contentEncoding"),
        (_obj(x={"oneOf": [{"title": "A", "const": "a"}]}), "number values"),
        (_obj(x={"type": "string", "enum": ["a", "b"]}), "enum"),
        (_obj(x=_obj(y={"type": "integer"}, z={"type": "object"})), "x.z: an object without properties"),
    ],
)
def test_walker_rejects_what_the_viewer_rejects(schema: dict, reason: str) -> None:
    with pytest.raises(RejectedError, match=None) as err:
        foxglove_datatypes(schema, "t.T")
    assert reason in str(err.value)


def test_walker_types_nested_objects_like_the_viewer() -> None:
    schema = json.loads(_embedded("SceneUpdate.json"))
    types = foxglove_datatypes(schema, "foxglove.SceneUpdate")
    assert types["foxglove.SceneUpdate"] == ["deletions", "entities"]
    assert types["foxglove.SceneUpdate.entities.lines"][:4] == [
        "LINE_STRIP",
        "LINE_LOOP",
        "LINE_LIST",
        "type",
    ]
    assert "foxglove.SceneUpdate.entities.models.pose.orientation" in types


def _one_channel_log(path: Path, name: str, schema: bytes, payloads: list[dict]) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/t", "json", w.register_schema(name, "jsonschema", schema))
        for i, p in enumerate(payloads):
            w.add_message(cid, log_time=i, publish_time=i, data=json.dumps(p).encode())
        w.finish()
    return path


def test_the_check_fails_on_what_loops_mcap_held_before(tmp_path: Path) -> None:
    """The old LoopCandidate schema, a null in a message, a field the schema lacks, a changed
    foxglove schema: each one fails the check."""
    nullable = json.dumps(_obj(x={"type": ["number", "null"]}) | {"title": "sgpr_logs.LoopCandidate"})
    with pytest.raises(RejectedError, match="unsupported type"):
        check_loops_mcap(
            _one_channel_log(tmp_path / "a.mcap", "sgpr_logs.LoopCandidate", nullable.encode(), [])
        )
    plain = json.dumps(_obj(x={"type": "number"}) | {"title": "sgpr_logs.T"}).encode()
    with pytest.raises(AssertionError, match="None is not of type"):
        check_loops_mcap(_one_channel_log(tmp_path / "b.mcap", "sgpr_logs.T", plain, [{"x": None}]))
    with pytest.raises(AssertionError, match="Additional properties"):
        check_loops_mcap(_one_channel_log(tmp_path / "c.mcap", "sgpr_logs.T", plain, [{"x": 1, "y": 2}]))
    pts = json.loads(_embedded("PosesInFrame.json"))
    with pytest.raises(AssertionError):  # json-equal but not the published bytes
        check_loops_mcap(_one_channel_log(tmp_path / "d.mcap", pts["title"], json.dumps(pts).encode(), []))


# -- the embedded schemas are the published ones ----------------------------------------------------


@pytest.mark.parametrize("name", sorted(OFFICIAL_BLOBS))
def test_embedded_foxglove_files_are_the_published_files(name: str) -> None:
    data = _embedded(name)
    assert _git_blob_id(data) == OFFICIAL_BLOBS[name]
    notice = _embedded("NOTICE").decode()
    assert f"{OFFICIAL_BLOBS[name]}  {name}" in notice
    if name.endswith(".json"):
        schema = json.loads(data)
        assert schema["title"] == "foxglove." + name.removesuffix(".json")
        foxglove_datatypes(schema, schema["title"])
        jsonschema.Draft202012Validator.check_schema(schema)


# -- a real run ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sgpr_logs.pipeline import run_detection

    out = tmp_path_factory.mktemp("town") / "town.sgpr"
    run_detection(SAMPLE_LOG, output_dir=out, write_mcap=True)
    return out


def test_loops_mcap_of_the_sample_log_opens_in_foxglove(sample_run: Path) -> None:
    from sgpr_logs.writers.csv_tables import read_candidates

    counts = check_loops_mcap(sample_run / "loops.mcap")
    kf = read_candidates(sample_run / "loop_candidates.csv")
    n_kf = (sample_run / "keyframes.csv").read_text().count("\n") - 1
    assert counts == {TOPIC_POSES: 1, TOPIC_SCENE: n_kf, TOPIC_CANDIDATES: len(kf), TOPIC_EVALUATION: 1}
    # Candidates without a geometric estimate leave the pose fields out, the others carry them all.
    with open(sample_run / "loops.mcap", "rb") as f:
        cands = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=[TOPIC_CANDIDATES])]
    with_pose = [c for c in cands if "x" in c]
    assert 0 < len(with_pose) < len(cands)
    assert all({"y", "z", "qx", "qy", "qz", "qw", "inliers", "residual"} <= set(c) for c in with_pose)
    assert sum(c["accepted"] for c in cands) == int(kf["accepted"].sum())


def test_evaluation_channel_carries_the_summary_json(sample_run: Path) -> None:
    with open(sample_run / "loops.mcap", "rb") as f:
        ((_, _, msg),) = list(make_reader(f).iter_messages(topics=[TOPIC_EVALUATION]))
    on_disk = json.loads((sample_run / "evaluation" / "summary.json").read_text())

    def drop_nulls(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: drop_nulls(x) for k, x in v.items() if x is not None and x != []}
        return v

    assert json.loads(msg.data) == drop_nulls(on_disk)


def test_non_finite_nodes_and_values_never_become_nulls(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import numpy as np
    from test_writers_mcap import G, _inputs

    from sgpr_logs.writers.mcap_channels import write_loops_mcap

    stamps, poses, graphs, cand = _inputs()
    bad = graphs[4].centroids.astype(np.float64)
    bad[1] = [np.inf, 0.0, 0.0]
    bad[2] = [0.0, np.nan, 0.0]
    bad[3] = [0.0, 0.0, 1e308]
    graphs[4] = G(graphs[4].classes, bad)
    cand.loc[0, "residual"] = np.inf
    summary = {
        "retrieval": {"f1_max": np.float32(0.5), "average_precision": np.nan},
        "n": np.int64(3),
        "ground_truth": {"extrinsic_from": [], "frame": "lidar"},  # a file in the cloud frame
    }
    with caplog.at_level("WARNING"):
        out = write_loops_mcap(
            tmp_path / "loops.mcap",
            frame_id="map",
            stamps_ns=stamps,
            poses=poses,
            graphs=graphs,
            candidates=cand,
            metadata={},
            summary=summary,
        )
    assert check_loops_mcap(out)[TOPIC_SCENE] == len(stamps)
    assert "2 graph nodes with a non-finite position" in caplog.text  # 1e308 stays finite
    with open(out, "rb") as f:
        msgs = {(c.topic, m.log_time): json.loads(m.data) for _, c, m in make_reader(f).iter_messages()}
    assert len(msgs[(TOPIC_SCENE, int(stamps[4]))]["entities"][0]["spheres"]) == 3
    first = msgs[(TOPIC_CANDIDATES, int(stamps[8]))]
    assert "residual" not in first and first["inliers"] == 9
    assert msgs[(TOPIC_EVALUATION, int(stamps[-1]))] == {
        "retrieval": {"f1_max": 0.5},
        "n": 3,
        "ground_truth": {"frame": "lidar"},  # an empty list left out like a null: no item type
    }


def test_no_evaluation_channel_without_a_summary(tmp_path: Path) -> None:
    from test_writers_mcap import _inputs

    from sgpr_logs.writers.mcap_channels import write_loops_mcap

    stamps, poses, graphs, cand = _inputs()
    out = write_loops_mcap(
        tmp_path / "loops.mcap",
        frame_id="map",
        stamps_ns=stamps,
        poses=poses,
        graphs=graphs,
        candidates=cand,
        metadata={},
    )
    assert set(check_loops_mcap(out)) == {TOPIC_POSES, TOPIC_SCENE, TOPIC_CANDIDATES}


def test_every_candidate_column_is_a_loop_candidate_field() -> None:
    from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS
    from sgpr_logs.writers.json_schemas import candidate_schema

    props = candidate_schema()["properties"]
    assert set(CANDIDATE_COLUMNS) <= set(props)
    assert all(isinstance(p.get("type"), str) for p in props.values())
