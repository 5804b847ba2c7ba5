"""Detector on hand-made score matrices: exclusion windows, threshold, top-k, suppression. Whole
searches go through the pipeline's own block search (`pipeline.retrieval.search`) and decision
(`pipeline.verification.verify`, without the geometric check), checked against a brute force."""

from __future__ import annotations

import numpy as np
import pytest

from sgpr_logs.config import resolve_config
from sgpr_logs.detector import (
    STATUS_ACCEPTED,
    STATUS_BELOW_THRESHOLD,
    STATUS_GEOMETRY,
    STATUS_SUPPRESSED,
    decide,
    eligible_mask,
    select_candidates,
    suppress_duplicates,
    top_k_block,
    travelled_distance,
)
from sgpr_logs.pipeline import retrieval
from sgpr_logs.pipeline.stages import NoProgress
from sgpr_logs.pipeline.verification import verify

S_NS = 1_000_000_000


class MatrixModel:
    """A `stages.PlaceModel` over a fixed score matrix S[query, database]: keyframe i's embedding
    is [i], so the search scores exactly the entries of S it asks for."""

    source = "matrix"

    def __init__(self, scores: np.ndarray) -> None:
        self.scores = np.asarray(scores, dtype=np.float32)

    def embed_graphs(self, graphs, batch=64):
        return np.arange(len(graphs), dtype=np.float32)[:, None]

    def score_matrix(self, e_q, e_d, block=1024, order=None):
        return self.scores[np.ix_(e_q[:, 0].astype(int), e_d[:, 0].astype(int))]


def _detect(scores: np.ndarray, stamps: np.ndarray, travelled: np.ndarray, **options):
    """(all top-k matches, decided candidate rows) the pipeline finds for a full score matrix."""
    options = {"top_k": 1, "verification": {"enabled": False}, "verify_top_k": 0, **options}
    cfg = resolve_config(None, options)
    model = MatrixModel(scores)
    E = model.embed_graphs(range(len(scores)))
    matches = retrieval.search(model, E, stamps, travelled, cfg)
    return matches, verify(matches, [], travelled, cfg, NoProgress()).table


def _brute_force_top_k(scores, stamps, travelled, k, time_window_s=30.0, distance_window_m=30.0):
    """Per query, in order: the k best (match, score) of the earlier keyframes outside both
    windows, by score then lower index, pair by pair."""
    out = []
    for q in range(len(scores)):
        eligible = [
            j
            for j in range(q)
            if (stamps[q] - stamps[j]) * 1e-9 >= time_window_s
            and travelled[q] - travelled[j] >= distance_window_m
        ]
        ranked = sorted(eligible, key=lambda j: (-float(scores[q, j]), j))[:k]
        out += [(q, j, float(scores[q, j]), r) for r, j in enumerate(ranked)]
    return out


@pytest.mark.parametrize(("k", "block", "col_block"), [(1, 512, 2048), (3, 7, 2048), (4, 16, 5), (50, 9, 11)])
def test_block_search_equals_brute_force(
    monkeypatch: pytest.MonkeyPatch, k: int, block: int, col_block: int
) -> None:
    rng = np.random.default_rng(k + block)
    n = 90
    stamps = np.cumsum(rng.integers(200_000_000, 1_500_000_000, n)).astype(np.int64)
    travelled = np.cumsum(rng.uniform(0.0, 3.0, n))  # standing still at times
    scores = rng.random((n, n)).astype(np.float32)
    scores[rng.random((n, n)) < 0.05] = 0.5  # ties: the lower index first
    monkeypatch.setattr(retrieval, "COL_BLOCK", col_block)
    matches, table = _detect(scores, stamps, travelled, top_k=k, block_size=block, threshold=0.9)
    found = [
        (int(q), int(m), float(sc), int(r))
        for q, m, sc, r in zip(matches.query, matches.match, matches.score, matches.rank, strict=True)
    ]
    expected = _brute_force_top_k(scores, stamps, travelled, k)
    assert len(found) > 0 and found == expected
    # The candidates: every match at or above the threshold, in query then rank order.
    above = [(q, m) for q, m, sc, _ in expected if sc >= 0.9]
    assert len(above) > 0 and above == list(zip(table.query, table.match, strict=True))


def _track(n: int, dt_s: float = 1.0, speed: float = 2.0):
    stamps = (np.arange(n) * dt_s * S_NS).astype(np.int64)
    travelled = np.arange(n) * dt_s * speed
    return stamps, travelled


def test_travelled_distance_is_path_length() -> None:
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 0], [3, 0, 0]], dtype=float)
    assert np.allclose(travelled_distance(p), [0, 5, 5, 9])


def test_exclusion_window_needs_both_time_and_distance() -> None:
    stamps, travelled = _track(100)  # 1 s apart, 2 m per keyframe
    rows, cols = np.arange(100), np.arange(100)
    m = eligible_mask(rows, cols, stamps, travelled, 30.0, 30.0)
    assert not m[np.triu_indices(100)].any()  # only earlier keyframes
    assert m[40, 10] and not m[40, 11]  # 30 s back is the first allowed
    m = eligible_mask(rows, cols, stamps, travelled, 30.0, 100.0)
    assert m[80, 30] and not m[80, 31]  # 100 m of travel needed: 50 keyframes back
    # Standing still: the time passes, the distance does not.
    still = np.zeros(100)
    assert not eligible_mask(rows, cols, stamps, still, 30.0, 30.0).any()


