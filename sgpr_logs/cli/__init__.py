"""Command-line interface: thin commands that build pipeline objects; the only place that prints
and chooses exit codes."""

from __future__ import annotations

import logging
import sys

# Each module adds its commands to `app` on import.
from sgpr_logs.cli import detect_commands as _detect_commands  # noqa: F401
from sgpr_logs.cli import graph_commands as _graph_commands  # noqa: F401
from sgpr_logs.cli import info_command as _info_command  # noqa: F401
from sgpr_logs.cli import model_commands as _model_commands  # noqa: F401
from sgpr_logs.cli import simulate_command as _simulate_command  # noqa: F401
from sgpr_logs.cli.app import app

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


def _print_any_file_name() -> None:
    """A file name that is not UTF-8 reaches Python as lone surrogates, which a strict stream
    refuses to print (a traceback after the whole run): print them as the name's own bytes."""
    for stream in (sys.stdout, sys.stderr):
        if getattr(stream, "errors", None) == "strict" and hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="surrogateescape")


def main(argv: list[str] | None = None) -> None:
    """Entry point: user mistakes become one line on stderr and a non-zero exit, never a traceback."""
    from sgpr_logs.errors import SgprError

    _print_any_file_name()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        app(args=argv, prog_name="sgpr-logs")
    except SgprError as exc:
        print(f"error: {exc.one_line()}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
