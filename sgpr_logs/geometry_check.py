"""Geometric verification of a candidate: the relative pose of the match in the query frame.

Correspondences are node pairs of the same class; RANSAC over minimal samples (2 nodes in the
gravity-aligned plane, or 3 in 3D) with a rigid-distance prefilter, every hypothesis scored at once
as arrays, then least-squares refinement (Kabsch) on the inliers. A candidate whose best hypothesis
explains too few nodes is rejected: the network alone cannot tell look-alike blocks apart, the
layout of the nodes can. Seeded per (query, match) so results do not depend on processing order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 256  # hypotheses scored per array pass (bounds memory at ~_CHUNK x 100 x 100 floats)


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
