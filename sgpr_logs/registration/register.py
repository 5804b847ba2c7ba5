"""Registration of a loop hypothesis: the node RANSAC's pose refined in full 6 DoF on the points.

GICP (small_gicp, KD-tree correspondences), not VGICP: the verification clouds are a few thousand
points, where a KD-tree search is cheap and each source point keeps its own correspondence, which
is what the overlap and the per-point Hessian measure; VGICP pays off on dense clouds, and its
voxel map (about 1 m for clouds this sparse) blurs the fit that decides acceptance.

Conventions: `pairs[k] = (target, source)` = (query, match) keyframes and `T_target_source` maps
source points into the target frame (p_target = T @ p_source): the pipeline's T_query_match.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import small_gicp

from sgpr_logs.registration.clouds import PreparedCloud, VerificationClouds
from sgpr_logs.registration.options import RegistrationOptions

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Registration:
    """One refined hypothesis.

    - `fitness`: share of source points whose nearest target point lies within
      `max_correspondence_m` after alignment; `rmse`: RMS distance (m) of those pairs (the
      definitions Open3D's evaluate_registration uses). Two grids of one surface never coincide,
      so the rmse has a floor near a third of the grid spacing (0.19-0.30 m on KITTI scans at the
      defaults, for a pose right to 2 cm): compare it between pairs, not with zero.
    - `overlap`: the smaller of `overlap_source` (share of source points with a target point
      within `overlap_radius_m`) and `overlap_target` (the same from the target side). The
      minimum, so that it does not depend on which keyframe is the source, and so that a small
      cloud lying inside a big one (a cropped or occluded scan) does not read as full overlap.
    - `information`: 6x6, rotation block first (rx, ry, rz in radians, then x, y, z in metres),
      for a right perturbation T @ exp(xi) of `T_target_source`, i.e. in the source (match)
      frame: GTSAM Pose3's order and frame; see `information.py` for g2o's. It is small_gicp's
      Gauss-Newton Hessian sum_i J_i^T (C_t + R C_s R^T)^-1 J_i over the inlier pairs, times
      `information_scale`: each point counts as an independent measurement with small_gicp's
      regularised covariances (1e-3 m^2 along the surface normal, 1 m^2 along the surface, so
      about 4.5 cm point-to-plane per pair). It grows with the number of inliers and overstates
      certainty, as neighbouring points are not independent: calibrate the scale before trusting
      its absolute size.
    - `iterations`: Gauss-Newton steps taken (small_gicp reports the last step's index).
    - `ok`: registration ran (a finite initial pose and at least `min_points` on each side);
      `converged` is small_gicp's step test.
    """

    ok: bool
    T_target_source: np.ndarray
    converged: bool
    iterations: int
    fitness: float
    rmse: float
    overlap: float
    overlap_source: float
    overlap_target: float
    information: np.ndarray
    inliers: int
    error: float  # small_gicp's final cost, 0.5 sum of squared Mahalanobis distances

    @staticmethod
    def failed() -> Registration:
        nan = float("nan")
        return Registration(
            False, np.full((4, 4), np.nan), False, 0, nan, nan, nan, nan, nan, np.full((6, 6), np.nan), 0, nan
        )


def _nearest_distances(points: np.ndarray, tree: small_gicp.KdTree, num_threads: int) -> np.ndarray:
    """Distance (m) from each point to its nearest neighbour in `tree` (inf where none)."""
    if len(points) == 0:
        return np.zeros(0)
    _, sq = tree.batch_knn_search(points, 1, num_threads)
    sq = np.asarray(sq, dtype=np.float64).reshape(-1)
    return np.sqrt(np.where(np.isfinite(sq) & (sq >= 0), sq, np.inf))


def register_prepared(
    target: PreparedCloud,
    source: PreparedCloud,
    initial_T_target_source: np.ndarray,
    options: RegistrationOptions | None = None,
    num_threads: int | None = None,
) -> Registration:
    """GICP of `source` onto `target` from `initial_T_target_source`, then the fit's measures."""
    opts = options or RegistrationOptions()
    threads = opts.num_threads if num_threads is None else int(num_threads)
    init = np.asarray(initial_T_target_source, dtype=np.float64).reshape(4, 4)
    too_few = min(len(target.points), len(source.points)) < opts.min_points
    if too_few or not np.isfinite(init).all():
        return Registration.failed()
    result = small_gicp.align(
        target.cloud,
        source.cloud,
        target.tree,
        init_T_target_source=init,
        registration_type="GICP",
        max_correspondence_distance=opts.max_correspondence_m,
        num_threads=threads,
        max_iterations=opts.max_iterations,
        rotation_epsilon=opts.rotation_eps_rad,
        translation_epsilon=opts.translation_eps_m,
    )
    T = np.array(result.T_target_source, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    d_source = _nearest_distances(source.points @ R.T + t, target.tree, threads)
    d_target = _nearest_distances((target.points - t) @ R, source.tree, threads)
    matched = d_source <= opts.max_correspondence_m
    fitness = float(matched.mean())
    rmse = float(np.sqrt(np.mean(d_source[matched] ** 2))) if matched.any() else float("nan")
    overlap_source = float(np.mean(d_source <= opts.overlap_radius_m))
    overlap_target = float(np.mean(d_target <= opts.overlap_radius_m))
    H = np.array(result.H, dtype=np.float64)
    information = 0.5 * (H + H.T) * opts.information_scale
    return Registration(
        ok=True,
        T_target_source=T,
        converged=bool(result.converged),
        iterations=int(result.iterations) + 1,
        fitness=fitness,
        rmse=rmse,
        overlap=min(overlap_source, overlap_target),
        overlap_source=overlap_source,
        overlap_target=overlap_target,
        information=information,
        inliers=int(result.num_inliers),
        error=float(result.error),
    )


def register_pairs(
    clouds: VerificationClouds,
    pairs: np.ndarray | Sequence[tuple[int, int]],
    initial_poses: np.ndarray,
    options: RegistrationOptions | None = None,
    num_threads: int | None = None,
) -> list[Registration]:
    """Every hypothesis of a block, results in `pairs` order: `pairs` (P, 2) (target, source)
    keyframe indices, `initial_poses` (P, 4, 4) T_target_source from the node RANSAC (NaN where it
    found none: that pair comes back `failed`). `num_threads` (default `options.num_threads`)
    parallelises inside each registration, covariance estimation and KD-tree: small_gicp holds the
    GIL, so Python threads over pairs would not run in parallel (the pipeline forks per shortlist).
    Each cloud is prepared once while it stays in the store's LRU cache: group pairs by query."""
    opts = options or clouds.options
    threads = opts.num_threads if num_threads is None else int(num_threads)
    idx = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    init = np.asarray(initial_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(init) != len(idx):
        raise ValueError(f"{len(idx)} pairs but {len(init)} initial poses")
    out = []
    for (target, source), T0 in zip(idx.tolist(), init, strict=True):
        if not np.isfinite(T0).all():
            out.append(Registration.failed())
            continue
        out.append(
            register_prepared(
                clouds.prepared(target, threads), clouds.prepared(source, threads), T0, opts, threads
            )
        )
    return out
