"""Evaluation against ground-truth poses: per-query retrieval and the paper's pair protocol.

Retrieval (what a loop-closure detector is judged by): a query is a revisit if any keyframe outside
its exclusion window lies within `revisit_radius_m` (planar, ground truth); its best match is a true
positive if it lies within that radius. Sweeping the threshold over the best scores gives the PR
curve; recall is over all revisiting queries.

Pairs (the SG-PR paper): every pair more than `pair_time_gap_s` apart is scored on its own;
positives within `revisit_radius_m`, negatives beyond `negative_radius_m`, the rest ignored.
Positive scores are kept exactly; negatives, which grow with the square of the drive, are counted
in 2**20 score bins (a threshold's false positives include its own bin: at most 1e-6 off).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.detector import eligible_mask, iter_blocks
from sgpr_logs.transforms import quats_to_matrices, relative_pose, rotation_angle_deg
from sgpr_logs.writers.csv_tables import POSE_COLUMNS

NEG_BINS = 1 << 20
MAX_CURVE_ROWS = 2000


def planar_distances(rows_xy: np.ndarray, cols_xy: np.ndarray) -> np.ndarray:
    """(R, C) planar distances between ground-truth positions."""
    d = rows_xy[:, None, :2] - cols_xy[None, :, :2]
    return np.sqrt(np.sum(d * d, axis=-1))


@dataclass(frozen=True)
class Curve:
    """A precision-recall curve, thresholds descending, with the counts behind each point."""

    threshold: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    positives: int

    @property
    def precision(self) -> np.ndarray:
        n = self.tp + self.fp
        return np.divide(self.tp, n, out=np.ones(len(n)), where=n > 0)

    @property
    def recall(self) -> np.ndarray:
        return self.tp / self.positives if self.positives else np.zeros(len(self.tp))

    def metrics(self) -> dict:
        """F1-max with its precision, recall and threshold; recall at 100 % precision; AP."""
        p, r = self.precision, self.recall
        out = {
            "positives": int(self.positives),
            "f1_max": 0.0,
            "precision_at_f1_max": float("nan"),
            "recall_at_f1_max": 0.0,
            "threshold_at_f1_max": float("nan"),
            "recall_at_100_precision": 0.0,
            "average_precision": 0.0,
        }
        if len(p) == 0 or self.positives == 0:
            return out
        f1 = np.divide(2 * p * r, p + r, out=np.zeros(len(p)), where=(p + r) > 0)
        k = int(np.argmax(f1))
        perfect = (self.fp == 0) & (self.tp > 0)
        out.update(
            f1_max=float(f1[k]),
            precision_at_f1_max=float(p[k]),
            recall_at_f1_max=float(r[k]),
            threshold_at_f1_max=float(self.threshold[k]),
            recall_at_100_precision=float(r[perfect].max()) if perfect.any() else 0.0,
            average_precision=float(np.sum(np.diff(np.concatenate([[0.0], r])) * p)),
        )
        return out

    def frame(self, protocol: str) -> pd.DataFrame:
        """The curve as rows (thinned evenly to at most MAX_CURVE_ROWS, the F1-max point kept)."""
        idx = np.arange(len(self.threshold))
        if len(idx) > MAX_CURVE_ROWS:
            keep = np.unique(np.linspace(0, len(idx) - 1, MAX_CURVE_ROWS).round().astype(int))
            p, r = self.precision, self.recall
            f1 = np.divide(2 * p * r, p + r, out=np.zeros(len(p)), where=(p + r) > 0)
            idx = np.union1d(keep, [int(np.argmax(f1))])
        return pd.DataFrame(
            {
                "protocol": protocol,
                "threshold": self.threshold[idx],
                "precision": self.precision[idx],
                "recall": self.recall[idx],
                "tp": self.tp[idx],
                "fp": self.fp[idx],
                "fn": self.positives - self.tp[idx],
            }
        )


def curve_from_predictions(score: np.ndarray, correct: np.ndarray, positives: int) -> Curve:
    """Curve over thresholds = the distinct prediction scores, descending."""
    score = np.asarray(score, dtype=np.float64)
    correct = np.asarray(correct, dtype=bool)
    order = np.argsort(-score, kind="stable")
    s, c = score[order], correct[order]
    tp, fp = np.cumsum(c), np.cumsum(~c)
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, dtype=bool)  # last of each tie
    return Curve(s[last], tp[last], fp[last], int(positives))


@dataclass(frozen=True)
class Window:
    time_window_s: float = 30.0
    distance_window_m: float = 30.0
    revisit_radius_m: float = 3.0
    negative_radius_m: float = 20.0
    pair_time_gap_s: float = 30.0


def revisits(
    gt_xy: np.ndarray,
    stamps_ns: np.ndarray,
    travelled_m: np.ndarray,
    window: Window,
    block: int = 512,
    col_block: int = 2048,
) -> np.ndarray:
    """(N,) bool: an earlier keyframe outside the exclusion window lies within the revisit radius.

    In blocks of rows and columns, so memory stays the same however long the drive."""
    n = len(stamps_ns)
    out = np.zeros(n, dtype=bool)
    for q0, q1 in iter_blocks(n, block):
        rows = np.arange(q0, q1)
        for c0 in range(0, q1, col_block):
            cols = np.arange(c0, min(q1, c0 + col_block))
            ok = eligible_mask(
                rows, cols, stamps_ns, travelled_m, window.time_window_s, window.distance_window_m
            )
            near = planar_distances(gt_xy[rows], gt_xy[cols]) <= window.revisit_radius_m
            out[q0:q1] |= np.any(ok & near, axis=1)
    return out


@dataclass
class RetrievalResult:
    curve: Curve
    revisit: np.ndarray  # (N,) bool
    correct: np.ndarray  # (N,) bool: the best match is within the radius
    best_match: np.ndarray
    best_score: np.ndarray


def retrieval_protocol(
    best_match: np.ndarray,
    best_score: np.ndarray,
    gt_xy: np.ndarray,
    stamps_ns: np.ndarray,
    travelled_m: np.ndarray,
    window: Window,
) -> RetrievalResult:
    """Per-query evaluation of each query's best eligible match (-1: none eligible)."""
    revisit = revisits(gt_xy, stamps_ns, travelled_m, window)
    has = best_match >= 0
    correct = np.zeros(len(best_match), dtype=bool)
    q = np.flatnonzero(has)
    d = np.linalg.norm(gt_xy[q, :2] - gt_xy[best_match[q], :2], axis=1)
    correct[q] = d <= window.revisit_radius_m
    curve = curve_from_predictions(best_score[q], correct[q], int(revisit.sum()))
    return RetrievalResult(curve, revisit, correct, best_match, best_score)


