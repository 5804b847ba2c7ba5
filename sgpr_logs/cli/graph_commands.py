"""`sgpr-logs graphs`: the semantic graph of every keyframe of a log, as JSON files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.reader.options import (
    CloudTopic,
    GtFile,
    GtFrame,
    GtTopic,
    LabelField,
    LabelTopic,
    PoseFile,
    PoseFrame,
    PoseTopic,
    StampSource,
)

_GRAPHS = "Graphs"


@app.command("graphs")
def graphs(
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
            help="Metres of travel between keyframes (default 1).",
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    keyframe_angle: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-angle",
            help="Degrees of turn that also make a keyframe (default off).",
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    keyframe_time: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-time",
            help="Seconds that also make a keyframe (default off).",
            rich_help_panel=_GRAPHS,
        ),
    ] = None,
    label_map: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option(
            "--label-map",
            help="Taxonomy of the labels: semantickitti (default), semantickitti-train, "
            "nuscenes-lidarseg, waymo-segmentation or a YAML file.",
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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary line.")] = False,
    cloud_topic: CloudTopic = None,
    label_topic: LabelTopic = None,
    label_field: LabelField = "label",
    pose_topic: PoseTopic = None,
    gt_topic: GtTopic = None,
    pose_file: PoseFile = None,
    gt_file: GtFile = None,
    gt_frame: GtFrame = None,
    pose_frame: PoseFrame = None,
    stamp_source: StampSource = "header",
) -> None:
    """Write one graph JSON per keyframe (named <keyframe>_<stamp_ns>.json) and index.csv."""
    from sgpr_logs.graph_io import GRAPH_FORMATS, write_keyframe_graphs
    from sgpr_logs.keyframes import KeyframeConfig, KeyframeFilter, Keyframer
    from sgpr_logs.label_maps import LabelMap
    from sgpr_logs.reader import open_log
    from sgpr_logs.reader.options import read_options
    from sgpr_logs.semantic_graph import GraphConfig, build_graph
    from sgpr_logs.sync import posed_scans
    from sgpr_logs.writers.results_dir import check_output

    if graph_format not in GRAPH_FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(GRAPH_FORMATS)}", param_hint="--format")
    opts = read_options(
        cloud_topic,
        label_topic,
        label_field,
        pose_topic,
        gt_topic,
        pose_file,
        gt_file,
        stamp_source,
        gt_frame=gt_frame,
        pose_frame=pose_frame,
    )
    spacing = {"distance_m": keyframe_distance, "angle_deg": keyframe_angle, "time_s": keyframe_time}
    keyframer = Keyframer(KeyframeConfig(**{k: v for k, v in spacing.items() if v is not None}))
    labels = LabelMap.resolve(label_map)
    config = GraphConfig()
    folder = output if output is not None else log.parent / f"{log.stem}.sgpr" / "graphs"
    inputs = [pose_file, gt_file, label_map if label_map and Path(label_map).is_file() else None]
    check_output(folder, "graphs", [log, *inputs], "-o/--output")  # before opening the log

    opened = open_log(log, opts)
    keep = KeyframeFilter(keyframer)
    result = write_keyframe_graphs(
        posed_scans(opened, keep),
        folder,
        lambda ps: True,  # keyframes already
        lambda xyz, lab: build_graph(xyz, lab, config, labels),
        fmt=graph_format,  # type: ignore[arg-type]
        source=log,
        inputs=inputs,
    )
    if not quiet:
        line = f"{result.keyframes} graphs from {keep.asked} scans in {result.folder} ({result.index.name})"
        typer.echo(line, err=True)
