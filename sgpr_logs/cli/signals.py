"""SIGINT and SIGTERM as one interruption: both raise KeyboardInterrupt in the main thread, so the
code that cleans up after Ctrl-C (partial files removed, workers stopped) also runs when a job
scheduler, `timeout` or `kill` ends the process; the entry point then prints one line."""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from dataclasses import dataclass

SIGINT = signal.SIGINT


@dataclass
class Caught:
    """The first interrupting signal seen, if any."""

    signal: int | None = None

    @property
    def terminated(self) -> bool:
        return self.signal == signal.SIGTERM

    @property
    def message(self) -> str:
        return "terminated" if self.terminated else "interrupted"


@contextlib.contextmanager
def interrupt_signals() -> Iterator[Caught]:
    """Install the handlers for the duration (restoring the previous ones after, as a test that
    calls `main` in its own process needs). Processes forked meanwhile (graph and geometry workers)
    inherit the handlers but are not this process: there the default action is taken, as before."""
    caught = Caught()
    owner = os.getpid()

    def handler(signum: int, frame: object) -> None:
        if os.getpid() != owner:  # a forked worker: die of the signal as it would have
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        if caught.signal is None:
            caught.signal = signum
        raise KeyboardInterrupt

    previous: dict[signal.Signals, object] = {}
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, handler)
    except ValueError:  # not the main thread: leave the signals alone
        pass
    try:
        yield caught
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)  # type: ignore[arg-type]
