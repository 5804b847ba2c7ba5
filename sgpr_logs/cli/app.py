"""The Typer application object shared by the command modules."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="sgpr-logs",
    help="Find loop closures in MCAP and ROS bag LiDAR logs with SG-PR semantic graphs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log detail (-vv debug)."),
) -> None:
    """Find loop closures in MCAP and ROS bag LiDAR logs with SG-PR semantic graphs."""
    import logging

    level = {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)
    logging.getLogger().setLevel(level)
