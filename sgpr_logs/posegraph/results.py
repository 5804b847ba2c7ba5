"""`optimize_results`: a detect results folder's pose graph optimised, its outputs written into
the folder as one unit (staged and swapped by `writers.results_dir`, the manifest rewritten; a
rerun replaces `optimized/`, the rest of the folder is kept as it was, the log is never opened).

`optimized/` holds:
- `trajectory.tum` and `trajectory_kitti.txt`: the optimised keyframe poses of the LiDAR (TUM
  with keyframes.tum's stamps and digits; KITTI: 12 numbers a line, row-major 3x4, one a keyframe);
  the odometry keyframe trajectory is detect's `keyframes.tum`, beside it, so
  `evo_ape tum keyframes_gt.tum optimized/trajectory.tum -a` compares them directly;
- `trajectory.mcap`: `/sgpr/optimized_poses` and `/sgpr/odometry_poses` (`foxglove.PosesInFrame`);
- `loops.csv`: every accepted loop, kept or rejected, with its weight and residuals (see LOOP_COLUMNS);
- `summary.json`: options, counts, the rejected loops and, with ground truth, the ATE before/after.
A folder without accepted loops is optimised too (the result is the odometry, the summary says
so): a detect that optimises too, over many drives, should not fail on one that never revisits a place.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sgpr_logs.posegraph.alignment import ate_rmse
from sgpr_logs.posegraph.options import OptimizeOptions
from sgpr_logs.posegraph.results_graph import ResultsGraph, read_results_graph
from sgpr_logs.posegraph.solve import Solution, loop_residuals, solve
from sgpr_logs.transforms import poses_to_tq

log = logging.getLogger(__name__)

FOLDER = "optimized"
TOPIC_OPTIMIZED = "/sgpr/optimized_poses"
TOPIC_ODOMETRY = "/sgpr/odometry_poses"
WRONG_LOOP_M, WRONG_LOOP_DEG = 1.0, 3.0  # issue 12's wrong relative pose (loops.csv `gt_wrong`)
LOOP_COLUMNS = {
    "query_index": "keyframe index of the query (keyframes.csv `index`)",
    "match_index": "keyframe index of the match",
    "query_stamp_ns": "stamp of the query keyframe",
    "match_stamp_ns": "stamp of the match keyframe",
    "score": "SG-PR score (loop_candidates.csv)",
    "kept": "the robust method kept the loop (weight >= 0.5 for GNC, >= kept_weight for a kernel)",
    "weight": "GNC's weight in [0, 1], or the kernel's weight at the solution",
    "chi2_before": "whitened squared error of the loop at the odometry poses",
    "chi2_after": "the same at the optimised poses",
    "translation_before_m": "translation of measurement^-1 (X_q^-1 X_m) at the odometry poses",
    "rotation_before_deg": "its rotation angle",
    "translation_after_m": "the same at the optimised poses",
    "rotation_after_deg": "its rotation angle",
    "gt_translation_error_m": "with ground truth: the measurement against the true relative pose",
    "gt_rotation_error_deg": "its rotation angle",
    "gt_wrong": f"with ground truth: error over {WRONG_LOOP_M} m or {WRONG_LOOP_DEG} deg",
}


@dataclass(frozen=True)
class OptimizeReport:
    results_dir: Path
    options: OptimizeOptions
    keyframes: int
    loops: pd.DataFrame  # loops.csv's table
    poses: np.ndarray  # (N, 4, 4) optimised
    ate_before_m: float | None
    ate_after_m: float | None
    seconds: float
    summary: dict[str, Any]
    files: list[Path] = field(default_factory=list)

    @property
    def kept(self) -> int:
        return int(self.loops["kept"].sum())

    @property
    def rejected(self) -> int:
        return int((~self.loops["kept"]).sum())


def loop_table(g: ResultsGraph, s: Solution) -> pd.DataFrame:
    """loops.csv's rows, in loop_candidates.csv order."""
    q = np.array([e.i for e in g.loops], dtype=np.int64)
    m = np.array([e.j for e in g.loops], dtype=np.int64)
    df = pd.DataFrame(
        {
            "query_index": q,
            "match_index": m,
            "query_stamp_ns": g.stamps_ns[q],
            "match_stamp_ns": g.stamps_ns[m],
            "score": g.loop_scores,
            "kept": s.kept.astype(bool),
            "weight": s.weights,
            "chi2_before": s.chi2_before,
            "chi2_after": s.chi2_after,
            "translation_before_m": s.translation_before_m,
            "rotation_before_deg": s.rotation_before_deg,
            "translation_after_m": s.translation_after_m,
            "rotation_after_deg": s.rotation_after_deg,
        }
    )
    if g.gt_poses is not None:
        t, r = loop_residuals(g.gt_poses, g.loops)
        df["gt_translation_error_m"], df["gt_rotation_error_deg"] = t, r
        df["gt_wrong"] = (t > WRONG_LOOP_M) | (r > WRONG_LOOP_DEG)
    return df


