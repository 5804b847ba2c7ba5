"""`sgpr-logs score` (one pair by hand) and `sgpr-logs train` (our own model from simulated logs)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgpr_logs.cli.app import app
from sgpr_logs.config.training import TrainConfig

_WEIGHTS_HELP = "Weights: an sgpr-logs checkpoint or the authors' model.pth (default: the shipped model)."
_TRAIN = TrainConfig()  # train's defaults and help texts are the training config's


def _help(name: str) -> str:
    return TrainConfig.model_fields[name].description or ""


_COORDS_HELP = "Override the node coordinates the weights expect: raw (authors') or gravity."


@app.command()
def score(
    graph_a: Annotated[Path, typer.Argument(help="First graph (the authors' JSON graph or ours).")],
    graph_b: Annotated[Path, typer.Argument(help="Second graph.")],
    weights: Annotated[Path | None, typer.Option("--weights", help=_WEIGHTS_HELP)] = None,
    coordinates: Annotated[str | None, typer.Option("--coordinates", help=_COORDS_HELP)] = None,
) -> None:
    """Score two graphs with SG-PR: both orders (the network is not symmetric) and the combined score."""
    from sgpr_logs.graph_io import read_graph
    from sgpr_logs.model import SGPRModel

    model = SGPRModel.load(weights, coordinates=coordinates)
    a, b = read_graph(graph_a), read_graph(graph_b)
    e = model.embed_graphs([a, b])
    forward = float(model.score_matrix(e[:1], e[1:], order="forward")[0, 0])
    backward = float(model.score_matrix(e[1:], e[:1], order="forward")[0, 0])
    combined = float(model.score_matrix(e[:1], e[1:])[0, 0])
    typer.echo(f"score(A, B) {forward:.7g}")
    typer.echo(f"score(B, A) {backward:.7g}")
    typer.echo(f"{model.pair_order:<11} {combined:.7g}  (what detection uses)")
    typer.echo(f"weights     {model.source} ({model.kind}, coordinates {model.coordinates})")


@app.command()
def train(
    logs: Annotated[list[Path], typer.Argument(help="Training logs with labelled clouds and ground truth.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Best model (by validation F1-max).")],
    val: Annotated[list[Path], typer.Option("--val", help="Validation log (repeatable); not a test log.")],
    epochs: Annotated[int, typer.Option(help=_help("epochs"))] = _TRAIN.epochs,
    seed: Annotated[int, typer.Option(help=_help("seed"))] = _TRAIN.seed,
    coordinates: Annotated[str, typer.Option(help=_help("coordinates"))] = _TRAIN.coordinates,
    pair_order: Annotated[str, typer.Option(help=_help("pair_order"))] = _TRAIN.pair_order,
    anchors: Annotated[int, typer.Option(help=_help("anchors_per_batch"))] = _TRAIN.anchors_per_batch,
    anchors_per_epoch: Annotated[
        int, typer.Option(help=_help("anchors_per_epoch"))
    ] = _TRAIN.anchors_per_epoch,
    near_negative: Annotated[float, typer.Option(help=_help("near_negative_m"))] = _TRAIN.near_negative_m,
    learning_rate: Annotated[float, typer.Option(help=_help("learning_rate"))] = _TRAIN.learning_rate,
    time_budget: Annotated[float, typer.Option(help="Stop after this many minutes (0: none).")] = 0.0,
    init_weights: Annotated[Path | None, typer.Option(help=_help("init_weights"))] = None,
    cache_dir: Annotated[
        Path | None, typer.Option(help="Cache each log's keyframe graphs here (one .npz per log).")
    ] = None,
    keyframe_distance: Annotated[float, typer.Option(help="Keyframe spacing in metres.")] = 1.0,
    resume: Annotated[bool, typer.Option(help="Continue from OUTPUT's .last checkpoint.")] = False,
) -> None:
    """Train an SG-PR model for loop detection on simulated (or any ground-truthed) logs."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

    from sgpr_logs.model.keyframe_sets import load_or_build
    from sgpr_logs.model.training import TrainConfig, Trainer

    config = TrainConfig.build(
        {
            "epochs": epochs,
            "seed": seed,
            "coordinates": coordinates,
            "pair_order": pair_order,
            "anchors_per_batch": anchors,
            "anchors_per_epoch": anchors_per_epoch,
            "learning_rate": learning_rate,
            "near_negative_m": near_negative,
            "time_budget_s": time_budget * 60.0,
            "init_weights": None if init_weights is None else str(init_weights),
        }
    )
    console = Console(stderr=True)
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns, console=console) as bar:
        sets = {}
        for path in [*logs, *val]:
            task = bar.add_task(f"graphs {path.name}", total=None, info="")

            def advance(n: int, t: TaskID = task) -> None:
                bar.update(t, completed=n)

            ks = load_or_build(path, cache_dir, keyframe_distance, on_keyframe=advance)
            bar.update(task, total=len(ks), completed=len(ks), info=f"{len(ks)} keyframes")
            sets[path] = ks
        trainer = Trainer([sets[p] for p in logs], [sets[p] for p in val], config, output)
        if resume and trainer.resume():
            console.print(f"resumed after epoch {trainer.epoch}")
        epoch_task = bar.add_task("epochs", total=epochs, completed=trainer.epoch, info="")
        batch_task = bar.add_task("batches", total=None, info="")

        def progress(phase: str, done: int, total: int, info: dict[str, float]) -> None:
            if phase == "train":
                bar.update(batch_task, total=total, completed=done, info=f"loss {info['loss']:.3f}")
            else:
                bar.update(epoch_task, completed=done)
                console.print(
                    f"epoch {done}: loss {info['train_loss']:.3f}, val per-query F1-max "
                    f"{info['val_per_query_f1_max']:.3f}, pair F1-max {info['val_pair_f1_max']:.3f}, "
                    f"{info['epoch_s']:.0f} s"
                )

        trainer.progress = progress
        result = trainer.run()
    typer.echo(
        f"best epoch {result.best_epoch}: val per-query F1-max "
        f"{result.best_metrics.get('val_per_query_f1_max', float('nan')):.3f}, pair F1-max "
        f"{result.best_metrics.get('val_pair_f1_max', float('nan')):.3f} -> {output}",
        err=True,
    )
