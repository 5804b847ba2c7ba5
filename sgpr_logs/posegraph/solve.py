"""The pose graph in GTSAM: odometry edges, loops and a prior on the first keyframe, solved with
the robust method of `OptimizeOptions` (see options.py for why GNC with TLS is the default).

Information block orders, the one place they are converted:
- g2o `EDGE_SE3:QUAT` (and so posegraph.g2o) orders the 6x6 information translation first, then
  rotation: [tx ty tz rx ry rz];
- GTSAM's Pose3 tangent space is rotation first: [rx ry rz tx ty tz].
`writers.g2o.from_g2o_information` swaps the two 3x3 block rows and columns (what `gtsam.readG2o` does on
reading, tests/test_posegraph_g2o.py checks against it); nothing is rescaled. (g2o's own EdgeSE3
error uses the quaternion's vector part, about half the angle, for the rotation; like readG2o, and
like the constants detect writes, "0.1 m, 1.8 deg", the rotation block is read as radians.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sgpr_logs.errors import ConfigError
from sgpr_logs.posegraph.options import OptimizeOptions
from sgpr_logs.posegraph.results_graph import Edge
from sgpr_logs.transforms import invert, rotation_angle_deg
from sgpr_logs.writers.g2o import from_g2o_information

LOOP_DOF = 6
PRIOR_SIGMA = 1e-6  # the first keyframe held where it is (g2o's FIX 0)


@dataclass(frozen=True)
class Solution:
    """The optimised poses and, per loop, the robust method's verdict and the residuals before
    (at the odometry) and after (at the solution)."""

    poses: np.ndarray  # (N, 4, 4)
    weights: np.ndarray  # (L,) GNC weight, or the kernel's weight at the solution; 1 for `none`
    kept: np.ndarray  # (L,) bool
    chi2_before: np.ndarray  # (L,) whitened squared error, at the odometry poses
    chi2_after: np.ndarray  # (L,) the same at the solution
    translation_before_m: np.ndarray  # (L,) |t| of measurement^-1 * (X_i^-1 X_j)
    translation_after_m: np.ndarray
    rotation_before_deg: np.ndarray  # (L,) its angle
    rotation_after_deg: np.ndarray
    seconds: float


def loop_residuals(poses: np.ndarray, loops: list[Edge]) -> tuple[np.ndarray, np.ndarray]:
    """Per loop, the translation (m) and angle (deg) of measurement^-1 * (X_i^-1 X_j) at `poses`
    (the odometry, the solution, or the ground truth)."""
    t, r = np.zeros(len(loops)), np.zeros(len(loops))
    for k, e in enumerate(loops):
        D = invert(e.T_ij) @ invert(poses[e.i]) @ poses[e.j]
        t[k], r[k] = float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])
    return t, r


def import_gtsam() -> Any:
    """gtsam, imported only when a graph is solved (`import sgpr_logs` never needs it)."""
    try:
        import gtsam
    except ImportError as exc:
        raise ConfigError(
            f"optimize needs GTSAM's Python package, which does not import ({exc})",
            option="pip install 'gtsam>=4.2,<5'",
        ) from exc
    return gtsam


def _kernel(gtsam: Any, options: OptimizeOptions, width: float) -> Any:
    est = gtsam.noiseModel.mEstimator
    if options.method == "cauchy":
        return est.Cauchy.Create(width)
    if options.method == "huber":
        return est.Huber.Create(width)
    return est.DCS.Create(width**2)  # DCS's parameter is on the squared error


def _values(gtsam: Any, poses: np.ndarray) -> Any:
    values = gtsam.Values()
    for k, T in enumerate(poses):
        values.insert(k, gtsam.Pose3(T))
    return values


def _poses(values: Any, n: int) -> np.ndarray:
    return np.stack([values.atPose3(k).matrix() for k in range(n)])


def solve(poses: np.ndarray, odometry: list[Edge], loops: list[Edge], options: OptimizeOptions) -> Solution:
    """Optimise from the odometry poses; known inliers are the prior and the odometry."""
    from scipy.stats import chi2

    gtsam = import_gtsam()

    started = time.perf_counter()
    n = len(poses)
    width = float(np.sqrt(chi2.ppf(options.inlier_probability, LOOP_DOF)))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        gtsam.PriorFactorPose3(0, gtsam.Pose3(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA))
    )
    for e in odometry:
        noise = gtsam.noiseModel.Gaussian.Information(from_g2o_information(e.information))
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
    known = graph.size()
    plain = []  # the loops without kernel: their chi2 before and after
    for e in loops:
        noise = gtsam.noiseModel.Gaussian.Information(from_g2o_information(e.information))
        plain.append(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
        if options.method in ("cauchy", "huber", "dcs"):
            noise = gtsam.noiseModel.Robust.Create(_kernel(gtsam, options, width), noise)
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
    initial = _values(gtsam, poses)
    lm = gtsam.LevenbergMarquardtParams()
    if options.method == "gnc" and loops:
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        if options.max_iterations != params.maxIterations:  # GTSAM prints a warning on any call
            params.setMaxIterations(options.max_iterations)
        params.setKnownInliers(list(range(known)))
        gnc = gtsam.GncLMOptimizer(graph, initial, params)
        gnc.setInlierCostThresholdsAtProbability(options.inlier_probability)
        result = gnc.optimize()
        weights = np.asarray(gnc.getWeights(), dtype=np.float64)[known:]
    else:
        lm.setMaxIterations(options.max_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, lm).optimize()
        weights = np.ones(len(loops))
    chi2_before = np.array([2.0 * f.error(initial) for f in plain])
    chi2_after = np.array([2.0 * f.error(result) for f in plain])
    if options.method in ("cauchy", "huber", "dcs"):
        kernel = _kernel(gtsam, options, width)
        weights = np.array([kernel.weight(float(np.sqrt(c))) for c in chi2_after])
    kept = weights >= (0.5 if options.method == "gnc" else options.kept_weight)
    out = _poses(result, n)
    t0, r0 = loop_residuals(poses, loops)
    t1, r1 = loop_residuals(out, loops)
    return Solution(
        out, weights, kept, chi2_before, chi2_after, t0, t1, r0, r1, time.perf_counter() - started
    )
