"""Command-line interface: thin commands that build pipeline objects; the only place that prints
and chooses exit codes.

This module is the console script's entry point (`sgpr_logs.cli:main`) and stays light: the
commands (typer, rich, and through them torch and the readers) are imported inside `main`, so that
Ctrl-C or SIGTERM while they load ends with one line, not a traceback. The Typer app (every
command registered) is `sgpr_logs.cli.app.app`.
"""

from __future__ import annotations

import sys

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM


def _print_any_file_name() -> None:
    """A file name that is not UTF-8 reaches Python as lone surrogates, which a strict stream
    refuses to print (a traceback after the whole run): print them as the name's own bytes."""
    for stream in (sys.stdout, sys.stderr):
        if getattr(stream, "errors", None) == "strict" and hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="surrogateescape")


def main(argv: list[str] | None = None) -> None:
    """Entry point: user mistakes become one line on stderr and a non-zero exit, never a traceback;
    so do Ctrl-C (exit 130) and SIGTERM (exit 143), also while the commands are being imported."""
    try:
        from sgpr_logs.cli.signals import SIGINT, interrupt_signals
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    with interrupt_signals() as caught:
        try:
            _run(argv)
        except KeyboardInterrupt:
            caught.signal = caught.signal or SIGINT  # also one raised without our handler
        except SystemExit:
            if caught.signal is None:
                raise
            # typer turns KeyboardInterrupt into exit 130 (older releases: "Aborted!", exit 1)
        if caught.signal is not None:
            print(caught.message, file=sys.stderr)
            sys.exit(EXIT_TERMINATED if caught.terminated else EXIT_INTERRUPTED)


def _run(argv: list[str] | None) -> None:
    import logging

    _print_any_file_name()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from sgpr_logs.cli.app import app
    from sgpr_logs.errors import SgprError

    try:
        app(args=argv, prog_name="sgpr-logs")
    except SgprError as exc:
        print(f"error: {exc.one_line()}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)


if __name__ == "__main__":
    main()
