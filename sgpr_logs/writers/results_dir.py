"""A results folder as one unit: checked before the run, written whole under a temporary sibling
name, then swapped in, with a manifest that marks it ours and complete.

    stage = stage_results(out, kind="detect", inputs=[log, gt_file], option="-o/--output")
    ...long work, writing under stage.path...
    stage.commit()              # or stage.abort(); `with stage:` aborts on any exception

Before any work `stage_results` refuses (OutputError, one line) an output that is an input or
would replace one (a folder holding the log, its bag files, the ground truth, weights, config), an
existing file, and an existing non-empty folder that is not ours: ours has a manifest naming
every file in it with its size (`manifest.json`; in a graphs folder `.sgpr-logs-manifest`, so
that loaders taking every `*.json` there see graphs only), or is a folder of an older sgpr-logs
(a `run.json` of ours and only names we write; graph files and `index.csv`). It then creates
`.<name>.tmp-<8 hex>` beside the target with a marker `.sgpr-logs-partial` (pid and host), so an
unwritable place fails at once, not after the run.

`commit` writes the manifest, removes the marker, moves nested units of another kind the old
folder holds (a `graphs/` folder written by `sgpr-logs graphs` into `<log>.sgpr/graphs/`) into
the new one, and swaps: on Linux one `renameat2(RENAME_EXCHANGE)`, elsewhere two renames (old
away to `.<name>.old-<8 hex>`, new in). What a crash leaves at each point:
  - before the swap: the previous results untouched, plus a temporary sibling;
  - between the two renames (fallback only): no folder under the name, the previous results
    under `.old-`; an exception there renames them back at once, and after a kill the next run
    does before it starts;
  - after the swap: the new results, plus the old ones under a temporary sibling name;
  - while carrying nested units over (before the swap): the old folder without them, the new
    with them, both as above: a `graphs/` folder can be lost there and rewritten from the log.
Every run removes such siblings left by dead runs: only names of that pattern holding our marker
or our manifest, and not those of a live process on this machine. One writer per folder at a time.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import logging
import os
import re
import secrets
import shutil
import socket
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from sgpr_logs.errors import SgprError
from sgpr_logs.writers.atomic_files import STAGING_MARKER, fsync_dir, pid_alive, write_text_atomic

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
# A graphs folder's is hidden and not `.json`: loaders that take every `*.json` there see graphs only.
MANIFEST_NAMES = {"detect": MANIFEST_NAME, "graphs": ".sgpr-logs-manifest"}
_MANIFEST_OWN_KEYS = ("format", "version", "kind", "complete", "files")  # written by every commit
_BOOKKEEPING = (*MANIFEST_NAMES.values(), STAGING_MARKER)
FORMAT_NAME = "sgpr-logs-results"
FORMAT_VERSION = 1
KINDS = ("detect", "graphs")

# What an sgpr-logs before manifests wrote (recognised so its folders can be replaced).
_LEGACY_DETECT = re.compile(
    r"(config\.yaml|loop_candidates\.csv|keyframes\.csv|keyframes(_gt)?\.tum|embeddings\.npy|posegraph\.g2o"
    r"|loops\.mcap|run\.json|[^/]+\.with_loops\.mcap"
    r"|evaluation/(summary\.json|pr_curve\.csv|pr_curve\.png|trajectory_loops\.png))"
)
_LEGACY_GRAPHS = re.compile(r"(\d{6}_\d+\.json|index\.csv)")
# Temporaries of `atomic_files` (`.<name>.<pid>.<8 hex>.tmp`) and of its mkstemp predecessor.
_ATOMIC_LEFTOVER = re.compile(r"(.*/)?\.[^/]+\.(\d+\.[0-9a-f]{8}|[a-z0-9_]{8})\.tmp")


class OutputError(SgprError):
    """The output path would replace an input or a file not ours, or cannot be written."""


def _sibling_pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(name)}\.(tmp|old)-[0-9a-f]{{8}}")


_ANY_SIBLING = re.compile(r"\..+\.(tmp|old)-[0-9a-f]{8}")


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The folder's manifest if it is one of ours, else None."""
    for kind, name in MANIFEST_NAMES.items():
        try:
            doc = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and doc.get("kind") == kind:
            break
    else:
        return None
    if (
        not isinstance(doc, dict)
        or doc.get("format") != FORMAT_NAME
        or not isinstance(doc.get("files"), dict)
    ):
        return None
    return doc


