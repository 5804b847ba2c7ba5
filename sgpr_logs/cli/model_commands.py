"""`sgpr-logs score` (one pair by hand) and `sgpr-logs train` (our own model from simulated logs)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgpr_logs.cli.app import app

_WEIGHTS_HELP = "Weights: an sgpr-logs checkpoint or the authors' model.pth (default: the shipped model)."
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
