"""What `sgpr-logs optimize` can be told, with the defaults and why they are the defaults.

Default method: graduated non-convexity with a truncated least squares loss (`gnc`, GTSAM's
`GncLMOptimizer`). TLS gives every loop a weight that ends at 0 or 1, so "rejected" is a decision
and not a reading of a soft kernel; GNC starts from the convex problem and tightens the loss step
by step, so it does not need the initial guess (the drifting odometry) to lie near the answer,
which robust kernels started from odometry do: far from it, a kernel down-weights true loops with
large residuals as readily as wrong ones. The odometry edges and the prior on the first
keyframe are known inliers; only loops are judged. The robust kernels (`cauchy`, `huber`, `dcs`)
and the plain least squares (`none`, every loop kept) are there to compare.

One threshold for all methods: a loop is an inlier while its whitened squared error (chi2 with
6 degrees of freedom) stays below the `inlier_probability` quantile, 0.99 by default (16.8, i.e.
4.1 sigma of the loop's information). GNC uses it as TLS's cost threshold
(`setInlierCostThresholdsAtProbability`); the kernels take its square root (4.1) as their width,
and a loop counts as kept when the kernel's weight at the solution is at least `kept_weight` (0.5:
for Cauchy, a residual within the width).
"""

from __future__ import annotations

from dataclasses import dataclass

from sgpr_logs.errors import ConfigError

METHODS = ("gnc", "cauchy", "huber", "dcs", "none")


@dataclass(frozen=True)
class OptimizeOptions:
    method: str = "gnc"
    inlier_probability: float = 0.99  # chi2 quantile (6 dof) of a loop's whitened error
    max_iterations: int = (
        100  # GNC outer steps (GTSAM's default), or Levenberg-Marquardt iterations of the kernels
    )
    kept_weight: float = 0.5  # a kernel's weight at the solution from which a loop counts as kept
    frame_id: str | None = None  # the trajectory channel's frame (default: loops.mcap's, else odom)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(
                f"unknown method {self.method!r}, one of {', '.join(METHODS)}", option="--method"
            )
        if not 0.0 < self.inlier_probability < 1.0:
            raise ConfigError(
                f"inlier probability {self.inlier_probability} is not in (0, 1)",
                option="--inlier-probability",
            )
        if self.max_iterations < 1:
            raise ConfigError("at least one iteration", option="--max-iterations")
        if not 0.0 < self.kept_weight <= 1.0:
            raise ConfigError(f"kept weight {self.kept_weight} is not in (0, 1]", option="--kept-weight")