@dataclass
class PairAccumulator:
    """The pair protocol, fed the same score blocks as the detector (query rows vs earlier keyframes)."""

    gt_xy: np.ndarray
    stamps_ns: np.ndarray
    window: Window
    positive_scores: list = field(default_factory=list)
    negative_hist: np.ndarray = field(default_factory=lambda: np.zeros(NEG_BINS + 1, dtype=np.int64))

    def add_block(self, rows: np.ndarray, cols: np.ndarray, scores: np.ndarray) -> None:
        dt = np.abs(self.stamps_ns[rows][:, None] - self.stamps_ns[cols][None, :]).astype(np.float64) * 1e-9
        use = (cols[None, :] < rows[:, None]) & (dt >= self.window.pair_time_gap_s)
        d = planar_distances(self.gt_xy[rows], self.gt_xy[cols])
        pos = use & (d <= self.window.revisit_radius_m)
        neg = use & (d >= self.window.negative_radius_m)
        self.positive_scores.append(np.asarray(scores[pos], dtype=np.float64))
        bins = np.clip((np.asarray(scores[neg], dtype=np.float64) * NEG_BINS).astype(np.int64), 0, NEG_BINS)
        self.negative_hist += np.bincount(bins, minlength=NEG_BINS + 1)

    def curve(self) -> Curve:
        pos = np.sort(np.concatenate(self.positive_scores or [np.zeros(0)]))[::-1]
        if len(pos) == 0:
            return Curve(np.zeros(0), np.zeros(0, int), np.zeros(0, int), 0)
        last = np.r_[pos[1:] != pos[:-1], True]
        thr = pos[last]
        tp = (np.flatnonzero(last) + 1).astype(np.int64)
        neg_ge = np.cumsum(self.negative_hist[::-1])[::-1]  # negatives in bin b or above
        bins = np.clip((thr * NEG_BINS).astype(np.int64), 0, NEG_BINS)
        return Curve(thr, tp, neg_ge[bins], len(pos))

    @property
    def negatives(self) -> int:
        return int(self.negative_hist.sum())


