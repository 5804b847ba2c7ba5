"""`sgpr-logs detect` and `sgpr-logs evaluate`: thin commands over sgpr_logs.pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Optional

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.cli.config_options import (
    CloudTopic,
    ConfigFile,
    GtFile,
    GtFrame,
    GtTopic,
    LabelField,
    LabelTopic,
    PoseFile,
    PoseFrame,
    PoseTopic,
    SetValues,
    StampSource,
    command_overrides,
)
from sgpr_logs.config import help_text

_DETECT = "Detection"


class RichProgress:
    """One rich progress bar per pipeline stage (the pipeline itself prints nothing)."""

    LABELS: ClassVar[dict[str, str]] = {
        "read": "reading scans",
        "score": "scoring pairs",
        "geometry": "geometric check",
    }

    def __init__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from sgpr_logs.cli.output import status_console

        self._bars = Progress(
            TextColumn("{task.description:<16}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            transient=False,
            console=status_console(),
        )
        self._tasks: dict[str, Any] = {}

    def __enter__(self) -> RichProgress:
        self._bars.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._bars.stop()

    def start(self, stage: str, total: int | None = None) -> None:
        self._tasks[stage] = self._bars.add_task(self.LABELS.get(stage, stage), total=total)

    def advance(self, stage: str, n: int = 1) -> None:
        if stage in self._tasks:
            self._bars.advance(self._tasks[stage], n)

    def finish(self, stage: str) -> None:
        task = self._tasks.get(stage)
        if task is not None:
            t = self._bars.tasks[self._bars.task_ids.index(task)]
            self._bars.update(task, total=t.completed)


def _summary_table(summary: dict, evaluation: dict | None):
    from rich.table import Table

    table = Table(title="sgpr-logs detect", show_header=False, title_justify="left")
    table.add_column("what", style="bold")
    table.add_column("value", justify="right")
    table.add_row("keyframes", str(summary["keyframes"]))
    table.add_row("candidates", str(summary["candidates"]))
    table.add_row("accepted", str(summary["accepted"]))
    seconds = summary["seconds"]
    for stage, s in seconds.items():
        if s > 0:
            table.add_row(f"time {stage}", f"{s:.2f} s")
    total = sum(seconds.values())
    table.add_row("time total", f"{total:.2f} s")
    if summary.get("log_duration_s") and total > 0:
        table.add_row("speed", f"{summary['log_duration_s'] / total:.1f}x real time")
    if evaluation is not None:
        for key, name in (("retrieval_verified", "F1-max (per query)"), ("retrieval", "F1-max (SG-PR only)")):
            r = evaluation.get(key)
            if not r or r.get("f1_max") is None:
                continue
            table.add_row(
                name,
                f"{r['f1_max']:.3f}  (P {r['precision_at_f1_max']:.3f}, "
                f"R {r['recall_at_f1_max']:.3f}, thr {r['threshold_at_f1_max']:.4f})",
            )
        if "pair" in evaluation:
            table.add_row("F1-max (pairs)", f"{evaluation['pair']['f1_max']:.3f}")
        acc = evaluation.get("accepted", {})
        if acc:
            table.add_row("accepted true / false", f"{acc['true_positives']} / {acc['false_positives']}")
    else:
        table.add_row("F1-max", "not evaluated")  # why: the line printed below the table
    if summary.get("ground_truth"):
        table.add_row("ground truth", summary["ground_truth"]["text"])
    if summary.get("output_dir"):
        table.add_row("results", summary["output_dir"])
    return table


@app.command()
def detect(
    ctx: typer.Context,
    log: Annotated[Path, typer.Argument(help="The log: .mcap, ROS 1 .bag, or a ROS 2 bag folder.")],
    output: Annotated[
        Optional[str],  # noqa: UP045 (typer reads the annotation at runtime; str so "" stays "")
        typer.Option(
            "--output",
            "-o",
            metavar="DIR",
            help="Results folder, replaced whole (default: <log stem>.sgpr/ beside the log).",
        ),
    ] = None,
    config: ConfigFile = None,
    set_values: SetValues = None,
    threshold: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--threshold", help=help_text("retrieval.threshold"), rich_help_panel=_DETECT),
    ] = None,
    top_k: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option("--top-k", help=help_text("retrieval.top_k"), rich_help_panel=_DETECT),
    ] = None,
    all_queries: Annotated[
        bool, typer.Option("--all-queries", help=help_text("retrieval.all_queries"), rich_help_panel=_DETECT)
    ] = False,
    time_window: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--time-window", help=help_text("retrieval.time_window_s"), rich_help_panel=_DETECT),
    ] = None,
    distance_window: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--distance-window", help=help_text("retrieval.distance_window_m"), rich_help_panel=_DETECT
        ),
    ] = None,
    keyframe_distance: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--keyframe-distance", help=help_text("keyframes.distance_m"), rich_help_panel=_DETECT),
    ] = None,
    keyframe_angle: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--keyframe-angle", help=help_text("keyframes.angle_deg"), rich_help_panel=_DETECT),
    ] = None,
    keyframe_time: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--keyframe-time", help=help_text("keyframes.time_s"), rich_help_panel=_DETECT),
    ] = None,
    nms_radius: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option("--nms-radius", help=help_text("retrieval.nms_radius_m"), rich_help_panel=_DETECT),
    ] = None,
    label_map: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option("--label-map", help=help_text("graph.label_map"), rich_help_panel=_DETECT),
    ] = None,
    weights: Annotated[
        Optional[Path],  # noqa: UP045
        typer.Option("--weights", help=help_text("model.weights"), rich_help_panel=_DETECT),
    ] = None,
    score_order: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option("--score-order", help=help_text("model.score_order"), rich_help_panel=_DETECT),
    ] = None,
    geometry_check: Annotated[
        Optional[bool],  # noqa: UP045
        typer.Option(
            "--geometry-check/--no-geometry-check",
            help=help_text("verification.enabled"),
            rich_help_panel=_DETECT,
        ),
    ] = None,
    verify_top_k: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option("--verify-top-k", help=help_text("retrieval.verify_top_k"), rich_help_panel=_DETECT),
    ] = None,
    registration: Annotated[
        Optional[bool],  # noqa: UP045
        typer.Option(
            "--registration/--no-registration",
            help=help_text("verification.registration"),
            rich_help_panel=_DETECT,
        ),
    ] = None,
    min_confidence: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--min-confidence", help=help_text("verification.min_confidence"), rich_help_panel=_DETECT
        ),
    ] = None,
    workers: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option("--workers", help=help_text("workers"), min=1),
    ] = None,
    with_input: Annotated[bool, typer.Option("--with-input", help=help_text("outputs.with_input"))] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or summary.")] = False,
    json_summary: Annotated[
        bool, typer.Option("--json", help="Print the summary as one JSON object on stdout.")
    ] = False,
    cloud_topic: CloudTopic = None,
    label_topic: LabelTopic = None,
    label_field: LabelField = None,
    pose_topic: PoseTopic = None,
    gt_topic: GtTopic = None,
    pose_file: PoseFile = None,
    gt_file: GtFile = None,
    gt_frame: GtFrame = None,
    pose_frame: PoseFrame = None,
    stamp_source: StampSource = None,
) -> None:
    """Find loop closures in a log: candidates, keyframes, loops.mcap, posegraph.g2o, evaluation.

    Options set the config tree's fields (--set reaches every field). Progress and the summary
    table go to stderr; --json prints the summary on stdout."""
    from sgpr_logs.cli.output import print_json, status_console
    from sgpr_logs.pipeline import NoProgress, run_detection

    overrides = command_overrides(ctx, set_values)
    if quiet:
        result = run_detection(log, config, output, progress=NoProgress(), **overrides)
    else:
        with RichProgress() as bars:
            result = run_detection(log, config, output, progress=bars, **overrides)
        console = status_console()
        console.print(_summary_table(result.summary, result.evaluation))
        if result.evaluation is None:
            console.print(result.candidates.attrs.get("no_evaluation", "no evaluation report"))
    if json_summary:
        print_json({**result.summary, "evaluation": result.evaluation})


@app.command()
def evaluate(
    results_dir: Annotated[Path, typer.Argument(help="A results folder written by `sgpr-logs detect`.")],
    gt_file: GtFile = None,
    gt_frame: GtFrame = None,
    log: Annotated[
        Optional[Path],  # noqa: UP045
        typer.Option(
            "--log", help="The run's log, whose TF gives --gt-frame's extrinsic (default: run.json's)."
        ),
    ] = None,
    weights: Annotated[
        Optional[Path],  # noqa: UP045
        typer.Option("--weights", help="Weights to rescore with (default: those of the run)."),
    ] = None,
    json_summary: Annotated[
        bool, typer.Option("--json", help="Print the evaluation summary as one JSON object on stdout.")
    ] = False,
) -> None:
    """Re-run the evaluation of a results folder against ground truth, without detection.

    The table goes to stderr; --json prints the summary on stdout."""
    from rich.table import Table

    from sgpr_logs.cli.output import print_json, status_console
    from sgpr_logs.config import load_run_config
    from sgpr_logs.pipeline import evaluate_results
    from sgpr_logs.writers.results_dir import check_output

    check_output(results_dir, "detect", [gt_file, weights], "RESULTS_DIR")  # before loading a model
    model = None
    if weights is not None:
        from sgpr_logs.model import SGPRModel

        model = SGPRModel.load(weights)
    elif (results_dir / "config.yaml").is_file():
        cfg = load_run_config(results_dir / "config.yaml")
        from sgpr_logs.model import SGPRModel

        model = SGPRModel.load(cfg.model.weights)
    summary = evaluate_results(results_dir, gt_file, model=model, gt_frame=gt_frame, log=log)
    table = Table(title=f"evaluation of {results_dir}", title_justify="left")
    for col in ("protocol", "F1-max", "precision", "recall", "threshold", "R@100%P", "AP", "positives"):
        table.add_column(col, justify="right")
    names = {"retrieval_verified": "verified", "retrieval": "SG-PR only", "pair": "pairs"}
    for proto, name in names.items():
        m = summary.get(proto)
        if m:
            table.add_row(
                name,
                f"{m['f1_max']:.3f}",
                f"{m['precision_at_f1_max']:.3f}",
                f"{m['recall_at_f1_max']:.3f}",
                f"{m['threshold_at_f1_max']:.4f}",
                f"{m['recall_at_100_precision']:.3f}",
                f"{m['average_precision']:.3f}",
                str(m["positives"]),
            )
    console = status_console()
    console.print(table)
    if summary.get("ground_truth"):
        console.print(
            f"ground truth: {summary['ground_truth']['text']}", markup=False, highlight=False, soft_wrap=True
        )
    console.print(f"written: {results_dir / 'evaluation'}")
    if json_summary:
        print_json(summary)
