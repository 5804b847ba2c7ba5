"""Training SG-PR for loop detection: many negatives per positive, mined hard negatives, model
selection by per-query F1-max.

Each batch holds P anchor keyframes of one log, a positive of each (within `positive_m`, a revisit
from another time when there is one, or the same scan augmented anew) and a hard negative of each
(beyond `negative_m`, among the ones the current model scores highest, mined once per epoch). The
graphs are embedded once and all G x G ordered pairs of the batch are scored with the blocked head,
so every anchor meets ~3P - 2 negatives per positive. Loss: BCE on labelled pairs (negatives
weighted up) plus a per-row ranking term (positives above the row's negatives), which is what a
per-query detector needs. Augmentations: the authors' (x-mirror, rotation about z, jitter, scale,
shift) plus node dropping and sector occlusion.

Deterministic: epoch e draws from seed (seed, e), so a resumed run continues exactly.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from sgpr_logs.config.constants import CoordinateMode
from sgpr_logs.config.training import TrainConfig
from sgpr_logs.errors import ConfigError, ModelError
from sgpr_logs.model.features import batch_arrays
from sgpr_logs.model.keyframe_sets import KeyframeSet
from sgpr_logs.model.network import NetworkConfig, SGPRNet
from sgpr_logs.model.scoring import pair_logits, score_matrix
from sgpr_logs.model.validation import evaluate_scores
from sgpr_logs.model.weights import checkpoint_dict, load_weights, save_checkpoint

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int, dict[str, float]], None]


@dataclass
class TrainResult:
    best_epoch: int
    best_metrics: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    output: str = ""


@dataclass
class _Arrays:
    """One log's network inputs before augmentation (coordinate mode applied)."""

    xyz: torch.Tensor  # (M, N, 3)
    classes: torch.Tensor  # (M, N) int64, -1 for padding
    distances: np.ndarray  # (M, M) planar
    stamps_ns: np.ndarray


def _prepare(ks: KeyframeSet, coordinates: CoordinateMode) -> _Arrays:
    xyz, onehot = batch_arrays(ks.graphs, coordinates)
    classes = np.where(onehot.any(axis=2), onehot.argmax(axis=2), -1)
    return _Arrays(torch.from_numpy(xyz), torch.from_numpy(classes), ks.planar_distances(), ks.stamps_ns)