def test_window_excludes_a_perfect_recent_score() -> None:
    n = 80
    stamps, travelled = _track(n)
    S = np.full((n, n), 0.1, dtype=np.float32)
    S[np.arange(1, n), np.arange(n - 1)] = 0.99  # the previous keyframe looks identical
    S[70, 5] = 0.8  # a real revisit
    matches, table = _detect(S, stamps, travelled, threshold=0.5)
    assert list(zip(table.query, table.match, strict=True)) == [(70, 5)]
    assert table.status[0] == STATUS_ACCEPTED
    # Queries before 30 s have no eligible match at all.
    assert matches.query.min() == 30


def test_threshold_and_all_queries() -> None:
    n = 60
    stamps, travelled = _track(n)
    rng = np.random.default_rng(0)
    S = rng.uniform(0, 0.4, (n, n)).astype(np.float32)
    S[50, 3] = 0.9
    S[55, 8] = 0.6
    _, t = _detect(S, stamps, travelled, threshold=0.7)
    assert list(t.query) == [50]
    _, t = _detect(S, stamps, travelled, threshold=0.5)
    assert list(t.query) == [50, 55]
    _, t = _detect(S, stamps, travelled, threshold=0.7, all_queries=True)
    assert list(t.query) == list(range(30, 60))  # every query with an eligible match, once
    assert set(t.status[t.query != 50]) == {STATUS_BELOW_THRESHOLD}
    assert t.status[list(t.query).index(50)] == STATUS_ACCEPTED
    # Its reported match is the best eligible one.
    best = [int(np.argmax(S[q, : q - 29])) for q in range(30, 60)]
    assert list(t.match) == best


def test_top_k_order_and_ties_are_deterministic() -> None:
    rows, cols = np.array([5]), np.arange(5)
    S = np.array([[0.3, 0.9, 0.9, 0.1, 0.5]], dtype=np.float32)
    mask = np.ones_like(S, dtype=bool)
    m = top_k_block(rows, cols, S, mask, 3)
    assert list(m.match) == [1, 2, 4] and list(m.rank) == [0, 1, 2]
    mask[0, 1] = False
    m = top_k_block(rows, cols, S, mask, 10)  # more than eligible: only the eligible ones
    assert list(m.match) == [2, 4, 0, 3]


def test_suppression_keeps_the_strongest_of_a_run() -> None:
    travelled = np.arange(200, dtype=float)  # 1 m per keyframe
    q = np.arange(100, 120)
    m = q - 90  # a revisit run: (100, 10), (101, 11), ...
    score = np.linspace(0.6, 0.8, 20)
    score[7] = 0.95
    keep = suppress_duplicates(q, m, score, travelled, 5.0)
    kept = np.flatnonzero(keep)
    assert 7 in kept
    # Kept loops are more than 5 m apart in query or in match travel; the rest are within 5 m of one.
    for a in kept:
        for b in kept:
            if a != b:
                assert abs(q[a] - q[b]) > 5 or abs(m[a] - m[b]) > 5
    assert len(kept) < 20 // 5 + 2
    # The same queries matching a different, distant place are not duplicates of the run.
    q2 = np.r_[q, 105]
    m2 = np.r_[m, 60]
    keep2 = suppress_duplicates(q2, m2, np.r_[score, 0.7], travelled, 5.0)
    assert keep2[-1]
    assert suppress_duplicates(q, m, score, travelled, 0.0).all()


def test_decide_statuses() -> None:
    travelled = np.arange(100, dtype=float)
    from sgpr_logs.detector import Matches

    rows = Matches(
        np.array([50, 51, 52, 80]),
        np.array([10, 11, 12, 40]),
        np.array([0.9, 0.8, 0.3, 0.95], dtype=np.float32),
        np.zeros(4, dtype=np.int64),
    )
    t = decide(
        select_candidates(rows, 0.5, all_queries=True),
        0.5,
        travelled,
        5.0,
        geometry_ok=np.array([True, True, False, False]),
    )
    assert list(t.status) == [STATUS_ACCEPTED, STATUS_SUPPRESSED, STATUS_BELOW_THRESHOLD, STATUS_GEOMETRY]


def test_top_k_over_column_chunks_equals_top_k_over_the_whole_row() -> None:
    from sgpr_logs.detector import merge_top_k

    rng = np.random.default_rng(4)
    S = rng.random((6, 50)).astype(np.float32)
    S[2, [3, 40]] = 0.999  # a tie across chunks: the lower index first
    rows, cols = np.arange(50, 56), np.arange(50)
    mask = rng.random(S.shape) > 0.2
    whole = top_k_block(rows, cols, S, mask, 4)
    parts = [
        top_k_block(rows, cols[c : c + 16], S[:, c : c + 16], mask[:, c : c + 16], 4)
        for c in range(0, 50, 16)
    ]
    merged = merge_top_k(parts, 4)
    for f in ("query", "match", "score", "rank"):
        assert np.array_equal(getattr(whole, f), getattr(merged, f)), f