def _files_under(folder: Path) -> list[str]:
    out: list[str] = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        rel = Path(root).relative_to(folder)
        out.extend((rel / f).as_posix() for f in sorted(files))
    return out


def _is_legacy_run(folder: Path) -> bool:
    try:
        doc = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "sgpr-logs" in (doc.get("versions") or {})


def unit_kind(folder: Path) -> str | None:
    """'detect' or 'graphs' for a folder that is one of our units (manifest or older layout)."""
    manifest = read_manifest(folder)
    if manifest is not None:
        return str(manifest.get("kind"))
    files = [f for f in _files_under(folder) if not _ATOMIC_LEFTOVER.fullmatch(f)]
    if files and all(_LEGACY_GRAPHS.fullmatch(f) for f in files):
        return "graphs"
    if _is_legacy_run(folder):
        return "detect"
    return None


def foreign_files(folder: Path, kind: str) -> list[str]:
    """Files under `folder` a `kind` run did not write (empty: the folder may be replaced)."""
    if not folder.is_dir():
        return []
    manifest = read_manifest(folder)
    if manifest is not None and manifest.get("kind") != kind:
        return [
            f"{MANIFEST_NAMES[manifest['kind']]} (a sgpr-logs {manifest['kind']} folder, not {kind} results)"
        ]
    listed = set(manifest["files"]) if manifest is not None else set()
    legacy = manifest is None and unit_kind(folder) == kind
    foreign = []
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        keep = []
        for d in sorted(dirs):
            sub = Path(root) / d
            if sub.is_symlink():
                foreign.append((rel / d).as_posix())
                continue
            nested = rel == Path(".") and unit_kind(sub) not in (None, kind)
            ours_tmp = _ANY_SIBLING.fullmatch(d) is not None and (
                (sub / STAGING_MARKER).exists() or unit_kind(sub) is not None
            )
            if not (nested or ours_tmp):
                keep.append(d)
        dirs[:] = keep
        for name in sorted(files):
            f = (rel / name).as_posix()
            if f in listed or f in _BOOKKEEPING or _ATOMIC_LEFTOVER.fullmatch(f):
                continue
            if legacy and (_LEGACY_DETECT if kind == "detect" else _LEGACY_GRAPHS).fullmatch(f):
                continue
            foreign.append(f)
    return foreign


def _resolved(p: str | Path) -> Path:
    return Path(os.path.abspath(Path(p).expanduser())).resolve()


def check_output(
    target: str | Path, kind: str, inputs: Iterable[str | Path | None], option: str = "-o/--output"
) -> Path:
    """The resolved folder `target` if a `kind` run may (re)place it; OutputError naming `option` if not."""
    if str(target).strip() == "":
        raise OutputError("the output folder is an empty path", option=f"{option} DIR")
    shown = Path(target)
    final = _resolved(target)
    fix = f"another {option}"
    for p in inputs:
        if p is None or str(p) == "":
            continue
        src = _resolved(p)
        if src == final or final in src.parents:
            if src == final:
                raise OutputError(f"the output folder is the input {p}", path=shown, option=fix)
            raise OutputError(
                f"the output folder holds the input {p}; it would be replaced",
                path=shown,
                option=f"{fix}, or move {src.name} out of the folder first",
            )
        if src.is_dir() and src in final.parents:  # a ROS 2 bag folder: writing inside changes it
            raise OutputError(f"the output folder lies inside the input {p}", path=shown, option=fix)
    if final.exists() and not final.is_dir():
        raise OutputError("exists and is not a folder; results are a folder", path=shown, option=fix)
    if os.path.ismount(final):  # the swap renames the folder, which a mount point cannot be
        raise OutputError(
            "is a mount point; results are swapped in by renaming their folder, which a mount point "
            "cannot be",
            path=shown,
            option=f"a folder inside it, e.g. -o {shown / 'results'}",
        )
    for parent in final.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot create the folder: {parent} is a file", path=shown, option=fix)
            break
    other = read_manifest(final) if final.is_dir() else None
    if other is not None and other.get("kind") != kind:
        raise OutputError(
            f"is a sgpr-logs {other['kind']} folder, not {kind} results; refusing to replace it",
            path=shown,
            option=fix,
        )
    foreign = foreign_files(final, kind)
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        raise OutputError(
            f"not a sgpr-logs results folder: it holds {foreign[0]}{more}, not from a complete "
            "sgpr-logs run; refusing to replace it",
            path=shown,
            option=f"{fix}, or move those files away",
        )
    return final


