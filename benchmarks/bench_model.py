"""SG-PR throughput: cached embeddings + blocked all-pairs scoring vs the authors' per-pair network.

    python benchmarks/bench_model.py [--keyframes 5000] [--sample-batches 8] [--weights PATH]
    python benchmarks/bench_model.py --eval LOG... [--compare PATH] [--cache-dir DIR]

Prints graphs embedded per second, the time to score all pairs of N keyframes, and the same work
done as the authors' evaluation does it (the whole network for each pair, batches of 128 pairs),
measured on a sample of batches and extrapolated to N x N pairs. With `--eval`, prints per-query
and pair-protocol F1-max on ground-truthed logs instead, for the chosen weights and `--compare`
weights (e.g. the authors' model.pth, scored in their raw coordinates).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from sgpr_logs.model import SGPRModel
from sgpr_logs.model.features import batch_arrays
from sgpr_logs.model.keyframe_sets import CachedGraph


def random_graphs(n: int, seed: int = 0) -> list[CachedGraph]:
    rng = np.random.default_rng(seed)
    out = []
    for k in rng.integers(30, 101, n):
        centroids = (rng.normal(size=(k, 3)) * [20, 20, 1]).astype(np.float32)
        out.append(CachedGraph(rng.integers(0, 12, k), centroids, rng.integers(50, 5000, k), -1.73))
    return out


def evaluate_logs(args: argparse.Namespace) -> None:
    from sgpr_logs.model.keyframe_sets import load_or_build
    from sgpr_logs.model.validation import evaluate_scores

    models = {"weights": SGPRModel.load(args.weights)}
    if args.compare:
        models["compare"] = SGPRModel.load(args.compare)
    for name, m in models.items():
        print(f"{name}: {m.source} ({m.kind}, coordinates {m.coordinates}, order {m.pair_order})")
    print(
        f"{'log':<24} {'keyframes':>9} {'revisits':>8} {'model':<8} "
        f"{'per-query F1':>12} {'top-1':>6} {'pair F1':>8}"
    )
    for path in args.eval:
        ks = load_or_build(path, args.cache_dir, args.keyframe_distance)
        for name, m in models.items():
            e = m.embed_graphs(ks.graphs)
            r = evaluate_scores(m.score_matrix(e, e), ks)
            print(
                f"{ks.name:<24} {len(ks):>9} {int(r['revisits']):>8} {name:<8} "
                f"{r['per_query_f1_max']:>12.3f} {r['top1_recall']:>6.3f} {r['pair_f1_max']:>8.3f}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=5000)
    parser.add_argument("--embed-graphs", type=int, default=1000)
    parser.add_argument("--sample-batches", type=int, default=8)
    parser.add_argument("--block", type=int, default=1024)
    parser.add_argument("--weights", default=None, help="default: the shipped model")
    parser.add_argument("--eval", nargs="+", default=None, help="logs to evaluate instead of timing")
    parser.add_argument("--compare", default=None, help="second weights for --eval")
    parser.add_argument("--cache-dir", default=None, help="graph cache for --eval")
    parser.add_argument("--keyframe-distance", type=float, default=1.0)
    args = parser.parse_args()
    if args.eval:
        evaluate_logs(args)
        return
    model = SGPRModel.load(args.weights)
    n = args.keyframes
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, weights {model.source}")

    graphs = random_graphs(args.embed_graphs)
    model.embed_graphs(graphs[:64])  # warm-up
    t0 = time.perf_counter()
    model.embed_graphs(graphs)
    embed_s = time.perf_counter() - t0
    rate = len(graphs) / embed_s
    print(f"embedding: {rate:,.0f} graphs/s ({len(graphs)} graphs of 30-100 nodes in {embed_s:.2f} s)")

    e = np.random.default_rng(1).normal(size=(n, model.embedding_size)).astype(np.float32)
    e = model.embed_graphs(random_graphs(min(n, 256), seed=2))[np.arange(n) % min(n, 256)] + e * 0.1
    for order in ("forward", "mean"):
        t0 = time.perf_counter()
        s = model.score_matrix(e, e.copy(), block=args.block, order=order)
        dt = time.perf_counter() - t0
        print(f"all pairs ({order}): {n} x {n} = {n * n:,} pairs in {dt:.2f} s ({n * n / dt:,.0f} pairs/s)")
        if order == "forward":
            score_s = dt
    del s
    ours_s = n / rate + score_s

    xyz, onehot = batch_arrays(random_graphs(256, seed=3), model.coordinates)
    xyz_t, onehot_t = torch.from_numpy(xyz), torch.from_numpy(onehot)
    rng = np.random.default_rng(4)
    per_pair = {}
    for fast in (False, True):  # False: the authors' edge-form layers; True: ours
        model.net.fast_inference = fast
        with torch.inference_mode():
            i, j = rng.integers(0, 256, (2, 128))
            model.net(xyz_t[i], onehot_t[i], xyz_t[j], onehot_t[j])  # warm-up
            t0 = time.perf_counter()
            for _ in range(args.sample_batches):
                i, j = rng.integers(0, 256, (2, 128))
                model.net(xyz_t[i], onehot_t[i], xyz_t[j], onehot_t[j])
            per_pair[fast] = (time.perf_counter() - t0) / (args.sample_batches * 128)
    model.net.fast_inference = True
    authors_s = per_pair[False] * n * n
    print(
        f"authors' way (full network per pair, batches of 128): {1 / per_pair[False]:,.0f} pairs/s, "
        f"{n * n:,} pairs extrapolated to {authors_s:,.0f} s ({authors_s / 3600:.1f} h); "
        f"with our per-node EdgeConv still per pair: {per_pair[True] * n * n / 3600:.1f} h"
    )
    print(f"ours for {n} keyframes (embed + all pairs): {ours_s:.2f} s; ratio {authors_s / ours_s:,.0f}x")


if __name__ == "__main__":
    main()
