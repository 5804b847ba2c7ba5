"""Least-squares refinement of each pair's best hypothesis on its inliers, all pairs at once.

A minimal sample fixes a pose from 2 or 3 nodes, each with its clustering noise; refitting on all
the nodes it explains, and re-associating, is what makes the pose worth writing out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sgpr_logs.geometry.correspondences import Batch, exclusive_cumsum, ranges, segment_argmin, sum_squares

ROUNDS = 3  # associate, refit; the inlier set settles within a few rounds


def rotate(rot: np.ndarray, cols: Sequence[np.ndarray]) -> list[np.ndarray]:
    """R x for points given as coordinate columns, with `rot` (N, D, D) one rotation per point."""
    dim = len(cols)
    out = []
    for i in range(dim):
        acc = cols[0] * rot[:, i, 0]
        for j in range(1, dim):
            acc = acc + cols[j] * rot[:, i, j]
        out.append(acc)
    return out


def _fit(
    w: np.ndarray, src: list[np.ndarray], dst: list[np.ndarray], V: int
) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch per pair: R, t minimising |R src + t - dst| over the points of each pair `w`
    (closed form with atan2 in 2D, SVD in 3D)."""
    dim = len(src)
    n = np.maximum(np.bincount(w, minlength=V), 1)
    cs = [np.bincount(w, x, V) / n for x in src]
    cd = [np.bincount(w, x, V) / n for x in dst]
    a = [x - c[w] for x, c in zip(src, cs, strict=True)]
    g = [x - c[w] for x, c in zip(dst, cd, strict=True)]
    if dim == 2:
        cross, dot = a[0] * g[1] - a[1] * g[0], a[0] * g[0] + a[1] * g[1]
        ang = np.arctan2(np.bincount(w, cross, V), np.bincount(w, dot, V))
        c, s = np.cos(ang), np.sin(ang)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    else:
        rows = [[np.bincount(w, a[i] * g[j], V) for j in range(dim)] for i in range(dim)]
        h = np.stack([np.stack(r, -1) for r in rows], -2)  # cross-covariance per pair
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", vt, u)))
        d[d == 0] = 1.0
        fix = np.tile(np.eye(dim), (V, 1, 1))
        fix[:, -1, -1] = d
        rot = np.einsum("hji,hjk,hlk->hil", vt, fix, u)
    t = np.stack([x - y for x, y in zip(cd, rotate(rot, cs), strict=True)], -1)
    return rot, t


def refine(
    b: Batch, pairs: np.ndarray, rot: np.ndarray, t: np.ndarray, inlier_m: float, need: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Associate each query node with its nearest same-class match node under the pose, refit on
    the inliers, `ROUNDS` times; a pair keeps its last association of at least `need` inliers.
    Returns the refined rotations (V, D, D) and translations (V, D) and, per kept inlier, its
    pair's slot, query node and match row."""
    dim = rot.shape[1]
    V = len(pairs)
    slot = np.full(len(b.km), -1)
    slot[pairs] = np.arange(V)
    segs = ranges(b.seg_base[pairs], b.n_cand[pairs])  # segments of these pairs
    s_len = b.seg_len[segs]
    corr = ranges(b.seg_off[segs], s_len)
    sub_off = exclusive_cumsum(s_len)
    sv = slot[b.seg_pair[segs]]  # slot of each segment
    cv = np.repeat(sv, s_len)  # ... and of each correspondence
    cq = [b.xq[b.corr_i[corr], k] for k in range(dim)]
    cm = [b.xm[b.corr_m[corr], k] for k in range(dim)]
    dq = [b.xq[b.seg_i[segs], k] for k in range(dim)]  # each segment's query node
    active = np.ones(V, dtype=bool)
    last = np.full(V, -1)  # the last round whose association a pair kept
    kept_inl, kept_at = [], []
    for it in range(ROUNDS):
        moved = rotate(rot[cv], cm)
        d2 = sum_squares([cq[k] - (moved[k] + t[cv, k]) for k in range(dim)])
        near, at = segment_argmin(np.sqrt(d2), sub_off, s_len)
        inl = near < inlier_m
        active &= np.bincount(sv[inl], minlength=V) >= need
        if not active.any():
            break
        last[active] = it
        kept_inl.append(inl)
        kept_at.append(at)
        use = inl & active[sv]
        new_rot, new_t = _fit(sv[use], [x[at[use]] for x in cm], [x[use] for x in dq], V)
        rot = np.where(active[:, None, None], new_rot, rot)
        t = np.where(active[:, None], new_t, t)
    if not kept_inl:
        empty = np.zeros(0, dtype=np.int64)
        return rot, t, empty, empty, empty
    pick = np.maximum(last[sv], 0)
    sel = np.stack(kept_inl)[pick, np.arange(len(segs))] & (last[sv] >= 0)
    at = np.stack(kept_at)[pick, np.arange(len(segs))]
    return rot, t, sv[sel], b.seg_i[segs[sel]], b.corr_m[corr[at[sel]]]
