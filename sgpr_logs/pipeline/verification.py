"""Verification: the geometric check of the shortlists, the re-ranking it gives, the decision."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sgpr_logs.config import DetectConfig
from sgpr_logs.detector import (
    CandidateTable,
    Matches,
    candidate_rows,
    decide,
    rerank_by_geometry,
    select_candidates,
    verified_confidence,
)
from sgpr_logs.pipeline import workers
from sgpr_logs.pipeline.stages import Progress
from sgpr_logs.transforms import matrices_to_quats, poses_from

if TYPE_CHECKING:
    from sgpr_logs.geometry_check import CheckOptions
    from sgpr_logs.pipeline.registration_check import RegistrationChecked

STATUS_REGISTRATION = "registration_rejected"

GEOMETRY_TASK = 64  # queries per task handed to a geometry worker
GEOMETRY_MIN_PARALLEL = 256  # fewer queries are checked here: forking would cost more than it saves


@dataclass
class Verified:
    """The decided candidate rows with their geometric estimates (rows aligned), and each
    keyframe's best match and confidence after the check (None without re-ranking)."""

    table: CandidateTable
    pose: np.ndarray  # (n, 7) x y z qx qy qz qw, NaN where none
    inliers: np.ndarray  # (n,) -1 where not checked
    residual: np.ndarray
    verified_best: tuple[np.ndarray, np.ndarray] | None
    registration: RegistrationChecked | None = None  # with `verification.registration`


def verify(
    matches: Matches,
    graphs: list,
    travelled: np.ndarray,
    cfg: DetectConfig,
    progress: Progress,
    clouds: Any = None,
    poses: np.ndarray | None = None,
) -> Verified:
    """SG-PR shortlists `verify_top_k` places per query, the geometric check re-ranks them (see
    detector.rerank_by_geometry), the best `top_k` are candidates; without re-ranking the
    candidates above the threshold are checked. With `clouds` (a `VerificationClouds`, when
    `verification.registration` is on) the candidates that pass are registered and decided on
    the points (pipeline.registration_check); `poses` are the keyframes' odometry poses."""
    n = len(travelled)
    verified_best = None
    if cfg.verification.enabled and cfg.retrieval.verify_top_k > 0:
        geo = check_rows(matches, graphs, cfg, progress, every_row=True)
        idx, rank = rerank_by_geometry(matches, geo[0], geo[2], cfg.retrieval.top_k)
        ranked = matches.take(idx, rank)
        ok_r, pose_r, inliers_r, residual_r = (a[idx] for a in geo)
        best_v, _ = ranked.best_per_query(n)
        conf = np.full(n, np.nan)
        top = ranked.rank == 0
        conf[ranked.query[top]] = verified_confidence(ranked.score[top], ok_r[top], inliers_r[top])
        verified_best = (best_v, conf)
        sel = candidate_rows(ranked, cfg.retrieval.threshold, cfg.retrieval.all_queries)
        rows = ranked.take(sel)
        ok, pose, inliers, residual = ok_r[sel], pose_r[sel], inliers_r[sel], residual_r[sel]
    else:
        rows = select_candidates(matches, cfg.retrieval.threshold, cfg.retrieval.all_queries)
        ok, pose, inliers, residual = check_rows(rows, graphs, cfg, progress)
    if clouds is None or ok is None:
        table = decide(rows, cfg.retrieval.threshold, travelled, cfg.retrieval.nms_radius_m, ok)
        return Verified(table, pose, inliers, residual, verified_best)
    from sgpr_logs.pipeline.registration_check import check_registration

    assert poses is not None
    todo = ok & (rows.score >= cfg.retrieval.threshold) & np.isfinite(pose).all(axis=1)
    T_node = np.full((len(todo), 4, 4), np.nan)
    if todo.any():
        T_node[todo] = poses_from(pose[todo, :3], pose[todo, 3:])
    nodes = np.asarray([len(g.classes) for g in graphs], dtype=np.int64)
    reg = check_registration(clouds, rows.query, rows.match, todo, T_node, inliers, nodes, poses, cfg)
    table = decide(
        rows, cfg.retrieval.threshold, travelled, cfg.retrieval.nms_radius_m, ok & ~(todo & ~reg.passed)
    )
    table.status[todo & ~reg.passed] = STATUS_REGISTRATION
    pose = pose.copy()
    if reg.registered.any():  # the registration's relative pose replaces the node estimate
        T = reg.T[reg.registered]
        pose[reg.registered] = np.c_[T[:, :3, 3], matrices_to_quats(T[:, :3, :3])]
    return Verified(table, pose, inliers, residual, verified_best, reg)