def accepted_report(candidates: pd.DataFrame, gt_poses: np.ndarray, radius_m: float) -> dict:
    """True / false accepted loops, and the error of their estimated relative poses."""
    acc = candidates[candidates["accepted"].astype(bool)]
    q, m = acc["query_index"].to_numpy(int), acc["match_index"].to_numpy(int)
    d = np.linalg.norm(gt_poses[q, :2, 3] - gt_poses[m, :2, 3], axis=1)
    tp = d <= radius_m
    out = {
        "accepted": len(acc),
        "true_positives": int(tp.sum()),
        "false_positives": int((~tp).sum()),
        "precision": float(tp.mean()) if len(acc) else float("nan"),
    }
    if {"x", "qw"} <= set(acc.columns) and len(acc):
        est = acc[POSE_COLUMNS].to_numpy(float)
        has = np.isfinite(est).all(axis=1) & tp
        t_err, r_err = [], []
        for k in np.flatnonzero(has):
            gt_rel = relative_pose(gt_poses[q[k]], gt_poses[m[k]])
            r = quats_to_matrices(est[k, 3:])
            t_err.append(float(np.linalg.norm(gt_rel[:3, 3] - est[k, :3])))
            r_err.append(rotation_angle_deg(gt_rel[:3, :3].T @ r))
        if t_err:
            out["relative_pose_median_translation_error_m"] = float(np.median(t_err))
            out["relative_pose_median_rotation_error_deg"] = float(np.median(r_err))
            out["relative_pose_evaluated"] = len(t_err)
    return out


