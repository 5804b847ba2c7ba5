"""The geometric check against a brute-force oracle written here: every 2-node hypothesis of small
graphs enumerated and scored by the inlier rule with plain distances. The package must draw only
such hypotheses, score them as the oracle does, keep an optimal one, break exact ties by draw
order, and recover known motions (reverse revisits included) the same way every time."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from sgpr_logs.geometry.correspondences import Batch
from sgpr_logs.geometry.ransac import TIE_M2, draw_samples, hypotheses, pick_best, score_hypotheses
from sgpr_logs.geometry_check import estimate_relative_pose, estimate_relative_poses


@dataclass(frozen=True)
class G:
    classes: np.ndarray
    centroids: np.ndarray
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))


def _rot(yaw: float) -> np.ndarray:
    return np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])


def _oracle_pose(q: G, m: G, i0: int, i1: int, j0: int, j1: int) -> tuple[np.ndarray, np.ndarray]:
    """The pose that turns side j0->j1 of the match onto side i0->i1 of the query, about midpoints."""
    vq = complex(*(q.centroids[i1, :2] - q.centroids[i0, :2]))
    vm = complex(*(m.centroids[j1, :2] - m.centroids[j0, :2]))
    R = _rot(np.angle(vq / vm))
    mid_q = (q.centroids[i0, :2] + q.centroids[i1, :2]) / 2
    mid_m = (m.centroids[j0, :2] + m.centroids[j1, :2]) / 2
    return R, mid_q - R @ mid_m


def _oracle_score(q: G, m: G, R: np.ndarray, t: np.ndarray, inlier_m: float) -> tuple[int, float, float]:
    """Inliers (query nodes whose nearest same-class match node, moved, is within `inlier_m`),
    their summed squared distance, and how close any nearest distance comes to the threshold."""
    moved = m.centroids[:, :2] @ R.T + t
    near = np.full(len(q.classes), np.inf)
    for i, (c, x) in enumerate(zip(q.classes, q.centroids[:, :2], strict=True)):
        same = moved[m.classes == c]
        if len(same):
            near[i] = min(np.hypot(*(x - y)) for y in same)
    inl = near < inlier_m
    return int(inl.sum()), float(np.sum(near[inl] ** 2)), float(np.min(np.abs(near - inlier_m)))


def _oracle_hypotheses(q: G, m: G, inlier_m: float) -> dict[tuple[int, int, int, int], tuple]:
    """Every minimal sample the rigid-distance rule admits (distinct query nodes, same-class
    partners, sides equal within `inlier_m` and longer than 2 `inlier_m`), keyed with i0 < i1."""
    out = {}
    xq, xm = q.centroids[:, :2], m.centroids[:, :2]
    for i0 in range(len(q.classes)):
        for i1 in range(i0 + 1, len(q.classes)):
            dq = np.hypot(*(xq[i0] - xq[i1]))
            for j0 in np.flatnonzero(m.classes == q.classes[i0]):
                for j1 in np.flatnonzero(m.classes == q.classes[i1]):
                    dm = np.hypot(*(xm[j0] - xm[j1]))
                    if abs(dq - dm) < inlier_m and dq > 2 * inlier_m:
                        out[(i0, i1, int(j0), int(j1))] = _oracle_pose(q, m, i0, i1, j0, j1)
    return out


def _small_pair(case: int) -> tuple[G, G]:
    """8-10 query nodes of 2-3 classes; the match either the query moved (noise, dropped nodes,
    strays) or an unrelated layout."""
    rng = np.random.default_rng(1000 + case)
    n, k = int(rng.integers(8, 11)), int(rng.integers(2, 4))
    q = G(rng.integers(0, k, n), np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(-1, 2, n)])
    if case % 3 == 2:
        m_n = int(rng.integers(6, 11))
        return q, G(rng.integers(0, k, m_n), np.c_[rng.uniform(-10, 10, (m_n, 2)), rng.uniform(-1, 2, m_n)])
    R, t = _rot(rng.uniform(-np.pi, np.pi)), rng.uniform(-3, 3, 2)
    keep = rng.random(n) > 0.25
    xm = (q.centroids[keep, :2] - t) @ R + rng.normal(0, 0.1, (keep.sum(), 2))  # xq = R xm + t
    extra = int(rng.integers(0, 4))
    xm = np.r_[xm, rng.uniform(-10, 10, (extra, 2))]
    cm = np.r_[q.classes[keep], rng.integers(0, k, extra)]
    return q, G(cm, np.c_[xm, rng.uniform(-1, 2, len(cm))])


def _ransac_stage(q: G, m: G, seed, iterations: int, inlier_m: float):
    """The package's hypotheses of one pair, their scores and its pick."""
    b = Batch.build(q, [m])
    pairs = np.array([0])
    n_hyp, iq, jm = draw_samples(b, pairs, [seed], iterations, inlier_m, 2)
    rot, t = hypotheses(b.xq[:, :2], b.xm[:, :2], iq, jm)
    counts, cost = score_hypotheses(b, pairs, n_hyp, rot, t, inlier_m)
    return iq, jm, rot, t, counts, cost, int(pick_best(counts, cost, n_hyp)[0])


