"""Atomic output files: write to a temporary name beside the target, fsync, then rename.

An interrupted run (crash, Ctrl-C, a writer raising midway) leaves either the previous complete
file or nothing under the final name, never a half-written file that looks whole. The temporary
name `.<name>.<pid>.<random>.tmp` carries the writer's process id, so a later write of the same
target removes what a killed process (SIGKILL, power loss) left behind, and nothing of a live one.
Files are created like `open()` creates them: mode 0666 less the umask (not mkstemp's 0600).

One helper for every writer (CSV, g2o, MCAP, JSON graphs, evaluation plots); a results folder as
a whole is made one unit by `writers.results_dir` on top of this.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

log = logging.getLogger(__name__)

_TMP_TAIL = re.compile(r"\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")
# In a folder being staged by `results_dir` (fresh, ours alone) there is nothing stale to look for.
STAGING_MARKER = ".sgpr-logs-partial"


def fsync_dir(directory: Path) -> None:
    """Make a rename in `directory` durable (where the filesystem lets a folder be opened)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def pid_alive(pid: int) -> bool:
    """Whether a process of that id runs on this machine (ours counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists, owned by someone else (or cannot tell): leave its files alone
    return True


def remove_stale_temporaries(target: Path) -> list[Path]:
    """Remove `.<target name>.<pid>.<random>.tmp` files beside `target` whose process is gone."""
    removed = []
    prefix = f".{target.name}."
    with contextlib.suppress(OSError):
        for entry in os.scandir(target.parent):
            if not entry.name.startswith(prefix):
                continue
            m = _TMP_TAIL.fullmatch(entry.name[len(prefix) - 1 :])
            if m is None or pid_alive(int(m["pid"])) or not entry.is_file(follow_symlinks=False):
                continue
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
                log.info("removed %s, left by a killed run", entry.path)
    return removed


def _in_staged_folder(folder: Path) -> bool:
    return any((d / STAGING_MARKER).exists() for d in (folder, *list(folder.parents)[:2]))


def _create_temporary(target: Path) -> Path:
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"no free temporary name beside {target}")


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """A temporary path to write (by any library); renamed onto `target` on success, removed on error."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staged = _in_staged_folder(target.parent)  # then made durable once, at the folder's commit
    if not staged:
        remove_stale_temporaries(target)
    tmp = _create_temporary(target)
    try:
        yield tmp
        if not staged:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, target)
        if not staged:
            fsync_dir(target.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_write(target: str | Path, mode: str = "w", **open_kwargs: Any) -> Iterator[IO[Any]]:
    """`open(target, mode)` that only appears under its name once closed without error."""
    if mode not in ("w", "wb"):
        raise ValueError("atomic_write supports modes 'w' and 'wb'")
    if mode == "w":
        open_kwargs.setdefault("encoding", "utf-8")
        open_kwargs.setdefault("newline", "")
    with atomic_path(target) as tmp, open(tmp, mode, **open_kwargs) as f:
        yield f
        f.flush()


def write_text_atomic(target: str | Path, text: str) -> Path:
    """Write `text` (UTF-8, '\\n' line ends as given) to `target` atomically."""
    with atomic_write(target, "w", newline="\n") as f:
        f.write(text)
    return Path(target)