def check_rows(rows: Matches, graphs: list, cfg: DetectConfig, progress: Progress, every_row: bool = False):
    """Geometric check of the rows above the threshold (`every_row`: of all rows), one batch per
    query (see geometry_check.estimate_relative_poses); (ok, pose, inliers, residual) in row order."""
    n = len(rows.query)
    ok = np.zeros(n, dtype=bool)
    pose = np.full((n, 7), np.nan)
    inliers = np.full(n, -1, dtype=np.int64)
    residual = np.full(n, np.nan)
    todo = np.arange(n) if every_row else np.flatnonzero(rows.score >= cfg.retrieval.threshold)
    if not cfg.verification.enabled:
        return None, pose, inliers, residual
    progress.start("geometry", len(todo))
    todo = todo[np.argsort(rows.query[todo], kind="stable")]
    groups = np.split(todo, np.flatnonzero(np.diff(rows.query[todo])) + 1) if len(todo) else []
    T = np.full((n, 4, 4), np.nan)
    shortlists = [(int(rows.query[g[0]]), [int(m) for m in rows.match[g]]) for g in groups]
    for group, checked in zip(groups, verify_shortlists(shortlists, graphs, cfg), strict=True):
        for i, r in zip(group, checked, strict=True):
            ok[i], inliers[i], T[i], residual[i] = r.ok, r.inliers, r.T_query_match, r.residual
        progress.advance("geometry", len(group))
    posed = np.isfinite(T).all(axis=(1, 2))
    residual[~posed] = np.nan
    if posed.any():
        quat = matrices_to_quats(T[posed, :3, :3])
        pose[posed] = np.c_[T[posed, :3, 3], quat]
    progress.finish("geometry")
    return ok, pose, inliers, residual


def geometry_options(cfg: DetectConfig) -> CheckOptions:
    """The geometric check's keyword options from a config (`geometry_check.estimate_relative_pose(s)`)."""
    return {
        "mode": cfg.verification.mode,
        "inlier_m": cfg.verification.inlier_m,
        "iterations": cfg.verification.iterations,
        "min_inliers": cfg.verification.min_inliers,
        "min_inlier_ratio": cfg.verification.min_inlier_ratio,
        "max_offset_m": cfg.verification.max_offset_m,
    }


def _verify_one(q: int, ms: list[int], graphs: list, cfg: DetectConfig) -> list:
    from sgpr_logs.geometry_check import estimate_relative_poses

    seeds = [(cfg.verification.seed, q, m) for m in ms]
    return estimate_relative_poses(graphs[q], [graphs[m] for m in ms], seeds, **geometry_options(cfg))


def _verify_task(state: tuple[list, DetectConfig], shortlists: list[tuple[int, list[int]]]) -> list[list]:
    graphs, cfg = state
    return [_verify_one(q, ms, graphs, cfg) for q, ms in shortlists]


def verify_shortlists(shortlists: list[tuple[int, list[int]]], graphs: list, cfg: DetectConfig):
    """Each (query, matches) checked, results in order; on `cfg.workers` forked processes when
    there are many (they inherit the graphs, so a task is just indices). Every pair is seeded by
    (seed, query, match), so where a shortlist runs does not change its results."""
    if cfg.workers <= 1 or len(shortlists) < GEOMETRY_MIN_PARALLEL or not workers.can_fork():
        for q, ms in shortlists:
            yield _verify_one(q, ms, graphs, cfg)
        return
    tasks = [shortlists[i : i + GEOMETRY_TASK] for i in range(0, len(shortlists), GEOMETRY_TASK)]
    for checked in workers.fork_map(_verify_task, (graphs, cfg), tasks, cfg.workers):
        yield from checked
