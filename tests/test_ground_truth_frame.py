"""Ground-truth files in another frame (--gt-frame), said in the summaries; keyframes.tum."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from reader_log_fixtures import sim_messages, write_log

from sgpr_logs.errors import PoseError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.reader.pose_files import read_pose_file
from sgpr_logs.sync import TfTree, posed_scans
from sgpr_logs.writers.trajectory import tum_text

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_logs" / "town.mcap"


def _tum_of_topic(log_path: Path, topic: str, out: Path) -> Path:
    """The topic's poses (parent -> child, e.g. map -> base_link) as TUM, as evo_traj exports them."""
    with open_log(log_path) as log:
        rows = [
            (s.stamp_ns, *s.translation, *s.rotation_xyzw)
            for s in log.pose_samples([topic])
            if s.topic == topic
        ]
    a = np.asarray(rows, dtype=np.float64)
    out.write_text(tum_text(np.asarray([r[0] for r in rows], dtype=np.int64), a[:, 1:]))
    return out


def _gt_poses(log_path: Path, **read) -> tuple[np.ndarray, dict | None]:
    with open_log(log_path, ReadOptions(**read)) as log:
        out = list(posed_scans(log))
    return np.stack([ps.gt_pose for ps in out]), out[-1].extras.get("ground_truth")


@pytest.fixture()
def sim_log(tmp_path: Path) -> Path:
    return write_log(tmp_path / "sim.mcap", "mcap", sim_messages(n_scans=6))


def test_a_base_link_file_with_gt_frame_equals_the_topic(sim_log: Path, tmp_path: Path) -> None:
    tum = _tum_of_topic(sim_log, "/ground_truth/odom", tmp_path / "gt_base.tum")
    topic, topic_info = _gt_poses(sim_log)
    framed, info = _gt_poses(sim_log, gt_file=tum, gt_frame="base_link")
    plain, plain_info = _gt_poses(sim_log, gt_file=tum)
    np.testing.assert_allclose(framed, topic, atol=1e-6)
    # Without the frame the file is taken as LiDAR poses: off by the extrinsic.
    assert np.abs(plain[:, :3, 3] - topic[:, :3, 3]).max() > 0.1
    assert topic_info["source"] == "topic" and topic_info["extrinsic"] == "base_link->lidar"
    assert (
        info["frame"] == "base_link" and info["frame_declared"] and info["extrinsic_from"] == ["/tf_static"]
    )
    assert info["text"] == f"{tum} (TUM) in base_link, extrinsic base_link->lidar from /tf_static"
    assert not plain_info["frame_declared"] and "assumed in the cloud frame 'lidar'" in plain_info["text"]


def test_a_kitti_file_with_gt_frame_is_taken_through_the_extrinsic(sim_log: Path, tmp_path: Path) -> None:
    topic, _ = _gt_poses(sim_log)
    with open_log(sim_log) as log:
        tf = TfTree.from_samples(log.pose_samples(log.roles.tf_topics))
    ext = tf.transform("base_link", "lidar", 0, 0)
    base = topic @ np.linalg.inv(ext)  # base_link poses at each scan
    kitti = tmp_path / "gt.txt"
    kitti.write_text("".join(" ".join(f"{v:.12f}" for v in T[:3].ravel()) + "\n" for T in base))
    framed, info = _gt_poses(sim_log, gt_file=kitti, gt_frame="/base_link")
    np.testing.assert_allclose(framed, topic, atol=1e-9)
    assert info["format"] == "kitti" and "(KITTI) in base_link" in info["text"]


def test_a_base_link_pose_file_with_pose_frame_equals_the_pose_topic(sim_log: Path, tmp_path: Path) -> None:
    tum = _tum_of_topic(sim_log, "/odom", tmp_path / "odom_base.tum")
    with open_log(sim_log) as log:
        topic = np.stack([ps.pose for ps in posed_scans(log)])
    with open_log(sim_log, ReadOptions(pose_file=tum, pose_frame="base_link")) as log:
        framed = np.stack([ps.pose for ps in posed_scans(log)])
    np.testing.assert_allclose(framed, topic, atol=1e-6)
    with open_log(sim_log, ReadOptions(pose_frame="base_link")) as log, pytest.raises(PoseError) as err:
        list(posed_scans(log))
    assert "--pose-frame base_link names the frame of a --pose-file" in err.value.one_line()