def augment(
    xyz: torch.Tensor, classes: torch.Tensor, config: TrainConfig, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Augmented (B, N, 3) positions and (B, N, C) one-hot; dropped nodes become padding."""
    b, n, _ = xyz.shape
    valid = classes >= 0
    u = lambda *shape: torch.rand(*shape, generator=gen)  # noqa: E731
    keep = valid & (u(b, n) >= u(b, 1) * config.node_drop_max)
    if config.occlusion_probability > 0:
        centre = u(b, 1) * 2 * math.pi
        width = torch.deg2rad(
            config.occlusion_deg_min + u(b, 1) * (config.occlusion_deg_max - config.occlusion_deg_min)
        )
        azimuth = torch.atan2(xyz[..., 1], xyz[..., 0])
        off = torch.remainder(azimuth - centre + math.pi, 2 * math.pi) - math.pi
        hidden = (off.abs() < width / 2) & (u(b, 1) < config.occlusion_probability)
        keep &= ~hidden
    keep = torch.where(keep.any(dim=1, keepdim=True), keep, valid)  # never drop a whole graph
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)  # kept nodes first, in order
    keep = torch.gather(keep, 1, order)
    xyz = torch.gather(xyz, 1, order.unsqueeze(-1).expand(-1, -1, 3))
    classes = torch.gather(classes, 1, order)

    angle = u(b) * 2 * math.pi if config.rotate else torch.zeros(b)
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    if config.mirror:
        rot[:, :, 0] *= torch.where(u(b) < 0.5, -1.0, 1.0).unsqueeze(-1)  # x -> -x before rotating
    scale = config.scale_min + u(b, 1, 1) * (config.scale_max - config.scale_min)
    shift = (u(b, 1, 3) * 2 - 1) * config.shift_m
    jitter = (torch.randn(b, n, 3, generator=gen) * config.jitter_m).clamp(
        -3 * config.jitter_m, 3 * config.jitter_m
    )
    out = (xyz @ rot.transpose(1, 2)) * scale + shift + jitter
    out = torch.where(keep.unsqueeze(-1), out, torch.zeros(()))
    onehot = F.one_hot(classes.clamp(min=0), NetworkConfig().num_classes).to(torch.float32)
    onehot = onehot * keep.unsqueeze(-1)
    return out.to(torch.float32), onehot


def batch_loss(
    logits: torch.Tensor, distances: np.ndarray, config: TrainConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss over all ordered pairs of a batch; `distances` (G, G) between the graphs' keyframes."""
    d = torch.from_numpy(distances)
    off_diagonal = ~torch.eye(len(d), dtype=torch.bool)
    pos = (d <= config.positive_m) & off_diagonal
    neg = d >= config.negative_m
    rank_neg = d > 1.5 * config.positive_m if config.near_negative_m > 0 else neg
    if not pos.any() or not neg.any():
        zero = logits.sum() * 0.0
        return zero, {"loss": 0.0}
    bce = F.binary_cross_entropy_with_logits(logits, pos.to(logits.dtype), reduction="none")
    loss = bce[pos].mean() + config.negative_weight * bce[neg].mean()
    rows = pos.any(dim=1) & rank_neg.any(dim=1)
    rank = torch.zeros(())
    if config.ranking_weight > 0 and rows.any():
        ninf = torch.tensor(-math.inf)
        lp = torch.where(pos, logits, ninf)[rows]
        la = torch.where(pos | rank_neg, logits, ninf)[rows]
        rank = (torch.logsumexp(la, dim=1) - torch.logsumexp(lp, dim=1)).mean()
        loss = loss + config.ranking_weight * rank
    return loss, {"loss": float(loss.detach()), "rank": float(rank.detach())}


def embed_all(net: SGPRNet, arrays: _Arrays, batch: int = 128) -> torch.Tensor:
    """Graph vectors of a whole log in eval mode (no augmentation)."""
    net.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(arrays.xyz), batch):
            cls = arrays.classes[i : i + batch]
            onehot = F.one_hot(cls.clamp(min=0), net.config.num_classes).to(torch.float32) * (
                cls >= 0
            ).unsqueeze(-1)
            out.append(net.embed(arrays.xyz[i : i + batch], onehot))
    return torch.cat(out) if out else torch.zeros(0, net.config.filters_3)


def evaluate(
    net: SGPRNet, arrays: Sequence[_Arrays], sets: Sequence[KeyframeSet], config: TrainConfig
) -> dict[str, float]:
    """Mean per-query and pair F1-max over the validation logs."""
    metrics: list[dict[str, float]] = []
    for a, ks in zip(arrays, sets, strict=True):
        e = embed_all(net, a)
        s = score_matrix(net, e, e, order=config.pair_order)
        metrics.append(evaluate_scores(s, ks, config.time_gap_s, config.positive_m, config.negative_m))
    keys = ("per_query_f1_max", "pair_f1_max", "top1_recall")
    return {f"val_{k}": float(np.nanmean([m[k] for m in metrics])) for k in keys}


def last_checkpoint_path(output: Path) -> Path:
    """The resumable checkpoint beside the best one: model.pt -> model.last.pt."""
    return output.with_name(f"{output.stem}.last{output.suffix or '.pt'}")


