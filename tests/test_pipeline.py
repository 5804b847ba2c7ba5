"""The detect pipeline end to end on a small synthetic world, with fakes for the reader, graph
builder and model that satisfy the protocols of `pipeline.stages` (the real ones are exercised in
test_pipeline_e2e.py)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from close_outputs import assert_csv_close, assert_g2o_close, assert_results_close

from sgpr_logs.config import DetectConfig
from sgpr_logs.errors import LabelError, PoseError
from sgpr_logs.keyframes import KeyframeConfig, KeyframeFilter, Keyframer
from sgpr_logs.pipeline import Stages, detect, evaluate_results, run_detection
from sgpr_logs.reader.containers import TopicInfo
from sgpr_logs.reader.topic_roles import TopicRoles
from sgpr_logs.records import PosedScan, Scan

N_LANDMARKS = 120
RANGE_M = 16.0


def _world(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks (class, xyz) along a 60 x 40 m rectangular block."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, N_LANDMARKS, endpoint=False)
    per = 2 * (60 + 40)
    s = t * per
    xy = np.where(
        s[:, None] < 60,
        np.c_[s, -5 + 0 * s],
        np.where(
            s[:, None] < 100,
            np.c_[65 + 0 * s, s - 60],
            np.where(s[:, None] < 160, np.c_[160 - s, 45 + 0 * s], np.c_[-5 + 0 * s, 200 - s]),
        ),
    )
    xy = xy + rng.normal(0, 1.0, xy.shape)
    z = rng.uniform(0.5, 3.0, N_LANDMARKS)
    return rng.integers(0, 12, N_LANDMARKS), np.c_[xy, z]


def _route(n_scans: int, laps: float, stand_still: int = 0) -> np.ndarray:
    """(n, 4, 4) poses driving around the 60 x 40 m rectangle, optionally standing still first."""
    per = 200.0
    s = np.linspace(0, laps * per, n_scans - stand_still) % per
    s = np.r_[np.zeros(stand_still), s]
    x = np.where(s < 60, s, np.where(s < 100, 60, np.where(s < 160, 160 - s, 0)))
    y = np.where(s < 60, 0, np.where(s < 100, s - 60, np.where(s < 160, 40, 200 - s)))
    yaw = np.where(s < 60, 0, np.where(s < 100, np.pi / 2, np.where(s < 160, np.pi, -np.pi / 2)))
    T = np.tile(np.eye(4), (n_scans, 1, 1))
    c, sn = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -sn, sn, c
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, 1.8
    return T


FAKE_ROLES = TopicRoles(
    cloud_topic="/points",
    label_topic=None,
    label_field="label",
    pose_source="topic",
    pose_topic="/odom",
    tf_topics=(),
    gt_source="topic",
    gt_topic="/ground_truth/odom",
)


@dataclass
class FakeLog:
    """A `stages.ScanLog`: the roles and index of a log of `len(poses)` clouds on /points."""

    path: Path
    poses: np.ndarray
    rate_hz: float = 4.0
    labels: bool = True
    with_poses: bool = True
    closed: bool = False
    seed: int = 0
    roles: TopicRoles = FAKE_ROLES

    def topics(self) -> dict[str, TopicInfo]:
        return {"/points": TopicInfo("/points", "sensor_msgs/msg/PointCloud2", len(self.poses))}

    def close(self) -> None:
        self.closed = True


def fake_posed_scans(log: FakeLog, keep):
    if not log.with_poses:
        return
    classes, lm = _world()
    rng = np.random.default_rng(log.seed)
    for i, T in enumerate(log.poses):
        local = (lm - T[:3, 3]) @ T[:3, :3]
        vis = np.flatnonzero(np.linalg.norm(local[:, :2], axis=1) < RANGE_M)
        pts = np.repeat(local[vis], 20, axis=0) + rng.normal(0, 0.05, (20 * len(vis), 3))
        labels = (np.repeat(classes[vis], 20) | (np.repeat(vis + 1, 20) << 16)).astype(np.uint32)
        stamp = 1_000_000_000 + int(i * 1e9 / log.rate_hz)
        if not keep(stamp, T, i):
            continue
        scan = Scan(
            stamp_ns=stamp,
            frame_id="lidar",
            xyz=pts.astype(np.float32),
            labels=labels if log.labels else None,
            topic="/points",
            index=i,
        )
        yield PosedScan(scan=scan, pose=T, gt_pose=T.copy(), extras={"fixed_frame": "odom"})


@dataclass(frozen=True)
class FakeGraph:
    classes: np.ndarray
    centroids: np.ndarray
    instances: np.ndarray
    point_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    ground_height: float = float("nan")


@dataclass(frozen=True)
class FakeGraphBuilder:
    """A `stages.GraphBuilder`: one node per instance id (picklable, for the graph workers)."""

    def __call__(self, xyz, labels, /) -> FakeGraph:
        inst = (labels >> 16).astype(np.int64)
        ids, inv = np.unique(inst, return_inverse=True)
        cent = np.zeros((len(ids), 3))
        np.add.at(cent, inv, xyz)
        counts = np.bincount(inv)
        cent /= counts[:, None]
        cls = np.zeros(len(ids), dtype=np.int64)
        cls[inv] = labels & 0xFFFF
        return FakeGraph(cls, cent.astype(np.float32), ids, counts)


def fake_build_graph(cfg) -> FakeGraphBuilder:
    return FakeGraphBuilder()


def keep_every_scan(cfg) -> KeyframeFilter:
    """The real keyframe filter with every spacing criterion off: each scan is a keyframe."""
    return KeyframeFilter(Keyframer(KeyframeConfig(distance_m=None)))


class FakeModel:
    """A `stages.PlaceModel`. Embedding: which landmarks are seen, weighted by their nearness;
    score: cosine similarity."""

    source = "fake"

    def embed_graphs(self, graphs, batch=64):
        e = np.zeros((len(graphs), N_LANDMARKS), dtype=np.float32)
        for i, g in enumerate(graphs):
            r = np.linalg.norm(np.asarray(g.centroids)[:, :2], axis=1)
            e[i, g.instances - 1] = np.exp(-((r / 6.0) ** 2))
        return e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9)

    def score_matrix(self, a, b, block=1024, order=None):
        return np.clip(a @ b.T, 0, 1).astype(np.float32)


def fake_stages(poses=None, **log_kwargs) -> Stages:
    poses = _route(320, 2.0) if poses is None else poses
    return Stages(
        open_log=lambda path, read: FakeLog(Path(path), poses, **log_kwargs),
        posed_scans=fake_posed_scans,
        keyframer=keep_every_scan,
        build_graph=fake_build_graph,
        load_model=lambda cfg: FakeModel(),
    )


def test_the_fakes_and_the_real_stages_implement_the_same_protocols(tmp_path: Path) -> None:
    """Production calls the stages without checks: every fake must have what the protocol names."""
    from sgpr_logs.model.keyframe_sets import CachedGraph
    from sgpr_logs.pipeline import GraphBuilder, PlaceModel, ScanFilter, ScanLog, stages
    from sgpr_logs.records import NodeGraph
    from sgpr_logs.semantic_graph import SemanticGraph

    fakes = fake_stages()
    cfg = DetectConfig()
    assert isinstance(fakes.open_log(tmp_path / "drive.mcap", {}), ScanLog)
    assert isinstance(fakes.keyframer(cfg), ScanFilter) and isinstance(
        stages.keyframe_filter(cfg), ScanFilter
    )
    assert isinstance(fakes.build_graph(cfg), GraphBuilder) and isinstance(
        stages.graph_builder(cfg), GraphBuilder
    )
    assert isinstance(fakes.load_model(cfg), PlaceModel)
    z = np.zeros(0, np.int64)
    for graph in (FakeGraph(z, np.zeros((0, 3), np.float32), z), SemanticGraph.empty(), CachedGraph(z, z, z)):
        assert isinstance(graph, NodeGraph)
    assert not isinstance(object(), ScanLog) and not isinstance(lambda *a: True, ScanFilter)


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    p = tmp_path / "drive.mcap"
    p.write_bytes(b"not read by the fakes")
    return p


def test_detect_finds_the_second_lap_and_writes_every_output(log_path: Path) -> None:
    res = run_detection(log_path, stages=fake_stages(), threshold=0.8, write_mcap=True)
    out = log_path.parent / "drive.sgpr"
    assert res.output_dir == out
    for name in (
        "loop_candidates.csv",
        "keyframes.csv",
        "posegraph.g2o",
        "loops.mcap",
        "config.yaml",
        "embeddings.npy",
        "run.json",
        "evaluation/summary.json",
        "evaluation/pr_curve.csv",
        "evaluation/pr_curve.png",
        "evaluation/trajectory_loops.png",
    ):
        assert (out / name).is_file(), name
    assert not [p for p in out.rglob("*.tmp")]
    c = res.candidates
    assert len(c) > 0 and c["accepted"].any()
    acc = c[c["accepted"]]
    # Every accepted loop is a second-lap query matched to a first-lap keyframe at the same place.
    poses = _route(320, 2.0)
    d = np.linalg.norm(poses[acc.query_index, :2, 3] - poses[acc.match_index, :2, 3], axis=1)
    assert (acc.query_index >= 160).all() and (d < 3.0).all()
    # Geometry check filled the relative pose: the match's position seen from the query.
    for row in acc.itertuples():
        rel = np.linalg.inv(poses[row.query_index]) @ poses[row.match_index]
        assert np.linalg.norm(rel[:3, 3] - [row.x, row.y, row.z]) < 0.5
        assert row.inliers >= 6
    # Duplicates suppressed: no two accepted loops have both queries and matches within 5 m of travel.
    from sgpr_logs.detector import travelled_distance

    s = travelled_distance(poses[:, :3, 3])
    sq, sm = s[acc.query_index.to_numpy()], s[acc.match_index.to_numpy()]
    close = (np.abs(sq[:, None] - sq[None]) <= 5.0) & (np.abs(sm[:, None] - sm[None]) <= 5.0)
    assert close.sum() == len(acc)  # only each loop with itself
    assert (c["status"] == "suppressed").any()
    summary = json.loads((out / "evaluation" / "summary.json").read_text())
    assert summary["retrieval"]["f1_max"] > 0.9
    assert summary["accepted"]["false_positives"] == 0
    assert res.summary["f1_max"] == summary["retrieval"]["f1_max"]
    assert set(res.summary["seconds"]) >= {"read", "graphs", "embed", "score", "geometry", "write"}


def test_input_is_never_modified(log_path: Path) -> None:
    before = log_path.read_bytes()
    run_detection(log_path, stages=fake_stages(), write_mcap=False)
    assert log_path.read_bytes() == before


def test_runs_are_byte_identical(log_path: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    run_detection(log_path, output_dir=a, stages=fake_stages(), all_queries=True)
    run_detection(log_path, output_dir=b, stages=fake_stages(), all_queries=True)
    for name in (
        "loop_candidates.csv",
        "keyframes.csv",
        "posegraph.g2o",
        "evaluation/pr_curve.csv",
        "evaluation/summary.json",
        "config.yaml",
    ):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_geometry_in_worker_processes_gives_the_same_outputs(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sgpr_logs.pipeline import verification, workers

    monkeypatch.setattr(verification, "GEOMETRY_MIN_PARALLEL", 1)  # fork even for this small log
    monkeypatch.setattr(verification, "GEOMETRY_TASK", 7)  # several tasks, results put back in order
    a, b = tmp_path / "a", tmp_path / "b"
    one = run_detection(log_path, output_dir=a, stages=fake_stages(), all_queries=True, workers=1)
    run_detection(log_path, output_dir=b, stages=fake_stages(), all_queries=True, workers=2)
    assert one.summary["accepted"] > 0
    # Another process may run other BLAS kernels: the same rows and statuses, numbers within tolerance.
    assert_results_close(a, b, ("loop_candidates.csv", "keyframes.csv", "evaluation/summary.json"))
    assert_g2o_close(a / "posegraph.g2o", b / "posegraph.g2o")
    assert workers._in_worker == {}  # the workers' inputs never touch this process


def test_without_fork_workers_are_threads_with_the_same_outputs(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sgpr_logs.pipeline import verification, workers

    monkeypatch.setattr(verification, "GEOMETRY_MIN_PARALLEL", 1)
    a, b = tmp_path / "a", tmp_path / "b"
    run_detection(log_path, output_dir=a, stages=fake_stages(), all_queries=True, workers=2)
    monkeypatch.setattr(workers, "can_fork", lambda: False)  # as on macOS or Windows
    run_detection(log_path, output_dir=b, stages=fake_stages(), all_queries=True, workers=2)
    assert_results_close(a, b, ("loop_candidates.csv",))


def test_all_queries_gives_each_query_its_best_match(log_path: Path) -> None:
    plain = detect(log_path, stages=fake_stages(), threshold=0.99, top_k=1, write=False)
    every = detect(log_path, stages=fake_stages(), threshold=0.99, top_k=1, all_queries=True, write=False)
    stamps = 1_000_000_000 + np.arange(320) * 250_000_000
    # A query has an eligible match once 30 s (and 30 m) have passed since the first keyframe.
    expected = int(np.sum((stamps - stamps[0]) * 1e-9 >= 30.0))
    assert every["query_index"].is_unique and len(every) == expected
    assert (every["rank"] == 0).all()
    assert (every["score"] < 0.99).any() and not every.loc[every["score"] < 0.99, "accepted"].any()
    assert len(plain) < len(every)
    assert (plain["score"] >= 0.99).all()


def test_threshold_and_top_k_options(log_path: Path) -> None:
    low = detect(log_path, stages=fake_stages(), threshold=0.3, write=False)
    high = detect(log_path, stages=fake_stages(), threshold=0.9, write=False)
    assert (low["score"] >= 0.3).all() and (high["score"] >= 0.9).all()
    assert len(high) < len(low)
    top3 = detect(log_path, stages=fake_stages(), threshold=0.3, top_k=3, write=False)
    assert top3.groupby("query_index").size().max() == 3
    # The extra matches of one query are near-duplicates of its best and are not accepted beside it,
    # unless they are another visit of the place (more than the 5 m suppression radius of travel away).
    from sgpr_logs.detector import travelled_distance

    s = travelled_distance(_route(320, 2.0)[:, :3, 3])
    acc = top3[top3["accepted"]]
    for _, group in acc.groupby("query_index"):
        sm = np.sort(s[group["match_index"].to_numpy()])
        assert (np.diff(sm) > 5.0).all()
    assert (top3["status"] == "suppressed").any()


def test_standing_still_is_not_a_loop(log_path: Path) -> None:
    # 80 scans (40 s) parked at the start, then one lap: no revisit exists, nothing may be found.
    poses = _route(320, 0.8, stand_still=160)
    c = detect(log_path, stages=fake_stages(poses), threshold=0.5, write=False)
    assert len(c) == 0
    # Without the distance window the parked keyframes match each other.
    c = detect(log_path, stages=fake_stages(poses), threshold=0.5, distance_window_m=0.0, write=False)
    assert len(c) > 0


def test_log_without_labels_is_a_one_line_error(log_path: Path) -> None:
    with pytest.raises(LabelError) as err:
        detect(log_path, stages=fake_stages(labels=False), write=False)
    text = err.value.one_line()
    assert "drive.mcap" in text and "/points" in text and "--label" in text and "\n" not in text


def test_log_without_poses_is_a_one_line_error(log_path: Path) -> None:
    with pytest.raises(PoseError) as err:
        detect(log_path, stages=fake_stages(with_poses=False), write=False)
    text = err.value.one_line()
    assert "drive.mcap" in text and "--pose-topic" in text


def test_interrupted_run_leaves_no_complete_looking_file(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sgpr_logs.writers.csv_tables as csv_tables

    out = tmp_path / "out"
    real = csv_tables.format_frame

    def half_then_crash(df, formats=None):
        raise KeyboardInterrupt("interrupted while writing")

    monkeypatch.setattr(csv_tables, "format_frame", half_then_crash)
    with pytest.raises(KeyboardInterrupt):
        run_detection(log_path, output_dir=out, stages=fake_stages())
    assert not (out / "loop_candidates.csv").exists()
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]
    monkeypatch.setattr(csv_tables, "format_frame", real)
    run_detection(log_path, output_dir=out, stages=fake_stages())
    assert (out / "loop_candidates.csv").is_file()


def test_config_file_and_effective_config(log_path: Path, tmp_path: Path) -> None:
    cfg_file = tmp_path / "detect.toml"
    cfg_file.write_text("[retrieval]\nthreshold = 0.95\ntop_k = 2\n")
    res = run_detection(log_path, config=cfg_file, output_dir=tmp_path / "o", stages=fake_stages())
    assert (res.candidates["score"] >= 0.95).all()
    from sgpr_logs.config import load_config

    eff = load_config(tmp_path / "o" / "config.yaml")
    assert eff.retrieval.threshold == 0.95 and eff.retrieval.top_k == 2
    assert eff == DetectConfig(retrieval={"threshold": 0.95, "top_k": 2})


def test_evaluate_results_folder_reproduces_the_summary(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    first = json.loads((out / "evaluation" / "summary.json").read_text())
    (out / "evaluation" / "summary.json").unlink()
    again = evaluate_results(out, model=FakeModel())
    assert (out / "evaluation" / "summary.json").is_file()
    assert again["retrieval"]["f1_max"] == pytest.approx(first["retrieval"]["f1_max"])
    assert again["pair"]["positives"] == first["pair"]["positives"]
    # The verified protocol too, from the best verified match per keyframe in keyframes.csv.
    assert "retrieval_verified" in first
    for key in ("f1_max", "precision_at_f1_max", "recall_at_f1_max", "average_precision"):
        assert again["retrieval_verified"][key] == pytest.approx(first["retrieval_verified"][key], abs=1e-9)
    # A TUM ground-truth file gives the same figures.
    kf = pd.read_csv(out / "keyframes.csv")
    tum = tmp_path / "gt.txt"
    rows = kf[["stamp_ns", "gt_x", "gt_y", "gt_z", "gt_qx", "gt_qy", "gt_qz", "gt_qw"]].to_numpy(float)
    tum.write_text("".join(f"{r[0] * 1e-9:.9f} " + " ".join(f"{v:.9f}" for v in r[1:]) + "\n" for r in rows))
    from_file = evaluate_results(out, gt_file=tum, model=FakeModel(), write=False)
    assert from_file["retrieval"]["f1_max"] == pytest.approx(first["retrieval"]["f1_max"])


def test_a_log_too_short_for_any_loop_still_writes_valid_outputs(log_path: Path) -> None:
    from mcap.reader import make_reader

    from sgpr_logs.writers.g2o import read_g2o

    res = run_detection(log_path, stages=fake_stages(_route(3, 0.02)))
    out = res.output_dir
    assert len(res.candidates) == 0 and len(res.keyframes) == 3
    assert (out / "loop_candidates.csv").read_text().count("\n") == 1  # the header only
    assert len(read_g2o(out / "posegraph.g2o").vertices) == 3
    with open(out / "loops.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == 1 + 3 + 1  # poses, 3 scenes, evaluation
    assert res.evaluation["retrieval"]["revisit_queries"] == 0


def test_column_chunking_does_not_change_the_results(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sgpr_logs.pipeline import retrieval

    a, b = tmp_path / "a", tmp_path / "b"
    run_detection(log_path, output_dir=a, stages=fake_stages(), all_queries=True, top_k=2, block_size=64)
    monkeypatch.setattr(retrieval, "COL_BLOCK", 37)
    run_detection(log_path, output_dir=b, stages=fake_stages(), all_queries=True, top_k=2, block_size=64)
    # Other column blocks give BLAS other shapes, so a float32 score may differ in its last bit
    # (seen on another x86 machine): the same candidates and statuses, scores within tolerance.
    assert_results_close(a, b, ("loop_candidates.csv", "evaluation/summary.json", "evaluation/pr_curve.csv"))


def test_result_comparison_tolerates_rounding_but_not_other_results(tmp_path: Path) -> None:
    """The tolerant comparison the tests above use still catches another status or a real change."""
    header = "query_index,score,status\n"
    base = tmp_path / "a.csv"
    base.write_text(header + "1,0.500000000,accepted\n")
    cases = {
        "1,0.500000060,accepted\n": True,  # a float32 last bit
        "1,0.500000000,suppressed\n": False,
        "2,0.500000000,accepted\n": False,
        "1,0.510000000,accepted\n": False,
    }
    for row, same in cases.items():
        other = tmp_path / "b.csv"
        other.write_text(header + row)
        try:
            assert_csv_close(base, other)
            agreed = True
        except AssertionError:
            agreed = False
        assert agreed is same, row
