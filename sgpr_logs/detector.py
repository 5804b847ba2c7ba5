"""Loop-closure candidates from pair scores: exclusion window, top-k, threshold, duplicate suppression.

Scores arrive in blocks of query rows against all earlier keyframes, so a drive of any length is
searched with memory bounded by the block size (`pipeline.retrieval.search` feeds the blocks).
Everything here is plain numpy over keyframe indices, stamps and travelled distance.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

STATUS_ACCEPTED = "accepted"
STATUS_BELOW_THRESHOLD = "below_threshold"
STATUS_GEOMETRY = "geometry_rejected"
STATUS_SUPPRESSED = "suppressed"


def travelled_distance(positions: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) along keyframe positions (N, 3): the distance window's clock."""
    positions = np.asarray(positions, dtype=np.float64)
    if len(positions) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def eligible_mask(
    rows: np.ndarray,
    cols: np.ndarray,
    stamps_ns: np.ndarray,
    travelled_m: np.ndarray,
    time_window_s: float,
    distance_window_m: float,
) -> np.ndarray:
    """(len(rows), len(cols)) bool: col is an earlier keyframe outside both exclusion windows of row.

    Both windows must be passed: the time gap keeps the previous keyframes out, the travelled
    distance keeps a vehicle that stands still (or crawls) from matching itself.
    """
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    s = np.asarray(travelled_m, dtype=np.float64)
    dt = (stamps[rows][:, None] - stamps[cols][None, :]).astype(np.float64) * 1e-9
    ds = s[rows][:, None] - s[cols][None, :]
    earlier = cols[None, :] < rows[:, None]
    return earlier & (dt >= time_window_s) & (ds >= distance_window_m)


@dataclass(frozen=True)
class Matches:
    """The k best eligible matches of each query that has any (rank 0 is the best)."""

    query: np.ndarray  # (M,) int64
    match: np.ndarray  # (M,) int64
    score: np.ndarray  # (M,) float32
    rank: np.ndarray  # (M,) int64

    @staticmethod
    def empty() -> Matches:
        z = np.zeros(0, dtype=np.int64)
        return Matches(z, z.copy(), np.zeros(0, dtype=np.float32), z.copy())

    @staticmethod
    def concat(parts: Iterable[Matches]) -> Matches:
        parts = list(parts)
        if not parts:
            return Matches.empty()
        return Matches(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("query", "match", "score", "rank"))
        )

    def take(self, idx: np.ndarray, rank: np.ndarray | None = None) -> Matches:
        """The rows `idx`, keeping their ranks unless new ones are given."""
        rank = self.rank[idx] if rank is None else np.asarray(rank, dtype=np.int64)
        return Matches(self.query[idx], self.match[idx], self.score[idx], rank)

    def best_per_query(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n,) best match index (-1 where none is eligible) and its score (nan where none)."""
        best = np.full(n, -1, dtype=np.int64)
        score = np.full(n, np.nan, dtype=np.float64)
        top = self.rank == 0
        best[self.query[top]] = self.match[top]
        score[self.query[top]] = self.score[top]
        return best, score


def top_k_block(rows: np.ndarray, cols: np.ndarray, scores: np.ndarray, mask: np.ndarray, k: int) -> Matches:
    """The k best eligible columns of each row of a score block (ties: lower index first)."""
    scores = np.where(mask, scores.astype(np.float32, copy=False), -np.inf)
    n_rows, n_cols = scores.shape
    if n_rows == 0 or n_cols == 0:
        return Matches.empty()
    k = min(k, n_cols)
    if k < n_cols:
        part = np.argpartition(-scores, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(n_cols), (n_rows, n_cols))
    part_scores = np.take_along_axis(scores, part, axis=1)
    # Order the k by score (desc), then by column index, deterministically.
    order = np.lexsort((part, -part_scores), axis=1)
    idx = np.take_along_axis(part, order, axis=1)
    val = np.take_along_axis(part_scores, order, axis=1)
    valid = np.isfinite(val)
    r = np.broadcast_to(np.asarray(rows)[:, None], idx.shape)
    rank = np.broadcast_to(np.arange(idx.shape[1]), idx.shape)
    return Matches(
        query=r[valid].astype(np.int64),
        match=np.asarray(cols)[idx[valid]].astype(np.int64),
        score=val[valid].astype(np.float32),
        rank=rank[valid].astype(np.int64),
    )


def merge_top_k(parts: Iterable[Matches], k: int) -> Matches:
    """The k best per query of several partial top-k lists (column chunks of one row block)."""
    m = Matches.concat(parts)
    if len(m.query) == 0:
        return m
    order = np.lexsort((m.match, -m.score.astype(np.float64), m.query))
    q, mt, sc = m.query[order], m.match[order], m.score[order]
    start = np.r_[0, np.flatnonzero(np.diff(q)) + 1]
    first = np.repeat(start, np.diff(np.r_[start, len(q)]))
    rank = np.arange(len(q)) - first
    keep = rank < k
    return Matches(q[keep], mt[keep], sc[keep], rank[keep])


def suppress_duplicates(
    query: np.ndarray, match: np.ndarray, score: np.ndarray, travelled_m: np.ndarray, radius_m: float
) -> np.ndarray:
    """Greedy non-maximum suppression along the match trajectory; returns the kept mask.

    A revisit makes a run of candidates (q, m), (q+1, m+1), ... that all say the same thing; of
    candidates whose queries and matches both lie within `radius_m` of travelled distance of a
    stronger kept one, only the strongest stays.
    """
    n = len(score)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    if radius_m <= 0:
        keep[:] = True
        return keep
    s = np.asarray(travelled_m, dtype=np.float64)
    sq, sm = s[query], s[match]
    order = np.lexsort((match, query, -np.asarray(score, dtype=np.float64)))
    alive = np.ones(n, dtype=bool)
    for i in order:
        if not alive[i]:
            continue
        keep[i] = True
        near = (np.abs(sq - sq[i]) <= radius_m) & (np.abs(sm - sm[i]) <= radius_m)
        alive &= ~near
    return keep


@dataclass(frozen=True)
class CandidateTable:
    """Candidate rows in output order (query, then rank) with their decision."""

    query: np.ndarray
    match: np.ndarray
    score: np.ndarray
    rank: np.ndarray
    status: np.ndarray  # (M,) object: STATUS_*

    @property
    def accepted(self) -> np.ndarray:
        return self.status == STATUS_ACCEPTED

    def __len__(self) -> int:
        return len(self.query)


def candidate_rows(matches: Matches, threshold: float, all_queries: bool) -> np.ndarray:
    """Indices of the rows to report, in output order (query, then rank): every top-k match at or
    above the threshold, plus with `all_queries` each query's best match even below it."""
    above = matches.score >= threshold
    keep = np.flatnonzero(above | ((matches.rank == 0) & all_queries))
    return keep[np.lexsort((matches.rank[keep], matches.query[keep]))]