def _clean(obj):
    """JSON-safe: NaN becomes null, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


@dataclass(frozen=True)
class AcceptedLoops:
    """Accepted candidates judged against ground truth, and the revisits they leave open."""

    query: np.ndarray
    match: np.ndarray
    true: np.ndarray  # (L,) bool: within the revisit radius
    missed: np.ndarray  # (N,) bool: a revisit query with no accepted true loop within cover_m


@dataclass
class EvaluationReport:
    summary: dict
    curves: pd.DataFrame
    retrieval: RetrievalResult
    positions_xy: np.ndarray
    loops: AcceptedLoops | None = None

    def write(self, out_dir: str | Path, threshold: float) -> list[Path]:
        """evaluation/summary.json, pr_curve.csv, pr_curve.png, trajectory_loops.png (atomically)."""
        from sgpr_logs.writers.atomic_files import atomic_path, atomic_write
        from sgpr_logs.writers.csv_tables import format_frame

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = []
        with atomic_write(out / "summary.json", "w") as f:
            json.dump(_clean(self.summary), f, indent=2, sort_keys=True)
            f.write("\n")
        written.append(out / "summary.json")
        with atomic_write(out / "pr_curve.csv", "w") as f:
            f.write(format_frame(self.curves, {"threshold": "%.9f", "precision": "%.6f", "recall": "%.6f"}))
        written.append(out / "pr_curve.csv")
        with atomic_path(out / "pr_curve.png") as tmp:
            plot_pr_curves(self.curves, self.summary, tmp)
        written.append(out / "pr_curve.png")
        with atomic_path(out / "trajectory_loops.png") as tmp:
            plot_trajectory(self.positions_xy, self.retrieval, threshold, tmp, self.loops)
        written.append(out / "trajectory_loops.png")
        return written


def evaluate(
    best_match: np.ndarray,
    best_score: np.ndarray,
    gt_poses: np.ndarray,
    stamps_ns: np.ndarray,
    travelled_m: np.ndarray,
    window: Window,
    *,
    pairs: PairAccumulator | None = None,
    candidates: pd.DataFrame | None = None,
    threshold: float | None = None,
    cover_m: float = 5.0,
    verified: tuple[np.ndarray, np.ndarray] | None = None,
) -> EvaluationReport:
    """Both protocols (the pair one when its accumulator was fed) and the accepted loops' quality.

    `verified` is each query's best match after the geometric check and its confidence
    (`detector.verified_confidence`): the per-query protocol again, as the detector outputs loops.
    """
    gt_xy = np.asarray(gt_poses)[:, :3, 3]
    ret = retrieval_protocol(best_match, best_score, gt_xy, stamps_ns, travelled_m, window)
    summary: dict = {"keyframes": len(stamps_ns), "window": window.__dict__.copy()}
    r = ret.curve.metrics()
    r.update(
        queries_with_match=int((best_match >= 0).sum()),
        revisit_queries=int(ret.revisit.sum()),
        best_match_correct_on_revisits=float(ret.correct[ret.revisit].mean()) if ret.revisit.any() else None,
    )
    if threshold is not None:
        pred = np.nan_to_num(best_score, nan=-np.inf) >= threshold
        r["at_threshold"] = {
            "threshold": threshold,
            "true_positives": int((pred & ret.correct).sum()),
            "false_positives": int((pred & ~ret.correct).sum()),
            "missed_revisits": int((ret.revisit & ~(pred & ret.correct)).sum()),
        }
    summary["retrieval"] = r
    frames = [ret.curve.frame("retrieval")]
    if verified is not None:
        vb, vc = verified
        ver = retrieval_protocol(vb, vc, gt_xy, stamps_ns, travelled_m, window)
        v = ver.curve.metrics()
        correct_share = float(ver.correct[ver.revisit].mean()) if ver.revisit.any() else None
        v.update(
            best_match_correct_on_revisits=correct_share,
            confidence="inlier nodes + SG-PR score of the best verified match; SG-PR score - 1 if none",
        )
        summary["retrieval_verified"] = v
        frames.append(ver.curve.frame("retrieval_verified"))
    if pairs is not None:
        pc = pairs.curve()
        p = pc.metrics()
        p.update(negatives=pairs.negatives)
        summary["pair"] = p
        frames.append(pc.frame("pair"))
    loops = None
    if candidates is not None:
        acc = accepted_report(candidates, np.asarray(gt_poses), window.revisit_radius_m)
        sel = candidates["accepted"].to_numpy(bool)
        q = candidates["query_index"].to_numpy(int)[sel]
        m = candidates["match_index"].to_numpy(int)[sel]
        true = np.linalg.norm(gt_xy[q, :2] - gt_xy[m, :2], axis=1) <= window.revisit_radius_m
        # A revisit is covered when an accepted true loop has its query within cover_m of travel.
        s = np.asarray(travelled_m, dtype=np.float64)
        covered = np.zeros(len(s), dtype=bool)
        if true.any():
            at = np.sort(s[q[true]])
            j = np.clip(np.searchsorted(at, s), 1, len(at) - 1) if len(at) > 1 else np.zeros(len(s), int)
            nearest = np.minimum(np.abs(at[j] - s), np.abs(at[np.maximum(j - 1, 0)] - s))
            covered = nearest <= cover_m
        missed = ret.revisit & ~covered
        acc["revisits_covered"] = float(1.0 - missed.sum() / ret.revisit.sum()) if ret.revisit.any() else None
        acc["cover_m"] = cover_m
        summary["accepted"] = acc
        loops = AcceptedLoops(q, m, true, missed)
    return EvaluationReport(summary, pd.concat(frames, ignore_index=True), ret, gt_xy[:, :2], loops)


def headline_f1(summary: dict) -> float | None:
    """The per-query F1-max of what the detector outputs: after the geometric check when it ran."""
    block = summary.get("retrieval_verified") or summary.get("retrieval") or {}
    return block.get("f1_max")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pr_curves(curves: pd.DataFrame, summary: dict, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=110)
    for proto, group in curves.groupby("protocol", sort=True):
        f1 = (summary.get(proto) or {}).get("f1_max", float("nan"))
        ax.plot(group["recall"], group["precision"], label=f"{proto} (F1-max {f1:.3f})", lw=1.5)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(loc="lower left")
    else:
        ax.text(0.5, 0.5, "no revisits in the ground truth", ha="center", va="center")
    ax.set_title("Precision-recall")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def plot_trajectory(
    xy: np.ndarray, ret: RetrievalResult, threshold: float, path: Path, loops: AcceptedLoops | None = None
) -> None:
    """The route (ground truth) with its loops: true green, false red, missed revisits orange.

    With `loops` these are the accepted loops (what the run outputs); without, each query's best
    match at the threshold.
    """
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    if loops is None:
        pred = np.nan_to_num(ret.best_score, nan=-np.inf) >= threshold
        q_all = np.flatnonzero(pred)
        m_all = ret.best_match[q_all]
        true = ret.correct[q_all]
        missed = ret.revisit & ~(pred & ret.correct)
        title = f"Best matches at threshold {threshold:g}"
    else:
        q_all, m_all, true, missed = loops.query, loops.match, loops.true, loops.missed
        title = f"Accepted loops (threshold {threshold:g})"
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=1.0, label="route", zorder=1)
    idx = np.flatnonzero(missed)
    ax.scatter(
        xy[idx, 0], xy[idx, 1], s=6, color="tab:orange", label=f"missed revisit ({len(idx)})", zorder=2
    )
    for sel, color, name in ((true, "tab:green", "true loop"), (~true, "tab:red", "false loop")):
        q, m = q_all[sel], m_all[sel]
        segs = np.stack([xy[q], xy[m]], axis=1) if len(q) else np.zeros((0, 2, 2))
        ax.add_collection(
            LineCollection(list(segs), colors=color, lw=1.0, label=f"{name} ({len(q)})", zorder=3)
        )
        ax.scatter(xy[q, 0], xy[q, 1], s=8, color=color, zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
