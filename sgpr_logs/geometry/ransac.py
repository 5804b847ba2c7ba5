"""RANSAC of a rigid motion over same-class correspondences, for every pair of a shortlist at once.

Minimal samples are 2 nodes in the gravity-aligned plane (yaw and planar shift) or 3 in 3D, drawn
from each pair's own generator so that a pair's result does not depend on its batch. A rigid
motion keeps distances, so samples whose sides disagree are dropped before any pose is computed.
Every hypothesis is scored against its pair's correspondences in one matrix product per pair.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sgpr_logs.geometry.correspondences import Batch, exclusive_cumsum, sum_squares

MAX_SCORES = 1 << 21  # (hypothesis, correspondence) distances per scoring pass: 16 MB
TIE_M2 = 1e-7  # m^2: hypotheses whose squared errors differ by less than this are tied


def _lengths(cols: Sequence[np.ndarray], i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """|x_i - x_j| for coordinate columns `cols`, as sqrt(dx * dx + dy * dy [+ dz * dz])."""
    return np.sqrt(sum_squares([x[i] - x[j] for x in cols]))


def draw_samples(
    b: Batch, pairs: np.ndarray, seeds: Sequence, iterations: int, inlier_m: float, dim: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimal samples of `dim` correspondences per pair, `iterations * 4` drawn from the pair's
    own generator, of which the first `iterations` that pass the rigid-distance prefilter are kept
    (distinct query nodes, sides equal within `inlier_m` and longer than 2 `inlier_m`, so that
    they fix a pose). Returns (hypotheses per pair, query nodes (H, dim), match rows (H, dim))."""
    n_draw = iterations * 4  # oversample: the prefilter drops most draws
    draws = np.empty((len(pairs), n_draw, dim), dtype=np.int64)
    u = np.empty((len(pairs), n_draw, dim))
    for v, p in enumerate(pairs):
        rng = np.random.default_rng(seeds[p])
        draws[v] = rng.integers(0, b.n_cand[p], size=(n_draw, dim))
        u[v] = rng.random((n_draw, dim))
    seg = b.seg_base[pairs][:, None, None] + draws  # the segment of each drawn query node
    iq = b.seg_i[seg]
    jm = b.corr_m[b.seg_off[seg] + np.floor(u * b.seg_len[seg]).astype(np.int64)]
    qi = [iq[..., a].copy() for a in range(dim)]  # contiguous index arrays gather faster
    mj = [jm[..., a].copy() for a in range(dim)]
    q_cols = [b.xq[:, k].copy() for k in range(dim)]
    m_cols = [b.xm[:, k].copy() for k in range(dim)]
    good = np.ones(iq.shape[:2], dtype=bool)
    for a in range(dim):
        for c in range(a + 1, dim):
            dq, dm = _lengths(q_cols, qi[a], qi[c]), _lengths(m_cols, mj[a], mj[c])
            good &= (qi[a] != qi[c]) & (np.abs(dq - dm) < inlier_m) & (dq > 2.0 * inlier_m)
    good &= np.cumsum(good, axis=1) <= iterations  # the first `iterations` survivors
    hv, hd = np.nonzero(good)  # pair-major, draw order within a pair
    return np.bincount(hv, minlength=len(pairs)), iq[hv, hd], jm[hv, hd]


