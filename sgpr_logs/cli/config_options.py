"""The command line's side of the configuration tree: the reader's flags every command that reads
a log shares (`info`, `detect`, `graphs`), `--config` and `--set`, and one function that turns
the flags a user gave into the tree's overrides.

A flag sets the tree field whose `flag` it is (sgpr_logs.config.flag_table); the parameter of a
flag `--time-window` is `time_window`. Only the flags given on the command line override, so a
config file's value is kept where the user did not repeat it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from sgpr_logs.config import DetectConfig, apply_overrides, flag_table, help_text, load_config
from sgpr_logs.config.flags import absolute_path
from sgpr_logs.errors import ConfigError

_PANEL = "Input"


CloudTopic = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--cloud-topic", help=help_text("read.cloud_topic"), rich_help_panel=_PANEL),
]
LabelTopic = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--label-topic", help=help_text("read.label_topic"), rich_help_panel=_PANEL),
]
LabelField = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--label-field", help=help_text("read.label_field"), rich_help_panel=_PANEL),
]
PoseTopic = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--pose-topic", help=help_text("read.pose_topic"), rich_help_panel=_PANEL),
]
GtTopic = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--gt-topic", help=help_text("read.gt_topic"), rich_help_panel=_PANEL),
]
PoseFile = Annotated[
    Optional[Path],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--pose-file", help=help_text("read.pose_file"), rich_help_panel=_PANEL),
]
GtFile = Annotated[
    Optional[Path],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--gt-file", help=help_text("read.gt_file"), rich_help_panel=_PANEL),
]
PoseFrame = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--pose-frame", help=help_text("read.pose_frame"), rich_help_panel=_PANEL),
]
GtFrame = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--gt-frame", help=help_text("read.gt_frame"), rich_help_panel=_PANEL),
]
StampSource = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option("--stamp-source", help=help_text("read.stamp_source"), rich_help_panel=_PANEL),
]

ConfigFile = Annotated[
    Optional[Path],  # noqa: UP045
    typer.Option(
        "--config",
        help="YAML, TOML or JSON file of the config tree (the config.yaml of a run works).",
    ),
]
SetValues = Annotated[
    Optional[list[str]],  # noqa: UP045
    typer.Option(
        "--set",
        metavar="KEY=VALUE",
        help="Any key of the config tree, e.g. graph.max_nodes=80 or verification.seed=1 "
        "(repeatable; the value is read as YAML).",
    ),
]


def param_name(flag: str) -> str:
    """The command parameter a flag fills (`--time-window` -> `time_window`)."""
    return flag.lstrip("-").replace("-", "_")


def flag_overrides(ctx: typer.Context) -> dict[str, Any]:
    """Dotted path -> value of every tree flag given on this command line."""
    out: dict[str, Any] = {}
    for dotted, flag in flag_table().items():
        name = param_name(flag)
        source = ctx.get_parameter_source(name) if name in ctx.params else None
        if source is None or source.name not in ("COMMANDLINE", "ENVIRONMENT"):
            continue
        value = ctx.params[name]
        if isinstance(value, Path):
            value = str(value.expanduser().resolve()) if absolute_path(dotted) else str(value)
        out[dotted] = value
    return out


def set_overrides(items: list[str] | None) -> dict[str, Any]:
    """`--set KEY=VALUE` items as overrides (values read as YAML: numbers, true, null, lists)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set needs KEY=VALUE, got {item!r}", option="--set graph.max_nodes=80")
        try:
            out[key.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            first = str(exc).strip().splitlines()[0]
            raise ConfigError(
                f"--set {key.strip()}: cannot read value {text!r} ({first})", option="--set"
            ) from exc
    return out


def command_overrides(ctx: typer.Context, sets: list[str] | None = None) -> dict[str, Any]:
    """The flags given, then the `--set` items (a later one wins)."""
    return {**flag_overrides(ctx), **set_overrides(sets)}


def command_config(
    ctx: typer.Context, config: Path | None = None, sets: list[str] | None = None
) -> DetectConfig:
    """The tree a command runs with: the defaults, the --config file, then the command line."""
    base = load_config(config) if config is not None else DetectConfig()
    return apply_overrides(base, command_overrides(ctx, sets))
