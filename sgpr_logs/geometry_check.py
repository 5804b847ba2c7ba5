"""Geometric verification of a candidate: the relative pose of the match in the query frame.

Correspondences are node pairs of the same class; RANSAC over minimal samples (2 nodes in the
gravity-aligned plane, or 3 in 3D) with a rigid-distance prefilter, every hypothesis scored at once
as arrays, then least-squares refinement (Kabsch) on the inliers. A candidate whose best hypothesis
explains too few nodes is rejected: the network alone cannot tell look-alike blocks apart, the
layout of the nodes can. Seeded per (query, match) so results do not depend on processing order.

`estimate_relative_pose` checks one pair and is the reference; `estimate_relative_poses` checks one
query against its whole shortlist with the same draws and results, but in a few array passes: the
graphs are small, so per-pair work is numpy call overhead, not arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 256  # hypotheses scored per array pass (bounds memory at ~_CHUNK x 100 x 100 floats)
_MAX_SCORES = 1 << 21  # (hypothesis, correspondence) distances per batched pass: 16 MB
_TIE_M2 = 1e-7  # m^2: costs closer than this are rescored exactly (expanded squares lose ~1e-10)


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


def _gravity(graph) -> np.ndarray:
    g = getattr(graph, "gravity_rotation", None)
    return np.eye(3) if g is None else np.asarray(g, dtype=np.float64)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R src + t - dst| (rows are points, any dimension)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    fix = np.eye(src.shape[1])
    fix[-1, -1] = d
    r = vt.T @ fix @ u.T
    return r, cd - r @ cs


def _hypotheses_2d(
    pq: np.ndarray, pm: np.ndarray, iq: np.ndarray, jm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (H, 2, 2) and translation (H, 2) mapping match xy onto query xy from 2 pairs each."""
    vq = pq[iq[:, 1]] - pq[iq[:, 0]]
    vm = pm[jm[:, 1]] - pm[jm[:, 0]]
    ang = np.arctan2(vq[:, 1], vq[:, 0]) - np.arctan2(vm[:, 1], vm[:, 0])
    c, s = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    mq = 0.5 * (pq[iq[:, 0]] + pq[iq[:, 1]])
    mm = 0.5 * (pm[jm[:, 0]] + pm[jm[:, 1]])
    return rot, mq - np.einsum("hij,hj->hi", rot, mm)


