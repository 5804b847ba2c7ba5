"""Every flag a message or help text names exists, and help texts give DetectConfig's defaults."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import typer

import sgpr_logs
from sgpr_logs.config import CLI_FLAGS, DetectConfig, help_default, option_hint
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


def test_config_fields_name_the_detect_flag_that_sets_them() -> None:
    detect = _flags(_commands()["detect"])
    assert set(CLI_FLAGS) <= {f.name for f in DetectConfig.__dataclass_fields__.values()}
    assert not set(CLI_FLAGS.values()) - detect
    for name in DetectConfig.__dataclass_fields__:
        for flag in FLAG.findall(option_hint(name)):
            assert flag in detect, (name, flag)


@pytest.mark.parametrize(
    ("change", "hint"),
    [
        ({"time_window_s": -1.0}, "(use --time-window)"),
        ({"keyframe_distance_m": -1.0}, "(use --keyframe-distance)"),
        ({"nms_radius_m": -1.0}, "(use --nms-radius)"),
        ({"top_k": 0}, "(use --top-k)"),
        ({"geometry_min_inliers": 1}, "(use geometry_min_inliers in a --config file)"),
        ({"block_size": 0}, "(use block_size in a --config file)"),
    ],
)
def test_bad_values_suggest_an_option_that_exists(change: dict, hint: str) -> None:
    with pytest.raises(ConfigError) as err:
        DetectConfig(**change)
    assert err.value.one_line().endswith(hint)


def test_a_bad_value_from_a_config_file_names_its_key(tmp_path: Path) -> None:
    from sgpr_logs.config import load_config

    cfg = tmp_path / "c.yaml"
    cfg.write_text("time_window_s: -1\n")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert "(use time_window_s in the config file or --time-window)" in err.value.one_line()


def test_help_defaults_are_the_config_defaults() -> None:
    """A detect option's "(default X" is DetectConfig's default of the field it sets."""
    by_flag = {flag: name for name, flag in CLI_FLAGS.items()}
    checked = 0
    for p in _commands()["detect"].params:
        flag = next((o for o in p.opts if o.startswith("--")), None)
        said = re.search(r"\(default ([^;:)]+)[;)]", p.help or "")
        if flag in by_flag and said:
            assert said.group(1) == help_default(by_flag[flag]), (flag, p.help)
            checked += 1
    assert checked >= 10
    assert help_default("top_k") == str(DetectConfig().top_k) == "3"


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
