"""Retrieval: every query scored against the earlier keyframes in blocks, top-k shortlists kept."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from sgpr_logs.config import DetectConfig
from sgpr_logs.detector import Matches, eligible_mask, iter_blocks, merge_top_k, top_k_block
from sgpr_logs.pipeline.stages import NoProgress, PlaceModel, Progress

COL_BLOCK = 2048  # database columns per scored block: memory per block stays fixed as drives grow


def shortlist_size(cfg: DetectConfig) -> int:
    """Matches kept per query: `verify_top_k` when the geometric check re-ranks them, else `top_k`."""
    verify = cfg.verification.enabled and cfg.retrieval.verify_top_k > 0
    return max(cfg.retrieval.top_k, cfg.retrieval.verify_top_k) if verify else cfg.retrieval.top_k


def score_blocks(
    model: PlaceModel,
    embeddings: np.ndarray,
    stamps_ns: np.ndarray,
    min_gap_s: float,
    block: int,
    order: str | None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(rows, cols, S) per block of queries against the earlier keyframes at least `min_gap_s` older,
    in column chunks of COL_BLOCK (rows ascending, then columns)."""
    n = len(embeddings)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    for q0, q1 in iter_blocks(n, block):
        c1 = int(np.searchsorted(stamps, stamps[q1 - 1] - int(min_gap_s * 1e9), side="right"))
        c1 = min(c1, q1)
        rows = np.arange(q0, q1)
        for c0 in range(0, c1, COL_BLOCK):
            c_end = min(c1, c0 + COL_BLOCK)
            S = model.score_matrix(embeddings[q0:q1], embeddings[c0:c_end], order=order)
            yield rows, np.arange(c0, c_end), np.asarray(S, dtype=np.float32)


def search(
    model: PlaceModel,
    E: np.ndarray,
    stamps: np.ndarray,
    travelled: np.ndarray,
    cfg: DetectConfig,
    pairs=None,
    progress: Progress | None = None,
    k: int | None = None,
    usable: np.ndarray | None = None,
) -> Matches:
    """Top-k (default `cfg.retrieval.top_k`) per query over all blocks; feeds the pair-protocol accumulator
    on the way. Keyframes not `usable` (graphs without nodes) are neither queries nor matches."""
    progress = progress or NoProgress()
    k = cfg.retrieval.top_k if k is None else k
    gap = (
        cfg.retrieval.time_window_s
        if pairs is None
        else min(cfg.retrieval.time_window_s, cfg.evaluation.pair_time_gap_s)
    )
    parts: list[Matches] = []
    row_parts: list[Matches] = []
    current = -1
    progress.start("score", len(E))
    for rows, cols, S in score_blocks(model, E, stamps, gap, cfg.retrieval.block_size, cfg.model.score_order):
        if rows[0] != current and row_parts:
            parts.append(merge_top_k(row_parts, k))
            row_parts = []
        if rows[0] != current:
            progress.advance("score", len(rows))
            current = int(rows[0])
        mask = eligible_mask(
            rows, cols, stamps, travelled, cfg.retrieval.time_window_s, cfg.retrieval.distance_window_m
        )
        if usable is not None:
            mask &= usable[rows][:, None] & usable[cols][None, :]
        row_parts.append(top_k_block(rows, cols, S, mask, k))
        if pairs is not None:
            pairs.add_block(rows, cols, S)
    if row_parts:
        parts.append(merge_top_k(row_parts, k))
    progress.finish("score")
    return Matches.concat(parts)
