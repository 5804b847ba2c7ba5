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


# -- a folder of keyframe graphs, and `sgpr-logs graphs` ------------------------------------------


def street_cloud(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Three poles and a wall beside a road, in the LiDAR frame."""
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    parts, labels = [], []
    for x in (4.0, 9.0, 14.0):
        ring = np.stack([x + 0.05 * np.cos(a), 3 + 0.05 * np.sin(a)], axis=1)
        parts.append(
            np.concatenate([np.column_stack([ring, np.full(8, z)]) for z in np.arange(-1.7, 1.3, 0.05)])
        )
        labels.append(np.full(len(parts[-1]), 80))
    gx, gz = np.meshgrid(np.arange(-10, 10, 0.25), np.arange(-1.7, 3, 0.25))
    parts.append(np.column_stack([gx.ravel(), np.full(gx.size, -8.0), gz.ravel()]))
    labels.append(np.full(gx.size, 50))
    road = rng.uniform(-15, 15, (3000, 3)) * [1, 1, 0] + [0, 0, -1.8]
    parts.append(road)
    labels.append(np.full(len(road), 40))
    return np.concatenate(parts).astype(np.float32), np.concatenate(labels).astype(np.uint32)


def street_log(path: Path, n_scans: int = 10, with_labels: bool = True) -> Path:
    from reader_log_fixtures import PC2, sim_messages, write_log, xyz_label_cloud

    rng = np.random.default_rng(0)
    msgs = sim_messages(n_scans=n_scans, with_labels=with_labels)
    for m in msgs:
        if m.topic == "/lidar/points":
            stamp = m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec
            xyz, labels = street_cloud(rng)
            m.msg = xyz_label_cloud(stamp, "lidar", xyz, labels if with_labels else None)
            assert m.msgtype == PC2
    return write_log(path, "mcap", msgs)


def test_sgpr_logs_graphs_command(tmp_path: Path):
    from typer.testing import CliRunner

    from sgpr_logs.cli.app import app

    log = street_log(tmp_path / "drive.mcap")
    out = tmp_path / "graphs"
    res = CliRunner().invoke(app, ["graphs", str(log), "-o", str(out)])
    assert res.exit_code == 0, res.output
    lines = (out / "index.csv").read_text().splitlines()
    assert lines[0] == "keyframe,stamp_ns,file,node_count,scan_index"
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) >= 4  # 0.5 m per scan, a keyframe per metre: every other scan
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    assert [int(r[4]) for r in rows] == list(range(0, 2 * len(rows), 2))
    files = sorted(p.name for p in out.glob("*.json"))
    assert files == sorted(r[2] for r in rows)
    for keyframe, stamp, name, nodes, _ in rows:
        assert name == f"{int(keyframe):06d}_{stamp}.json"
        doc = json.loads((out / name).read_text())
        assert list(doc)[:3] == ["nodes", "centers", "pose"]
        g = read_graph(out / name)
        assert g.num_nodes == int(nodes) == 4  # three poles, one wall
        assert sorted(g.classes.tolist()) == [5, 10, 10, 10]
        assert g.stamp_ns == int(stamp) and g.ground_height == pytest.approx(-1.8, abs=0.01)
    assert f"{len(rows)} graphs from 10 scans" in res.output  # every scan placed, half decoded
    # the same log gives the same bytes
    res2 = CliRunner().invoke(
        app, ["graphs", str(log), "-o", str(tmp_path / "again"), "--format", "sgpr", "-q"]
    )
    assert res2.exit_code == 0, res2.output
    assert (tmp_path / "again" / "index.csv").read_text() == (out / "index.csv").read_text()
    first = rows[0][2]
    assert json.loads((tmp_path / "again" / first).read_text())["format"] == "sgpr-logs-graph"


def test_graphs_command_options_and_errors(tmp_path: Path):
    from sgpr_logs.cli import main

    log = street_log(tmp_path / "drive.mcap", n_scans=6)
    out = tmp_path / "every"
    main_args = ["graphs", str(log), "-o", str(out), "--keyframe-distance", "0.1", "-q"]
    with pytest.raises(SystemExit) as done:
        main(main_args)
    assert done.value.code in (0, None)
    assert len((out / "index.csv").read_text().splitlines()) == 1 + 6

    bare = street_log(tmp_path / "bare.mcap", n_scans=3, with_labels=False)
    with pytest.raises(SystemExit) as failed:
        main(["graphs", str(bare), "-o", str(tmp_path / "x")])
    assert failed.value.code == 2
    with pytest.raises(SystemExit) as bad_map:
        main(["graphs", str(log), "--label-map", "klingon"])
    assert bad_map.value.code == 2


def test_label_error_names_log_topic_and_option(tmp_path: Path):
    from sgpr_logs.errors import LabelError
    from sgpr_logs.graph_io import write_keyframe_graphs
    from sgpr_logs.records import PosedScan, Scan

    scans = [PosedScan(Scan(5, "lidar", np.zeros((3, 3), np.float32), None, topic="/points"), np.eye(4))]
    with pytest.raises(LabelError) as err:
        write_keyframe_graphs(scans, tmp_path, lambda ps: True, lambda xyz, labels: None, source="drive.mcap")
    text = err.value.one_line()
    assert "drive.mcap" in text and "/points" in text and "--label" in text


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_written_files_get_normal_permissions(tmp_path: Path, umask: int):
    import os
    import stat

    old = os.umask(umask)
    try:
        path = write_graph(tmp_path / "g.json", sample_graph())
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert os.umask(old) == old  # the umask is left as it was


def test_graphs_command_takes_the_detect_config(tmp_path: Path):
    """The graph, keyframes and read sections a user sets for detect reach graph dumps too; the
    command line (a flag, --set) wins over the file."""
    from sgpr_logs.cli import main

    log = street_log(tmp_path / "drive.mcap", n_scans=6)
    cfg = tmp_path / "detect.yaml"
    cfg.write_text(
        "keyframes:\n  distance_m: 0.1\ngraph:\n  min_points: {pole: 100000}\nretrieval:\n  top_k: 2\n"
    )
    out = tmp_path / "g"
    with pytest.raises(SystemExit) as done:
        main(["graphs", str(log), "-o", str(out), "--config", str(cfg), "-q"])
    assert done.value.code in (0, None)
    rows = [line.split(",") for line in (out / "index.csv").read_text().splitlines()[1:]]
    assert len(rows) == 6 and {int(r[3]) for r in rows} == {1}  # every scan; the poles are gone
    again = tmp_path / "g2"
    args = ["--config", str(cfg), "--keyframe-distance", "1", "--set", "graph.min_points={pole: 1}", "-q"]
    with pytest.raises(SystemExit) as done:
        main(["graphs", str(log), "-o", str(again), *args])
    assert done.value.code in (0, None)
    rows = [line.split(",") for line in (again / "index.csv").read_text().splitlines()[1:]]
    assert len(rows) == 3 and {int(r[3]) for r in rows} == {4}
