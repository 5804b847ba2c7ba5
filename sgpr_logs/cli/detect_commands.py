"""`sgpr-logs detect` and `sgpr-logs evaluate`: thin commands over sgpr_logs.pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Optional

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.config import help_default
from sgpr_logs.reader.options import (
    CloudTopic,
    GtFile,
    GtFrame,
    GtTopic,
    LabelField,
    LabelTopic,
    PoseFile,
    PoseFrame,
    PoseTopic,
    StampSource,
)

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
    config: Annotated[
        Optional[Path],  # noqa: UP045
        typer.Option("--config", help="YAML or TOML file of detect options (config.yaml of a run works)."),
    ] = None,
    threshold: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--threshold",
            help=f"Score a candidate needs (default {help_default('threshold')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    top_k: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option(
            "--top-k",
            help=f"Matches kept per query (default {help_default('top_k')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    all_queries: Annotated[
        bool,
        typer.Option(
            "--all-queries",
            help="Also write each query's best match below the threshold.",
            rich_help_panel=_DETECT,
        ),
    ] = False,
    time_window: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--time-window",
            help=f"Seconds a match must lie in the past (default {help_default('time_window_s')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    distance_window: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--distance-window",
            help=f"Metres of travel a match must lie behind (default {help_default('distance_window_m')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    keyframe_distance: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-distance",
            help=f"Metres of travel between keyframes (default {help_default('keyframe_distance_m')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    keyframe_angle: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-angle",
            help=f"Degrees of turn that also make a keyframe (default {help_default('keyframe_angle_deg')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    keyframe_time: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--keyframe-time",
            help=f"Seconds that also make a keyframe (default {help_default('keyframe_time_s')}).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    nms_radius: Annotated[
        Optional[float],  # noqa: UP045
        typer.Option(
            "--nms-radius",
            help="Metres of travel within which weaker duplicate loops are suppressed "
            f"(default {help_default('nms_radius_m')}; 0 off).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    label_map: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option(
            "--label-map",
            help="Taxonomy of the labels: semantickitti (default), "
            "semantickitti-train, nuscenes-lidarseg, waymo-segmentation or a YAML file.",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    weights: Annotated[
        Optional[Path],  # noqa: UP045
        typer.Option(
            "--weights",
            help="Model weights: ours or the authors' .pth (default: shipped).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    score_order: Annotated[
        Optional[str],  # noqa: UP045
        typer.Option(
            "--score-order",
            help="forward, reverse, mean, min or max (default: the model's).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    geometry_check: Annotated[
        Optional[bool],  # noqa: UP045
        typer.Option(
            "--geometry-check/--no-geometry-check",
            help="Verify candidates by node layout.",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    verify_top_k: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option(
            "--verify-top-k",
            help="SG-PR matches per query checked geometrically and re-ranked "
            f"(default {help_default('verify_top_k')}; 0: only top-k).",
            rich_help_panel=_DETECT,
        ),
    ] = None,
    workers: Annotated[
        Optional[int],  # noqa: UP045
        typer.Option(
            "--workers",
            help=f"Processes for graphs and the geometric check (default {help_default('workers')}; 1: one).",
            min=1,
        ),
    ] = None,
    with_input: Annotated[
        bool,
        typer.Option("--with-input", help="Also write a copy of the input MCAP with the result channels."),
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or summary.")] = False,
    json_summary: Annotated[
        bool, typer.Option("--json", help="Print the summary as one JSON object on stdout.")
    ] = False,
    cloud_topic: CloudTopic = None,
    label_topic: LabelTopic = None,
    label_field: LabelField = "label",
    pose_topic: PoseTopic = None,
    gt_topic: GtTopic = None,
    pose_file: PoseFile = None,
    gt_file: GtFile = None,
    gt_frame: GtFrame = None,
    pose_frame: PoseFrame = None,
    stamp_source: StampSource = "header",
) -> None:
    """Find loop closures in a log: candidates, keyframes, loops.mcap, posegraph.g2o, evaluation.

    Progress and the summary table go to stderr; --json prints the summary on stdout."""
    from sgpr_logs.cli.output import print_json, status_console
    from sgpr_logs.pipeline import NoProgress, run_detection
    from sgpr_logs.reader.options import read_options

    read_options(
        cloud_topic,
        label_topic,
        label_field,
        pose_topic,
        gt_topic,
        pose_file,
        gt_file,
        stamp_source,
        gt_frame=gt_frame,
        pose_frame=pose_frame,
    )
    read = {
        "cloud_topic": cloud_topic,
        "label_topic": label_topic,
        "pose_topic": pose_topic,
        "gt_topic": gt_topic,
        "pose_file": None if pose_file is None else str(pose_file),
        "gt_file": None if gt_file is None else str(gt_file),
        "gt_frame": gt_frame,
        "pose_frame": pose_frame,
    }
    read = {k: v for k, v in read.items() if v is not None}
    if label_field != "label":
        read["label_field"] = label_field
    if stamp_source != "header":
        read["stamp_source"] = stamp_source
    options = {
        "threshold": threshold,
        "top_k": top_k,
        "time_window_s": time_window,
        "distance_window_m": distance_window,
        "keyframe_distance_m": keyframe_distance,
        "keyframe_angle_deg": keyframe_angle,
        "keyframe_time_s": keyframe_time,
        "nms_radius_m": nms_radius,
        "label_map": label_map,
        "weights": None if weights is None else str(weights.expanduser().resolve()),
        "score_order": score_order,
        "geometry_check": geometry_check,
        "verify_top_k": verify_top_k,
        "workers": workers,
    }
    overrides: dict[str, Any] = {k: v for k, v in options.items() if v is not None}
    if all_queries:
        overrides["all_queries"] = True
    if with_input:
        overrides["with_input"] = True
    if read:
        overrides["read"] = read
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
    from sgpr_logs.config import load_config
    from sgpr_logs.pipeline import evaluate_results
    from sgpr_logs.writers.results_dir import check_output

    check_output(results_dir, "detect", [gt_file, weights], "RESULTS_DIR")  # before loading a model
    model = None
    if weights is not None:
        from sgpr_logs.model import SGPRModel

        model = SGPRModel.load(weights)
    elif (results_dir / "config.yaml").is_file():
        cfg = load_config(results_dir / "config.yaml")
        from sgpr_logs.model import SGPRModel

        model = SGPRModel.load(cfg.weights)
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