def _key(i: np.ndarray, j: np.ndarray) -> tuple[int, int, int, int]:
    """A sample as the oracle keys it: the same sample either way round."""
    a, b = (0, 1) if i[0] < i[1] else (1, 0)
    return int(i[a]), int(i[b]), int(j[a]), int(j[b])


@pytest.mark.parametrize("case", range(12))
def test_ransac_keeps_an_optimal_hypothesis_of_all_there_are(case: int) -> None:
    q, m = _small_pair(case)
    inlier_m = 1.0
    everything = _oracle_hypotheses(q, m, inlier_m)
    assert everything, "the case has no admissible sample: pick another"
    scores = {k: _oracle_score(q, m, *pose, inlier_m) for k, pose in everything.items()}
    top = max(s[0] for s in scores.values())
    least = min(s[1] for s in scores.values() if s[0] == top)
    # Enough draws that every admissible sample comes up (a few hundred exist).
    iq, jm, rot, t, counts, cost, best = _ransac_stage(q, m, (case, 3), 5000, inlier_m)
    drawn = {_key(i, j) for i, j in zip(iq, jm, strict=True)}
    assert drawn <= set(everything)  # only admissible samples
    assert len(drawn) == len(everything)
    for h in range(0, len(iq), 7):
        R, tt = everything[_key(iq[h], jm[h])]
        assert np.allclose(rot[h], R, atol=1e-9) and np.allclose(t[h], tt, atol=1e-9)
        n_in, sq, margin = scores[_key(iq[h], jm[h])]
        if margin > 1e-6:  # no distance on the threshold, where rounding may decide
            assert counts[h] == n_in
            assert cost[h] == pytest.approx(sq, abs=1e-6)
    assert counts[best] == top
    assert cost[best] == pytest.approx(least, abs=1e-6)


@pytest.mark.parametrize("case", [c for c in range(12) if c % 3 != 2])
def test_the_whole_check_keeps_what_the_best_hypothesis_explains(case: int) -> None:
    """Refinement starts from an optimal hypothesis and, on a real revisit, loses none of its inliers."""
    q, m = _small_pair(case)
    top = max(_oracle_score(q, m, *pose, 1.0)[0] for pose in _oracle_hypotheses(q, m, 1.0).values())
    r = estimate_relative_pose(q, m, min_inliers=3, iterations=5000, seed=(case, 3))
    assert r.ok
    n_in, _, _ = _oracle_score(q, m, r.T_query_match[:2, :2], r.T_query_match[:2, 3], 1.0)
    assert n_in >= top and r.inliers >= top


def _seen_from(q: G, yaw_deg: float, t, rng, noise: float = 0.05, drop: float = 0.3, extra: int = 10) -> G:
    """The query's nodes seen from a keyframe at (yaw, t) in the query frame: noisy, some lost, strays."""
    R = np.eye(3)
    R[:2, :2] = _rot(np.radians(yaw_deg))
    xm = (q.centroids - np.asarray(t)) @ R + rng.normal(0, noise, q.centroids.shape)
    keep = rng.random(len(xm)) > drop
    strays = np.c_[rng.uniform(-30, 30, (extra, 2)), rng.uniform(-1.5, 3, extra)]
    return G(np.r_[q.classes[keep], rng.integers(0, 12, extra)], np.r_[xm[keep], strays])


def _town_block(seed: int, n: int = 50) -> G:
    rng = np.random.default_rng(seed)
    return G(rng.integers(0, 12, n), np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-1.5, 3, n)])


