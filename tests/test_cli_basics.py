from __future__ import annotations

import subprocess
import sys


def test_version_command_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sgpr_logs", "version"], capture_output=True, text=True, check=True
    )
    from sgpr_logs import __version__

    assert out.stdout.strip() == __version__


def test_unknown_command_exits_non_zero() -> None:
    out = subprocess.run([sys.executable, "-m", "sgpr_logs", "no-such-command"], capture_output=True)
    assert out.returncode != 0
