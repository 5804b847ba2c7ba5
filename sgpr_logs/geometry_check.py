"""Geometric verification of a candidate: the relative pose of the match in the query frame.

Correspondences are node pairs of the same class; RANSAC over minimal samples (2 nodes in the
gravity-aligned plane, or 3 in 3D) with a rigid-distance prefilter, then least-squares refinement
on the inliers (stages in `sgpr_logs.geometry`). A candidate whose best hypothesis explains too
few nodes is rejected: the network alone cannot tell look-alike blocks apart, the layout of the
nodes can. Seeded per (query, match) so results do not depend on processing order or batch.

One implementation, batched: `estimate_relative_poses` checks one query against its whole
shortlist in a few array passes (the graphs are small, so per-pair work would be numpy call
overhead, not arithmetic); `estimate_relative_pose` is that check with one match.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from sgpr_logs.geometry.correspondences import Batch, exclusive_cumsum, gravity, sum_squares
from sgpr_logs.geometry.ransac import draw_samples, hypotheses, pick_best, score_hypotheses
from sgpr_logs.geometry.refine import refine, rotate
from sgpr_logs.records import NodeGraph

if TYPE_CHECKING:
    from typing_extensions import Unpack


@dataclass(frozen=True)
class RelativePose:
    """`T_query_match` (4x4, p_query = T @ p_match) with its support."""

    ok: bool
    T_query_match: np.ndarray
    inliers: int
    residual: float  # RMS distance (m) of the inlier correspondences after refinement

    @staticmethod
    def failed() -> RelativePose:
        return RelativePose(False, np.full((4, 4), np.nan), 0, float("nan"))


class CheckOptions(TypedDict, total=False):
    """The check's options (`estimate_relative_poses` documents them and holds the defaults)."""

    mode: str
    inlier_m: float
    iterations: int
    min_inliers: int
    min_inlier_ratio: float
    max_offset_m: float | None


def estimate_relative_pose(
    query_graph: NodeGraph,
    match_graph: NodeGraph,
    *,
    seed: int | tuple[int, ...] = 0,
    **options: Unpack[CheckOptions],
) -> RelativePose:
    """`estimate_relative_poses` with one match graph and its seed."""
    return estimate_relative_poses(query_graph, [match_graph], [seed], **options)[0]


def _median_per_pair(x: np.ndarray, w: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median of `x` over the rows of each pair `w` (0 where a pair has none)."""
    x_sorted = x[np.lexsort((x, w))]
    hi = exclusive_cumsum(n) + n // 2
    lo = np.where(n % 2 == 1, hi, hi - 1)
    lo, hi = np.minimum(lo, len(x) - 1), np.minimum(hi, len(x) - 1)
    return np.where(n > 0, (x_sorted[lo] + x_sorted[hi]) / 2, 0.0)


def estimate_relative_poses(
    query_graph: NodeGraph,
    match_graphs: Sequence[NodeGraph],
    seeds: Sequence[Any],
    *,
    mode: str = "2d",
    inlier_m: float = 1.0,
    iterations: int = 200,
    min_inliers: int = 6,
    min_inlier_ratio: float = 0.0,
    max_offset_m: float | None = None,
) -> list[RelativePose]:
    """RANSAC over class-consistent node correspondences of one query against many matches,
    `seeds[p]` seeding `match_graphs[p]` (its own generator: a pair's result does not depend on
    the batch).

    `ok` when at least `min_inliers` nodes, and at least `min_inlier_ratio` of the smaller graph's
    nodes, agree, and (with `max_offset_m`) the match lies within that planar distance of the
    query: two keyframes of one street a few metres apart are geometrically consistent too, and
    it is the estimated offset, not the node count, that tells a revisit from its neighbours.
    Work is in each graph's gravity-aligned frame, so that 2D means yaw + planar shift (height
    offset: the median over the inliers).
    """
    seeds = list(seeds)
    if len(seeds) != len(match_graphs):
        raise ValueError(f"{len(match_graphs)} match graphs but {len(seeds)} seeds")
    out = [RelativePose.failed()] * len(match_graphs)
    if not match_graphs:
        return out
    dim = 2 if mode == "2d" else 3
    need = dim  # points per minimal sample
    b = Batch.build(query_graph, match_graphs)
    pairs = np.flatnonzero((b.n_cand >= max(need, min_inliers)) & (b.km >= need))
    if len(pairs) == 0:
        return out
    n_hyp, iq, jm = draw_samples(b, pairs, seeds, iterations, inlier_m, dim)
    pairs, n_hyp = pairs[n_hyp > 0], n_hyp[n_hyp > 0]
    if len(pairs) == 0:
        return out
    rot, t = hypotheses(b.xq[:, :dim], b.xm[:, :dim], iq, jm)
    counts, cost = score_hypotheses(b, pairs, n_hyp, rot, t, inlier_m)
    best = pick_best(counts, cost, n_hyp)
    rot, t, w, qrow, mrow = refine(b, pairs, rot[best], t[best], inlier_m, need)
    if len(w) == 0:
        return out

    # Full 3D transform in the gravity frames, residual over the refined correspondences.
    V = len(pairs)
    xq, xm = b.xq, b.xm
    n_in = np.bincount(w, minlength=V)
    T2 = np.tile(np.eye(4), (V, 1, 1))
    T2[:, :dim, :dim], T2[:, :dim, 3] = rot, t
    moved = [x + t[w, k] for k, x in enumerate(rotate(rot[w], [xm[mrow, k] for k in range(dim)]))]
    if dim == 2:
        T2[:, 2, 3] = _median_per_pair(xq[qrow, 2] - xm[mrow, 2], w, n_in)
        moved.append(xm[mrow, 2] + T2[w, 2, 3])
    sq = sum_squares([xq[qrow, k] - moved[k] for k in range(3)])
    residual = np.sqrt(np.bincount(w, sq, V) / np.maximum(n_in, 1))
    Gq = np.eye(4)
    Gq[:3, :3] = gravity(query_graph)
    Gm = np.tile(np.eye(4), (V, 1, 1))
    Gm[:, :3, :3] = np.stack([gravity(match_graphs[int(p)]) for p in pairs])
    T = Gq.T @ T2 @ Gm  # back from the gravity-aligned frames to the sensor frames
    for v in np.flatnonzero(n_in > 0):
        p, k = int(pairs[v]), int(n_in[v])
        ok = k >= min_inliers and k >= min_inlier_ratio * min(len(b.cq), int(b.km[p]))
        if max_offset_m is not None:
            ok = ok and float(np.hypot(T2[v, 0, 3], T2[v, 1, 3])) <= max_offset_m
        out[p] = RelativePose(bool(ok), T[v], k, float(residual[v]))
    return out
