"""`sgpr-logs score` and `sgpr-logs train` end to end (tiny simulated logs)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from sgpr_logs.cli.app import app

runner = CliRunner()


def test_score_prints_both_orders_of_the_authors_graphs(shared_data: Path) -> None:
    ref = shared_data / "sgpr_reference"
    result = runner.invoke(
        app,
        [
            "score",
            str(ref / "graphs" / "0.json"),
            str(ref / "graphs" / "3.json"),
            "--weights",
            str(ref / "model.pth"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "score(A, B) 0.99797" in result.output
    assert "score(B, A) 0.98184" in result.output
    assert "mean" in result.output and "authors" in result.output


def test_score_with_missing_weights_is_a_model_error(shared_data: Path, tmp_path: Path) -> None:
    g = shared_data / "sgpr_reference" / "graphs" / "0.json"
    result = runner.invoke(app, ["score", str(g), str(g), "--weights", str(tmp_path / "none.pt")])
    assert result.exit_code != 0
    assert "--weights" in str(result.exception)


@pytest.fixture(scope="module")
def tiny_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("logs")
    paths = []
    for seed in (1001, 2001):
        path = folder / f"tiny_{seed}.mcap"
        args = ["simulate", "-o", str(path), "--seed", str(seed), "--beams", "16", "--columns", "256"]
        args += ["--rate", "1", "--route", "loop-ccw,loop-cw", "--block-size", "45-55"]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        paths.append(path)
    return paths


def test_train_then_score_with_the_trained_model(
    tiny_logs: list[Path], tmp_path: Path, shared_data: Path
) -> None:
    out = tmp_path / "model.pt"
    cache = tmp_path / "cache"
    args = ["train", str(tiny_logs[0]), "--val", str(tiny_logs[1]), "-o", str(out)]
    args += ["--epochs", "1", "--anchors", "8", "--cache-dir", str(cache), "--seed", "5"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "best epoch 1" in result.output
    assert len(list(cache.glob("*.npz"))) == 2  # one graph cache per log
    ckpt = torch.load(out, weights_only=True)
    assert ckpt["training"]["config"]["seed"] == 5
    assert ckpt["training"]["train_logs"] == ["tiny_1001"]

    resumed = runner.invoke(
        app, [*args[:-4], "--epochs", "2", "--cache-dir", str(cache), "--seed", "5", "--resume"]
    )
    assert resumed.exit_code == 0, resumed.output
    assert "resumed after epoch 1" in resumed.output
    assert len(torch.load(out.with_name("model.last.pt"), weights_only=True)["training"]["history"]) == 2

    g = shared_data / "sgpr_reference" / "graphs"
    scored = runner.invoke(app, ["score", str(g / "0.json"), str(g / "250.json"), "--weights", str(out)])
    assert scored.exit_code == 0, scored.output
    assert "coordinates gravity" in scored.output