def _hypotheses_3d(
    pq: np.ndarray, pm: np.ndarray, iq: np.ndarray, jm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched Kabsch on 3 pairs each: rotation (H, 3, 3), translation (H, 3)."""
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


def _nearest_same_class(pq, cq, moved, cm) -> tuple[np.ndarray, np.ndarray]:
    """For hypotheses' moved match points (H, Km, D): per query node the nearest same-class match
    node distance (H, Kq) and its index."""
    d = np.linalg.norm(pq[None, :, None, :] - moved[:, None, :, :], axis=-1)  # (H, Kq, Km)
    d = np.where((cq[:, None] == cm[None, :])[None], d, np.inf)
    j = np.argmin(d, axis=2)
    return np.take_along_axis(d, j[..., None], axis=2)[..., 0], j


def estimate_relative_pose(
    query_graph,
    match_graph,
    *,
    mode: str = "2d",
    inlier_m: float = 1.0,
    iterations: int = 200,
    min_inliers: int = 6,
    min_inlier_ratio: float = 0.0,
    max_offset_m: float | None = None,
    seed: int | tuple[int, ...] = 0,
) -> RelativePose:
    """RANSAC over class-consistent node correspondences.

    `ok` when at least `min_inliers` nodes, and at least `min_inlier_ratio` of the smaller graph's
    nodes, agree, and (with `max_offset_m`) the match lies within that planar distance of the
    query: two keyframes of one street a few metres apart are geometrically consistent too, and
    it is the estimated offset, not the node count, that tells a revisit from its neighbours.
    """
    cq = np.asarray(query_graph.classes, dtype=np.int64)
    cm = np.asarray(match_graph.classes, dtype=np.int64)
    gq, gm = _gravity(query_graph), _gravity(match_graph)
    # Work in each graph's gravity-aligned frame, so that 2D means yaw + planar shift.
    xq = np.asarray(query_graph.centroids, dtype=np.float64) @ gq.T
    xm = np.asarray(match_graph.centroids, dtype=np.float64) @ gm.T
    dim = 2 if mode == "2d" else 3
    need = dim  # points per minimal sample
    shared = np.isin(cq, cm)
    cand_q = np.flatnonzero(shared)
    if len(cand_q) < max(need, min_inliers) or len(cm) < need:
        return RelativePose.failed()
    rng = np.random.default_rng(seed)
    # Match nodes grouped by class, so a same-class partner is one random offset away.
    order_m = np.argsort(cm, kind="stable")
    classes, start, count = np.unique(cm[order_m], return_index=True, return_counts=True)
    pos = np.searchsorted(classes, cq)

    pq, pm = xq[:, :dim], xm[:, :dim]
    n_draw = iterations * 4  # oversample: the rigid-distance prefilter drops most draws
    iq = cand_q[rng.integers(0, len(cand_q), size=(n_draw, need))]
    distinct = np.ones(n_draw, dtype=bool)
    for a in range(need):
        for b in range(a + 1, need):
            distinct &= iq[:, a] != iq[:, b]
    u = rng.random((n_draw, need))
    jm = order_m[start[pos[iq]] + np.floor(u * count[pos[iq]]).astype(np.int64)]
    # A rigid motion keeps distances: drop samples whose sides disagree or are too short to fix a pose.
    good = distinct.copy()
    for a in range(need):
        for b in range(a + 1, need):
            dq = np.linalg.norm(pq[iq[:, a]] - pq[iq[:, b]], axis=1)
            dm = np.linalg.norm(pm[jm[:, a]] - pm[jm[:, b]], axis=1)
            good &= (np.abs(dq - dm) < inlier_m) & (dq > 2.0 * inlier_m)
    iq, jm = iq[good][:iterations], jm[good][:iterations]
    if len(iq) == 0:
        return RelativePose.failed()

    hyp = _hypotheses_2d if dim == 2 else _hypotheses_3d
    best_count, best_cost, best = -1, np.inf, None
    for h0 in range(0, len(iq), _CHUNK):
        rot, t = hyp(pq, pm, iq[h0 : h0 + _CHUNK], jm[h0 : h0 + _CHUNK])
        moved = np.einsum("hij,mj->hmi", rot, pm) + t[:, None, :]
        dist, _ = _nearest_same_class(pq, cq, moved, cm)
        inl = dist < inlier_m
        counts = inl.sum(axis=1)
        cost = np.where(inl, dist**2, 0.0).sum(axis=1)
        # Most inliers; ties broken by the smaller squared error, then by draw order.
        k = int(np.lexsort((np.arange(len(counts)), cost, -counts))[0])
        if counts[k] > best_count or (counts[k] == best_count and cost[k] < best_cost):
            best_count, best_cost, best = int(counts[k]), float(cost[k]), (rot[k], t[k])
    assert best is not None  # len(iq) > 0: the first hypothesis always beats best_count = -1
    rot, t = best

    # Refine on the inliers with least squares, re-associating twice.
    pairs_q = pairs_m = np.zeros(0, dtype=np.int64)
    for _ in range(3):
        moved = (pm @ rot.T + t)[None]
        dist, j = _nearest_same_class(pq, cq, moved, cm)
        inl = dist[0] < inlier_m
        if inl.sum() < need:
            break
        pairs_q, pairs_m = np.flatnonzero(inl), j[0][inl]
        rot, t = _kabsch(pm[pairs_m], pq[pairs_q])
    if len(pairs_q) < need:
        return RelativePose.failed()

    T2 = np.eye(4)
    if dim == 2:
        T2[:2, :2] = rot
        T2[:2, 3] = t
        T2[2, 3] = float(np.median(xq[pairs_q, 2] - xm[pairs_m, 2]))
    else:
        T2[:3, :3] = rot
        T2[:3, 3] = t
    # Residual in 3D with the full transform, over the refined correspondences.
    res = xq[pairs_q] - (xm[pairs_m] @ T2[:3, :3].T + T2[:3, 3])
    residual = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    Gq, Gm = np.eye(4), np.eye(4)
    Gq[:3, :3], Gm[:3, :3] = gq, gm
    T = Gq.T @ T2 @ Gm  # back from the gravity-aligned frames to the sensor frames
    n_in = len(pairs_q)
    ok = n_in >= min_inliers and n_in >= min_inlier_ratio * min(len(cq), len(cm))
    if max_offset_m is not None:
        ok = ok and float(np.hypot(T2[0, 3], T2[1, 3])) <= max_offset_m
    return RelativePose(ok, T, n_in, residual)


def _exclusive_cumsum(n: np.ndarray) -> np.ndarray:
    out = np.zeros(len(n), dtype=np.int64)
    np.cumsum(n[:-1], out=out[1:])
    return out


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated `arange(s, s + n)` for each (s, n)."""
    total = int(lengths.sum())
    return np.repeat(starts - _exclusive_cumsum(lengths), lengths) + np.arange(total)


def _segment_argmin(d: np.ndarray, seg_off: np.ndarray, seg_len: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per contiguous segment the smallest value and the first position holding it (argmin's tie rule)."""
    low = np.minimum.reduceat(d, seg_off)
    at = np.where(d == np.repeat(low, seg_len), np.arange(len(d)), len(d))
    return low, np.minimum.reduceat(at, seg_off)


@dataclass(frozen=True)
class _Batch:
    """One query and its matches in the gravity frames, with their same-class correspondences.

    A segment is a (pair, query node) with at least one match node of its class; its
    correspondences are those match nodes in ascending row order: the class group the single-pair
    check draws from and the candidates of its nearest search. Segments run pair by pair, query
    node by query node, and correspondences segment by segment.
    """

    xq: np.ndarray  # (Kq, 3)
    cq: np.ndarray
    xm: np.ndarray  # (sum Km, 3): all match graphs, one after the other
    cms: list[np.ndarray]
    km: np.ndarray  # (P,) nodes per match graph
    moff: np.ndarray  # (P,) first row of each match graph in `xm`
    n_cand: np.ndarray  # (P,) segments per pair: query nodes whose class the match has
    seg_base: np.ndarray  # (P,) first segment of each pair
    seg_pair: np.ndarray  # per segment: its pair
    seg_i: np.ndarray  # ... its query node
    seg_len: np.ndarray  # ... its number of correspondences
    seg_off: np.ndarray  # ... its first correspondence
    corr_m: np.ndarray  # per correspondence: its match row in `xm`
    corr_i: np.ndarray  # ... its query node
    n_corr: np.ndarray  # (P,) correspondences per pair
    corr_base: np.ndarray  # (P,) first correspondence of each pair

    @staticmethod
    def build(query_graph, match_graphs) -> _Batch:
        cq = np.asarray(query_graph.classes, dtype=np.int64).reshape(-1)
        xq = np.asarray(query_graph.centroids, dtype=np.float64).reshape(-1, 3) @ _gravity(query_graph).T
        cms = [np.asarray(g.classes, dtype=np.int64).reshape(-1) for g in match_graphs]
        xm = np.concatenate(
            [np.asarray(g.centroids, dtype=np.float64).reshape(-1, 3) @ _gravity(g).T for g in match_graphs]
        )
        P, kq = len(match_graphs), len(cq)
        km = np.array([len(c) for c in cms], dtype=np.int64)
        codes, inv = np.unique(np.concatenate([cq, *cms]), return_inverse=True)
        nc = len(codes)
        key_m = np.repeat(np.arange(P), km) * nc + inv[kq:]  # (pair, class) of each match row
        order_m = np.argsort(key_m, kind="stable")  # match rows by (pair, class, row)
        per_key = np.bincount(key_m, minlength=P * nc)
        key_q = (np.arange(P)[:, None] * nc + inv[:kq][None, :]).reshape(-1)  # (pair, query node)
        n_pi = per_key[key_q]
        cand = n_pi > 0
        n_cand = cand.reshape(P, kq).sum(axis=1)
        seg_i = np.tile(np.arange(kq), P)[cand]
        seg_len = n_pi[cand]
        seg_pair = np.repeat(np.arange(P), kq)[cand]
        corr_m = order_m[_ranges(_exclusive_cumsum(per_key)[key_q[cand]], seg_len)]
        corr_seg = np.repeat(np.arange(len(seg_len)), seg_len)
        n_corr = np.bincount(seg_pair[corr_seg], minlength=P)
        return _Batch(
            xq=xq,
            cq=cq,
            xm=xm,
            cms=cms,
            km=km,
            moff=_exclusive_cumsum(km),
            n_cand=n_cand,
            seg_base=_exclusive_cumsum(n_cand),
            seg_pair=seg_pair,
            seg_i=seg_i,
            seg_len=seg_len,
            seg_off=_exclusive_cumsum(seg_len),
            corr_m=corr_m,
            corr_i=seg_i[corr_seg],
            n_corr=n_corr,
            corr_base=_exclusive_cumsum(n_corr),
        )


def _draw_samples(
    b: _Batch, pairs: np.ndarray, seeds: list, iterations: int, inlier_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The single-pair check's minimal samples of each pair, from its own generator, after the same
    rigid-distance prefilter: (n_hyp per pair, query nodes (H, 2), match rows (H, 2))."""
    n_draw = iterations * 4
    draws = np.empty((len(pairs), n_draw, 2), dtype=np.int64)
    u = np.empty((len(pairs), n_draw, 2))
    for v, p in enumerate(pairs):
        rng = np.random.default_rng(seeds[p])
        draws[v] = rng.integers(0, b.n_cand[p], size=(n_draw, 2))
        u[v] = rng.random((n_draw, 2))
    seg = b.seg_base[pairs][:, None, None] + draws  # the segment of each drawn query node
    iq = b.seg_i[seg]
    jm = b.corr_m[b.seg_off[seg] + np.floor(u * b.seg_len[seg]).astype(np.int64)]
    i0, i1 = np.moveaxis(iq, 2, 0).copy()  # contiguous index arrays gather faster
    j0, j1 = np.moveaxis(jm, 2, 0).copy()
    # The single-pair check's norms, bit for bit: sqrt(x * x + y * y).
    nqx, nqy = b.xq[:, :2].T.copy()
    nmx, nmy = b.xm[:, :2].T.copy()
    ax, ay = nqx[i0] - nqx[i1], nqy[i0] - nqy[i1]
    bx, by = nmx[j0] - nmx[j1], nmy[j0] - nmy[j1]
    dq, dm = np.sqrt(ax * ax + ay * ay), np.sqrt(bx * bx + by * by)
    good = (i0 != i1) & (np.abs(dq - dm) < inlier_m) & (dq > 2.0 * inlier_m)
    good &= np.cumsum(good, axis=1) <= iterations  # the first `iterations` survivors
    hv, hd = np.nonzero(good)  # pair-major, draw order within a pair
    return np.bincount(hv, minlength=len(pairs)), iq[hv, hd], jm[hv, hd]


def _score_hypotheses(
    b: _Batch, pairs: np.ndarray, n_hyp: np.ndarray, c, s, tx, ty, inlier_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier count and squared error of every hypothesis, as the single-pair check counts them.

    |q - R m - t|^2 for every (hypothesis, correspondence of its pair) is one matrix product per
    pair: per-correspondence features times per-hypothesis coefficients (the square expanded), then
    a minimum per segment (the nearest same-class match node of each query node).
    """
    pq, pm = b.xq[:, :2], b.xm[:, :2]
    qx, qy = pq[b.corr_i, 0], pq[b.corr_i, 1]
    mx, my = pm[b.corr_m, 0], pm[b.corr_m, 1]
    # d^2 = |q|^2 + |m|^2 + |t|^2 - 2 c (q.m) - 2 s (q x m) - 2 t.q + 2 (R^T t).m
    sq, one = qx * qx + qy * qy + mx * mx + my * my, np.ones_like(qx)
    feat = np.stack([sq, one, qx * mx + qy * my, qy * mx - qx * my, qx, qy, mx, my])  # (8, C)
    rtx, rty = c * tx + s * ty, c * ty - s * tx
    coef = np.stack(
        [np.ones_like(c), tx * tx + ty * ty, -2 * c, -2 * s, -2 * tx, -2 * ty, 2 * rtx, 2 * rty], 1
    )
    sizes = n_hyp * b.n_corr[pairs]
    hyp_base = _exclusive_cumsum(n_hyp)
    near2 = []  # per (hypothesis, query node): the nearest same-class match node, squared
    bounds = np.flatnonzero(np.diff(np.cumsum(sizes) // _MAX_SCORES)) + 1  # memory: pairs in groups
    for group in np.split(np.arange(len(pairs)), bounds):
        block = _exclusive_cumsum(sizes[group])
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
    hyp_off = _exclusive_cumsum(np.repeat(b.n_cand[pairs], n_hyp))
    return np.add.reduceat(inl, hyp_off, dtype=np.int64), np.add.reduceat(np.where(inl, near2, 0.0), hyp_off)


def _break_near_ties(
    best: np.ndarray,
    counts: np.ndarray,
    cost: np.ndarray,
    hyp_pair: np.ndarray,
    params: np.ndarray,
    need: int,
    rescore,
) -> np.ndarray:
    """Re-pick a pair's best hypothesis where distinct poses tie within the rounding of the
    expanded distances: two inliers fit equally well either way round (poses 180 degrees apart),
    and only the single-pair check's own arithmetic tells which one it would keep. Equal poses
    (the same sample drawn twice) need no re-pick: any of them refines to the same result."""
    lead = best[hyp_pair]
    tied = (counts == counts[lead]) & (cost <= cost[lead] + _TIE_M2) & (counts[lead] >= need)
    distinct = tied & (np.abs(params - params[lead]).max(axis=1) > 1e-9)
    best = best.copy()
    for v in np.unique(hyp_pair[distinct]):
        cand = np.flatnonzero(tied & (hyp_pair == v))  # in draw order
        n_in, cost_v = rescore(int(v), cand)
        best[v] = cand[np.lexsort((np.arange(len(cand)), cost_v, -n_in))[0]]
    return best


def _refine(
    b: _Batch, pairs: np.ndarray, c, s, tx, ty, inlier_m: float, need: int
) -> tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray, np.ndarray]:
    """The single-pair check's refinement for all pairs at once: associate each query node with its
    nearest same-class match node, closed-form 2D Kabsch on the inliers, three times; a pair keeps
    its last association of at least `need` inliers. Returns the refined (c, s, tx, ty) and, per
    kept inlier, its pair's slot, query node and match row."""
    V = len(pairs)
    slot = np.full(len(b.km), -1)
    slot[pairs] = np.arange(V)
    segs = _ranges(b.seg_base[pairs], b.n_cand[pairs])  # segments of these pairs
    s_len = b.seg_len[segs]
    corr = _ranges(b.seg_off[segs], s_len)
    sub_off = _exclusive_cumsum(s_len)
    sv = slot[b.seg_pair[segs]]  # slot of each segment
    cv = np.repeat(sv, s_len)  # ... and of each correspondence
    pq, pm = b.xq[:, :2], b.xm[:, :2]
    cqx, cqy = pq[b.corr_i[corr], 0], pq[b.corr_i[corr], 1]
    cmx, cmy = pm[b.corr_m[corr], 0], pm[b.corr_m[corr], 1]
    dqx, dqy = pq[b.seg_i[segs], 0], pq[b.seg_i[segs], 1]  # each segment's query node
    active = np.ones(V, dtype=bool)
    last = np.full(V, -1)  # the last iteration whose association a pair kept
    kept_inl, kept_at = [], []
    for it in range(3):
        cc, ss = c[cv], s[cv]
        ex = cqx - (cmx * cc - cmy * ss + tx[cv])
        ey = cqy - (cmx * ss + cmy * cc + ty[cv])
        near, at = _segment_argmin(np.sqrt(ex * ex + ey * ey), sub_off, s_len)
        inl = near < inlier_m
        active &= np.bincount(sv[inl], minlength=V) >= need
        if not active.any():
            break
        last[active] = it
        kept_inl.append(inl)
        kept_at.append(at)
        use = inl & active[sv]
        w, a_ = sv[use], at[use]
        sx, sy, gx, gy = cmx[a_], cmy[a_], dqx[use], dqy[use]
        n = np.maximum(np.bincount(w, minlength=V), 1)
        csx, csy = np.bincount(w, sx, V) / n, np.bincount(w, sy, V) / n
        cdx, cdy = np.bincount(w, gx, V) / n, np.bincount(w, gy, V) / n
        sx, sy, gx, gy = sx - csx[w], sy - csy[w], gx - cdx[w], gy - cdy[w]
        ang = np.arctan2(np.bincount(w, sx * gy - sy * gx, V), np.bincount(w, sx * gx + sy * gy, V))
        nc_, ns_ = np.cos(ang), np.sin(ang)
        c, s = np.where(active, nc_, c), np.where(active, ns_, s)
        tx = np.where(active, cdx - (nc_ * csx - ns_ * csy), tx)
        ty = np.where(active, cdy - (ns_ * csx + nc_ * csy), ty)
    if not kept_inl:
        empty = np.zeros(0, dtype=np.int64)
        return (c, s, tx, ty), empty, empty, empty
    pick = np.maximum(last[sv], 0)
    sel = np.stack(kept_inl)[pick, np.arange(len(segs))] & (last[sv] >= 0)
    at = np.stack(kept_at)[pick, np.arange(len(segs))]
    return (c, s, tx, ty), sv[sel], b.seg_i[segs[sel]], b.corr_m[corr[at[sel]]]


def estimate_relative_poses(
    query_graph,
    match_graphs,
    seeds,
    *,
    mode: str = "2d",
    inlier_m: float = 1.0,
    iterations: int = 200,
    min_inliers: int = 6,
    min_inlier_ratio: float = 0.0,
    max_offset_m: float | None = None,
) -> list[RelativePose]:
    """`estimate_relative_pose` of one query against many matches, `seeds[p]` for `match_graphs[p]`.

    Same draws per pair as the single-pair check (each pair's own generator), so a pair's result
    does not depend on the batch; but the hypotheses of all pairs are scored in a few array passes
    over the same-class correspondences only, and the refinement is a closed-form 2D Kabsch over
    all pairs at once. Small graphs make the single-pair check pay numpy's per-call cost, not
    arithmetic. 3D mode runs the single-pair check per match.
    """
    seeds = list(seeds)
    if len(seeds) != len(match_graphs):
        raise ValueError(f"{len(match_graphs)} match graphs but {len(seeds)} seeds")
    if mode != "2d":
        return [
            estimate_relative_pose(
                query_graph,
                g,
                seed=s,
                mode=mode,
                inlier_m=inlier_m,
                iterations=iterations,
                min_inliers=min_inliers,
                min_inlier_ratio=min_inlier_ratio,
                max_offset_m=max_offset_m,
            )
            for g, s in zip(match_graphs, seeds, strict=True)
        ]
    out = [RelativePose.failed()] * len(match_graphs)
    if not match_graphs:
        return out
    need = 2
    b = _Batch.build(query_graph, match_graphs)
    pairs = np.flatnonzero((b.n_cand >= max(need, min_inliers)) & (b.km >= need))
    if len(pairs) == 0:
        return out
    n_hyp, iq, jm = _draw_samples(b, pairs, seeds, iterations, inlier_m)
    pairs, n_hyp = pairs[n_hyp > 0], n_hyp[n_hyp > 0]
    if len(pairs) == 0:
        return out
    pq, pm = b.xq[:, :2], b.xm[:, :2]
    rot, t = _hypotheses_2d(pq, pm, iq, jm)
    c, s, tx, ty = rot[:, 0, 0], rot[:, 1, 0], t[:, 0], t[:, 1]
    counts, cost = _score_hypotheses(b, pairs, n_hyp, c, s, tx, ty, inlier_m)

    def rescore(v: int, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inlier counts and costs of hypotheses `cand` of `pairs[v]` as the single-pair check scores them."""
        p = pairs[v]
        moved = np.einsum("hij,mj->hmi", rot[cand], pm[b.moff[p] : b.moff[p] + b.km[p]]) + t[cand][:, None, :]
        dist, _ = _nearest_same_class(pq, b.cq, moved, b.cms[p])
        inl = dist < inlier_m
        return inl.sum(axis=1), np.where(inl, dist**2, 0.0).sum(axis=1)

    # Most inliers; ties broken by the smaller squared error, then by draw order.
    hyp_pair = np.repeat(np.arange(len(pairs)), n_hyp)
    best = np.lexsort((np.arange(len(counts)), cost, -counts, hyp_pair))[_exclusive_cumsum(n_hyp)]
    best = _break_near_ties(best, counts, cost, hyp_pair, np.stack([c, s, tx, ty], axis=1), need, rescore)
    (c, s, tx, ty), w, qrow, mrow = _refine(b, pairs, c[best], s[best], tx[best], ty[best], inlier_m, need)
    if len(w) == 0:
        return out

    # Height offset (median), residual in 3D, back to the sensor frames.
    V = len(pairs)
    xq, xm = b.xq, b.xm
    n_in = np.bincount(w, minlength=V)
    dz = xq[qrow, 2] - xm[mrow, 2]
    dz_sorted = dz[np.lexsort((dz, w))]
    hi = _exclusive_cumsum(n_in) + n_in // 2
    lo = np.where(n_in % 2 == 1, hi, hi - 1)
    lo, hi = np.minimum(lo, len(dz) - 1), np.minimum(hi, len(dz) - 1)
    tz = np.where(n_in > 0, (dz_sorted[lo] + dz_sorted[hi]) / 2, 0.0)
    rx = xq[qrow, 0] - (c[w] * xm[mrow, 0] - s[w] * xm[mrow, 1] + tx[w])
    ry = xq[qrow, 1] - (s[w] * xm[mrow, 0] + c[w] * xm[mrow, 1] + ty[w])
    rz = xq[qrow, 2] - (xm[mrow, 2] + tz[w])
    residual = np.sqrt(np.bincount(w, rx * rx + ry * ry + rz * rz, V) / np.maximum(n_in, 1))
    T2 = np.tile(np.eye(4), (V, 1, 1))
    T2[:, 0, 0], T2[:, 0, 1], T2[:, 1, 0], T2[:, 1, 1] = c, -s, s, c
    T2[:, 0, 3], T2[:, 1, 3], T2[:, 2, 3] = tx, ty, tz
    Gq = np.eye(4)
    Gq[:3, :3] = _gravity(query_graph)
    Gm = np.tile(np.eye(4), (V, 1, 1))
    Gm[:, :3, :3] = np.stack([_gravity(match_graphs[p]) for p in pairs])
    T = Gq.T @ T2 @ Gm
    for v in np.flatnonzero(n_in > 0):
        p, k = int(pairs[v]), int(n_in[v])
        ok = k >= min_inliers and k >= min_inlier_ratio * min(len(b.cq), int(b.km[p]))
        if max_offset_m is not None:
            ok = ok and float(np.hypot(tx[v], ty[v])) <= max_offset_m
        out[p] = RelativePose(bool(ok), T[v], k, float(residual[v]))
    return out
