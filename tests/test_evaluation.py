"""Evaluation against a hand-made ground truth whose precision and recall are known by hand."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from sgpr_logs.evaluation import PairAccumulator, Window, curve_from_predictions, evaluate, retrieval_protocol

# Eight keyframes on a line: 4, 5 and 7 revisit 0, 1 and 2 (1 m off); 6 is somewhere new.
XY = np.array([[0, 0], [100, 0], [200, 0], [300, 0], [1, 0], [101, 0], [500, 0], [201, 0]], dtype=float)
STAMPS = np.arange(8, dtype=np.int64) * 60 * 1_000_000_000  # a minute apart: every window is passed
TRAVELLED = np.arange(8) * 100.0
WINDOW = Window(
    time_window_s=30, distance_window_m=30, revisit_radius_m=3, negative_radius_m=20, pair_time_gap_s=30
)
# Best match and score per query (-1: no eligible match for the first keyframe).
BEST = np.array([-1, 0, 1, 0, 0, 3, 2, 2])
SCORE = np.array([np.nan, 0.2, 0.1, 0.3, 0.9, 0.8, 0.7, 0.6])


def _gt() -> np.ndarray:
    T = np.tile(np.eye(4), (8, 1, 1))
    T[:, :2, 3] = XY
    return T


def test_retrieval_protocol_known_precision_recall() -> None:
    r = retrieval_protocol(BEST, SCORE, np.c_[XY, np.zeros(8)], STAMPS, TRAVELLED, WINDOW)
    assert list(np.flatnonzero(r.revisit)) == [4, 5, 7]
    assert list(np.flatnonzero(r.correct)) == [4, 7]
    m = r.curve.metrics()
    # Sorted: 0.9 TP, 0.8 FP, 0.7 FP, 0.6 TP, then three FPs; 3 revisits.
    assert m["positives"] == 3
    assert m["f1_max"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert m["precision_at_f1_max"] == pytest.approx(0.5)
    assert m["recall_at_f1_max"] == pytest.approx(2 / 3)
    assert m["threshold_at_f1_max"] == pytest.approx(0.6)
    assert m["recall_at_100_precision"] == pytest.approx(1 / 3)
    assert m["average_precision"] == pytest.approx(1 / 3 * 1.0 + 1 / 3 * 0.5)
    assert list(r.curve.tp) == [1, 1, 1, 2, 2, 2, 2] and list(r.curve.fp) == [0, 1, 2, 2, 3, 4, 5]


def test_revisit_needs_the_match_outside_the_window() -> None:
    # The same positions but 4 comes 10 s after 0: inside the time window, so not a revisit.
    stamps = np.array([0, 1, 2, 3, 10, 70, 130, 190], dtype=np.int64) * 1_000_000_000
    r = retrieval_protocol(BEST, SCORE, np.c_[XY, np.zeros(8)], stamps, TRAVELLED, WINDOW)
    assert not r.revisit[4] and r.revisit[5] and r.revisit[7]


def _pair_scores() -> np.ndarray:
    S = np.full((8, 8), 0.1)
    S[4, 0], S[5, 1], S[7, 2] = 0.9, 0.5, 0.4  # the three positives
    S[6, 3] = 0.6  # one strong negative
    return S


def test_pair_protocol_known_precision_recall() -> None:
    acc = PairAccumulator(np.c_[XY, np.zeros(8)], STAMPS, WINDOW)
    S = _pair_scores()
    for q0, q1 in ((0, 3), (3, 8)):  # in blocks, as the pipeline feeds it
        acc.add_block(np.arange(q0, q1), np.arange(q1), S[q0:q1, :q1])
    c = acc.curve()
    assert c.positives == 3 and acc.negatives == 28 - 3
    m = c.metrics()
    assert m["f1_max"] == pytest.approx(2 * 0.75 / 1.75)
    assert m["threshold_at_f1_max"] == pytest.approx(0.4)
    assert m["recall_at_100_precision"] == pytest.approx(1 / 3)
    assert m["average_precision"] == pytest.approx((1 + 2 / 3 + 0.75) / 3)


def test_pair_protocol_drops_pairs_close_in_time() -> None:
    stamps = np.arange(8, dtype=np.int64) * 10 * 1_000_000_000  # 10 s apart
    acc = PairAccumulator(np.c_[XY, np.zeros(8)], stamps, WINDOW)
    acc.add_block(np.arange(8), np.arange(8), _pair_scores())
    # (4, 0) is 40 s apart and (5, 1) 40 s, (7, 2) 50 s: kept; pairs < 30 s apart are dropped.
    assert acc.curve().positives == 3
    n_far = sum(1 for i in range(8) for j in range(i) if (i - j) * 10 >= 30)
    assert acc.negatives == n_far - 3


def test_curve_ties_share_one_threshold() -> None:
    c = curve_from_predictions(np.array([0.5, 0.5, 0.2]), np.array([True, False, True]), 2)
    assert list(c.threshold) == [0.5, 0.2] and list(c.tp) == [1, 2] and list(c.fp) == [1, 1]


def test_evaluate_writes_report_and_checks_accepted_loops(tmp_path) -> None:
    gt = _gt()
    acc = PairAccumulator(gt[:, :3, 3], STAMPS, WINDOW)
    acc.add_block(np.arange(8), np.arange(8), _pair_scores())
    rel = np.linalg.inv(gt[4]) @ gt[0]
    cand = pd.DataFrame(
        {
            "query_index": [4, 6],
            "match_index": [0, 2],
            "accepted": [True, True],
            "x": [rel[0, 3] + 0.2, np.nan],
            "y": [0.0, np.nan],
            "z": [0.0, np.nan],
            "qx": [0.0, np.nan],
            "qy": [0.0, np.nan],
            "qz": [0.0, np.nan],
            "qw": [1.0, np.nan],
        }
    )
    rep = evaluate(BEST, SCORE, gt, STAMPS, TRAVELLED, WINDOW, pairs=acc, candidates=cand, threshold=0.65)
    s = rep.summary
    assert s["accepted"]["true_positives"] == 1 and s["accepted"]["false_positives"] == 1
    assert s["accepted"]["relative_pose_median_translation_error_m"] == pytest.approx(0.2)
    # Of the revisits 4, 5, 7 only 4 has an accepted true loop within 5 m of travel.
    assert s["accepted"]["revisits_covered"] == pytest.approx(1 / 3)
    assert list(np.flatnonzero(rep.loops.missed)) == [5, 7] and list(rep.loops.true) == [True, False]
    at = s["retrieval"]["at_threshold"]
    assert (at["true_positives"], at["false_positives"], at["missed_revisits"]) == (1, 2, 2)
    files = rep.write(tmp_path / "evaluation", threshold=0.65)
    names = sorted(p.name for p in files)
    assert names == ["pr_curve.csv", "pr_curve.png", "summary.json", "trajectory_loops.png"]
    for p in files:
        assert p.stat().st_size > 0
    assert (tmp_path / "evaluation" / "pr_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    loaded = json.loads((tmp_path / "evaluation" / "summary.json").read_text())
    assert loaded["pair"]["f1_max"] == pytest.approx(2 * 0.75 / 1.75)
    curve = pd.read_csv(tmp_path / "evaluation" / "pr_curve.csv")
    assert set(curve["protocol"]) == {"retrieval", "pair"}
    assert list(tmp_path.joinpath("evaluation").glob(".*")) == []
