"""Pose-graph optimisation of a results folder (`sgpr-logs optimize`): odometry edges and the
accepted loops of `posegraph.g2o` solved in GTSAM with a robust method that rejects wrong loops.

gtsam is imported only inside this subpackage's functions, so `import sgpr_logs` and every other
command work (and start fast) without it.

    from sgpr_logs.posegraph import OptimizeOptions, optimize_results
    report = optimize_results("drive.sgpr", OptimizeOptions(method="gnc"))
    report.ate_before_m, report.ate_after_m, report.rejected
"""

from sgpr_logs.posegraph.options import METHODS, OptimizeOptions
from sgpr_logs.posegraph.results import OptimizeReport, optimize_results

__all__ = ["METHODS", "OptimizeOptions", "OptimizeReport", "optimize_results"]
