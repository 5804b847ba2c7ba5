"""Training: augmentation, loss, checkpoints (weights_only), resume and model selection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_fakes import synthetic_drive

from sgpr_logs.errors import ConfigError
from sgpr_logs.model import SGPRModel
from sgpr_logs.model.keyframe_sets import load_keyframe_set, save_keyframe_set
from sgpr_logs.model.training import TrainConfig, Trainer, augment, batch_loss, last_checkpoint_path
from sgpr_logs.model.validation import per_query_f1_max

TINY = TrainConfig(epochs=1, anchors_per_batch=8, seed=3, hard_negatives=3)


@pytest.fixture(scope="module")
def sets() -> tuple[list, list]:
    short = dict(laps=1.3, side_m=40.0, step_m=4.0)
    return [synthetic_drive(1, **short)], [synthetic_drive(2, **short)]


def test_augment_keeps_padding_zero_and_drops_nodes() -> None:
    gen = torch.Generator().manual_seed(0)
    xyz = torch.randn(16, 100, 3) * 10
    classes = torch.randint(0, 12, (16, 100))
    classes[:, 60:] = -1
    xyz[:, 60:] = 0
    cfg = TINY.replace(node_drop_max=0.5, occlusion_probability=1.0)
    out, onehot = augment(xyz, classes, cfg, gen)
    kept = onehot.sum(-1) > 0
    assert (onehot.sum(-1) <= 1).all()
    assert not out[~kept].any()  # dropped and padding nodes are zero, like the reference padding
    assert (kept.sum(1) < 60).all() and (kept.sum(1) >= 1).all()
    assert (kept[:, :-1].int() >= kept[:, 1:].int()).all()  # kept nodes packed first
    # geometry: distances between kept nodes scale by at most the scale range (plus jitter)
    plain = TINY.replace(
        node_drop_max=0.0,
        occlusion_probability=0.0,
        jitter_m=0.0,
        shift_m=0.0,
        scale_min=1.0,
        scale_max=1.0,
    )
    rotated, _ = augment(xyz, classes, plain, torch.Generator().manual_seed(1))
    torch.testing.assert_close(rotated.norm(dim=-1)[:, :60], xyz.norm(dim=-1)[:, :60], atol=1e-4, rtol=1e-4)
    assert not torch.allclose(rotated, xyz)


def test_batch_loss_prefers_positives_above_negatives() -> None:
    d = np.array([[0, 1, 50], [1, 0, 50], [50, 50, 0]], dtype=np.float64)
    good = torch.tensor([[9.0, 5.0, -5.0], [5.0, 9.0, -5.0], [-5.0, -5.0, 9.0]])
    loss_good, _ = batch_loss(good, d, TINY)
    loss_bad, _ = batch_loss(-good, d, TINY)
    assert float(loss_good) < float(loss_bad)


def test_per_query_f1_counts_best_earlier_match() -> None:
    stamps = np.array([0, 40, 80], dtype=np.int64) * 1_000_000_000
    d = np.array([[0, 50, 1], [50, 0, 60], [1, 60, 0]], dtype=np.float64)
    s = np.array([[0, 0, 0], [0.1, 0, 0], [0.9, 0.2, 0]])
    out = per_query_f1_max(s, stamps, d)
    assert out["per_query_f1_max"] == pytest.approx(1.0)
    s[2] = [0.2, 0.9, 0]  # the best match is now the wrong place
    assert per_query_f1_max(s, stamps, d)["per_query_f1_max"] < 1.0


def test_graph_cache_round_trip(tmp_path: Path, sets: tuple[list, list]) -> None:
    ks = sets[0][0]
    save_keyframe_set(tmp_path / "a.npz", ks)
    back = load_keyframe_set(tmp_path / "a.npz")
    assert back.name == ks.name and len(back) == len(ks)
    np.testing.assert_array_equal(back.stamps_ns, ks.stamps_ns)
    for g, h in zip(ks.graphs, back.graphs, strict=True):
        np.testing.assert_array_equal(g.classes, h.classes)
        np.testing.assert_array_equal(g.centroids, h.centroids)
        assert g.ground_height == h.ground_height


def test_train_writes_loadable_checkpoints_and_resumes(tmp_path: Path, sets: tuple[list, list]) -> None:
    out = tmp_path / "model.pt"
    first = Trainer(*sets, TINY, out).run()
    assert first.best_epoch == 1 and out.is_file() and last_checkpoint_path(out).is_file()
    raw = torch.load(out, weights_only=True)
    assert raw["training"]["config"]["seed"] == 3
    assert "optimizer" not in raw  # the shipped form stays small
    assert "optimizer" in torch.load(last_checkpoint_path(out), weights_only=True)
    model = SGPRModel.load(out)
    assert model.coordinates == "gravity" and model.pair_order == "mean"

    # resuming for one more epoch equals training two epochs straight
    longer = TINY.replace(epochs=2)
    resumed = Trainer(*sets, longer, out)
    assert resumed.resume() and resumed.epoch == 1
    resumed.run()
    straight = Trainer(*sets, longer, tmp_path / "straight.pt")
    straight.run()
    for k, v in straight.net.state_dict().items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, atol=1e-5, rtol=1e-4)
    assert len(resumed.history) == 2


def test_resume_refuses_other_configuration(tmp_path: Path, sets: tuple[list, list]) -> None:
    out = tmp_path / "model.pt"
    Trainer(*sets, TINY, out).run()
    other = Trainer(*sets, TINY.replace(learning_rate=0.5), out)
    with pytest.raises(ConfigError, match="learning_rate"):
        other.resume()


def test_bad_training_config() -> None:
    with pytest.raises(ConfigError):
        TrainConfig(coordinates="polar")
    with pytest.raises(ConfigError):
        Trainer([], [], TINY, "x.pt")


def test_near_negatives_join_the_batch_and_the_ranking(tmp_path: Path, sets: tuple[list, list]) -> None:
    cfg = TINY.replace(near_negative_m=12.0)
    trainer = Trainer(*sets, cfg, tmp_path / "m.pt")
    a = trainer.train_arrays[0]
    anchors = np.arange(8)
    idx = trainer._partners(a, anchors, trainer._mine(np.random.default_rng(0))[0], np.random.default_rng(1))
    assert len(idx) == 4 * len(anchors)
    near = a.distances[anchors, idx[24:]]
    assert ((near > 4.5) & (near <= 12.0)).mean() > 0.5
    # a pair 6 m apart ranked above the positive costs loss only with near negatives on
    d = np.array([[0, 1, 6, 50], [1, 0, 6, 50], [6, 6, 0, 50], [50, 50, 50, 0]], dtype=np.float64)
    logits = torch.tensor([[0, 2.0, 5.0, -5], [2.0, 0, 5.0, -5], [5.0, 5.0, 0, -5], [-5, -5, -5, 0]])
    _, off = batch_loss(logits, d, TINY)
    _, on = batch_loss(logits, d, cfg)
    assert on["rank"] > off["rank"] + 1.0
