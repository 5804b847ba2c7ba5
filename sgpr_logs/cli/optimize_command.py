"""`sgpr-logs optimize RESULTS_DIR`: a thin command over `sgpr_logs.posegraph.optimize_results`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.posegraph.options import METHODS, OptimizeOptions

_D = OptimizeOptions()


def _table(report):
    from rich.table import Table

    s = report.summary
    table = Table(
        title=f"sgpr-logs optimize ({report.options.method})", show_header=False, title_justify="left"
    )
    table.add_column("what", style="bold")
    table.add_column("value", justify="right")
    table.add_row("keyframes", str(report.keyframes))
    table.add_row("loops kept / rejected", f"{report.kept} / {report.rejected}")
    if "gt_loops" in s:
        gl = s["gt_loops"]
        table.add_row("wrong loops (ground truth) rejected", f"{gl['wrong_rejected']} of {gl['wrong']}")
        table.add_row("right loops rejected", str(gl["right_rejected"]))
    if report.ate_before_m is not None:
        table.add_row("ATE odometry (aligned RMSE)", f"{report.ate_before_m:.3f} m")
        table.add_row("ATE optimised", f"{report.ate_after_m:.3f} m")
        if s.get("ate_reduction"):
            table.add_row("reduction", f"{s['ate_reduction']:.1f}x")
    else:
        table.add_row("ATE", "no keyframes_gt.tum: no ground truth")
    table.add_row("time", f"{report.seconds:.2f} s")
    if report.files:
        table.add_row("written", str(report.files[0].parent))
    return table


@app.command()
def optimize(
    results_dir: Annotated[Path, typer.Argument(help="A results folder written by `sgpr-logs detect`.")],
    method: Annotated[
        str,
        typer.Option(
            "--method",
            help=f"Robust method: {', '.join(METHODS)} (gnc: graduated non-convexity with truncated "
            "least squares; none: every loop kept).",
        ),
    ] = _D.method,
    inlier_probability: Annotated[
        float,
        typer.Option(
            "--inlier-probability",
            help="chi2 quantile (6 dof) of a loop's whitened error below which it is an inlier "
            "(all methods).",
        ),
    ] = _D.inlier_probability,
    max_iterations: Annotated[
        int,
        typer.Option("--max-iterations", help="GNC steps or LM iterations."),
    ] = _D.max_iterations,
    kept_weight: Annotated[
        float,
        typer.Option(
            "--kept-weight",
            help="A kernel's weight from which a loop counts as kept.",
        ),
    ] = _D.kept_weight,
    frame_id: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option("--frame-id", help="Frame of the MCAP trajectories (default: loops.mcap's, else odom)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress and no table.")] = False,
    json_summary: Annotated[
        bool, typer.Option("--json", help="Print optimized/summary.json as one JSON object on stdout.")
    ] = False,
) -> None:
    """Optimise the pose graph of a results folder (odometry and accepted loops, GTSAM) with a
    method that rejects wrong loops; writes RESULTS_DIR/optimized/ (trajectory TUM / KITTI / MCAP,
    loops.csv with kept and rejected loops, summary.json with the ATE before and after when the
    folder has ground truth). A folder without loops gives the odometry as the result.

    The table goes to stderr; --json prints the summary on stdout."""
    from sgpr_logs.cli.output import print_json, status_console
    from sgpr_logs.posegraph import optimize_results

    options = OptimizeOptions(method, inlier_probability, max_iterations, kept_weight, frame_id)
    console = status_console()
    if quiet:
        report = optimize_results(results_dir, options)
    else:
        with console.status(f"optimising the pose graph of {results_dir}"):
            report = optimize_results(results_dir, options)
        console.print(_table(report))
        if report.summary.get("note"):
            console.print(report.summary["note"], markup=False, highlight=False)
    if json_summary:
        print_json(report.summary)
