"""Every flag a message or help text names exists, and help texts give DetectConfig's defaults."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import typer

import sgpr_logs
from sgpr_logs.cli.config_options import param_name
from sgpr_logs.config import DetectConfig, flag_table, help_default, help_text, option_hint, resolve_config
from sgpr_logs.config.base import field_at, leaves
from sgpr_logs.errors import ConfigError

FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9]*(?:-[a-z0-9]+)*")
SOURCE = Path(sgpr_logs.__file__).parent


def _commands() -> dict[str, object]:
    from sgpr_logs.cli.app import app

    root = typer.main.get_command(app)
    return {"": root, **root.commands}  # type: ignore[attr-defined]


def _flags(command) -> set[str]:
    out = {"--help"}
    for p in command.params:
        out.update(o for o in (*p.opts, *p.secondary_opts) if o.startswith("--"))
    return out


def _every_flag() -> set[str]:
    return set().union(*(_flags(c) for c in _commands().values()))


def _named_flags() -> list[tuple[str, str]]:
    """(file:line, flag) for every --flag in a string of the package (messages, hints, help)."""
    found = []
    for path in sorted(SOURCE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                for flag in FLAG.findall(node.value):
                    found.append((f"{path.relative_to(SOURCE)}:{node.lineno}", flag))
    return found


def test_every_flag_named_in_the_source_is_an_option() -> None:
    named = _named_flags()
    assert len(named) > 50  # the scan finds the hints (a broken pattern would pass trivially)
    known = _every_flag()
    unknown = [f"{where} {flag}" for where, flag in named if flag not in known]
    assert not unknown, "flags that no command has:\n" + "\n".join(unknown)


# detect's parameters that set no value of the config tree.
NOT_CONFIG = {"log", "output", "config", "set_values", "quiet", "json_summary"}


def test_detect_options_and_tree_flags_agree_both_ways() -> None:
    detect = _commands()["detect"]
    table = flag_table()
    by_param = {p.name: p for p in detect.params}  # type: ignore[attr-defined]
    setting = set(by_param) - NOT_CONFIG
    # Every detect option that sets a config value is the flag of a tree field ...
    assert setting == {param_name(flag) for flag in table.values()}
    # ... and every tree field with a flag is an option of detect, under that flag.
    for dotted, flag in table.items():
        assert flag in by_param[param_name(flag)].opts, (dotted, flag)
        assert field_at(DetectConfig, dotted) is not None
    assert len(table) >= 25
    for dotted, _ in leaves(DetectConfig):
        for flag in FLAG.findall(option_hint(DetectConfig, dotted) or ""):
            assert flag in _flags(detect), (dotted, flag)


@pytest.mark.parametrize(
    ("change", "hint"),
    [
        ({"time_window_s": -1.0}, "(use --time-window)"),
        ({"distance_m": -1.0}, "(use --keyframe-distance)"),
        ({"nms_radius_m": -1.0}, "(use --nms-radius)"),
        ({"top_k": 0}, "(use --top-k)"),
        ({"min_inliers": 1}, "(use verification.min_inliers in a --config file)"),
        ({"block_size": 0}, "(use retrieval.block_size in a --config file)"),
        ({"graph": {"max_nodes": 0}}, "(use graph.max_nodes in a --config file)"),
    ],
)
def test_bad_values_suggest_an_option_that_exists(change: dict, hint: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_config(None, change)
    assert err.value.one_line().endswith(hint)


def test_a_bad_value_from_a_config_file_names_its_key(tmp_path: Path) -> None:
    from sgpr_logs.config import load_config

    cfg = tmp_path / "c.yaml"
    cfg.write_text("retrieval:\n  time_window_s: -1\n")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert "(use retrieval.time_window_s in the config file or --time-window)" in err.value.one_line()


def test_help_texts_and_defaults_come_from_the_tree() -> None:
    """A detect option's help is its tree field's description, its "(default X" the field's default."""
    table = flag_table()
    by_flag = {flag: dotted for dotted, flag in table.items()}
    checked = 0
    for p in _commands()["detect"].params:
        flag = next((o for o in p.opts if o.startswith("--")), None)
        if flag not in by_flag:
            continue
        assert p.help == help_text(by_flag[flag]), (flag, p.help)
        said = re.search(r"\(default ([^;:)]+)[;)]", p.help or "")
        if said:
            assert said.group(1) == help_default(by_flag[flag]), (flag, p.help)
            checked += 1
    assert checked >= 10
    assert help_default("retrieval.top_k") == str(DetectConfig().retrieval.top_k) == "3"


