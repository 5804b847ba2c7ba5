"""Time the geometric check per query (`estimate_relative_poses`, what `detect` runs) on real
shortlists, each query's 20 best SG-PR matches, against the same check called pair by pair.

    python benchmarks/bench_geometry.py                                  # sample_logs/town.mcap
    python benchmarks/bench_geometry.py --log drive.mcap --queries 100   # any log with ground truth
    python benchmarks/bench_geometry.py --graphs scratch/cache/NAME.graphs.npz

Keyframe graphs are built once per log (cached in scratch/bench_geometry/); the shortlists come from
the shipped model with detect's exclusion windows (30 s and 30 m of travel). Both paths check the
same pairs with detect's defaults (2D, 100 hypotheses, seeds (0, q, m)) and end with the pose as a
quaternion, as `pipeline.verification.check_rows` does. There is one implementation: pair by pair means
`estimate_relative_pose`, the batched check with one match, so the comparison shows what batching
a shortlist saves and that a pair's result does not depend on its batch (poses within 1e-9).
Prints the graph sizes, the pairs that differ, and the best of `--repeats` runs in ms per query
(wall and process CPU) for each path and their ratio; also the batched path on 2 threads.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sgpr_logs.config import DetectConfig
from sgpr_logs.detector import eligible_mask
from sgpr_logs.geometry_check import RelativePose, estimate_relative_pose, estimate_relative_poses
from sgpr_logs.model import SGPRModel
from sgpr_logs.model.keyframe_sets import KeyframeSet, load_keyframe_set, load_or_build
from sgpr_logs.pipeline import geometry_options

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "scratch" / "bench_geometry"

Shortlists = list[tuple[int, list[int]]]


def shortlists(ks: KeyframeSet, cfg: DetectConfig, k: int, n_queries: int) -> Shortlists:
    """Each query's `k` best-scoring eligible earlier keyframes, for up to `n_queries` spread queries."""
    model = SGPRModel.load(cfg.model.weights)
    E = model.embed_graphs(ks.graphs)
    S = model.score_matrix(E, E)
    steps = np.linalg.norm(np.diff(ks.positions[:, :2], axis=0), axis=1)
    travelled = np.r_[0.0, np.cumsum(steps)]
    idx = np.arange(len(ks))
    mask = eligible_mask(
        idx, idx, ks.stamps_ns, travelled, cfg.retrieval.time_window_s, cfg.retrieval.distance_window_m
    )
    queries = np.flatnonzero(mask.sum(axis=1) >= k)
    pick = queries[np.unique(np.linspace(0, len(queries) - 1, min(n_queries, len(queries))).astype(int))]
    out = []
    for q in pick:
        cols = np.flatnonzero(mask[q])
        best = cols[np.argsort(-S[q, cols], kind="stable")[:k]]
        out.append((int(q), [int(m) for m in best]))
    return out


def per_pair(ks: KeyframeSet, lists: Shortlists, cfg: DetectConfig) -> list[list[RelativePose]]:
    """One check per pair (a batch of one), one quaternion per posed row."""
    out = []
    for q, ms in lists:
        rs = []
        opts = geometry_options(cfg)
        for m in ms:
            r = estimate_relative_pose(ks.graphs[q], ks.graphs[m], seed=(cfg.verification.seed, q, m), **opts)
            if np.isfinite(r.T_query_match).all():
                Rotation.from_matrix(r.T_query_match[:3, :3]).as_quat()
            rs.append(r)
        out.append(rs)
    return out


def batched(
    ks: KeyframeSet, lists: Shortlists, cfg: DetectConfig, workers: int = 1
) -> list[list[RelativePose]]:
    """One batched check per query, one quaternion pass per query."""

    def one(item: tuple[int, list[int]]) -> list[RelativePose]:
        q, ms = item
        seeds = [(cfg.verification.seed, q, m) for m in ms]
        rs = estimate_relative_poses(ks.graphs[q], [ks.graphs[m] for m in ms], seeds, **geometry_options(cfg))
        T = np.stack([r.T_query_match for r in rs])
        posed = np.isfinite(T).all(axis=(1, 2))
        if posed.any():
            Rotation.from_matrix(T[posed, :3, :3]).as_quat()
        return rs

    if workers == 1:
        return [one(item) for item in lists]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, lists))


def best_time(fn: Callable[[], object], repeats: int) -> tuple[float, float, object]:
    wall, cpu, result = np.inf, np.inf, None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        result = fn()
        cpu = min(cpu, time.process_time() - c)
        wall = min(wall, time.perf_counter() - w)
    return wall, cpu, result


def disagreements(a: list[list[RelativePose]], b: list[list[RelativePose]]) -> int:
    bad = 0
    for ra, rb in zip((r for rs in a for r in rs), (r for rs in b for r in rs), strict=True):
        same = (ra.ok, ra.inliers) == (rb.ok, rb.inliers)
        if np.isnan(ra.T_query_match).all():
            same = same and bool(np.isnan(rb.T_query_match).all())
        else:
            same = same and float(np.abs(ra.T_query_match - rb.T_query_match).max()) < 1e-9
        bad += not same
    return bad


def load(args: argparse.Namespace) -> KeyframeSet:
    if args.graphs is not None:
        return load_keyframe_set(args.graphs)
    return load_or_build(args.log, CACHE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--log", type=Path, default=REPO / "sample_logs" / "town.mcap")
    source.add_argument("--graphs", type=Path, default=None, help="a cached .graphs.npz instead of a log")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    cfg = DetectConfig()
    ks = load(args)
    lists = shortlists(ks, cfg, cfg.retrieval.verify_top_k, args.queries)
    if not lists:
        raise SystemExit(f"no query has {cfg.retrieval.verify_top_k} eligible matches in {ks.name}")
    nodes = np.array([len(g.classes) for g in ks.graphs])
    n_pairs = sum(len(ms) for _, ms in lists)
    print(
        f"{ks.name}: {len(ks)} keyframes, nodes per graph median {np.median(nodes):.0f} "
        f"(min {nodes.min()}, max {nodes.max()}); {len(lists)} queries x {cfg.retrieval.verify_top_k} matches"
    )
    w_old, c_old, old = best_time(lambda: per_pair(ks, lists, cfg), args.repeats)
    w_new, c_new, new = best_time(lambda: batched(ks, lists, cfg), args.repeats)
    w_thr, c_thr, thr = best_time(lambda: batched(ks, lists, cfg, workers=2), args.repeats)
    accepted = sum(r.ok for rs in old for r in rs)
    print(
        f"pairs {n_pairs}, accepted {accepted}; pairs that differ from pair-by-pair checks: "
        f"batched {disagreements(old, new)}, batched on 2 threads {disagreements(old, thr)}"
    )
    n = len(lists)
    for name, w, c in (
        ("pair by pair", w_old, c_old),
        ("batched", w_new, c_new),
        ("batched, 2 threads", w_thr, c_thr),
    ):
        print(f"  {name:<20} {w / n * 1e3:7.2f} ms/query wall  {c / n * 1e3:7.2f} ms/query cpu")
    speed = f"{w_old / w_new:.1f}x wall ({c_old / c_new:.1f}x cpu)"
    print(f"  speed-up: {speed}; on 2 threads {w_old / w_thr:.1f}x wall")


if __name__ == "__main__":
    main()
