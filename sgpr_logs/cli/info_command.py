"""`sgpr-logs version` and `sgpr-logs info LOG`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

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


@app.command()
def version() -> None:
    """Print the sgpr-logs version."""
    from sgpr_logs import __version__

    print(__version__)


@app.command()
def info(
    log: Annotated[Path, typer.Argument(help="A .mcap file, a ROS 1 .bag or a ROS 2 bag folder.")],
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
    """Show a log's container, duration, topics (type, count, rate), chosen roles and cloud fields."""
    from sgpr_logs.reader import open_log
    from sgpr_logs.reader.options import read_options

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
    with open_log(log, opts, strict=False) as opened:
        print(opened.info().to_text())
