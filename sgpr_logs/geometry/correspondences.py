"""Same-class node correspondences of one query graph against its whole shortlist, as flat arrays.

The graphs are small (tens of nodes), so checking pair by pair pays numpy's per-call cost, not
arithmetic; laying every pair's correspondences out one after the other lets sampling, scoring and
refinement treat the whole shortlist in a few array passes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sgpr_logs.records import NodeGraph


def gravity(graph: NodeGraph) -> np.ndarray:
    """The graph's rotation into its gravity-aligned frame."""
    return np.asarray(graph.gravity_rotation, dtype=np.float64)


def exclusive_cumsum(n: np.ndarray) -> np.ndarray:
    """Start offsets of consecutive segments of lengths `n`."""
    out = np.zeros(len(n), dtype=np.int64)
    np.cumsum(n[:-1], out=out[1:])
    return out


def ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated `arange(s, s + n)` for each (s, n)."""
    total = int(lengths.sum())
    return np.repeat(starts - exclusive_cumsum(lengths), lengths) + np.arange(total)


def sum_squares(cols: Sequence[np.ndarray]) -> np.ndarray:
    """x0 * x0 + x1 * x1 + ..., left to right (the order fixes the rounding of every distance)."""
    acc = cols[0] * cols[0]
    for x in cols[1:]:
        acc = acc + x * x
    return acc


def segment_argmin(d: np.ndarray, seg_off: np.ndarray, seg_len: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per contiguous segment the smallest value and the first position holding it (argmin's tie rule)."""
    low = np.minimum.reduceat(d, seg_off)
    at = np.where(d == np.repeat(low, seg_len), np.arange(len(d)), len(d))
    return low, np.minimum.reduceat(at, seg_off)


@dataclass(frozen=True)
class Batch:
    """One query and its matches in their gravity frames, with their same-class correspondences.

    A segment is a (pair, query node) with at least one match node of its class; its
    correspondences are those match nodes in ascending row order: the class group a sample draws
    its partner from and the candidates of the nearest-node search. Segments run pair by pair,
    query node by query node, and correspondences segment by segment.
    """

    xq: np.ndarray  # (Kq, 3)
    cq: np.ndarray
    xm: np.ndarray  # (sum Km, 3): all match graphs, one after the other
    km: np.ndarray  # (P,) nodes per match graph
    n_cand: np.ndarray  # (P,) segments per pair: query nodes whose class the match has
    seg_base: np.ndarray  # (P,) first segment of each pair
    seg_pair: np.ndarray  # per segment: its pair
    seg_i: np.ndarray  # ... its query node
    seg_len: np.ndarray  # ... its number of correspondences
    seg_off: np.ndarray  # ... its first correspondence
    corr_m: np.ndarray  # per correspondence: its match row in `xm`
    corr_i: np.ndarray  # ... its query node
    n_corr: np.ndarray  # (P,) correspondences per pair
    corr_base: np.ndarray  # (P,) first correspondence of each pair

    @staticmethod
    def build(query_graph: NodeGraph, match_graphs: Sequence[NodeGraph]) -> Batch:
        cq = np.asarray(query_graph.classes, dtype=np.int64).reshape(-1)
        xq = np.asarray(query_graph.centroids, dtype=np.float64).reshape(-1, 3) @ gravity(query_graph).T
        cms = [np.asarray(g.classes, dtype=np.int64).reshape(-1) for g in match_graphs]
        xm = np.concatenate(
            [np.asarray(g.centroids, dtype=np.float64).reshape(-1, 3) @ gravity(g).T for g in match_graphs]
        )
        P, kq = len(match_graphs), len(cq)
        km = np.array([len(c) for c in cms], dtype=np.int64)
        codes, inv = np.unique(np.concatenate([cq, *cms]), return_inverse=True)
        nc = len(codes)
        key_m = np.repeat(np.arange(P), km) * nc + inv[kq:]  # (pair, class) of each match row
        order_m = np.argsort(key_m, kind="stable")  # match rows by (pair, class, row)
        per_key = np.bincount(key_m, minlength=P * nc)
        key_q = (np.arange(P)[:, None] * nc + inv[:kq][None, :]).reshape(-1)  # (pair, query node)
        n_pi = per_key[key_q]
        cand = n_pi > 0
        n_cand = cand.reshape(P, kq).sum(axis=1)
        seg_i = np.tile(np.arange(kq), P)[cand]
        seg_len = n_pi[cand]
        seg_pair = np.repeat(np.arange(P), kq)[cand]
        corr_m = order_m[ranges(exclusive_cumsum(per_key)[key_q[cand]], seg_len)]
        corr_seg = np.repeat(np.arange(len(seg_len)), seg_len)
        n_corr = np.bincount(seg_pair[corr_seg], minlength=P)
        return Batch(
            xq=xq,
            cq=cq,
            xm=xm,
            km=km,
            n_cand=n_cand,
            seg_base=exclusive_cumsum(n_cand),
            seg_pair=seg_pair,
            seg_i=seg_i,
            seg_len=seg_len,
            seg_off=exclusive_cumsum(seg_len),
            corr_m=corr_m,
            corr_i=seg_i[corr_seg],
            n_corr=n_corr,
            corr_base=exclusive_cumsum(n_corr),
        )
