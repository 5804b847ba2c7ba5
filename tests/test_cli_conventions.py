"""What users of command-line tools expect: --version, shell completion, data on stdout and the
rest on stderr, and Ctrl-C / SIGTERM ending with one line and 130 / 143, also during imports."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sgpr_logs import __version__

REPO = Path(__file__).resolve().parents[1]


def _env(**extra: str) -> dict[str, str]:
    env = {**os.environ, **extra}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def _cli(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sgpr_logs", *args],
        capture_output=True,
        text=True,
        env=_env(**env),
        timeout=120,
    )


def test_version_option() -> None:
    done = _cli("--version")
    assert done.returncode == 0 and done.stdout == f"sgpr-logs {__version__}\n" and done.stderr == ""


def test_shell_completion_script_and_answers() -> None:
    script = _cli("--show-completion", "bash")
    assert script.returncode == 0 and "_SGPR_LOGS_COMPLETE=complete_bash" in script.stdout
    commands = _cli(_SGPR_LOGS_COMPLETE="complete_bash", COMP_WORDS="sgpr-logs de", COMP_CWORD="1")
    assert commands.returncode == 0 and commands.stdout.split() == ["detect"]
    options = _cli(_SGPR_LOGS_COMPLETE="complete_bash", COMP_WORDS="sgpr-logs detect --top", COMP_CWORD="2")
    assert options.stdout.split() == ["--top-k"]


def test_status_lines_go_to_stderr(tmp_path: Path) -> None:
    """simulate and graphs print nothing on stdout (their status lines are for the terminal)."""
    log = tmp_path / "x.mcap"
    small = ["--beams", "8", "--columns", "128", "--rate", "2", "--length", "40", "--seed", "1"]
    sim = _cli("simulate", "-o", str(log), *small)
    assert sim.returncode == 0, sim.stderr
    assert sim.stdout == "" and "wrote" in sim.stderr
    graphs = _cli("graphs", str(log), "-o", str(tmp_path / "g"))
    assert graphs.returncode == 0, graphs.stderr
    assert graphs.stdout == "" and "graphs from" in graphs.stderr
    info = _cli("info", str(log))  # info's report is its data: stdout
    assert info.returncode == 0 and "/lidar/points" in info.stdout


# A child that signals readiness on stdout, then blocks in a command (or in an import), so the
# test signals it at a known point.
_BLOCK_IN_COMMAND = """
import sys, time
import sgpr_logs.reader
def slow(*args, **kwargs):
    print("ready", flush=True)
    time.sleep(60)
sgpr_logs.reader.open_log = slow
from sgpr_logs.cli import main
main(["info", "any.mcap"])
"""

_BLOCK_IN_IMPORT = """
import builtins, sys, time
real = builtins.__import__
def slow_import(name, *args, **kwargs):
    if name == "typer":
        builtins.__import__ = real
        print("ready", flush=True)
        time.sleep(60)
    return real(name, *args, **kwargs)
builtins.__import__ = slow_import
from sgpr_logs.cli import main
main(["--help"])
"""


def _signalled(code: str, signum: int) -> subprocess.CompletedProcess:
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env()
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
        time.sleep(0.2)  # inside the sleep
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.parametrize(
    ("signum", "code", "line"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
@pytest.mark.parametrize("where", [_BLOCK_IN_COMMAND, _BLOCK_IN_IMPORT], ids=["command", "import"])
def test_interrupt_and_terminate_end_with_one_line(signum: int, code: int, line: str, where: str) -> None:
    done = _signalled(where, signum)
    assert done.returncode == code, done.stderr
    assert done.stderr == f"{line}\n"  # no traceback


def test_handlers_raise_keyboard_interrupt_and_are_restored() -> None:
    """SIGTERM reaches the code that cleans up after Ctrl-C; a caller's own handlers come back."""
    from sgpr_logs.cli.signals import interrupt_signals

    before = signal.getsignal(signal.SIGTERM)
    with interrupt_signals() as caught, pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler runs at the next bytecode: never reached
    assert caught.terminated and caught.message == "terminated"
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.skipif(not hasattr(os, "fork"), reason="forked workers exist only where fork does")
def test_a_forked_worker_dies_of_sigterm_as_before() -> None:
    """Workers forked while the handlers are installed are not the CLI: no KeyboardInterrupt there
    (a pool's terminate() must not print a traceback per worker)."""
    import multiprocessing

    from sgpr_logs.cli.signals import interrupt_signals

    def suicide() -> None:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)

    with interrupt_signals():
        child = multiprocessing.get_context("fork").Process(target=suicide)
        child.start()
        child.join(30)
    assert child.exitcode == -signal.SIGTERM


def test_json_summary_is_one_line_of_strict_json(capsys) -> None:
    """numpy numbers and paths become JSON numbers and strings, NaN null (jq rejects NaN)."""
    import json

    import numpy as np

    from sgpr_logs.cli.output import print_json

    print_json({"f1": np.float32(0.5), "n": np.int64(3), "nan": float("nan"), "dir": Path("/x"), "l": [1.0]})
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert json.loads(out) == {"f1": 0.5, "n": 3, "nan": None, "dir": "/x", "l": [1.0]}
