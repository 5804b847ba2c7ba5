"""The Typer application object, its root options (--version, -v, shell completion) and the
registration of every command module.

Streams: stdout carries a command's data only (`info`'s report, `score`'s scores, the `--json`
summaries of `detect` and `evaluate`), so it can be piped; progress bars, summary tables and
status lines go to stderr.
"""

from __future__ import annotations

from typing import Annotated

import typer

app = typer.Typer(
    name="sgpr-logs",
    help="Find loop closures in MCAP and ROS bag LiDAR logs with SG-PR semantic graphs.",
    no_args_is_help=True,
    # --install-completion / --show-completion for bash, zsh, fish and PowerShell; completion
    # runs the entry point with _SGPR_LOGS_COMPLETE set and answers before any command is loaded.
    add_completion=True,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from sgpr_logs import __version__

        typer.echo(f"sgpr-logs {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log detail (-vv debug)."),
    version: Annotated[
        bool,
        typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit."),
    ] = False,
) -> None:
    """Find loop closures in MCAP and ROS bag LiDAR logs with SG-PR semantic graphs."""
    import logging

    level = {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)
    logging.getLogger().setLevel(level)


def _register_commands() -> None:
    """Each module adds its commands to `app` on import (they import `app` from here, so this
    runs after `app` exists)."""
    from sgpr_logs.cli import (  # noqa: F401
        detect_commands,
        graph_commands,
        info_command,
        model_commands,
        optimize_command,
        simulate_command,
    )


_register_commands()