def test_gt_frame_is_a_config_key(tmp_path: Path) -> None:
    from sgpr_logs.config import load_config

    cfg = tmp_path / "c.yaml"
    cfg.write_text("read:\n  gt_file: gt.txt\n  gt_frame: base_link\n")
    assert load_config(cfg).read == ReadOptions(gt_file="gt.txt", gt_frame="base_link")
    assert load_config(cfg).read.gt_frame == "base_link"


def test_a_frame_not_in_the_tf_is_a_one_line_error(sim_log: Path, tmp_path: Path) -> None:
    tum = _tum_of_topic(sim_log, "/ground_truth/odom", tmp_path / "gt_base.tum")
    with pytest.raises(PoseError) as err:
        _gt_poses(sim_log, gt_file=tum, gt_frame="base_lnk")
    text = err.value.one_line()
    assert "'base_lnk'" in text and "not in the log's TF" in text
    assert "frames: base_link, lidar, odom" in text and text.endswith("(use --gt-frame)")
    with pytest.raises(PoseError, match="names the frame of a --gt-file"):
        _gt_poses(sim_log, gt_frame="base_link")


# -- the sample log, end to end ----------------------------------------------------------------


def _cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sgpr_logs", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory) -> tuple[Path, Path]:
    """detect on the sample log (in-log ground truth) and a base_link TUM of /ground_truth/odom."""
    if not SAMPLE.is_file():
        pytest.skip("sample_logs/town.mcap not found")
    from sgpr_logs.errors import SgprError
    from sgpr_logs.model.weights import load_weights

    try:
        load_weights(None)
    except SgprError:
        pytest.skip("the shipped model is not available")
    tmp = tmp_path_factory.mktemp("sample")
    res = _cli("detect", str(SAMPLE), "-o", str(tmp / "run.sgpr"), "--quiet")
    assert res.returncode == 0, res.stderr
    return tmp / "run.sgpr", _tum_of_topic(SAMPLE, "/ground_truth/odom", tmp / "gt_base.tum")


def test_the_sample_log_evaluated_against_a_base_link_file(sample_run: tuple[Path, Path]) -> None:
    from sgpr_logs.pipeline import evaluate_results

    out, tum = sample_run
    in_log = json.loads((out / "evaluation" / "summary.json").read_text())
    assert in_log["ground_truth"]["text"] == (
        "topic /ground_truth/odom (map->base_link), extrinsic base_link->lidar from /tf_static"
    )
    assert json.loads((out / "run.json").read_text())["ground_truth"] == in_log["ground_truth"]
    framed = evaluate_results(out, gt_file=tum, gt_frame="base_link", write=False)
    plain = evaluate_results(out, gt_file=tum, write=False)
    for key in ("retrieval_verified", "retrieval", "pair"):
        assert framed[key]["f1_max"] == pytest.approx(in_log[key]["f1_max"], abs=1e-9)
    assert framed["accepted"]["false_positives"] == in_log["accepted"]["false_positives"] == 0
    assert framed["ground_truth"]["extrinsic"] == "base_link->lidar"
    # The problem this option fixes: the same file taken as LiDAR poses (0.952 -> 0.921, 2 false).
    assert plain["retrieval_verified"]["f1_max"] < in_log["retrieval_verified"]["f1_max"] - 0.02
    assert plain["accepted"]["false_positives"] >= 1
    assert "assumed in the cloud frame" in plain["ground_truth"]["text"]


