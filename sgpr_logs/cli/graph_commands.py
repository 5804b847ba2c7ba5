"""`sgpr-logs graphs`: the semantic graph of every keyframe of a log, as JSON files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.cli.config_options import (
    CloudTopic,
    ConfigFile,
    GtFile,
    GtFrame,
    GtTopic,
    LabelField,
    LabelTopic,
    PoseFile,
    PoseFrame,
    PoseTopic,
    SetValues,
    StampSource,
    command_config,
)
from sgpr_logs.config import help_text

_GRAPHS = "Graphs"


@app.command("graphs")
def graphs(
    ctx: typer.Context,
    log: Annotated[Path, typer.Argument(help="MCAP file, ROS 1 .bag or ROS 2 bag folder.")],
    output: Annotated[
        Optional[str],  # noqa: UP045 (typer reads the annotation at runtime; str so "" stays "")
        typer.Option(
            "--output",
            "-o",
            metavar="DIR",
            help="Folder for the graphs, replaced whole (default: <log stem>.sgpr/graphs/).",
        ),
    ] = None,
    keyframe_distance: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-distance",
            help=help_text("keyframes.distance_m"),
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    keyframe_angle: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-angle",
            help=help_text("keyframes.angle_deg"),
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    keyframe_time: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-time",
            help=help_text("keyframes.time_s"),
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    label_map: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option(
            "--label-map",
            help=help_text("graph.label_map"),
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    graph_format: Annotated[
        str,
        typer.Option(
            "--format",
            help="authors (SG-PR JSON: nodes, centers, pose) or sgpr (ours).",
            rich_help_panel=_GRAPHS,
        ),
    ] = "authors",
    config: ConfigFile = None,
    set_values: SetValues = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary line.")] = False,
    cloud_topic: CloudTopic = None,
    label_topic: LabelTopic = None,
    label_field: LabelField = None,
    pose_topic: PoseTopic = None,
    gt_topic: GtTopic = None,
    pose_file: PoseFile = None,
    gt_file: GtFile = None,
    gt_frame: GtFrame = None,
    pose_frame: PoseFrame = None,
    stamp_source: StampSource = None,
) -> None:
    """Write one graph JSON per keyframe (named <keyframe>_<stamp_ns>.json) and index.csv.

    The read, keyframes and graph sections of a --config file (a detect config) apply here too."""
    from sgpr_logs.graph_io import GRAPH_FORMATS, write_keyframe_graphs
    from sgpr_logs.keyframes import KeyframeFilter, Keyframer
    from sgpr_logs.label_maps import LabelMap
    from sgpr_logs.reader import open_log
    from sgpr_logs.semantic_graph import build_graph
    from sgpr_logs.sync import posed_scans
    from sgpr_logs.writers.results_dir import check_output

    if graph_format not in GRAPH_FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(GRAPH_FORMATS)}", param_hint="--format")
    cfg = command_config(ctx, config, set_values)
    keyframer = Keyframer(cfg.keyframes)
    labels = LabelMap.resolve(cfg.graph.label_map)
    label_map = cfg.graph.label_map
    folder = output if output is not None else log.parent / f"{log.stem}.sgpr" / "graphs"
    inputs = [cfg.read.pose_file, cfg.read.gt_file, config]
    inputs.append(label_map if label_map and Path(label_map).is_file() else None)
    check_output(folder, "graphs", [log, *inputs], "-o/--output")  # before opening the log

    opened = open_log(log, cfg.read)
    keep = KeyframeFilter(keyframer)
    result = write_keyframe_graphs(
        posed_scans(opened, keep),
        folder,
        lambda ps: True,  # keyframes already
        lambda xyz, lab: build_graph(xyz, lab, cfg.graph, labels),
        fmt=graph_format,  # type: ignore[arg-type]
        source=log,
        inputs=inputs,
    )
    if not quiet:
        line = f"{result.keyframes} graphs from {keep.asked} scans in {result.folder} ({result.index.name})"
        typer.echo(line, err=True)