def hypotheses(
    pq: np.ndarray, pm: np.ndarray, iq: np.ndarray, jm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (H, D, D) and translation (H, D) mapping match points onto query points, from
    each sample's D pairs: in 2D the yaw between the two sides and the shift of their midpoints,
    in 3D Kabsch on the three pairs."""
    if pq.shape[1] == 2:
        vq = pq[iq[:, 1]] - pq[iq[:, 0]]
        vm = pm[jm[:, 1]] - pm[jm[:, 0]]
        ang = np.arctan2(vq[:, 1], vq[:, 0]) - np.arctan2(vm[:, 1], vm[:, 0])
        c, s = np.cos(ang), np.sin(ang)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        mq = 0.5 * (pq[iq[:, 0]] + pq[iq[:, 1]])
        mm = 0.5 * (pm[jm[:, 0]] + pm[jm[:, 1]])
        return rot, mq - np.einsum("hij,hj->hi", rot, mm)
    a, b = pm[jm], pq[iq]  # (H, 3, 3): sample, point, xyz
    ca, cb = a.mean(axis=1, keepdims=True), b.mean(axis=1, keepdims=True)
    h = np.einsum("hpi,hpj->hij", a - ca, b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", vt, u)))
    d[d == 0] = 1.0
    fix = np.tile(np.eye(3), (len(h), 1, 1))
    fix[:, 2, 2] = d
    rot = np.einsum("hji,hjk,hlk->hil", vt, fix, u)
    return rot, cb[:, 0] - np.einsum("hij,hj->hi", rot, ca[:, 0])


def _distance_terms(b: Batch, rot: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|q - R m - t|^2 = coef @ feat: per-correspondence features (F, C), per-hypothesis
    coefficients (H, F), from |q|^2 + |m|^2 + |t|^2 - 2 q.Rm - 2 t.q + 2 (R^T t).m. In 2D
    q.Rm = c (q.m) + s (q x m); in 3D it is sum R_ij q_i m_j."""
    dim = rot.shape[1]
    q = [b.xq[b.corr_i, k] for k in range(dim)]
    m = [b.xm[b.corr_m, k] for k in range(dim)]
    sq, tt = sum_squares([*q, *m]), sum_squares([t[:, k] for k in range(dim)])
    one, ones = np.ones_like(q[0]), np.ones(len(rot))
    if dim == 2:
        c, s = rot[:, 0, 0], rot[:, 1, 0]
        cross_f, cross_c = [q[0] * m[0] + q[1] * m[1], q[1] * m[0] - q[0] * m[1]], [-2 * c, -2 * s]
        rtt = [c * t[:, 0] + s * t[:, 1], c * t[:, 1] - s * t[:, 0]]
    else:
        cross_f = [q[i] * m[j] for i in range(dim) for j in range(dim)]
        cross_c = [-2 * rot[:, i, j] for i in range(dim) for j in range(dim)]
        rtt = [sum(rot[:, i, j] * t[:, i] for i in range(dim)) for j in range(dim)]  # R^T t
    feat = np.stack([sq, one, *cross_f, *q, *m])
    coef = np.stack([ones, tt, *cross_c, *(-2 * t[:, k] for k in range(dim)), *(2 * r for r in rtt)], 1)
    return feat, coef


def score_hypotheses(
    b: Batch, pairs: np.ndarray, n_hyp: np.ndarray, rot: np.ndarray, t: np.ndarray, inlier_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier count and summed squared error of every hypothesis: each query node's nearest
    same-class match node after the motion, an inlier when closer than `inlier_m`.

    The squared distance of every (hypothesis, correspondence of its pair) is one matrix product
    per pair (the square expanded), then a minimum per segment (one query node's candidates).
    """
    feat, coef = _distance_terms(b, rot, t)
    sizes = n_hyp * b.n_corr[pairs]
    hyp_base = exclusive_cumsum(n_hyp)
    near2 = []  # per (hypothesis, query node): the nearest same-class match node, squared
    bounds = np.flatnonzero(np.diff(np.cumsum(sizes) // MAX_SCORES)) + 1  # memory: pairs in groups
    for group in np.split(np.arange(len(pairs)), bounds):
        block = exclusive_cumsum(sizes[group])
        d2 = np.empty(int(sizes[group].sum()))
        starts = []
        for v, o in zip(group, block, strict=True):
            p, h0, h = pairs[v], hyp_base[v], n_hyp[v]
            a, n = b.corr_base[p], b.n_corr[p]
            np.matmul(coef[h0 : h0 + h], feat[:, a : a + n], out=d2[o : o + h * n].reshape(h, n))
            local = b.seg_off[b.seg_base[p] : b.seg_base[p] + b.n_cand[p]] - a
            starts.append((o + n * np.arange(h)[:, None] + local[None, :]).reshape(-1))
        near2.append(np.minimum.reduceat(d2, np.concatenate(starts)))
    near2 = np.maximum(np.concatenate(near2), 0.0)
    inl = near2 < inlier_m * inlier_m
    hyp_off = exclusive_cumsum(np.repeat(b.n_cand[pairs], n_hyp))
    return np.add.reduceat(inl, hyp_off, dtype=np.int64), np.add.reduceat(np.where(inl, near2, 0.0), hyp_off)


def pick_best(counts: np.ndarray, cost: np.ndarray, n_hyp: np.ndarray) -> np.ndarray:
    """Per pair, the index of the hypothesis kept: the most inliers, then the least squared error,
    where errors within `TIE_M2` of the least count as equal and the first drawn of them wins.

    Why the tolerance: two inliers fit a pose and its turn by 180 degrees about their midpoint
    exactly equally well (so can a symmetric layout), and the expanded-square errors then differ
    only by rounding (~1e-10 m^2), which would let BLAS kernels or batch shapes pick the pose.
    Draw order does not depend on them, so equal fits always give the same pose.
    """
    off = exclusive_cumsum(n_hyp)
    pair = np.repeat(np.arange(len(n_hyp)), n_hyp)
    at_top = counts == np.maximum.reduceat(counts, off)[pair]
    low = np.minimum.reduceat(np.where(at_top, cost, np.inf), off)
    tied = at_top & (cost <= low[pair] + TIE_M2)
    return np.minimum.reduceat(np.where(tied, np.arange(len(counts)), len(counts)), off)
