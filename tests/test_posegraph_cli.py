"""`sgpr-logs optimize RESULTS_DIR` on a real detect results folder of the sample log, reruns,
and bad inputs (one line on stderr, exit code 2)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from posegraph_drives import simulated_drive, write_results_folder

from sgpr_logs.cli import main
from sgpr_logs.reader.pose_files import read_pose_file
from sgpr_logs.writers.results_dir import check_output, read_manifest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_logs" / "town.mcap"
OPT = ("trajectory.tum", "trajectory_kitti.txt", "trajectory.mcap", "loops.csv", "summary.json")


def _cli(*args: str) -> subprocess.CompletedProcess:
    """The console entry point in this process (its exit code, stdout, stderr): a subprocess
    costs seconds of imports a call."""
    out, err = io.StringIO(), io.StringIO()
    code: int | str | None = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(list(args))
        except SystemExit as exc:
            code = exc.code
    return subprocess.CompletedProcess(args, code or 0, out.getvalue(), err.getvalue())


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def detected(tmp_path_factory) -> Path:
    if not SAMPLE.is_file():
        pytest.skip("sample_logs/town.mcap not found")
    out = tmp_path_factory.mktemp("opt") / "town.sgpr"
    cmd = [sys.executable, "-m", "sgpr_logs", "detect", str(SAMPLE), "-o", str(out), "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr
    return out


def _assert_manifest_matches(folder: Path) -> None:
    manifest = read_manifest(folder)
    assert manifest is not None
    on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {"manifest.json"}
    assert set(manifest["files"]) == on_disk
    assert all((folder / f).stat().st_size == size for f, size in manifest["files"].items())


def test_optimize_the_sample_results(detected: Path) -> None:
    log_digest = _digest(SAMPLE)
    kept_digests = {f: _digest(detected / f) for f in ("keyframes.csv", "posegraph.g2o", "keyframes.tum")}
    res = _cli("optimize", str(detected), "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert "ATE odometry" in res.stderr and "kept / rejected" in res.stderr  # the table on stderr
    opt = detected / "optimized"
    assert sorted(p.name for p in opt.iterdir()) == sorted(OPT)
    assert summary == json.loads((opt / "summary.json").read_text())
    _assert_manifest_matches(detected)
    assert {f: _digest(detected / f) for f in kept_digests} == kept_digests
    assert _digest(SAMPLE) == log_digest  # the log is never touched
    loops = pd.read_csv(opt / "loops.csv")
    accepted = pd.read_csv(detected / "loop_candidates.csv").query("accepted")
    assert len(loops) == len(accepted) == summary["loops"] > 0
    assert summary["ate_after_m"] * 5 <= summary["ate_before_m"]  # 1.07 m -> 0.15 m
    assert summary["gt_loops"]["wrong"] == 0 and summary["rejected"] == 0
    tum = read_pose_file(opt / "trajectory.tum")
    odo = read_pose_file(detected / "keyframes.tum")  # the odometry trajectory, beside it
    assert np.array_equal(tum.stamps_ns, odo.stamps_ns) and len(tum.stamps_ns) == summary["keyframes"]
    kitti = np.loadtxt(opt / "trajectory_kitti.txt")
    assert kitti.shape == (summary["keyframes"], 12)
    assert np.allclose(kitti[:, [3, 7, 11]], tum.translations, atol=2e-6)


def test_the_trajectory_mcap_has_posesinframe_channels(detected: Path) -> None:
    from mcap.reader import make_reader

    if not (detected / "optimized" / "trajectory.mcap").exists():
        assert _cli("optimize", str(detected), "-q").returncode == 0
    with open(detected / "optimized" / "trajectory.mcap", "rb") as f:
        reader = make_reader(f)
        msgs = [(ch.topic, sc.name, json.loads(m.data)) for sc, ch, m in reader.iter_messages()]
    assert {(t, s) for t, s, _ in msgs} == {
        ("/sgpr/optimized_poses", "foxglove.PosesInFrame"),
        ("/sgpr/odometry_poses", "foxglove.PosesInFrame"),
    }
    n = len(pd.read_csv(detected / "keyframes.csv"))
    assert all(len(m["poses"]) == n and m["frame_id"] == "odom" for _, _, m in msgs)


def test_a_rerun_replaces_the_optimisation_and_detect_may_replace_the_folder(detected: Path) -> None:
    assert _cli("optimize", str(detected), "-q").returncode == 0
    res = _cli("optimize", str(detected), "--method", "none", "-q", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["options"]["method"] == "none"
    assert json.loads((detected / "optimized" / "summary.json").read_text())["options"]["method"] == "none"
    _assert_manifest_matches(detected)
    assert not [p for p in detected.parent.iterdir() if p.name.startswith(".")]  # no staging left
    check_output(detected, "detect", [SAMPLE])  # a detect rerun may replace the whole folder


def test_no_loops_gives_the_odometry_result(tmp_path: Path) -> None:
    drive = simulated_drive(3502, 400.0, keyframe_m=5.0)
    out = write_results_folder(tmp_path / "drive.sgpr", drive, [])
    res = _cli("optimize", str(out), "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["loops"] == 0 and "no accepted loops" in summary["note"]
    assert summary["ate_after_m"] == pytest.approx(summary["ate_before_m"], abs=1e-6)
    assert "no accepted loops" in res.stderr


def _one_line_error(res: subprocess.CompletedProcess, *words: str) -> None:
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_bad_inputs_give_one_line(detected: Path, tmp_path: Path) -> None:
    _one_line_error(_cli("optimize", str(tmp_path / "none")), "not found")
    (tmp_path / "plain").mkdir()
    _one_line_error(_cli("optimize", str(tmp_path / "plain")), "not a results folder")
    _one_line_error(_cli("optimize", str(SAMPLE)), "not found or not a folder")
    _one_line_error(_cli("optimize", str(detected), "--method", "magic"), "--method")

    missing = shutil.copytree(detected, tmp_path / "missing.sgpr")
    (missing / "posegraph.g2o").unlink()
    _one_line_error(_cli("optimize", str(missing)), "posegraph.g2o", "missing", "sgpr-logs detect")

    changed = shutil.copytree(detected, tmp_path / "changed.sgpr")
    with open(changed / "keyframes.csv", "a") as f:
        f.write("1,2,3\n")
    _one_line_error(_cli("optimize", str(changed)), "keyframes.csv", "manifest.json")

    damaged = shutil.copytree(detected, tmp_path / "damaged.sgpr")
    g2o = damaged / "posegraph.g2o"
    text = g2o.read_text()
    g2o.write_text(text.replace("EDGE_SE3:QUAT 5 6", "EDGE_SE3:QUAT 5 x", 1))  # the same size
    _one_line_error(_cli("optimize", str(damaged)), "posegraph.g2o", "damaged")


def test_evaluate_after_optimize_keeps_the_optimized_entry_of_the_manifest(tmp_path):
    """A command that adds to a results folder carries the others' manifest entries over."""
    import json

    from sgpr_logs.writers.results_dir import stage_results

    folder = tmp_path / "run.sgpr"
    with stage_results(folder, "detect", [], "-o") as staged:
        (staged.path / "a.txt").write_text("a")
        staged.commit({"optimized": {"method": "gnc"}})
    with stage_results(folder, "detect", [], "RESULTS_DIR") as staged:
        staged.keep_from_final(lambda f: True)
        (staged.path / "evaluation").mkdir()
        (staged.path / "evaluation" / "s.json").write_text("{}")
        staged.commit({"evaluated": {"gt_file": None}})
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["optimized"] == {"method": "gnc"} and manifest["evaluated"] == {"gt_file": None}
    assert set(manifest["files"]) == {"a.txt", "evaluation/s.json"}
    with stage_results(folder, "detect", [], "-o") as staged:  # a new detect replaces everything
        staged.commit()
    assert "optimized" not in json.loads((folder / "manifest.json").read_text())