class Trainer:
    """Train on some logs, select on others; writes the best model and a resumable last state."""

    def __init__(
        self,
        train_sets: Sequence[KeyframeSet],
        val_sets: Sequence[KeyframeSet],
        config: TrainConfig,
        output: str | Path,
        progress: Progress | None = None,
    ) -> None:
        if not train_sets:
            raise ConfigError("no training logs given")
        if not val_sets:
            raise ConfigError("no validation logs given", option="--val")
        self.config = config
        self.output = Path(output)
        self.progress = progress or (lambda *_: None)
        self.train_sets, self.val_sets = list(train_sets), list(val_sets)
        self.train_arrays = [_prepare(ks, config.coordinates) for ks in train_sets]
        self.val_arrays = [_prepare(ks, config.coordinates) for ks in val_sets]
        torch.manual_seed(config.seed)
        if config.init_weights:
            self.net = load_weights(config.init_weights).net
        else:
            self.net = SGPRNet(NetworkConfig())
        self.optimizer = torch.optim.Adam(
            self.net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        self.epoch = 0
        self.best_epoch = -1
        self.best_metrics: dict[str, float] = {}
        self.history: list[dict[str, float]] = []

    # -- checkpoints -------------------------------------------------------------------------
    def _training_info(self, metrics: dict[str, float]) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "epoch": self.epoch,
            "metrics": metrics,
            "best_epoch": self.best_epoch,
            "best_metrics": self.best_metrics,
            "history": self.history,
            "pair_order": self.config.pair_order,
            "train_logs": [ks.name for ks in self.train_sets],
            "val_logs": [ks.name for ks in self.val_sets],
            "torch_version": str(torch.__version__),
        }

    def resume(self) -> bool:
        """Continue from the last checkpoint when there is one; True if resumed."""
        path = last_checkpoint_path(self.output)
        if not path.is_file():
            return False
        loaded = load_weights(path)
        if loaded.optimizer is None:
            raise ModelError("checkpoint has no optimizer state to resume from", path=path)
        saved = TrainConfig.from_dict(loaded.training.get("config", {}))
        ignore = {"epochs", "time_budget_s"}
        diff = [k for k, v in saved.to_dict().items() if k not in ignore and self.config.to_dict()[k] != v]
        if diff:
            raise ConfigError(
                f"resume: configuration differs from the checkpoint's ({', '.join(diff)})", path=path
            )
        self.net.load_state_dict(loaded.net.state_dict())
        self.optimizer.load_state_dict(loaded.optimizer)
        self.epoch = int(loaded.training["epoch"])
        self.best_epoch = int(loaded.training.get("best_epoch", -1))
        self.best_metrics = dict(loaded.training.get("best_metrics", {}))
        self.history = list(loaded.training.get("history", []))
        return True

    # -- one epoch ---------------------------------------------------------------------------
    def _mine(self, rng: np.random.Generator) -> list[np.ndarray]:
        """(M, h) hard negatives per log: the highest-scoring keyframes beyond `negative_m`."""
        h = self.config.hard_negatives
        out = []
        for a in self.train_arrays:
            e = embed_all(self.net, a)
            s = score_matrix(self.net, e, e, order=self.config.pair_order)
            s[a.distances < self.config.negative_m] = -np.inf
            k = min(h, len(s))
            top = np.argsort(-s, axis=1, kind="stable")[:, :k]
            bad = ~np.isfinite(np.take_along_axis(s, top, axis=1))
            random = rng.integers(0, len(s), size=top.shape)  # rows with too few negatives
            out.append(np.where(bad, random, top))
        return out

    def _partners(
        self, a: _Arrays, anchors: np.ndarray, hard: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        c = self.config
        d = a.distances[anchors]
        dt = np.abs(a.stamps_ns[anchors][:, None] - a.stamps_ns[None, :]) * 1e-9
        positives = np.empty(len(anchors), dtype=np.int64)
        for r, i in enumerate(anchors):
            near = np.flatnonzero((d[r] <= c.positive_m) & (np.arange(len(d[r])) != i))
            revisit = near[dt[r, near] >= c.time_gap_s]
            draw = rng.random()
            if draw < c.same_scan_positive or len(near) == 0:
                positives[r] = i
            elif len(revisit) and rng.random() < c.revisit_positive:
                positives[r] = rng.choice(revisit)
            else:
                positives[r] = rng.choice(near)
        negatives = hard[anchors, rng.integers(0, hard.shape[1], len(anchors))]
        if c.near_negative_m <= 0:
            return np.concatenate([anchors, positives, negatives])
        near_negatives = np.empty(len(anchors), dtype=np.int64)
        for r in range(len(anchors)):
            band = np.flatnonzero((d[r] > 1.5 * c.positive_m) & (d[r] <= c.near_negative_m))
            other = band[dt[r, band] >= c.time_gap_s]
            pool = other if len(other) else band
            near_negatives[r] = rng.choice(pool) if len(pool) else negatives[r]
        return np.concatenate([anchors, positives, negatives, near_negatives])

    def _train_epoch(self, rng: np.random.Generator, gen: torch.Generator) -> dict[str, float]:
        hard = self._mine(rng)
        batches = []
        p = self.config.anchors_per_batch
        for li, a in enumerate(self.train_arrays):
            perm = rng.permutation(len(a.xyz))
            batches += [(li, perm[i : i + p]) for i in range(0, len(perm), p) if len(perm[i : i + p]) >= 2]
        order = rng.permutation(len(batches))
        if self.config.anchors_per_epoch > 0:
            order = order[: max(1, self.config.anchors_per_epoch // p)]
        losses = []
        self.net.train()
        for n, bi in enumerate(order):
            li, anchors = batches[bi]
            a = self.train_arrays[li]
            idx = self._partners(a, anchors, hard[li], rng)
            xyz, onehot = augment(a.xyz[idx], a.classes[idx], self.config, gen)
            e = self.net.embed(xyz, onehot)
            logits = pair_logits(self.net, e, e)
            loss, info = batch_loss(logits, a.distances[np.ix_(idx, idx)], self.config)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(info["loss"])
            self.progress(
                "train", n + 1, len(order), {"epoch": self.epoch + 1, "loss": float(np.mean(losses))}
            )
        return {"train_loss": float(np.mean(losses)) if losses else float("nan")}

    def run(self) -> TrainResult:
        c = self.config
        start = time.monotonic()
        last_epoch_s = 0.0
        while self.epoch < c.epochs:
            if c.time_budget_s and time.monotonic() - start + last_epoch_s > c.time_budget_s:
                log.info("time budget reached after %d epochs", self.epoch)
                break
            t0 = time.monotonic()
            rng = np.random.default_rng([c.seed, self.epoch])
            gen = torch.Generator().manual_seed(c.seed * 100_003 + self.epoch)
            for group in self.optimizer.param_groups:  # cosine decay over the planned epochs
                group["lr"] = c.learning_rate * 0.5 * (1 + math.cos(math.pi * self.epoch / c.epochs))
            metrics = self._train_epoch(rng, gen)
            train_s = time.monotonic() - t0
            metrics.update(evaluate(self.net, self.val_arrays, self.val_sets, c))
            self.epoch += 1
            last_epoch_s = time.monotonic() - t0
            metrics.update({"epoch": float(self.epoch), "epoch_s": last_epoch_s, "train_s": train_s})
            self.history.append(metrics)
            key = (metrics["val_per_query_f1_max"], metrics["val_pair_f1_max"])
            best_key = (
                self.best_metrics.get("val_per_query_f1_max", -1.0),
                self.best_metrics.get("val_pair_f1_max", -1.0),
            )
            if key > best_key:
                self.best_epoch, self.best_metrics = self.epoch, metrics
                save_checkpoint(
                    self.output, checkpoint_dict(self.net, c.coordinates, self._training_info(metrics))
                )
            save_checkpoint(
                last_checkpoint_path(self.output),
                checkpoint_dict(
                    self.net, c.coordinates, self._training_info(metrics), self.optimizer.state_dict()
                ),
            )
            self.progress("epoch", self.epoch, c.epochs, metrics)
        return TrainResult(self.best_epoch, self.best_metrics, self.history, str(self.output))
