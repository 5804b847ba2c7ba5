"""Graph files: the SG-PR authors' JSON format and our own stable JSON form, read and written.

Authors' format (kxhit/SG_PR `data/*.json`): `nodes` (class 0..11 per node), `centers` (x, y, z in
metres, LiDAR frame) and `pose` (12 numbers, the 3x4 row-major pose; theirs is KITTI's cam0 pose,
ours the LiDAR pose in the fixed frame). Their training files name the keys `nodes_1` /
`centers_1`; both spellings are read. Their loaders ignore other keys, so we add ours
(`point_counts`, `stamp_ns`, `ground_height`, `gravity_rotation`) beside them and a round trip
loses nothing.

Our form: `{"format": "sgpr-logs-graph", "version": 1, "classes", "centroids", "point_counts",
"ground_height", "gravity_rotation", "stamp_ns", "pose"}` with `null` for unknown values.

Files are written to a temporary name and renamed, so a crash never leaves a half-written graph.
`write_keyframe_graphs` writes a folder of them, one per keyframe, with an index CSV, as one unit
(`writers.results_dir`: staged beside, swapped in whole, with a manifest).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sgpr_logs.errors import SgprError
from sgpr_logs.label_maps import scan_labels
from sgpr_logs.records import PosedScan
from sgpr_logs.semantic_graph import SemanticGraph
from sgpr_logs.writers.atomic_files import write_text_atomic

FORMAT_NAME = "sgpr-logs-graph"
FORMAT_VERSION = 1
GraphFormat = Literal["authors", "sgpr"]
GRAPH_FORMATS: tuple[str, ...] = ("authors", "sgpr")


class GraphFileError(SgprError):
    """A graph file cannot be read or does not hold a valid graph."""


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def _optional_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def graph_to_authors(graph: SemanticGraph, *, extras: bool = True) -> dict[str, Any]:
    """The authors' JSON document (plus our extra keys unless `extras` is False)."""
    doc: dict[str, Any] = {
        "nodes": graph.classes.tolist(),
        "centers": _floats(graph.centroids.astype(np.float64)),
    }
    if graph.pose is not None:
        doc["pose"] = _floats(graph.pose[:3, :4].reshape(-1))
    if extras:
        doc["point_counts"] = graph.point_counts.tolist()
        doc["stamp_ns"] = graph.stamp_ns
        doc["ground_height"] = _optional_float(graph.ground_height)
        doc["gravity_rotation"] = _floats(graph.gravity_rotation)
    return doc


def graph_to_sgpr(graph: SemanticGraph) -> dict[str, Any]:
    """Our stable JSON document."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "classes": graph.classes.tolist(),
        "centroids": _floats(graph.centroids.astype(np.float64)),
        "point_counts": graph.point_counts.tolist(),
        "ground_height": _optional_float(graph.ground_height),
        "gravity_rotation": _floats(graph.gravity_rotation),
        "stamp_ns": graph.stamp_ns,
        "pose": None if graph.pose is None else _floats(graph.pose),
    }


def _pose_matrix(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size == 12:
        pose = np.eye(4)
        pose[:3, :4] = a.reshape(3, 4)
        return pose
    if a.size == 16:
        return a.reshape(4, 4)
    raise ValueError(f"pose must have 12 (3x4) or 16 (4x4) numbers, got {a.size}")


def graph_from_document(doc: Any) -> SemanticGraph:
    """A graph from a parsed JSON document in either format (ValueError if it is not one)."""
    if not isinstance(doc, dict):
        raise ValueError("a graph file holds a JSON object")
    if doc.get("format") == FORMAT_NAME:
        if int(doc.get("version", 0)) > FORMAT_VERSION:
            raise ValueError(f"graph format version {doc['version']} is newer than this sgpr-logs reads")
        classes, centroids = doc["classes"], doc["centroids"]
    else:
        key = "nodes" if "nodes" in doc else "nodes_1" if "nodes_1" in doc else None
        if key is None or ("centers" + key[5:]) not in doc:
            raise ValueError("no 'nodes' and 'centers' (authors' format) or 'format' (ours) key")
        classes, centroids = doc[key], doc["centers" + key[5:]]
    classes = np.asarray(classes if classes else [], dtype=np.float64)
    if classes.size and not np.all(classes == np.round(classes)):
        raise ValueError("node classes must be integers")
    n = classes.size
    centroids = np.asarray(centroids if centroids else np.zeros((0, 3)), dtype=np.float64)
    if centroids.ndim != 2 or centroids.shape[1] != 3:
        raise ValueError(f"centres must be a list of [x, y, z], got shape {centroids.shape}")
    counts = doc.get("point_counts")
    ground = doc.get("ground_height")
    rotation = doc.get("gravity_rotation")
    stamp = doc.get("stamp_ns")
    return SemanticGraph(
        classes=classes.astype(np.int64),
        centroids=centroids,
        point_counts=np.zeros(n, np.int64) if counts is None else np.asarray(counts, dtype=np.int64),
        ground_height=float("nan") if ground is None else float(ground),
        gravity_rotation=np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64),
        stamp_ns=None if stamp is None else int(stamp),
        pose=_pose_matrix(doc.get("pose")),
    )


def read_graph(path: str | Path) -> SemanticGraph:
    """A graph file in the authors' format or ours (told apart by its keys)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise GraphFileError(f"cannot read graph file: {exc.strerror or exc}", path=path) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise GraphFileError(f"graph file is not JSON: {exc}", path=path) from exc
    try:
        return graph_from_document(doc)
    except (ValueError, TypeError, KeyError) as exc:
        raise GraphFileError(f"not a semantic graph: {exc}", path=path) from exc


