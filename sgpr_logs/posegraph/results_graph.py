"""A detect results folder read back as a pose graph: keyframe poses, odometry and loop edges.

Which file gives what, and why:
- poses and edges from `posegraph.g2o`: it is what pose-graph tools read, so optimising it is
  optimising what users get; its vertices carry 9 decimals (keyframes.csv 6) and its edges the
  information matrices (today one constant per kind, later ones from registration: whatever the
  file holds is used, nothing assumed). The first N-1 edges are the odometry i -> i+1 (that is
  how `writers.g2o` writes them), the rest the accepted loops in loop_candidates.csv order.
- stamps from `keyframes.csv` (exact integer ns), checked against the vertices' positions;
- loop scores from the accepted rows of `loop_candidates.csv`, checked edge for edge;
- ground truth, where detect had one, from `keyframes_gt.tum` (the file evo reads too).
Every fault is a one-line `ResultsError` naming the file; the fix is a fresh `sgpr-logs detect`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.errors import ResultsError, SgprError

REDO = "`sgpr-logs detect` to rewrite the folder"
POSITION_TOLERANCE_M = 1e-5  # keyframes.csv's 6 decimals against the g2o's 9


@dataclass(frozen=True)
class Edge:
    """An EDGE_SE3:QUAT: the pose of j in i's frame and its information, in g2o's block order
    (translation, then rotation)."""

    i: int
    j: int
    T_ij: np.ndarray  # (4, 4)
    information: np.ndarray  # (6, 6)


@dataclass(frozen=True)
class ResultsGraph:
    folder: Path
    stamps_ns: np.ndarray  # (N,) int64
    poses: np.ndarray  # (N, 4, 4): the odometry keyframe poses detect used
    odometry: list[Edge]
    loops: list[Edge]
    loop_scores: np.ndarray  # (L,) SG-PR score of each loop
    gt_poses: np.ndarray | None  # (N, 4, 4) or None without ground truth
    frame_id: str


def _manifest_sizes(d: Path) -> dict[str, int]:
    from sgpr_logs.writers.results_dir import read_manifest, unit_kind

    if not d.is_dir():
        raise ResultsError(
            "not found or not a folder", path=d, option="RESULTS_DIR written by `sgpr-logs detect`"
        )
    if unit_kind(d) != "detect":
        raise ResultsError(
            "not a results folder of `sgpr-logs detect` (no manifest.json of one)",
            path=d,
            option="RESULTS_DIR written by `sgpr-logs detect`",
        )
    manifest = read_manifest(d)
    return {} if manifest is None else {str(k): int(v) for k, v in manifest["files"].items()}


def _checked(d: Path, name: str, sizes: dict[str, int], required: bool = True) -> Path | None:
    p = d / name
    if not p.is_file():
        if required:
            raise ResultsError("missing from the results folder", path=p, option=REDO)
        return None
    if name in sizes and p.stat().st_size != sizes[name]:
        raise ResultsError(
            f"changed since detect wrote it ({p.stat().st_size} bytes, manifest.json says {sizes[name]})",
            path=p,
            option=REDO,
        )
    return p


def _keyframe_stamps(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        df = pd.read_csv(path)
        stamps = df["stamp_ns"].to_numpy(np.int64)
        xyz = df[["x", "y", "z"]].to_numpy(np.float64)
    except (ValueError, KeyError, pd.errors.ParserError) as exc:
        raise ResultsError(f"damaged ({type(exc).__name__}: {exc})", path=path, option=REDO) from exc
    return stamps, xyz


def _edges(path: Path, n: int):
    from sgpr_logs.writers.g2o import read_g2o

    try:
        graph = read_g2o(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        text = str(exc).removeprefix(f"{path}:")
        raise ResultsError(f"damaged ({text})", path=path, option=REDO) from exc
    if sorted(graph.vertices) != list(range(n)):
        raise ResultsError(
            f"{len(graph.vertices)} vertices, not the {n} keyframes of keyframes.csv", path=path, option=REDO
        )
    poses = np.stack([graph.vertices[k] for k in range(n)]) if n else np.zeros((0, 4, 4))
    edges = [Edge(i, j, T, info) for i, j, T, info in graph.edges]
    for k, e in enumerate(edges):
        if not (0 <= e.i < n and 0 <= e.j < n) or e.i == e.j:
            raise ResultsError(f"edge {k} joins vertices {e.i} and {e.j}", path=path, option=REDO)
        if not (np.isfinite(e.T_ij).all() and np.isfinite(e.information).all()):
            raise ResultsError(f"edge {e.i} -> {e.j} holds a non-finite number", path=path, option=REDO)
        if np.linalg.eigvalsh(e.information).min() <= 0:
            raise ResultsError(
                f"edge {e.i} -> {e.j}: its information matrix is not positive definite",
                path=path,
                option=REDO,
            )
    odometry = edges[: max(n - 1, 0)]
    if any((e.i, e.j) != (k, k + 1) for k, e in enumerate(odometry)) or len(odometry) < n - 1:
        raise ResultsError(
            "the first edges are not the odometry i -> i+1 of every keyframe", path=path, option=REDO
        )
    return poses, odometry, edges[len(odometry) :]


def _loop_scores(path: Path, loops: list[Edge]) -> np.ndarray:
    from sgpr_logs.writers.csv_tables import read_candidates

    try:
        df = read_candidates(path)
        acc = df[df["accepted"]]
        pairs = list(zip(acc["query_index"].astype(int), acc["match_index"].astype(int), strict=True))
        scores = acc["score"].to_numpy(np.float64)
    except (ValueError, KeyError, pd.errors.ParserError) as exc:
        raise ResultsError(f"damaged ({type(exc).__name__}: {exc})", path=path, option=REDO) from exc
    if pairs != [(e.i, e.j) for e in loops]:
        raise ResultsError(
            f"its {len(pairs)} accepted loops are not the {len(loops)} loop edges of posegraph.g2o",
            path=path,
            option=REDO,
        )
    return scores


def _ground_truth(path: Path | None, stamps: np.ndarray) -> np.ndarray | None:
    if path is None:
        return None
    from sgpr_logs.reader.pose_files import read_pose_file
    from sgpr_logs.transforms import poses_from

    try:
        table = read_pose_file(path, option="--gt-file")
    except SgprError as exc:
        raise ResultsError(f"damaged ({exc.message})", path=path, option=REDO) from exc
    if table.stamps_ns is None or not np.array_equal(table.stamps_ns, stamps):
        raise ResultsError("its stamps are not the keyframes' of keyframes.csv", path=path, option=REDO)
    return poses_from(table.translations, table.quaternions)


def _frame_id(d: Path) -> str:
    """The fixed frame detect wrote loops.mcap in (its metadata record), else `odom`."""
    from mcap.reader import make_reader

    from sgpr_logs.writers.mcap_channels import METADATA_NAME

    with contextlib.suppress(Exception), open(d / "loops.mcap", "rb") as f:  # optional: a default
        for record in make_reader(f).iter_metadata():
            if record.name == METADATA_NAME and record.metadata.get("frame_id"):
                return str(record.metadata["frame_id"])
    return "odom"


def read_results_graph(results_dir: str | Path) -> ResultsGraph:
    """The pose graph of a detect results folder (see the module docstring for which file gives what)."""
    d = Path(results_dir)
    sizes = _manifest_sizes(d)
    kf = _checked(d, "keyframes.csv", sizes)
    g2o = _checked(d, "posegraph.g2o", sizes)
    cands = _checked(d, "loop_candidates.csv", sizes)
    gt = _checked(d, "keyframes_gt.tum", sizes, required=False)
    assert kf is not None and g2o is not None and cands is not None
    stamps, xyz = _keyframe_stamps(kf)
    if len(stamps) < 2:
        raise ResultsError(f"{len(stamps)} keyframes: nothing to optimise", path=kf, option=REDO)
    poses, odometry, loops = _edges(g2o, len(stamps))
    if np.abs(poses[:, :3, 3] - xyz).max() > POSITION_TOLERANCE_M:
        raise ResultsError("its vertices are not the keyframe poses of keyframes.csv", path=g2o, option=REDO)
    scores = _loop_scores(cands, loops)
    return ResultsGraph(d, stamps, poses, odometry, loops, scores, _ground_truth(gt, stamps), _frame_id(d))