def test_detect_with_gt_frame_on_the_sample_log(sample_run: tuple[Path, Path], tmp_path: Path) -> None:
    out, tum = sample_run
    res = _cli(
        "detect",
        str(SAMPLE),
        "-o",
        str(tmp_path / "f.sgpr"),
        "--gt-file",
        str(tum),
        "--gt-frame",
        "base_link",
    )
    assert res.returncode == 0, res.stderr
    assert "ground truth" in res.stderr and "base_link->lidar" in res.stderr
    framed = json.loads((tmp_path / "f.sgpr" / "evaluation" / "summary.json").read_text())
    in_log = json.loads((out / "evaluation" / "summary.json").read_text())
    assert framed["retrieval_verified"]["f1_max"] == pytest.approx(
        in_log["retrieval_verified"]["f1_max"], abs=1e-9
    )
    a, b = (pd.read_csv(d / "keyframes.csv") for d in (out, tmp_path / "f.sgpr"))
    gt = [c for c in a.columns if c.startswith("gt_")]
    np.testing.assert_allclose(b[gt].to_numpy(), a[gt].to_numpy(), atol=1e-5)
    # A frame the log's TF lacks: one line, exit 2.
    bad = _cli(
        "detect",
        str(SAMPLE),
        "-o",
        str(tmp_path / "g.sgpr"),
        "--gt-file",
        str(tum),
        "--gt-frame",
        "imu",
        "-q",
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
    assert (
        "'imu'" in bad.stderr
        and "frames: base_link, lidar, odom" in bad.stderr
        and "--gt-frame" in bad.stderr
    )


def test_keyframes_tum_round_trips_and_matches_keyframes_csv(sample_run: tuple[Path, Path]) -> None:
    out, _ = sample_run
    kf = pd.read_csv(out / "keyframes.csv")
    for name, prefix in (("keyframes.tum", ""), ("keyframes_gt.tum", "gt_")):
        table = read_pose_file(out / name)
        assert table.format == "tum"
        np.testing.assert_array_equal(table.stamps_ns, kf["stamp_ns"].to_numpy(np.int64))  # exact ns
        np.testing.assert_allclose(table.translations, kf[[f"{prefix}{c}" for c in "xyz"]].to_numpy(), atol=0)
        np.testing.assert_allclose(
            table.quaternions, kf[[f"{prefix}q{c}" for c in "xyzw"]].to_numpy(), atol=2e-9
        )
        # The same digits as keyframes.csv.
        lines = [ln.split() for ln in (out / name).read_text().splitlines() if not ln.startswith("#")]
        csv_rows = (out / "keyframes.csv").read_text().splitlines()[1:]
        head = (out / "keyframes.csv").read_text().splitlines()[0].split(",")
        cols = [head.index(f"{prefix}{c}") for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        for tum_row, csv_row in zip(lines, csv_rows, strict=True):
            cells = csv_row.split(",")
            assert tum_row[1:] == [cells[c] for c in cols]


def test_tum_stamps_are_exact_nanoseconds(tmp_path: Path) -> None:
    stamps = np.array([-1_500_000_001, 0, 1, 1_700_000_000_123_456_789], dtype=np.int64)
    text = tum_text(stamps, np.tile([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0], (4, 1)))
    assert text.splitlines()[0].split()[0] == "-1.500000001"
    assert text.splitlines()[3].split()[0] == "1700000000.123456789"
    path = tmp_path / "t.tum"
    path.write_text(text)
    np.testing.assert_array_equal(read_pose_file(path).stamps_ns, stamps)


def test_detect_with_a_gt_file_in_the_cloud_frame_writes_every_output(
    sample_run: tuple[Path, Path], tmp_path: Path
) -> None:
    """No --gt-frame: the file is taken as LiDAR poses, the summary says so, and loops.mcap (whose
    evaluation channel carries that summary, with no extrinsic to name) is written too."""
    _out, tum = sample_run
    res = _cli("detect", str(SAMPLE), "-o", str(tmp_path / "c.sgpr"), "--gt-file", str(tum), "-q")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    summary = json.loads((tmp_path / "c.sgpr" / "evaluation" / "summary.json").read_text())
    assert "assumed in the cloud frame 'lidar'" in summary["ground_truth"]["text"]
    assert (tmp_path / "c.sgpr" / "loops.mcap").stat().st_size > 0