def dumps_graph(graph: SemanticGraph, fmt: GraphFormat = "authors") -> str:
    """The file text: same graph, same bytes."""
    if fmt == "authors":
        doc = graph_to_authors(graph)
    elif fmt == "sgpr":
        doc = graph_to_sgpr(graph)
    else:
        raise SgprError(f"unknown graph format {fmt!r}", option=f"one of {', '.join(GRAPH_FORMATS)}")
    return json.dumps(doc, allow_nan=False) + "\n"


def write_graph(path: str | Path, graph: SemanticGraph, fmt: GraphFormat = "authors") -> Path:
    """Write one graph file atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    text = dumps_graph(graph, fmt)
    write_text_atomic(path, text)
    return path


INDEX_NAME = "index.csv"
INDEX_COLUMNS: tuple[str, ...] = ("keyframe", "stamp_ns", "file", "node_count", "scan_index")


def graph_file_name(keyframe: int, stamp_ns: int) -> str:
    """`<keyframe index, 6 digits>_<stamp ns>.json`: sorts by keyframe, names the scan's time."""
    return f"{keyframe:06d}_{stamp_ns}.json"


@dataclass(frozen=True)
class GraphFolder:
    """What `write_keyframe_graphs` wrote."""

    folder: Path
    index: Path
    keyframes: int
    scans: int


def write_keyframe_graphs(
    scans: Iterable[PosedScan],
    folder: str | Path,
    is_keyframe: Callable[[PosedScan], bool],
    graph_of: Callable[[Any, Any], SemanticGraph],
    fmt: GraphFormat = "authors",
    progress: Callable[[int], None] | None = None,
    source: str | Path | None = None,
    inputs: Iterable[str | Path | None] = (),
    option: str = "-o/--output",
) -> GraphFolder:
    """One graph file per keyframe of a posed-scan stream, plus `index.csv`; clouds are dropped.

    `is_keyframe(ps)` decides; keyframes are numbered in stream order. `graph_of(xyz, labels)`
    builds the graph. The index is written last. `source` (the log) names errors. The folder is
    checked and staged before the first scan (`results_dir.stage_results`: it must not hold
    `source` or `inputs`, nor files not ours; OutputError naming `option`) and replaces the previous
    one whole at the end.
    """
    from sgpr_logs.writers.results_dir import stage_results

    with stage_results(folder, "graphs", [source, *inputs], option) as staged:  # "" is refused there
        rows, n_scans = _write_graphs(scans, staged.path, is_keyframe, graph_of, fmt, progress, source)
        staged.commit()
    return GraphFolder(Path(folder), Path(folder) / INDEX_NAME, len(rows), n_scans)


def _write_graphs(scans, folder: Path, is_keyframe, graph_of, fmt, progress, source) -> tuple[list, int]:
    rows: list[tuple] = []
    n_scans = 0
    for ps in scans:
        n_scans += 1
        if not is_keyframe(ps):
            continue
        scan = ps.scan
        labels = scan_labels(scan, source)
        index = len(rows)
        graph = graph_of(scan.xyz, labels).with_meta(stamp_ns=scan.stamp_ns, pose=ps.pose)
        name = graph_file_name(index, scan.stamp_ns)
        write_graph(folder / name, graph, fmt)
        rows.append((index, scan.stamp_ns, name, graph.num_nodes, int(scan.index)))
        if progress is not None:
            progress(len(rows))
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(INDEX_COLUMNS)
    writer.writerows(rows)
    write_text_atomic(folder / INDEX_NAME, text.getvalue())
    return rows, n_scans
