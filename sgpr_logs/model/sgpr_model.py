"""`SGPRModel`: the network with its weights, coordinate mode and pair order, for the pipeline."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgpr_logs.errors import ModelError
from sgpr_logs.model.features import COORDINATE_MODES, batch_arrays
from sgpr_logs.model.network import SGPRNet
from sgpr_logs.model.scoring import PAIR_ORDERS, score_matrix
from sgpr_logs.model.weights import load_weights
from sgpr_logs.records import NodeGraph

DEFAULT_PAIR_ORDER = "mean"


class SGPRModel:
    """Embed graphs once (`embed_graphs`), then score all pairs cheaply (`score_matrix`).

    `pair_order` is how detection combines the two orders of the asymmetric score: "mean" of
    score(q, d) and score(d, q) by default (see the README's model section for why).
    """

    def __init__(
        self,
        net: SGPRNet,
        coordinates: str = "gravity",
        pair_order: str = DEFAULT_PAIR_ORDER,
        source: str = "",
        kind: str = "checkpoint",
    ) -> None:
        if coordinates not in COORDINATE_MODES:
            raise ModelError(f"unknown coordinate mode {coordinates!r}; expected one of {COORDINATE_MODES}")
        if pair_order not in PAIR_ORDERS:
            raise ModelError(f"unknown pair order {pair_order!r}; expected one of {PAIR_ORDERS}")
        self.net = net.eval()
        self.coordinates = coordinates
        self.pair_order = pair_order
        self.source = source
        self.kind = kind

    @classmethod
    def load(cls, weights: str | Path | None = None, coordinates: str | None = None) -> SGPRModel:
        """None -> the shipped default; a path -> our checkpoint or the authors' .pth.

        `coordinates` overrides the mode stored with the weights (the authors' weights: "raw").
        """
        loaded = load_weights(weights)
        order = str(loaded.training.get("pair_order", DEFAULT_PAIR_ORDER))
        return cls(loaded.net, coordinates or loaded.coordinates, order, loaded.source, loaded.kind)

    @property
    def embedding_size(self) -> int:
        return self.net.config.filters_3

    def embed_graphs(self, graphs: Sequence[NodeGraph], batch: int = 64) -> np.ndarray:
        """(N, 32) float32 graph vectors; compute once per keyframe and cache."""
        out = np.zeros((len(graphs), self.embedding_size), dtype=np.float32)
        with torch.inference_mode():
            for i in range(0, len(graphs), batch):
                xyz, onehot = batch_arrays(graphs[i : i + batch], self.coordinates)  # type: ignore[arg-type]
                e = self.net.embed(torch.from_numpy(xyz), torch.from_numpy(onehot))
                out[i : i + len(xyz)] = e.numpy()
        return out

    def score_matrix(
        self, e_q: np.ndarray, e_d: np.ndarray, block: int = 1024, order: str | None = None
    ) -> np.ndarray:
        """(Nq, Nd) float32; "forward" gives S[i, j] = score(q_i, d_j) exactly."""
        return score_matrix(self.net, e_q, e_d, block=block, order=order or self.pair_order)  # type: ignore[arg-type]

    def score_graphs(self, a: Any, b: Any, order: str = "forward") -> float:
        """The score of one pair; "forward" is the authors' score(a, b)."""
        e = self.embed_graphs([a, b])
        return float(self.score_matrix(e[:1], e[1:], order=order)[0, 0])
