"""Model selection figures on a keyframe set: per-query and pair-protocol F1-max.

Per query (what a loop detector does): the best-scoring earlier keyframe outside the time window
is the query's prediction; it is a true positive if within `positive_m`; a query is a revisit if
any eligible keyframe lies within `positive_m`. Pair protocol (the paper's): every eligible pair
within `positive_m` (positive) or beyond `negative_m` (negative) is scored on its own.
"""

from __future__ import annotations

import numpy as np

from sgpr_logs.detector import eligible_mask
from sgpr_logs.model.keyframe_sets import KeyframeSet


def _f1_max(scores: np.ndarray, hits: np.ndarray, n_relevant: int) -> tuple[float, float]:
    """F1-max and its threshold, from the same curve the detector's evaluation draws."""
    from sgpr_logs.evaluation import curve_from_predictions

    if n_relevant == 0 or len(scores) == 0:
        return 0.0, float("nan")
    m = curve_from_predictions(scores, hits, n_relevant).metrics()
    return float(m["f1_max"]), float(m["threshold_at_f1_max"])


def eligible(stamps_ns: np.ndarray, time_gap_s: float) -> np.ndarray:
    """(M, M) bool: column j is an earlier keyframe than row i by at least the time gap (the
    detector's exclusion window without its distance part)."""
    idx = np.arange(len(stamps_ns))
    return eligible_mask(idx, idx, stamps_ns, np.zeros(len(idx)), time_gap_s, 0.0)


def _eligible_and_near(
    stamps_ns: np.ndarray, distances: np.ndarray, time_gap_s: float, positive_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(M, M) eligible pairs, and those of them within `positive_m`."""
    ok = eligible(stamps_ns, time_gap_s)
    return ok, ok & (distances <= positive_m)


def per_query_f1_max(
    scores: np.ndarray,
    stamps_ns: np.ndarray,
    distances: np.ndarray,
    time_gap_s: float = 30.0,
    positive_m: float = 3.0,
) -> dict[str, float]:
    ok, near = _eligible_and_near(stamps_ns, distances, time_gap_s, positive_m)
    has = ok.any(axis=1)
    masked = np.where(ok, scores, -np.inf)
    best = masked.argmax(axis=1)
    rows = np.flatnonzero(has)
    hit = distances[rows, best[rows]] <= positive_m
    revisit = np.asarray(near.any(axis=1))  # any(axis): typed as maybe a scalar
    f1, threshold = _f1_max(masked[rows, best[rows]], hit, int(revisit.sum()))
    return {
        "per_query_f1_max": f1,
        "per_query_threshold": threshold,
        "revisits": float(revisit.sum()),
        "top1_recall": float(hit[revisit[rows]].mean()) if revisit.any() else float("nan"),
    }


def pair_f1_max(
    scores: np.ndarray,
    stamps_ns: np.ndarray,
    distances: np.ndarray,
    time_gap_s: float = 30.0,
    positive_m: float = 3.0,
    negative_m: float = 20.0,
) -> dict[str, float]:
    ok, pos = _eligible_and_near(stamps_ns, distances, time_gap_s, positive_m)
    neg = ok & (distances >= negative_m)
    keep = pos | neg
    f1, threshold = _f1_max(scores[keep], pos[keep], int(pos.sum()))
    return {"pair_f1_max": f1, "pair_threshold": threshold, "pairs_positive": float(pos.sum())}


def evaluate_scores(
    scores: np.ndarray,
    ks: KeyframeSet,
    time_gap_s: float = 30.0,
    positive_m: float = 3.0,
    negative_m: float = 20.0,
) -> dict[str, float]:
    """Both protocols on one log's (M, M) score matrix."""
    d = ks.planar_distances()
    out = per_query_f1_max(scores, ks.stamps_ns, d, time_gap_s, positive_m)
    out.update(pair_f1_max(scores, ks.stamps_ns, d, time_gap_s, positive_m, negative_m))
    return out
