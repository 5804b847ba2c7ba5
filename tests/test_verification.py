"""Retrieval then verification: the geometric check re-ranks SG-PR's shortlist per query."""

from __future__ import annotations

import numpy as np

from sgpr_logs.detector import Matches, rerank_by_geometry, verified_confidence
from sgpr_logs.evaluation import Window, evaluate, headline_f1


def _matches(query, match, score, rank) -> Matches:
    return Matches(
        np.asarray(query, dtype=np.int64),
        np.asarray(match, dtype=np.int64),
        np.asarray(score, dtype=np.float32),
        np.asarray(rank, dtype=np.int64),
    )


def test_rerank_puts_verified_matches_first_by_inliers_then_score() -> None:
    m = _matches([5, 5, 5, 7, 7], [1, 2, 3, 0, 1], [0.9, 0.8, 0.7, 0.95, 0.6], [0, 1, 2, 0, 1])
    ok = np.array([False, True, True, False, False])
    inliers = np.array([12, 9, 11, 30, 2])
    idx, rank = rerank_by_geometry(m, ok, inliers, k=2)
    r = m.take(idx, rank)
    # Query 5: the verified matches (11 then 9 inliers) before the unverified best SG-PR score.
    assert r.query.tolist() == [5, 5, 7, 7]
    assert r.match.tolist() == [3, 2, 0, 1]
    assert r.rank.tolist() == [0, 1, 0, 1]
    # Query 7: nothing verified, so SG-PR order stays (30 inliers without passing count for nothing).
    assert r.score[2] > r.score[3]


def test_rerank_of_nothing_is_empty() -> None:
    idx, rank = rerank_by_geometry(Matches.empty(), np.zeros(0, bool), np.zeros(0, int), k=3)
    assert len(idx) == 0 and len(rank) == 0


def test_verified_confidence_orders_every_verified_match_above_every_unverified() -> None:
    score, ok = np.array([0.99, 0.01, 0.5]), np.array([False, True, True])
    conf = verified_confidence(score, ok, np.array([40, 8, 9]))
    assert conf[1] > conf[0] and conf[2] > conf[1]
    assert conf[0] < 0  # unverified: score - 1


def test_verified_protocol_is_reported_and_is_the_headline() -> None:
    # A straight road driven twice: keyframes 0..9 then 10..19 over the same places, 100 s later.
    xy = np.r_[np.c_[np.arange(10) * 5.0, np.zeros(10)], np.c_[np.arange(10) * 5.0, np.zeros(10)]]
    poses = np.repeat(np.eye(4)[None], 20, axis=0)
    poses[:, :2, 3] = xy
    stamps = np.r_[np.arange(10), 100 + np.arange(10)].astype(np.int64) * 1_000_000_000
    travelled = np.r_[np.arange(10) * 5.0, 1000 + np.arange(10) * 5.0]
    # SG-PR's best match is wrong for every query of the second pass (one place off = 5 m);
    # after verification it is right for 8 of the 10 and wrong, but unverified, for 2.
    sgpr_best = np.full(20, -1)
    sgpr_best[10:] = (np.arange(10) + 1) % 10
    sgpr_score = np.where(sgpr_best >= 0, 0.9, np.nan)
    ver_best = sgpr_best.copy()
    ver_best[10:18] = np.arange(8)
    ver_conf = np.where(ver_best >= 0, -0.1, np.nan)
    ver_conf[10:18] = 10.5
    rep = evaluate(sgpr_best, sgpr_score, poses, stamps, travelled, Window(), verified=(ver_best, ver_conf))
    s = rep.summary
    assert s["retrieval"]["f1_max"] == 0.0
    v = s["retrieval_verified"]
    assert v["precision_at_f1_max"] == 1.0
    assert abs(v["recall_at_f1_max"] - 0.8) < 1e-9
    assert abs(v["f1_max"] - 2 * 0.8 / 1.8) < 1e-9
    assert headline_f1(s) == v["f1_max"]
    assert set(rep.curves["protocol"]) == {"retrieval", "retrieval_verified"}