def _main_error(capsys, *args: str) -> str:
    from sgpr_logs.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def test_set_reaches_every_leaf_and_names_a_bad_key_or_value(tmp_path: Path, capsys) -> None:
    town = Path(__file__).resolve().parents[1] / "sample_logs" / "town.mcap"
    out = str(tmp_path / "out")
    err = _main_error(capsys, "detect", str(town), "-q", "-o", out, "--set", "verification.min_inliers=1")
    assert err.startswith("error: verification.min_inliers: must be at least 2, got 1")
    err = _main_error(capsys, "detect", str(town), "-q", "-o", out, "--set", "graph.max_nodez=3")
    assert "unknown key 'graph.max_nodez'" in err and "max_nodes" in err
    err = _main_error(capsys, "detect", str(town), "-q", "-o", out, "--set", "graph.max_nodes")
    assert "--set needs KEY=VALUE" in err
    err = _main_error(capsys, "detect", str(town), "-q", "-o", out, "--set", "graph.tolerance_m=[1, 2")
    assert "--set graph.tolerance_m: cannot read value" in err
    err = _main_error(capsys, "detect", str(town), "-q", "-o", out, "--stamp-source", "radio")
    assert "read.stamp_source: must be one of 'header' or 'log', got 'radio'" in err
    assert err.endswith("(use --stamp-source)")
    assert not (tmp_path / "out").exists()


def test_set_and_flags_build_the_overrides(tmp_path: Path) -> None:
    """The command's overrides, seen through a fake run_detection (no log is read)."""
    import sgpr_logs.pipeline as pipeline
    from sgpr_logs.cli import main

    seen: dict = {}

    class StopError(Exception):
        pass

    def fake(log, config, output, progress=None, **overrides):
        seen.update(overrides)
        raise StopError

    real = pipeline.run_detection
    pipeline.run_detection = fake
    try:
        with pytest.raises(StopError):
            main(
                [
                    *("detect", "x.mcap", "-q", "--threshold", "0.6", "--no-geometry-check"),
                    *("--weights", "w.pt", "--set", "graph.tolerance_m={car: 0.7}"),
                    *("--set", "verification.seed=3", "--cloud-topic", "/p"),
                ]
            )
    finally:
        pipeline.run_detection = real
    assert seen.pop("model.weights") == str(Path("w.pt").resolve())
    assert seen == {
        "read.cloud_topic": "/p",
        "retrieval.threshold": 0.6,
        "verification.enabled": False,
        "graph.tolerance_m": {"car": 0.7},
        "verification.seed": 3,
    }
    cfg = resolve_config(None, seen)
    assert cfg.graph.tolerance_m[0] == 0.7 and cfg.verification.seed == 3 and not cfg.verification.enabled


@pytest.mark.parametrize("option", ["--gt-file", "--pose-file"])
def test_a_pose_file_error_speaks_of_the_file_not_of_clouds(tmp_path: Path, capsys, option: str) -> None:
    from sgpr_logs.cli import main

    town = Path(__file__).resolve().parents[1] / "sample_logs" / "town.mcap"
    bad = tmp_path / "poses.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(SystemExit) as exc:
        main(["detect", str(town), option, str(bad), "-q", "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and err.startswith(f"error: {bad}: line 1 has 3 columns; a ")
    assert ("ground-truth file" if option == "--gt-file" else "pose file") + " needs 8 columns" in err
    assert "cloud" not in err and err.endswith(f"(use {option})") and "\n" not in err


def test_training_config_flags_are_train_options() -> None:
    from sgpr_logs.config.base import flag_of
    from sgpr_logs.config.training import TrainConfig

    train = _flags(_commands()["train"])
    flags = [flag_of(info) for info in TrainConfig.model_fields.values()]
    assert len([f for f in flags if f]) >= 8
    assert not {f for f in flags if f} - train
