"""The reader's CLI flags, shared by every command that reads a log (`info`, `detect`, `graphs`).

Use the `Annotated` aliases as parameter types and pass the values to `read_options`:

    from sgpr_logs.reader.options import CloudTopic, LabelTopic, ..., read_options

    @app.command()
    def detect(log: Path, cloud_topic: CloudTopic = None, label_topic: LabelTopic = None, ...):
        opts = read_options(cloud_topic=cloud_topic, label_topic=label_topic, ...)
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sgpr_logs.reader.log import STAMP_SOURCES, ReadOptions

_PANEL = "Input"

CloudTopic = Annotated[
    Optional[str],  # noqa: UP045 (typer reads the annotation at runtime)
    typer.Option(
        "--cloud-topic",
        help="PointCloud2 topic of the LiDAR (default: the only one).",
        rich_help_panel=_PANEL,
    ),
]
LabelTopic = Annotated[
    Optional[str],  # noqa: UP045
    typer.Option(
        "--label-topic",
        help="Second PointCloud2 topic with per-point labels (same stamps and point counts).",
        rich_help_panel=_PANEL,
    ),
]
LabelField = Annotated[
    str,
    typer.Option("--label-field", help="Name of the integer label field.", rich_help_panel=_PANEL),
]
PoseTopic = Annotated[
    Optional[str],  # noqa: UP045
    typer.Option(
        "--pose-topic",
        help="Odometry / PoseStamped / PoseWithCovarianceStamped topic, or /tf (default: found).",
        rich_help_panel=_PANEL,
    ),
]
GtTopic = Annotated[
    Optional[str],  # noqa: UP045
    typer.Option(
        "--gt-topic",
        help="Ground-truth pose topic (default: a topic named like ground truth).",
        rich_help_panel=_PANEL,
    ),
]
PoseFile = Annotated[
    Optional[Path],  # noqa: UP045
    typer.Option(
        "--pose-file",
        help="TUM or KITTI pose file (of the LiDAR, or of --pose-frame), instead of a pose topic.",
        rich_help_panel=_PANEL,
    ),
]
GtFile = Annotated[
    Optional[Path],  # noqa: UP045
    typer.Option(
        "--gt-file",
        help="TUM or KITTI ground-truth pose file (of the LiDAR, or of --gt-frame).",
        rich_help_panel=_PANEL,
    ),
]
PoseFrame = Annotated[
    Optional[str],  # noqa: UP045
    typer.Option(
        "--pose-frame",
        help="TF frame of the --pose-file poses, e.g. base_link (default: the cloud frame, the LiDAR's).",
        rich_help_panel=_PANEL,
    ),
]
GtFrame = Annotated[
    Optional[str],  # noqa: UP045
    typer.Option(
        "--gt-frame",
        help="TF frame of the --gt-file poses, e.g. base_link (default: the cloud frame, the LiDAR's).",
        rich_help_panel=_PANEL,
    ),
]
StampSource = Annotated[
    str,
    typer.Option(
        "--stamp-source",
        help="Which time stamps scans and poses: 'header' (message header stamps) or 'log' (receive time).",
        rich_help_panel=_PANEL,
    ),
]


def read_options(
    cloud_topic: str | None = None,
    label_topic: str | None = None,
    label_field: str = "label",
    pose_topic: str | None = None,
    gt_topic: str | None = None,
    pose_file: Path | None = None,
    gt_file: Path | None = None,
    stamp_source: str = "header",
    gt_frame: str | None = None,
    pose_frame: str | None = None,
) -> ReadOptions:
    """ReadOptions from the CLI values (a bad --stamp-source is a typer.BadParameter)."""
    if stamp_source not in STAMP_SOURCES:
        raise typer.BadParameter(f"must be one of {', '.join(STAMP_SOURCES)}", param_hint="--stamp-source")
    return ReadOptions(
        cloud_topic=cloud_topic,
        label_topic=label_topic,
        label_field=label_field,
        pose_topic=pose_topic,
        gt_topic=gt_topic,
        pose_file=pose_file,
        gt_file=gt_file,
        stamp_source=stamp_source,
        gt_frame=gt_frame,
        pose_frame=pose_frame,
    )