def _marker_is_stale(folder: Path) -> bool:
    try:
        doc = json.loads((folder / STAGING_MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return True  # the marker is written first; unreadable means the run died creating it
    if doc.get("host") != socket.gethostname():
        return False  # another machine's run on a shared disk: cannot tell, leave it
    return not pid_alive(int(doc.get("pid", 0)))


def remove_stale_siblings(final: Path) -> None:
    """Restore or remove what killed runs left beside `final` (see the module docstring)."""
    pattern = _sibling_pattern(final.name)
    try:
        names = sorted(e.name for e in os.scandir(final.parent) if pattern.fullmatch(e.name) and e.is_dir())
    except OSError:
        return
    for name in names:
        path = final.parent / name
        if (path / STAGING_MARKER).exists():
            if not _marker_is_stale(path):
                continue  # a live run's
        elif unit_kind(path) is None:
            with contextlib.suppress(OSError):
                path.rmdir()  # died between mkdir and marker: empty; anything else is not ours
            continue
        elif ".old-" in name and not final.exists():  # died between the two renames
            os.rename(path, final)
            log.warning("%s: restored the previous results, left aside by an interrupted run", final)
            continue
        shutil.rmtree(path, ignore_errors=True)
        log.info("removed %s, left by an interrupted run", path)


def _exchange_function() -> Callable[[Path, Path], bool] | None:
    """`renameat2(RENAME_EXCHANGE)` where the C library has it (Linux), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2

    def exchange(a: Path, b: Path) -> bool:
        return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0

    return exchange


_exchange = _exchange_function()
try:
    _syncfs: Callable[[int], int] | None = ctypes.CDLL(ctypes.util.find_library("c") or None).syncfs
except (OSError, AttributeError):
    _syncfs = None


def _make_durable(folder: Path) -> None:
    """One `syncfs` for the whole folder (Linux), else an fsync per file and folder."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        if _syncfs is not None and _syncfs(fd) == 0:
            return
    finally:
        os.close(fd)
    for root, _, files in os.walk(folder):
        for name in files:
            with open(os.path.join(root, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(Path(root))


def _new_sibling(final: Path, what: str) -> Path:
    return final.with_name(f".{final.name}.{what}-{secrets.token_hex(4)}")


class StagedFolder:
    """A results folder being written under a temporary name (see the module docstring)."""

    def __init__(self, final: Path, shown: Path, kind: str, option: str) -> None:
        self.final, self.shown, self.kind, self.option = final, shown, kind, option
        self.path = _new_sibling(final, "tmp")
        self.done = False
        self.carried: dict[str, Any] = {}  # the old manifest's entries of other commands
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_siblings(final)
            os.mkdir(self.path, 0o777)  # the umask applies
            marker = {"pid": os.getpid(), "host": socket.gethostname(), "kind": kind}
            (self.path / STAGING_MARKER).write_text(json.dumps(marker) + "\n", encoding="utf-8")
        except OSError as exc:
            self.abort()
            raise OutputError(
                f"cannot write results here: {exc.strerror or exc}", path=shown, option=f"another {option}"
            ) from exc

    def __enter__(self) -> StagedFolder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.done:
            self.abort()

    def keep_from_final(self, keep: Callable[[str], bool]) -> None:
        """Hard-link (or copy) the files of the current folder that `keep` names into the new one,
        and carry its manifest's entries of other commands (`evaluated`, `optimized`, ...) over:
        a command that adds to a folder keeps what the others recorded there."""
        if not self.final.is_dir():
            return
        old = read_manifest(self.final) or {}
        self.carried = {k: v for k, v in old.items() if k not in _MANIFEST_OWN_KEYS}
        nested = {
            p.name for p in self.final.iterdir() if p.is_dir() and unit_kind(p) not in (None, self.kind)
        }
        for f in _files_under(self.final):
            if f.split("/", 1)[0] in nested:
                continue  # carried over whole at commit
            if f in _BOOKKEEPING or _ATOMIC_LEFTOVER.fullmatch(f) or not keep(f):
                continue
            src, dst = self.final / f, self.path / f
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)  # files are only ever replaced, never edited: sharing is safe
            except OSError:
                shutil.copy2(src, dst)

    def abort(self) -> None:
        """Remove the temporary folder; the previous results stay as they were."""
        self.done = True
        shutil.rmtree(self.path, ignore_errors=True)

    def commit(self, extra: dict[str, Any] | None = None) -> Path:
        """Write the manifest and swap the new folder in; returns the final path."""
        try:
            self._commit(extra or {})
        except BaseException:
            self.abort()
            raise
        self.done = True
        return self.final

    def _commit(self, extra: dict[str, Any]) -> None:
        files = [f for f in _files_under(self.path) if f not in _BOOKKEEPING]
        manifest = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "kind": self.kind,
            "complete": True,
            **self.carried,
            **extra,
            "files": {f: (self.path / f).stat().st_size for f in files},
        }
        write_json(self.path / MANIFEST_NAMES[self.kind], manifest)
        _make_durable(self.path)  # every file's data on disk before the folder takes the name
        (self.path / STAGING_MARKER).unlink()
        if not self.final.exists():
            os.rename(self.path, self.final)  # onto nothing (or an empty folder made meanwhile)
            fsync_dir(self.final.parent)
            return
        foreign = foreign_files(self.final, self.kind)
        if foreign:  # changed during the run
            raise OutputError(
                f"{foreign[0]} appeared in the folder during the run; not replacing it",
                path=self.shown,
                option=f"another {self.option}",
            )
        for sub in sorted(p for p in self.final.iterdir() if p.is_dir()):
            if unit_kind(sub) not in (None, self.kind) and not (self.path / sub.name).exists():
                os.rename(sub, self.path / sub.name)  # e.g. graphs/ of `sgpr-logs graphs`
        if _exchange is not None and _exchange(self.path, self.final):
            old = self.path  # the temporary name now holds the previous results
        else:
            old = _new_sibling(self.final, "old")
            os.rename(self.final, old)
            try:
                os.rename(self.path, self.final)
            except BaseException:
                os.rename(old, self.final)  # put the previous results back before giving up
                raise
        fsync_dir(self.final.parent)
        shutil.rmtree(old, ignore_errors=True)


def stage_results(
    target: str | Path, kind: str, inputs: Iterable[str | Path | None] = (), option: str = "-o/--output"
) -> StagedFolder:
    """Check `target` (see `check_output`) and start writing its replacement."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}")
    final = check_output(target, kind, inputs, option)
    return StagedFolder(final, Path(target), kind, option)


def _own_config(p: Path) -> bool:
    """A results folder's own config.yaml, passed back with --config: read before the run starts,
    and what it held is in the new folder's config.yaml (the effective configuration), so the
    rerun that replaces it loses nothing (the README's way of repeating a run)."""
    return p.name == "config.yaml" and unit_kind(_resolved(p).parent) == "detect"


def detect_inputs(log_path: Path, cfg: Any, config: Any = None) -> list[str | Path | None]:
    """Every file a detect run reads: the log, its config file, weights, label map, pose files."""
    files: list[str | Path | None] = [
        log_path,
        cfg.model.weights,
        cfg.read.gt_file,
        cfg.read.pose_file,
    ]
    if isinstance(config, (str, Path)) and not _own_config(Path(config)):
        files.append(config)
    if cfg.graph.label_map and Path(cfg.graph.label_map).is_file():
        files.append(cfg.graph.label_map)
    return files


def write_json(path: Path, doc: Any) -> Path:
    """A JSON file as every results file is written: sorted keys, indented, atomic."""
    return write_text_atomic(path, json.dumps(doc, indent=2, sort_keys=True) + "\n")
