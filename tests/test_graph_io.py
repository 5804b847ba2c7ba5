"""Graph files: the authors' JSON (their published graphs load) and ours, round trips, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sgpr_logs.graph_io import GraphFileError, dumps_graph, read_graph, write_graph
from sgpr_logs.semantic_graph import SemanticGraph


def sample_graph(with_meta: bool = True) -> SemanticGraph:
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    pose[:3, 3] = (10.5, -3.25, 0.125)
    rot = np.array([[1.0, 0, 0], [0, 0.99, -0.141], [0, 0.141, 0.99]])
    g = SemanticGraph(
        classes=np.array([0, 0, 5, 7, 10]),
        centroids=rng.normal(0, 10, (5, 3)).astype(np.float32),
        point_counts=np.array([900, 120, 5000, 800, 101]),
        ground_height=-1.73,
        gravity_rotation=rot,
    )
    return g.with_meta(stamp_ns=1_234_567_890_123, pose=pose) if with_meta else g


def assert_equal(a: SemanticGraph, b: SemanticGraph) -> None:
    np.testing.assert_array_equal(a.classes, b.classes)
    np.testing.assert_array_equal(a.centroids, b.centroids)  # float32 survives JSON exactly
    np.testing.assert_array_equal(a.point_counts, b.point_counts)
    assert a.ground_height == b.ground_height or (np.isnan(a.ground_height) and np.isnan(b.ground_height))
    np.testing.assert_array_equal(a.gravity_rotation, b.gravity_rotation)
    assert a.stamp_ns == b.stamp_ns
    assert (a.pose is None and b.pose is None) or np.array_equal(a.pose, b.pose)


@pytest.mark.parametrize("fmt", ["authors", "sgpr"])
@pytest.mark.parametrize("with_meta", [True, False])
def test_round_trip(tmp_path: Path, fmt: str, with_meta: bool):
    g = sample_graph(with_meta)
    p = write_graph(tmp_path / "sub" / "g.json", g, fmt)
    assert_equal(g, read_graph(p))
    assert not [q for q in p.parent.iterdir() if q.name != "g.json"]  # no temporary left behind


def test_authors_format_keys_and_pose_layout():
    doc = json.loads(dumps_graph(sample_graph(), "authors"))
    assert list(doc)[:3] == ["nodes", "centers", "pose"]
    assert doc["nodes"] == [0, 0, 5, 7, 10]
    assert len(doc["pose"]) == 12 and doc["pose"][3] == 10.5 and doc["pose"][7] == -3.25  # 3x4 row-major
    assert doc["ground_height"] == pytest.approx(-1.73)


def test_unknown_ground_is_null_and_same_graph_same_bytes():
    g = SemanticGraph(np.array([3]), np.zeros((1, 3)), np.array([400]))
    text = dumps_graph(g, "sgpr")
    assert json.loads(text)["ground_height"] is None and "NaN" not in text
    assert dumps_graph(g, "sgpr") == text


@pytest.mark.parametrize("name", ["0", "3", "250"])
def test_the_authors_published_graphs_load(shared_data: Path, tmp_path: Path, name: str):
    path = shared_data / "sgpr_reference" / "graphs" / f"{name}.json"
    raw = json.loads(path.read_text())
    g = read_graph(path)
    assert 31 <= g.num_nodes <= 43
    np.testing.assert_array_equal(g.classes, raw["nodes"])
    np.testing.assert_allclose(g.centroids, raw["centers"], rtol=1e-6)
    np.testing.assert_allclose(g.pose[:3, :4].reshape(-1), raw["pose"])
    assert (g.point_counts == 0).all() and np.isnan(g.ground_height)
    # written back in their format, the same numbers come out
    again = json.loads(dumps_graph(g, "authors"))
    assert again["nodes"] == raw["nodes"]
    np.testing.assert_allclose(again["centers"], raw["centers"], rtol=1e-6)
    np.testing.assert_allclose(again["pose"], raw["pose"])


def test_training_file_key_spelling(tmp_path: Path):
    p = tmp_path / "pair.json"
    p.write_text(json.dumps({"nodes_1": [1, 2], "centers_1": [[0, 0, 0], [1, 2, 3]], "pose": [0] * 12}))
    assert read_graph(p).num_nodes == 2


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        "[1, 2]",
        '{"nodes": [1]}',
        '{"nodes": [1, 2], "centers": [[0, 0, 0]]}',
        '{"nodes": [12], "centers": [[0, 0, 0]]}',
        '{"nodes": [1.5], "centers": [[0, 0, 0]]}',
        '{"nodes": [1], "centers": [[0, 0]]}',
        '{"nodes": [1], "centers": [[0, 0, 0]], "pose": [1, 2, 3]}',
        '{"format": "sgpr-logs-graph", "version": 99, "classes": [], "centroids": []}',
    ],
)
def test_bad_files_are_typed_errors_naming_the_file(tmp_path: Path, text: str):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(GraphFileError) as err:
        read_graph(p)
    assert str(p) in str(err.value)


def test_missing_file(tmp_path: Path):
    with pytest.raises(GraphFileError, match="cannot read"):
        read_graph(tmp_path / "nope.json")