def _kitti_text(poses: np.ndarray) -> str:
    rows = np.asarray(poses)[:, :3, :].reshape(-1, 12)
    return "\n".join(" ".join(f"{v:.9f}" for v in row) for row in rows) + "\n"


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    from sgpr_logs import __version__

    out = {"sgpr-logs": __version__}
    try:
        out["gtsam"] = version("gtsam")
    except PackageNotFoundError:
        out["gtsam"] = ""
    return out


def _summary(g: ResultsGraph, o: OptimizeOptions, loops: pd.DataFrame, before, after, seconds) -> dict:
    rejected = loops[~loops["kept"]]
    out: dict[str, Any] = {
        "options": dataclasses.asdict(o),
        "keyframes": len(g.stamps_ns),
        "loops": len(loops),
        "kept": int(loops["kept"].sum()),
        "rejected": len(rejected),
        "rejected_loops": rejected[["query_index", "match_index"]].to_numpy().tolist(),
        "ground_truth": "keyframes_gt.tum" if g.gt_poses is not None else None,
        "ate_before_m": before,
        "ate_after_m": after,
        "ate_reduction": None if before is None or not after else round(before / after, 3),
        "frame_id": g.frame_id,
        "seconds": round(seconds, 3),
        "versions": _versions(),
        "columns": LOOP_COLUMNS,
    }
    if not len(loops):
        out["note"] = "no accepted loops: the optimised trajectory is the odometry"
    if "gt_wrong" in loops.columns:
        wrong = loops["gt_wrong"].to_numpy(bool)
        kept = loops["kept"].to_numpy(bool)
        out["gt_loops"] = {
            "wrong": int(wrong.sum()),
            "wrong_rejected": int((wrong & ~kept).sum()),
            "right_rejected": int((~wrong & ~kept).sum()),
        }
    return out


def _write(folder: Path, g: ResultsGraph, s: Solution, loops: pd.DataFrame, summary: dict) -> list[Path]:
    from sgpr_logs.writers.atomic_files import write_text_atomic
    from sgpr_logs.writers.csv_tables import write_csv
    from sgpr_logs.writers.mcap_channels import write_trajectories_mcap
    from sgpr_logs.writers.results_dir import write_json
    from sgpr_logs.writers.trajectory import write_tum

    folder.mkdir()
    t, q = poses_to_tq(s.poses)
    formats = {c: "%.6f" for c in LOOP_COLUMNS if c.endswith(("_m", "_deg"))}
    formats.update(score="%.9f", weight="%.6f", chi2_before="%.6f", chi2_after="%.6f")
    return [
        write_tum(
            folder / "trajectory.tum", g.stamps_ns, np.hstack([t, q]), "optimised keyframe poses of the LiDAR"
        ),
        write_text_atomic(folder / "trajectory_kitti.txt", _kitti_text(s.poses)),
        write_trajectories_mcap(
            folder / "trajectory.mcap",
            frame_id=g.frame_id,
            stamps_ns=g.stamps_ns,
            trajectories={TOPIC_OPTIMIZED: s.poses, TOPIC_ODOMETRY: g.poses},
            metadata={
                "options": json.dumps(summary["options"], sort_keys=True),
                "versions": json.dumps(summary["versions"], sort_keys=True),
                "frame_id": g.frame_id,
            },
        ),
        write_csv(folder / "loops.csv", loops, formats),
        write_json(folder / "summary.json", summary),
    ]


def _rounded(x: float | None) -> float | None:
    return None if x is None else round(float(x), 6)


def optimize_results(
    results_dir: str | Path, options: OptimizeOptions | None = None, *, write: bool = True
) -> OptimizeReport:
    """Optimise the pose graph of a detect results folder and (with `write`) add `optimized/`."""
    from sgpr_logs.writers.results_dir import stage_results

    o = options or OptimizeOptions()
    g = read_results_graph(results_dir)
    if o.frame_id:
        g = dataclasses.replace(g, frame_id=o.frame_id)
    s = solve(g.poses, g.odometry, g.loops, o)
    loops = loop_table(g, s)
    before = after = None
    if g.gt_poses is not None:
        before, after = _rounded(ate_rmse(g.poses, g.gt_poses)), _rounded(ate_rmse(s.poses, g.gt_poses))
    summary = _summary(g, o, loops, before, after, s.seconds)
    log.info(
        "optimised %d keyframes, %d loops (%d rejected) in %.2f s",
        len(g.poses),
        len(loops),
        summary["rejected"],
        s.seconds,
    )
    files: list[Path] = []
    if write:
        extra = {FOLDER: {"method": o.method, "kept": summary["kept"], "rejected": summary["rejected"]}}
        with stage_results(g.folder, "detect", [], "RESULTS_DIR") as staged:
            staged.keep_from_final(lambda f: not f.startswith(f"{FOLDER}/"))
            names = _write(staged.path / FOLDER, g, s, loops, summary)
            final = staged.commit(extra)
        files = [final / FOLDER / p.name for p in names]
    return OptimizeReport(g.folder, o, len(g.poses), loops, s.poses, before, after, s.seconds, summary, files)