def test_known_motions_and_reverse_revisits_are_recovered() -> None:
    """Revisits driven the same way and the other way round (yaw near 180 degrees), with noise and
    strays, side by side with unrelated places in one shortlist."""
    rng = np.random.default_rng(11)
    q = _town_block(7)
    motions = [(3.0, [1.0, -0.5, 0.1]), (178.0, [-2.0, 1.0, 0.0]), (-176.5, [0.5, 2.5, -0.2])]
    motions += [(180.0, [0, 0, 0]), (-90.0, [2.0, 2.0, 0.0]), (-179.9, [-1.0, -1.5, 0.3])]
    matches = [_seen_from(q, yaw, t, rng) for yaw, t in motions] + [_town_block(s) for s in (40, 41)]
    got = estimate_relative_poses(q, matches, [(5, k) for k in range(len(matches))], max_offset_m=3.5)
    for (yaw, t), r in zip(motions, got[: len(motions)], strict=True):
        assert r.ok and r.inliers >= 25
        assert np.allclose(r.T_query_match[:3, 3], t, atol=0.1)
        assert np.allclose(r.T_query_match[:2, :2], _rot(np.radians(yaw)), atol=0.01)
        assert r.residual < 0.15
    assert not any(r.ok for r in got[len(motions) :])


def _two_point_ties(n_cases: int):
    """Places where only two same-class nodes can agree, about equally far apart in both graphs:
    the pose and its turn by 180 degrees about their midpoint fit exactly equally well."""
    for case in range(n_cases):
        rng = np.random.default_rng(case)
        xq = np.c_[rng.uniform(-30, 30, (8, 2)), rng.uniform(-1, 2, 8)]
        xm = np.c_[rng.uniform(-30, 30, (8, 2)), rng.uniform(-1, 2, 8)]
        cq = np.r_[0, 0, rng.integers(1, 4, 6)]
        cm = np.r_[0, 0, cq[2:5], rng.integers(4, 6, 3)]
        gap = np.linalg.norm(xq[0, :2] - xq[1, :2]) + rng.uniform(-0.5, 0.5)
        ang = rng.uniform(0, 2 * np.pi)
        xm[1, :2] = xm[0, :2] + gap * np.array([np.cos(ang), np.sin(ang)])
        yield G(cq, xq), G(cm, xm), case


def test_equal_fits_go_to_the_first_drawn_whatever_the_rounding() -> None:
    """The tie rule: most inliers, least squared error, errors within TIE_M2 equal, first drawn
    wins. Checked against the oracle's own scores, and against the package's scores shaken by
    more than the rounding another BLAS kernel could add: the pick must not move."""
    turned = 0
    shake = np.random.default_rng(0)
    for q, m, case in _two_point_ties(15):
        iq, _, rot, t, counts, cost, best = _ransac_stage(q, m, (case, 1), 100, 1.0)
        if len(iq) == 0:
            continue
        oracle = [_oracle_score(q, m, rot[h], t[h], 1.0) for h in range(len(iq))]
        n_in = np.array([o[0] for o in oracle])
        sq = np.array([o[1] for o in oracle])
        top = n_in == n_in.max()
        gap = sq - sq[top].min()
        assert not np.any(top & (np.abs(gap - TIE_M2) < 1e-9))  # nothing on the tolerance's edge
        expected = int(np.flatnonzero(top & (gap <= TIE_M2))[0])
        assert best == expected
        for _ in range(5):
            noisy = cost + shake.uniform(-1e-9, 1e-9, len(cost))
            assert pick_best(counts, noisy, np.array([len(cost)]))[0] == expected
        tied = np.flatnonzero(top & (gap <= TIE_M2))
        turned += bool(np.any((rot[tied] @ rot[expected].T)[:, 0, 0] < -0.99))  # a turn by 180 degrees
    assert turned >= 3  # the cases do hold poses that tie with their turn by 180 degrees


def test_same_input_same_output() -> None:
    rng = np.random.default_rng(3)
    q = _town_block(2, 40)
    matches = [_seen_from(q, yaw, [1.0, 0.5, 0.0], rng) for yaw in (0.0, 120.0, 180.0)] + [_town_block(9)]
    ties = [m for _, m, _ in _two_point_ties(4)]
    tq = next(_two_point_ties(1))[0]
    seeds = [(1, k) for k in range(len(matches))]
    for query, graphs, s in ((q, matches, seeds), (tq, ties, [(0, k) for k in range(4)])):
        a = estimate_relative_poses(query, graphs, s, min_inliers=2)
        b = estimate_relative_poses(query, graphs, s, min_inliers=2)
        for x, y in zip(a, b, strict=True):
            assert (x.ok, x.inliers) == (y.ok, y.inliers)
            assert np.array_equal(x.T_query_match, y.T_query_match, equal_nan=True)
            assert np.array_equal(x.residual, y.residual, equal_nan=True)
