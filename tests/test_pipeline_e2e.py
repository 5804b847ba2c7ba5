"""`sgpr-logs detect` with the real reader, keyframer, graph builder and model on a simulated log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from close_outputs import assert_json_close
from reader_log_fixtures import sim_messages, write_log

from sgpr_logs.errors import LabelError, PoseError, SgprError

REPO = Path(__file__).resolve().parents[1]
AUTHORS = REPO.parent / "shared" / "data" / "sgpr_reference" / "model.pth"


def _weights() -> str | None:
    """The shipped model when it exists, else the authors' weights from the shared fixtures."""
    from sgpr_logs.model.weights import load_weights

    try:
        load_weights(None)
        return None
    except SgprError:
        if AUTHORS.is_file():
            return str(AUTHORS)
    pytest.skip("neither the shipped model nor the authors' weights are available")


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    from typer.testing import CliRunner

    from sgpr_logs.cli.app import app

    path = tmp_path_factory.mktemp("sim") / "drive.mcap"
    res = CliRunner().invoke(
        app,
        [
            "simulate",
            "-o",
            str(path),
            "--seed",
            "3901",
            "--length",
            "260",
            "--beams",
            "16",
            "--columns",
            "256",
            "--rate",
            "5",
        ],
    )
    assert res.exit_code == 0, res.output
    return path


def test_cli_detect_on_a_simulated_log_writes_every_output(sim_log: Path) -> None:
    from mcap.reader import make_reader
    from typer.testing import CliRunner

    from sgpr_logs.cli.app import app
    from sgpr_logs.writers.csv_tables import read_candidates
    from sgpr_logs.writers.g2o import read_g2o
    from sgpr_logs.writers.mcap_channels import TOPIC_CANDIDATES

    before = sim_log.read_bytes()
    cfg = sim_log.parent / "detect.yaml"
    cfg.write_text("retrieval:\n  threshold: 0.9\n  nms_radius_m: 4.0\nread:\n  cloud_topic: /lidar/points\n")
    args = ["detect", str(sim_log), "--all-queries", "--time-window", "10", "--distance-window", "20"]
    args += ["--with-input", "--config", str(cfg), "--threshold", "0.4"]
    args += ["--verify-top-k", "12", "--workers", "1", "--json"]
    w = _weights()
    if w is not None:
        args += ["--weights", w]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    # The table on stderr; stdout holds the --json summary alone, so it can be piped.
    assert "keyframes" in res.stderr and "F1-max" in res.stderr
    piped = json.loads(res.stdout)
    assert res.stdout.count("\n") == 1 and isinstance(piped, dict)
    assert piped["keyframes"] > 0 and piped["evaluation"]["retrieval"]["f1_max"] == piped["f1_max"]
    out = sim_log.parent / "drive.sgpr"
    assert piped["output_dir"] == str(out)
    assert sim_log.read_bytes() == before
    for name in (
        "loop_candidates.csv",
        "keyframes.csv",
        "posegraph.g2o",
        "loops.mcap",
        "config.yaml",
        "evaluation/summary.json",
        "evaluation/pr_curve.png",
        "evaluation/trajectory_loops.png",
    ):
        assert (out / name).is_file(), name
    # The config file applies, the command line wins over it, and the effective config is written.
    from sgpr_logs.config import load_config

    eff = load_config(out / "config.yaml")
    assert (eff.retrieval.threshold, eff.retrieval.nms_radius_m, eff.retrieval.time_window_s) == (
        0.4,
        4.0,
        10.0,
    )
    assert eff.read.cloud_topic == "/lidar/points" and eff.retrieval.all_queries
    assert (eff.retrieval.verify_top_k, eff.workers) == (12, 1)
    cand = read_candidates(out / "loop_candidates.csv")
    kf = np.genfromtxt(out / "keyframes.csv", delimiter=",", names=True)
    best = cand[cand["rank"] == 0]
    assert len(kf) > 20 and len(best) > 0 and best["query_index"].is_unique
    assert (cand.loc[cand["rank"] > 0, "score"] >= 0.4).all()  # only the best is kept below threshold
    # The simulated log carries ground truth: keyframes.csv has it and the evaluation ran.
    assert "gt_x" in kf.dtype.names
    summary = json.loads((out / "evaluation" / "summary.json").read_text())
    assert summary["keyframes"] == len(kf) and 0.0 <= summary["retrieval"]["f1_max"] <= 1.0
    # loops.mcap: every channel has a schema, every message decodes, candidate count = CSV rows.
    with open(out / "loops.mcap", "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert all(ch.schema_id in summ.schemas for ch in summ.channels.values())
        n = 0
        for _, channel, message in reader.iter_messages():
            payload = json.loads(message.data)
            n += channel.topic == TOPIC_CANDIDATES
            assert isinstance(payload, dict)
    assert n == len(cand)
    # --with-input: a copy of the log with every input topic plus the result channels.
    with open(out / "drive.with_loops.mcap", "rb") as f, open(sim_log, "rb") as g:
        topics_copy = {c.topic for c in make_reader(f).get_summary().channels.values()}
        topics_in = {c.topic for c in make_reader(g).get_summary().channels.values()}
    assert topics_in < topics_copy and "/sgpr/scene" in topics_copy
    # `evaluate` reruns the evaluation from the folder alone (ground truth from keyframes.csv).
    (out / "evaluation" / "summary.json").unlink()
    res = CliRunner().invoke(app, ["evaluate", str(out), "--json"] + (["--weights", w] if w else []))
    assert res.exit_code == 0, res.output
    again = json.loads((out / "evaluation" / "summary.json").read_text())
    assert json.loads(res.stdout) == again and "verified" in res.stderr
    assert again["retrieval"]["f1_max"] == summary["retrieval"]["f1_max"]
    assert_json_close(again["pair"], summary["pair"])  # rescored: other batch shapes, other BLAS kernels
    assert again["retrieval_verified"]["f1_max"] == pytest.approx(summary["retrieval_verified"]["f1_max"])
    assert "verified" in res.output
    g = read_g2o(out / "posegraph.g2o")
    assert len(g.vertices) == len(kf)
    assert len(g.edges) == len(kf) - 1 + int(cand["accepted"].sum())


def test_with_input_rejects_a_bag(tmp_path: Path) -> None:
    from sgpr_logs.pipeline import run_detection

    bag = write_log(tmp_path / "drive.bag", "ros1", sim_messages(n_scans=3))
    with pytest.raises(SgprError, match="--with-input"):
        run_detection(bag, with_input=True, write=False)


def test_real_log_without_labels(tmp_path: Path) -> None:
    from sgpr_logs.pipeline import detect

    log = write_log(tmp_path / "nolabels.mcap", "mcap", sim_messages(n_scans=5, with_labels=False))
    with pytest.raises(LabelError) as err:
        detect(log, write=False, weights=_weights())
    text = err.value.one_line()
    assert "nolabels.mcap" in text and "/lidar/points" in text and "--label" in text


def test_real_log_without_poses(tmp_path: Path) -> None:
    from sgpr_logs.pipeline import detect

    msgs = [m for m in sim_messages(n_scans=5) if m.topic == "/lidar/points"]
    log = write_log(tmp_path / "noposes.mcap", "mcap", msgs)
    with pytest.raises(PoseError) as err:
        detect(log, write=False, weights=_weights())
    text = err.value.one_line()
    assert "noposes.mcap" in text and "/lidar/points" in text and "--pose" in text and "\n" not in text