def select_candidates(matches: Matches, threshold: float, all_queries: bool) -> Matches:
    """The rows of `candidate_rows` as Matches."""
    return matches.take(candidate_rows(matches, threshold, all_queries))


def rerank_by_geometry(
    matches: Matches, ok: np.ndarray, inliers: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of each query's `k` best shortlisted matches after the geometric check, best first,
    and their new ranks (for `Matches.take`).

    SG-PR ranks places only moderately well (its best match is often a near-miss a few metres
    off, or a look-alike street), while the node layout of a true revisit agrees under one rigid
    motion: so the shortlist is re-ordered by verification first (passed, then more inlier nodes),
    SG-PR score second.
    """
    ok = np.asarray(ok, dtype=bool)
    key = np.where(ok, np.asarray(inliers, dtype=np.int64), -1)
    order = np.lexsort((matches.match, -matches.score.astype(np.float64), -key, ~ok, matches.query))
    q = matches.query[order]
    if len(q) == 0:
        return order, np.zeros(0, dtype=np.int64)
    start = np.r_[0, np.flatnonzero(np.diff(q)) + 1]
    rank = np.arange(len(q)) - np.repeat(start, np.diff(np.r_[start, len(q)]))
    keep = rank < k
    return order[keep], rank[keep]


def verified_confidence(score: np.ndarray, ok: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """One number per match that orders loops after verification: inliers + score (so more
    agreeing nodes first, SG-PR breaking ties) when the check passed, score - 1 (below every
    verified match) when it did not. The per-query precision-recall curve of a verified run is
    drawn over this."""
    score = np.asarray(score, dtype=np.float64)
    return np.where(np.asarray(ok, dtype=bool), np.asarray(inliers, dtype=np.float64) + score, score - 1.0)


def decide(
    rows: Matches,
    threshold: float,
    travelled_m: np.ndarray,
    nms_radius_m: float,
    geometry_ok: np.ndarray | None = None,
) -> CandidateTable:
    """Status per row: below threshold, rejected by the geometric check, suppressed, or accepted."""
    n = len(rows.score)
    status = np.full(n, STATUS_BELOW_THRESHOLD, dtype=object)
    above = rows.score >= threshold
    ok = above.copy() if geometry_ok is None else above & np.asarray(geometry_ok, dtype=bool)
    status[above & ~ok] = STATUS_GEOMETRY
    idx = np.flatnonzero(ok)
    keep = suppress_duplicates(rows.query[idx], rows.match[idx], rows.score[idx], travelled_m, nms_radius_m)
    status[idx[keep]] = STATUS_ACCEPTED
    status[idx[~keep]] = STATUS_SUPPRESSED
    return CandidateTable(rows.query, rows.match, rows.score, rows.rank, status)


def iter_blocks(n: int, block: int) -> Iterable[tuple[int, int]]:
    """Query row ranges [q0, q1) covering 0..n."""
    for q0 in range(0, n, block):
        yield q0, min(n, q0 + block)
