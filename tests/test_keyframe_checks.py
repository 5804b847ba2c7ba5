"""Logs that used to give silent nonsense (exit 0, no warning): labels that map to no node class,
poses that never move, equal stamps, clouds of NaN. Each is now an error or a warning that names
the cause and the option; graphs without nodes are never matched."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
from reader_log_fixtures import TFM, Msg, odom_msg, sim_messages, tf_msg, write_log, xyz_label_cloud
from test_pipeline import FakeGraph, FakeGraphBuilder, FakeModel, _route, fake_posed_scans, fake_stages

from sgpr_logs import keyframe_checks as checks
from sgpr_logs.errors import CloudError, LabelError, PoseError
from sgpr_logs.pipeline import run_detection
from sgpr_logs.reader.pointcloud2 import decode_pointcloud2, header_stamp_ns

T0 = 1_700_000_000_000_000_000

# -- small real logs ------------------------------------------------------------------------------


def _log(tmp_path: Path, name: str, n_scans: int = 12, cloud=None, odom=None, keep=None) -> Path:
    """The fixture drive with its clouds / odometry rewritten by `cloud(msg, i)` / `odom(msg)`."""
    out, i = [], 0
    for m in sim_messages(n_scans=n_scans):
        if keep is not None and not keep(m):
            continue
        if m.topic == "/lidar/points" and cloud is not None:
            m = Msg(m.topic, m.msgtype, m.log_time_ns, cloud(m.msg, i))
            i += 1
        elif m.topic == "/odom" and odom is not None:
            m = Msg(m.topic, m.msgtype, m.log_time_ns, odom(m.msg))
        out.append(m)
    return write_log(tmp_path / name, "mcap", out)


def _relabel(value: int):
    def cloud(msg, i):
        d = decode_pointcloud2(msg)
        return xyz_label_cloud(header_stamp_ns(msg), "lidar", d.xyz, np.full(len(d.xyz), value, np.uint32))

    return cloud


def _error(exc_type, log: Path, **kw) -> str:
    with pytest.raises(exc_type) as err:
        run_detection(log, write=False, **kw)
    text = err.value.one_line()
    assert "\n" not in text and log.name in text
    return text


def test_a_pose_that_never_moves_is_an_error(tmp_path):
    still = _log(
        tmp_path, "still.mcap", odom=lambda m: odom_msg(header_stamp_ns(m), "odom", "base_link", np.eye(4))
    )
    text = _error(PoseError, still)
    assert "the pose from /odom never moves: 12 clouds, 1 keyframe" in text
    assert "is --pose-topic the odometry?" in text and "(use --pose-topic)" in text


def test_only_a_static_tf_is_an_error(tmp_path):
    def keep(m):
        return m.topic in ("/lidar/points", "/tf_static")

    msgs = [m for m in sim_messages(n_scans=12) if keep(m)]
    msgs.append(Msg("/tf_static", TFM, T0 + 1, tf_msg([(T0, "odom", "base_link", np.eye(4))])))
    text = _error(PoseError, write_log(tmp_path / "static_tf.mcap", "mcap", msgs))
    assert "the pose from TF (" in text and "never moves: 12 clouds, 1 keyframe" in text
    assert "--pose-topic" in text


def test_equal_stamps_are_an_error_and_log_time_fixes_them(tmp_path):
    def same_stamp(msg, i):
        return dataclasses.replace(msg, header=dataclasses.replace(msg.header, stamp=_stamp(T0 + 57_000_000)))

    log = _log(tmp_path, "stamps.mcap", cloud=same_stamp)
    text = _error(PoseError, log)
    assert f"all 12 clouds have the same stamp ({T0 + 57_000_000} ns)" in text
    assert "(use --stamp-source log)" in text
    res = run_detection(log, write=False, read={"stamp_source": "log"})
    assert len(res.keyframes) >= 2


def _stamp(ns: int):
    from reader_log_fixtures import T

    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def test_clouds_of_nan_are_an_error(tmp_path):
    def nan(msg, i):
        d = decode_pointcloud2(msg)
        return xyz_label_cloud(header_stamp_ns(msg), "lidar", np.full_like(d.xyz, np.nan), d.labels)

    text = _error(CloudError, _log(tmp_path, "nan.mcap", cloud=nan))
    assert "topic /lidar/points" in text and "none of the 12 clouds holds a valid point" in text
    assert (
        "NaN, inf or farther than 10000 m" in text
        and "is --cloud-topic the LiDAR" in text
        and "(use --cloud-topic)" in text
    )


def test_fewer_than_two_keyframes_is_an_error_not_an_empty_results_folder(tmp_path, capsys):
    from sgpr_logs.cli import main

    short = _log(tmp_path, "short.mcap", n_scans=2)  # 0.5 m of driving: one keyframe
    text = _error(PoseError, short)
    assert "the log gives 1 keyframe from 2 placed clouds" in text and "--keyframe-distance" in text
    out = tmp_path / "short.sgpr"
    with pytest.raises(SystemExit) as exit_:
        main(["detect", str(short), "-o", str(out), "--quiet"])
    assert exit_.value.code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "1 keyframe" in err[-1]
    # Closer keyframes make it a run.
    assert len(run_detection(short, write=False, distance_m=0.2).keyframes) >= 2


def test_labels_that_map_to_no_class_are_an_error(tmp_path):
    text = _error(LabelError, _log(tmp_path, "ffff.mcap", cloud=_relabel(0xFFFFFFFF)))
    assert "keyframe graphs have no nodes: 100.0% of the labels" in text
    assert "map to no node class of label map semantickitti" in text
    assert "most common: 4294967295 (0xFFFFFFFF) 100.0%" in text
    assert "topic /lidar/points" in text and "(use --label-map or --label-field)" in text


def test_a_wrong_label_map_is_an_error(tmp_path):
    yaml = tmp_path / "other.yaml"
    yaml.write_text("name: other-taxonomy\ninstances: false\nnodes:\n  9999: car\nground: []\n")
    text = _error(LabelError, _log(tmp_path, "drive.mcap"), label_map=str(yaml))
    assert "label map other-taxonomy" in text and "100.0% of the labels" in text and "--label-map" in text


def test_no_ground_truth_message_is_true(tmp_path):
    without = _log(tmp_path, "nogt.mcap", keep=lambda m: m.topic != "/ground_truth/odom")
    res = run_detection(without, write=False)
    assert res.evaluation is None
    assert res.candidates.attrs["no_evaluation"].startswith("no ground truth in the log")
    res = run_detection(_log(tmp_path, "gt.mcap"), write=False)
    assert res.evaluation is not None and "no_evaluation" not in res.candidates.attrs


# -- graphs without nodes, with the fakes of test_pipeline ------------------------------------------

EMPTY = np.uint32(0xFFFFFFFF)


def _stages_with_empty(every: int | None = None, first: int = 0, poses=None):
    """Fake stages whose scans with index % every == 0 (or index < first) carry only 0xFFFFFFFF
    labels; those make empty graphs, and the model gives every empty graph the same embedding, so
    unmasked they would all match each other with score 1."""
    stages = fake_stages(poses)

    def posed(log, keep):
        for ps in fake_posed_scans(log, keep):
            i = ps.scan.index
            if (every and i % every == 0) or i < first:
                labels = np.full(ps.scan.num_points, EMPTY, np.uint32)
                ps = dataclasses.replace(ps, scan=dataclasses.replace(ps.scan, labels=labels))
            yield ps

    return dataclasses.replace(
        stages, posed_scans=posed, build_graph=lambda cfg: EmptyAwareBuilder(), load_model=lambda cfg: Model()
    )


class EmptyAwareBuilder(FakeGraphBuilder):
    """The fake builder, with an empty graph for a cloud of 0xFFFFFFFF labels."""

    def __call__(self, xyz, labels, /) -> FakeGraph:
        if len(labels) and (labels == EMPTY).all():
            z = np.zeros(0, np.int64)
            return FakeGraph(z, np.zeros((0, 3), np.float32), z, z)
        return super().__call__(xyz, labels)


class Model(FakeModel):
    """The fake model, with one embedding for every empty graph."""

    def embed_graphs(self, graphs, batch=64):
        e = super().embed_graphs(graphs, batch)
        e[[len(g.classes) == 0 for g in graphs]] = 1.0 / np.sqrt(e.shape[1])
        return e


def test_empty_graphs_are_never_candidates_and_warned(tmp_path, caplog, monkeypatch):
    log = tmp_path / "drive.mcap"
    log.write_bytes(b"fake")
    with caplog.at_level(logging.WARNING):
        res = run_detection(
            log, stages=_stages_with_empty(every=5), write=False, threshold=0.5, all_queries=True
        )
    nodes = res.keyframes["nodes"].to_numpy()
    empty = set(np.flatnonzero(nodes == 0))
    assert len(empty) == 64 and len(res.keyframes) == 320
    c = res.candidates
    assert len(c) > 0 and not (set(c["query_index"]) | set(c["match_index"])) & empty
    assert "64 of 320 keyframe graphs have no nodes; they are never matched" in caplog.text
    # The check could fail: without the mask the empty graphs match each other with score 1.
    monkeypatch.setattr(checks, "usable", lambda counts: np.ones(len(counts), bool))
    unmasked = run_detection(log, stages=_stages_with_empty(every=5), write=False, threshold=0.5)
    both = unmasked.candidates[
        unmasked.candidates["query_index"].isin(empty) & unmasked.candidates["match_index"].isin(empty)
    ]
    assert len(both) > 0 and (both["score"] > 0.99).all()


def test_half_empty_is_a_warning_more_is_an_error(tmp_path, caplog):
    log = tmp_path / "drive.mcap"
    log.write_bytes(b"fake")
    poses = _route(40, 0.3)
    with caplog.at_level(logging.WARNING):
        res = run_detection(log, stages=_stages_with_empty(first=20, poses=poses), write=False)
    assert (res.keyframes["nodes"] == 0).sum() == 20 and "20 of 40 keyframe graphs" in caplog.text
    with pytest.raises(LabelError) as err:
        run_detection(log, stages=_stages_with_empty(first=21, poses=poses), write=False)
    text = err.value.one_line()
    assert "21 of 40 keyframe graphs have no nodes" in text and "--label-map or --label-field" in text
    assert "most common: 4294967295 (0xFFFFFFFF)" in text


def test_evaluate_results_skips_empty_graphs_as_detect_did(tmp_path):
    from sgpr_logs.pipeline import evaluate_results

    log = tmp_path / "drive.mcap"
    log.write_bytes(b"fake")
    stages = _stages_with_empty(every=5)
    res = run_detection(log, output_dir=tmp_path / "o", stages=stages)
    again = evaluate_results(tmp_path / "o", model=stages.load_model(None), write=False)
    assert again["retrieval"]["f1_max"] == pytest.approx(res.evaluation["retrieval"]["f1_max"])


def test_partial_ground_truth_says_so_instead_of_no_ground_truth(tmp_path):
    log = tmp_path / "drive.mcap"
    log.write_bytes(b"fake")
    stages = fake_stages()

    def posed(the_log, keep):
        for ps in fake_posed_scans(the_log, keep):
            yield ps if ps.scan.index < 100 else dataclasses.replace(ps, gt_pose=None)

    res = run_detection(log, stages=dataclasses.replace(stages, posed_scans=posed), write=False)
    assert res.evaluation is None
    note = res.candidates.attrs["no_evaluation"]
    assert "covers 100 of the 320 keyframes" in note and "--gt-file" in note
    assert "no ground truth in the log" not in note


# -- the diagnosis itself -----------------------------------------------------------------------------


def _ctx() -> checks.Context:
    return checks.Context(Path("drive.mcap"), "/points")


def test_byte_swapped_labels_point_at_is_bigendian():
    labels = np.array([40, 48, 50, 70, 10] * 50, np.uint32).byteswap()  # road, sidewalk, building, ...
    with pytest.raises(LabelError) as err:
        checks.check_graphs(np.zeros(3), [labels], _ctx())
    assert "is_bigendian" in err.value.one_line()


def test_labels_that_map_but_make_no_nodes_say_so(caplog):
    labels = np.array([50, 70] * 100, np.uint32)  # building, vegetation: every label maps
    with caplog.at_level(logging.WARNING):
        ok = checks.check_graphs(np.array([0, 5, 7]), [labels], _ctx())
    assert ok.tolist() == [False, True, True]
    assert "1 of 3 keyframe graphs" in caplog.text and "0.0% of the labels" in caplog.text
    assert "clusters are too small" in caplog.text


def test_motion_tracks_distance_angle_and_stamps():
    m = checks.Motion()
    T = np.eye(4)
    m.observe(5, T)
    m.observe(5, T)
    assert m.still and m.same_stamp
    R = np.eye(4)
    R[:2, :2] = [[0, -1], [1, 0]]  # 90 degrees
    m.observe(6, R)
    assert not m.still and not m.same_stamp and m.max_angle_rad == pytest.approx(np.pi / 2)


def test_a_wrong_is_bigendian_flag_is_named(tmp_path):
    flipped = _log(
        tmp_path, "be.mcap", n_scans=20, cloud=lambda m, i: dataclasses.replace(m, is_bigendian=True)
    )
    text = _error(LabelError, flipped)
    assert "keyframe graphs have no nodes" in text and "is the cloud's is_bigendian flag wrong?" in text


def test_cli_says_why_there_is_no_evaluation(tmp_path, capsys):
    from sgpr_logs.cli import main

    half = T0 + 600_000_000  # ground truth for the first half of the drive only
    log = _log(
        tmp_path, "halfgt.mcap", keep=lambda m: m.topic != "/ground_truth/odom" or m.log_time_ns < half
    )
    try:
        main(["detect", str(log), "-o", str(tmp_path / "out")])
    except SystemExit as done:
        assert done.code in (0, None)
    captured = capsys.readouterr()
    err = " ".join(captured.err.split())  # rich wraps long lines
    assert "no ground truth in the log" not in err + captured.out and "not evaluated" in err
    assert "no evaluation: /ground_truth/odom covers" in err and "--gt-file" in err
