"""`sgpr-logs version` and `sgpr-logs info LOG`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.cli.config_options import (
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
    command_config,
)


@app.command()
def version() -> None:
    """Print the sgpr-logs version."""
    from sgpr_logs import __version__

    print(__version__)


@app.command()
def info(
    ctx: typer.Context,
    log: Annotated[Path, typer.Argument(help="A .mcap file, a ROS 1 .bag or a ROS 2 bag folder.")],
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
    """Show a log's container, duration, topics (type, count, rate), chosen roles and cloud fields."""
    from sgpr_logs.reader import open_log

    opts = command_config(ctx).read
    with open_log(log, opts, strict=False) as opened:
        print(opened.info().to_text())
