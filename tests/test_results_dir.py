"""Results folders as one unit: outputs that would lose data are refused before any work, reruns
replace the whole folder, interrupted runs leave the previous results, killed runs' leftovers go,
files honour the umask; the same for `sgpr-logs graphs`, `evaluate` and `--with-input`."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_pipeline import FakeModel, fake_posed_scans, fake_stages

from sgpr_logs.config import load_config
from sgpr_logs.pipeline import Stages, evaluate_results, run_detection
from sgpr_logs.writers.atomic_files import STAGING_MARKER, atomic_write
from sgpr_logs.writers.results_dir import MANIFEST_NAME, OutputError, read_manifest


def _no_work_stages() -> Stages:
    """Stages that fail the test if the run gets as far as loading the model."""

    def boom(cfg):
        raise AssertionError("the output should have been refused before any work")

    return dataclasses.replace(fake_stages(), load_model=boom)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def _siblings(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}."))


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    p = tmp_path / "drive.mcap"
    p.write_bytes(b"not read by the fakes")
    return p


# -- data loss ---------------------------------------------------------------------------------


def test_output_folder_holding_the_log_is_refused(tmp_path: Path) -> None:
    own = tmp_path / "own"
    own.mkdir()
    log = own / "loops.mcap"  # named like one of our outputs, in the folder given as -o
    log.write_bytes(b"the user's log")
    with pytest.raises(OutputError, match="holds the input") as err:
        run_detection(log, output_dir=own, stages=_no_work_stages())
    assert "-o/--output" in err.value.one_line()
    assert log.read_bytes() == b"the user's log" and sorted(os.listdir(own)) == ["loops.mcap"]
    assert _siblings(own) == []
    with pytest.raises(OutputError, match="is the input"):
        run_detection(log, output_dir=log, stages=_no_work_stages())


@pytest.mark.parametrize("role", ["gt_file", "weights"])
def test_output_folder_holding_another_input_is_refused(log_path: Path, tmp_path: Path, role: str) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    kept = out / "config.yaml"  # a rerun with the run's own files as inputs would delete them
    before = _snapshot(out)
    kwargs = {"config": kept} if role == "config" else {role: str(kept)}
    with pytest.raises(OutputError, match="holds the input"):
        run_detection(log_path, output_dir=out, stages=_no_work_stages(), **kwargs)
    assert _snapshot(out) == before


def test_a_mount_point_or_a_folder_inside_an_input_folder_is_refused_before_any_work(tmp_path: Path) -> None:
    from sgpr_logs.writers.results_dir import check_output

    # "/" is a mount point on every machine: the swap would have to rename it (EBUSY after the run).
    with pytest.raises(
        OutputError, match=r"is a mount point.*\(use a folder inside it, e\.g\. -o /results\)"
    ):
        check_output("/", "detect", [])
    bag = tmp_path / "bag2"  # a ROS 2 bag folder is an input: nothing may be written inside it
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(OutputError, match="lies inside the input"):
        check_output(bag / "out", "detect", [bag])
    assert sorted(os.listdir(bag)) == ["metadata.yaml"]


def test_a_run_repeated_with_its_own_config_replaces_the_folder(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages(), threshold=0.8)
    run_detection(log_path, output_dir=out, config=out / "config.yaml", stages=fake_stages(), top_k=2)
    again = load_config(out / "config.yaml")
    assert (again.retrieval.threshold, again.retrieval.top_k) == (0.8, 2)
    assert read_manifest(out)["kind"] == "detect"
    foreign = tmp_path / "mine" / "config.yaml"  # a config.yaml that is not a run's own stays sacred
    foreign.parent.mkdir()
    foreign.write_text("retrieval:\n  threshold: 0.7\n")
    with pytest.raises(OutputError, match="holds the input"):
        run_detection(log_path, output_dir=foreign.parent, config=foreign, stages=_no_work_stages())
    assert foreign.read_text() == "retrieval:\n  threshold: 0.7\n"


def test_empty_output_is_an_error_and_the_working_folder_is_untouched(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from sgpr_logs.cli import main

    work = tmp_path / "work"
    work.mkdir()
    (work / "config.yaml").write_text("mine: true\n")
    monkeypatch.chdir(work)
    with pytest.raises(OutputError, match="empty path"):
        run_detection(log_path, output_dir="", stages=_no_work_stages())
    with pytest.raises(SystemExit) as done:
        main(["detect", str(log_path), "-o", "", "-q"])
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: the output folder is an empty path (use -o/--output DIR)"]
    assert (
        sorted(os.listdir(work)) == ["config.yaml"] and (work / "config.yaml").read_text() == "mine: true\n"
    )
    with pytest.raises(OutputError, match="not a sgpr-logs results folder"):  # `-o .`: not ours
        run_detection(log_path, output_dir=".", stages=_no_work_stages())


def test_folder_not_ours_is_refused_naming_the_file_and_option(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "papers"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError) as err:
        run_detection(log_path, output_dir=out, stages=_no_work_stages())
    text = err.value.one_line()
    assert "notes.txt, not from a complete sgpr-logs run" in text and "another -o/--output" in text
    assert (out / "notes.txt").read_text() == "keep me"
    # ... also when it sits beside our files in a results folder
    good = tmp_path / "good"
    run_detection(log_path, output_dir=good, stages=fake_stages())
    (good / "evaluation" / "my_plot.png").write_bytes(b"mine")
    with pytest.raises(OutputError, match=r"evaluation/my_plot\.png"):
        run_detection(log_path, output_dir=good, stages=_no_work_stages())


def test_existing_file_as_output_is_a_one_line_error(
    log_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from sgpr_logs.cli import main

    target = tmp_path / "results.txt"
    target.write_text("a file")
    with pytest.raises(SystemExit) as done:
        main(["detect", str(log_path), "-o", str(target), "-q"])
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists and is not a folder" in err[0] and "-o/--output" in err[0]
    assert target.read_text() == "a file"


def test_unwritable_output_is_found_before_any_work(log_path: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "plain_file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        run_detection(log_path, output_dir=blocker / "out", stages=_no_work_stages())
    # A real failure of creating the temporary folder (name too long once the suffix is added),
    # found by creating it up front, not after the run.
    long = tmp_path / ("r" * 245)
    with pytest.raises(OutputError, match="cannot write results here") as err:
        run_detection(log_path, output_dir=long, stages=_no_work_stages())
    assert "another -o/--output" in err.value.one_line()
    assert sorted(os.listdir(tmp_path)) == ["drive.mcap", "plain_file"]


# -- one unit ----------------------------------------------------------------------------------


def test_rerun_replaces_the_whole_folder(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    assert (out / "evaluation" / "summary.json").is_file()
    (out / ".loop_candidates.csv.a1b2c3d4.tmp").write_text("left by an older sgpr-logs")

    def without_gt(log, keep):
        for ps in fake_posed_scans(log, keep):
            yield dataclasses.replace(ps, gt_pose=None)

    res = run_detection(
        log_path, output_dir=out, stages=dataclasses.replace(fake_stages(), posed_scans=without_gt)
    )
    assert res.evaluation is None
    assert not (out / "evaluation").exists()  # the first run's evaluation is gone with it
    manifest = read_manifest(out)
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert sorted(manifest["files"]) == [f for f in files if f != MANIFEST_NAME]
    assert all((out / f).stat().st_size == n for f, n in manifest["files"].items())
    assert manifest["kind"] == "detect" and manifest["complete"] is True
    assert sorted(res.files) == sorted(out / f for f in manifest["files"])
    assert json.loads((out / "run.json").read_text())["output_dir"] == str(out)
    assert _siblings(out) == []


def test_results_of_an_older_sgpr_logs_are_replaced(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    (out / MANIFEST_NAME).unlink()  # as written before manifests: run.json of ours, our names only
    run_detection(log_path, output_dir=out, stages=fake_stages())
    assert read_manifest(out) is not None


@pytest.mark.parametrize(
    "where", ["sgpr_logs.writers.g2o.write_g2o", "sgpr_logs.writers.mcap_channels._write"]
)
@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_interrupted_rerun_leaves_the_previous_results_intact(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str, exc: type
) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    before = _snapshot(out)
    module, name = where.rsplit(".", 1)
    real = getattr(__import__(module, fromlist=[name]), name)

    def write_then_fail(*args, **kwargs):
        real(*args, **kwargs)  # the file is written in full, then the run dies
        raise exc("interrupted while writing")

    monkeypatch.setattr(where, write_then_fail)
    with pytest.raises(exc):
        run_detection(log_path, output_dir=out, stages=fake_stages(), threshold=0.95)
    assert _snapshot(out) == before
    assert _siblings(out) == []


def test_interrupted_swap_without_the_atomic_exchange_keeps_the_previous_results(
    log_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sgpr_logs.writers.results_dir as results_dir

    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    before = _snapshot(out)
    monkeypatch.setattr(results_dir, "_exchange", None)  # where the atomic exchange is missing
    real_rename = os.rename

    def die_moving_the_new_in(src, dst):
        if Path(src).name.startswith(".o.tmp-"):
            raise KeyboardInterrupt
        real_rename(src, dst)

    monkeypatch.setattr(results_dir.os, "rename", die_moving_the_new_in)
    with pytest.raises(KeyboardInterrupt):
        run_detection(log_path, output_dir=out, stages=fake_stages(), threshold=0.95)
    assert _snapshot(out) == before and _siblings(out) == []  # put back at once
    monkeypatch.setattr(results_dir.os, "rename", real_rename)
    # Killed between the two renames: the next run finds the previous results back first.
    real_rename(out, tmp_path / ".o.old-0123abcd")
    results_dir.remove_stale_siblings(out.resolve())
    assert _snapshot(out) == before and _siblings(out) == []
    run_detection(log_path, output_dir=out, stages=fake_stages(), threshold=0.95)  # the fallback swap
    from sgpr_logs.config import load_config

    assert load_config(out / "config.yaml").retrieval.threshold == 0.95
    assert _siblings(out) == []


def test_leftovers_of_killed_runs_are_removed_and_only_those(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    dead, alive = _dead_pid(), os.getpid()
    marker = {"host": socket.gethostname(), "kind": "detect"}

    def sibling(name: str, pid: int | None, payload: str = "x") -> Path:
        d = tmp_path / name
        d.mkdir()
        (d / "loop_candidates.csv").write_text(payload)
        if pid is not None:
            (d / STAGING_MARKER).write_text(json.dumps({**marker, "pid": pid}))
        return d

    killed = sibling(".o.tmp-0123abcd", dead)  # SIGKILL while running
    live = sibling(".o.tmp-89abcdef", alive)  # another run, still going
    theirs = sibling(".o.tmp-deadbeef", None, "someone's data")  # our name pattern, not our marker
    old = tmp_path / ".o.old-00ff00ff"  # killed after the swap, before removing the old folder
    shutil.copytree(out, old)
    leftover = tmp_path / f".plain.txt.{dead}.0badf00d.tmp"  # a killed atomic write beside a file
    leftover.write_text("half")
    with atomic_write(tmp_path / "plain.txt") as f:
        f.write("whole\n")
    run_detection(log_path, output_dir=out, stages=fake_stages())
    assert not killed.exists() and not old.exists() and not leftover.exists()
    assert live.is_dir() and (theirs / "loop_candidates.csv").read_text() == "someone's data"
    assert (tmp_path / "plain.txt").read_text() == "whole\n"


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_files_and_folders_honour_the_umask(log_path: Path, tmp_path: Path, umask: int) -> None:
    out = tmp_path / "o"
    old = os.umask(umask)
    try:
        run_detection(log_path, output_dir=out, stages=fake_stages(), write_mcap=True)
    finally:
        os.umask(old)
    paths = [out, *out.rglob("*")]
    assert len(paths) > 10
    for p in paths:
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        assert stat.S_IMODE(p.stat().st_mode) == want, p


# -- graphs, evaluate, --with-input ------------------------------------------------------------


def _graph_scans(n: int):
    from sgpr_logs.records import PosedScan, Scan

    rng = np.random.default_rng(1)
    for i in range(n):
        xyz = rng.normal(0, 5, (50, 3)).astype(np.float32)
        scan = Scan(10**9 * (i + 1), "lidar", xyz, np.full(50, 40, np.uint32), topic="/points", index=i)
        yield PosedScan(scan, np.eye(4))


def _write_graphs(folder: Path, n: int, **kwargs):
    from sgpr_logs.graph_io import write_keyframe_graphs
    from sgpr_logs.semantic_graph import SemanticGraph

    def graph_of(xyz, labels):
        return SemanticGraph(
            classes=np.array([1]),
            centroids=xyz[:1].astype(np.float32),
            point_counts=np.array([len(xyz)]),
            ground_height=-1.0,
            gravity_rotation=np.eye(3),
        )

    return write_keyframe_graphs(_graph_scans(n), folder, lambda ps: True, graph_of, **kwargs)


def test_graphs_rerun_leaves_only_the_new_graphs(tmp_path: Path) -> None:
    out = tmp_path / "graphs"
    _write_graphs(out, 6)
    _write_graphs(out, 3)
    names = sorted(os.listdir(out))
    index = (out / "index.csv").read_text().splitlines()
    assert len(index) == 1 + 3
    assert [n for n in names if n.endswith(".json")] == sorted(line.split(",")[2] for line in index[1:])
    assert read_manifest(out)["kind"] == "graphs" and _siblings(out) == []
    # A folder not ours, or a detect results folder, is not replaced by graphs.
    with pytest.raises(OutputError, match="holds the input"):
        _write_graphs(out, 2, source=out / "000000_1000000000.json")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "data.json").write_text("{}")
    with pytest.raises(OutputError, match=r"data\.json"):
        _write_graphs(tmp_path / "mine", 2)


def test_graphs_inside_a_results_folder_survive_a_detect_rerun(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "drive.sgpr"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    _write_graphs(out / "graphs", 4)  # the default of `sgpr-logs graphs`: <log>.sgpr/graphs/
    graphs = _snapshot(out / "graphs")
    run_detection(log_path, output_dir=out, stages=fake_stages(), threshold=0.9)
    assert _snapshot(out / "graphs") == graphs
    with pytest.raises(OutputError, match="is a sgpr-logs detect folder"):
        _write_graphs(out, 2)


def test_evaluate_rewrites_the_folder_as_one_unit(log_path: Path, tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    kept = {k: v for k, v in _snapshot(out).items() if not k.startswith("evaluation/") and k != MANIFEST_NAME}
    (out / "evaluation" / "pr_curve.png").unlink()  # what evaluate rewrites comes back
    evaluate_results(out, model=FakeModel())
    after = _snapshot(out)
    assert {k: v for k, v in after.items() if k in kept} == kept
    assert "evaluation/pr_curve.png" in after
    manifest = read_manifest(out)
    assert sorted(manifest["files"]) == sorted(k for k in after if k != MANIFEST_NAME)
    assert "evaluated" in manifest and _siblings(out) == []
    _write_graphs(out / "graphs", 2)  # a nested graphs folder is carried, not listed as detect's
    evaluate_results(out, model=FakeModel())
    assert not any(f.startswith("graphs/") for f in read_manifest(out)["files"])
    assert read_manifest(out / "graphs")["kind"] == "graphs"
    after = _snapshot(out)
    # interrupted while writing: the folder as it was
    import sgpr_logs.evaluation as evaluation

    def fail(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "plot_trajectory", fail)
    with pytest.raises(KeyboardInterrupt):
        evaluate_results(out, model=FakeModel())
    assert _snapshot(out) == after and _siblings(out) == []


def _small_mcap(path: Path, n: int = 400) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2048)
        w.start()
        sid = w.register_schema("demo.Msg", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/demo", "json", sid)
        for i in range(n):
            t = 1_000_000_000 + i * 100_000_000
            w.add_message(
                cid, log_time=t, data=json.dumps({"i": i, "pad": "x" * 40}).encode(), publish_time=t
            )
        w.add_metadata("recorder", {"who": "test"})
        w.finish()
    return path


@pytest.mark.parametrize("damage", ["truncated", "corrupt chunk", "bad length"])
def test_with_input_on_a_damaged_log_copies_what_is_readable(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    from mcap.reader import make_reader

    from sgpr_logs.writers.mcap_channels import write_loops_mcap

    whole = _small_mcap(tmp_path / "whole.mcap")
    data = bytearray(whole.read_bytes())
    with open(whole, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[9]  # of 18
    assert data[chunk.chunk_start_offset] == 0x06  # a chunk record's opcode
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "corrupt chunk":  # the summary still reads; the chunk's CRC fails
        mid = chunk.chunk_start_offset + chunk.chunk_length // 2
        data[mid : mid + 8] = bytes(b ^ 0xFF for b in data[mid : mid + 8])
    else:  # a chunk's length field far beyond the file, and no summary to go around it
        data[chunk.chunk_start_offset + 1 : chunk.chunk_start_offset + 9] = (2**40).to_bytes(8, "little")
        data = data[:-20]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        out = write_loops_mcap(
            tmp_path / "bad.with_loops.mcap",
            frame_id="odom",
            stamps_ns=np.zeros(0, np.int64),
            poses=np.zeros((0, 4, 4)),
            graphs=[],
            candidates=run_candidates_frame(),
            metadata={"config": "x"},
            input_mcap=bad,
        )
    assert bad.read_bytes() == bytes(data)  # never modified
    with open(out, "rb") as f:
        got = [json.loads(m.data)["i"] for _, c, m in make_reader(f).iter_messages() if c.topic == "/demo"]
    assert 0 < len(got) < 400 and got == list(range(len(got)))
    warning = [r.getMessage() for r in caplog.records if "damaged" in r.getMessage()]
    assert len(warning) == 1 and "bad.mcap" in warning[0] and f"holds the {len(got)} messages" in warning[0]


def run_candidates_frame():
    import pandas as pd

    from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS

    return pd.DataFrame({c: [] for c in CANDIDATE_COLUMNS})


def test_graphs_and_evaluate_commands_refuse_with_one_line(
    log_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from sgpr_logs.cli import main

    def exit_code(args: list[str]) -> tuple[int, list[str]]:
        with pytest.raises(SystemExit) as done:
            main(args)
        return done.value.code, capsys.readouterr().err.strip().splitlines()

    code, err = exit_code(["graphs", str(log_path), "-o", "", "-q"])
    assert code == 2 and err == ["error: the output folder is an empty path (use -o/--output DIR)"]
    code, err = exit_code(["graphs", str(log_path), "-o", str(log_path), "-q"])
    assert code == 2 and len(err) == 1 and "is the input" in err[0]
    code, err = exit_code(["graphs", str(log_path), "-o", str(tmp_path), "-q"])  # holds the log
    assert code == 2 and len(err) == 1 and "holds the input" in err[0]
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    (out / "gt.txt").write_text("1 0 0 0 0 0 0 1\n")
    code, err = exit_code(["evaluate", str(out), "--gt-file", str(out / "gt.txt")])
    assert code == 2 and len(err) == 1 and "holds the input" in err[0]
    (out / "gt.txt").unlink()
    (out / "notes.txt").write_text("mine")
    code, err = exit_code(["evaluate", str(out)])
    assert code == 2 and len(err) == 1 and "notes.txt" in err[0] and "RESULTS_DIR" in err[0]
    assert (out / "notes.txt").read_text() == "mine"


def test_a_run_killed_while_writing_is_cleaned_up_by_the_next(log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    run_detection(log_path, output_dir=out, stages=fake_stages())
    before = _snapshot(out)
    script = (
        "import os, signal, sys\n"
        "from sgpr_logs.writers.atomic_files import atomic_write\n"
        "from sgpr_logs.writers.results_dir import stage_results\n"
        "s = stage_results(sys.argv[1], 'detect')\n"
        "with atomic_write(s.path / 'loop_candidates.csv') as f:\n"
        "    f.write('half')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", script, str(out)], env=env, check=False)
    assert done.returncode == -9
    assert _snapshot(out) == before and len(_siblings(out)) == 1  # the killed run's folder
    run_detection(log_path, output_dir=out, stages=fake_stages())
    assert _siblings(out) == [] and read_manifest(out) is not None
