"""Time `build_graph` on real ~120k-point HDL-64E scans, one thread.

    python benchmarks/bench_graph.py [--data ../shared/data] [--repeats 20]
        [--log DRIVE.mcap [--clouds 30] [--every 30]]

Two sets of real KITTI sequence 00 scans:
- semantickitti/seq00 (frames 52, 88, 850) with their SemanticKITTI ground-truth labels;
- kitti/seq00/velodyne (frames 0-5, unlabelled) with a fixed synthetic labelling: points below
  the road level are road / sidewalk / terrain by lateral band, the others take the class of
  their 3 m x 3 m ground tile (a fixed hash of the tile picks building, vegetation, car, fence,
  trunk, pole or traffic-sign in about SemanticKITTI's proportions). Harder than real labels:
  the small-tolerance classes (0.2 m) cover whole tiles of dense near-range points.

With `--log`, also clouds of a recorded drive (e.g. the simulated 64-beam drive of
`sgpr-logs detect`'s speed target): every `--every`-th cloud, `--clouds` of them, read with the
log reader and built with the defaults `sgpr-logs detect` uses (GraphConfig(), the SemanticKITTI
label map). Their mean is the cost per keyframe.

Prints, per scan, the median wall time and the median CPU time of the process (less sensitive
to other load on the machine), and the median over all scans of each set. Target: < 30 ms.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy (and torch, if anything imports it) loads

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from sgpr_logs.semantic_graph import build_graph  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def synthetic_labels(xyz: np.ndarray) -> np.ndarray:
    """A fixed labelling of an unlabelled scan (see the module docstring)."""
    tiles = np.floor(xyz[:, :2] / 3.0).astype(np.int64)
    tile_hash = (tiles[:, 0] * 73856093) ^ (tiles[:, 1] * 19349663)
    # building, vegetation, car, fence, trunk, pole, traffic-sign, roughly SemanticKITTI's mix
    objects = np.repeat(np.array([50, 70, 10, 51, 71, 80, 81], dtype=np.uint32), [10, 10, 4, 2, 1, 1, 1])
    labels = objects[np.abs(tile_hash) % len(objects)]
    ground = xyz[:, 2] < -1.4
    lateral = np.abs(xyz[:, 1])
    labels[ground] = np.where(lateral[ground] < 6, 40, np.where(lateral[ground] < 9, 48, 72)).astype(
        np.uint32
    )
    return labels


def time_scan(xyz: np.ndarray, labels: np.ndarray, repeats: int) -> tuple[float, float, int]:
    build_graph(xyz, labels)  # warm caches and lazy imports
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        g = build_graph(xyz, labels)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(wall) * 1e3, statistics.median(cpu) * 1e3, g.num_nodes


def report(
    name: str, scans: list[tuple[str, np.ndarray, np.ndarray]], repeats: int, quiet: bool = False
) -> None:
    print(f"\n{name}")
    walls, cpus = [], []
    for frame, xyz, labels in scans:
        wall, cpu, nodes = time_scan(xyz, labels, repeats)
        walls.append(wall)
        cpus.append(cpu)
        line = f"  {frame}  {len(xyz):>7} points  {nodes:>3} nodes  wall {wall:6.1f} ms  cpu {cpu:6.1f} ms"
        if not quiet:
            print(line)
    print(f"  median per scan: wall {statistics.median(walls):.2f} ms, cpu {statistics.median(cpus):.2f} ms")
    if quiet:
        print(f"  mean per scan: wall {statistics.mean(walls):.2f} ms, cpu {statistics.mean(cpus):.2f} ms")


def drive_clouds(path: Path, count: int, every: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Every `every`-th cloud of a log, `count` of them, as the pipeline reads them."""
    from sgpr_logs.reader.log import open_log

    out = []
    with open_log(path) as log:
        for i, scan in enumerate(log.scans()):
            if i % every == 0:
                out.append((f"cloud {i:>5}", np.asarray(scan.xyz), np.asarray(scan.labels)))
                if len(out) == count:
                    break
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--log", type=Path, help="also time clouds of this recorded drive")
    parser.add_argument("--clouds", type=int, default=30, help="clouds of --log to time")
    parser.add_argument("--every", type=int, default=30, help="take every n-th cloud of --log")
    args = parser.parse_args()

    sk = args.data / "semantickitti" / "seq00"
    labelled = [
        (
            f.stem,
            np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3],
            np.fromfile(sk / "labels" / f"{f.stem}.label", dtype=np.uint32),
        )
        for f in sorted((sk / "velodyne").glob("*.bin"))
    ]
    raw = []
    for f in sorted((args.data / "kitti" / "seq00" / "velodyne").glob("*.bin")):
        xyz = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3]
        raw.append((f.stem, xyz, synthetic_labels(xyz)))
    drive = drive_clouds(args.log, args.clouds, args.every) if args.log else []
    if not labelled and not raw and not drive:
        print(f"no scans under {args.data}", file=sys.stderr)
        return 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cpus = os.cpu_count()
    print(f"build_graph, one thread, {args.repeats} repeats per scan; load average {load:.2f} on {cpus} CPUs")
    if labelled:
        report("SemanticKITTI seq 00, ground-truth labels", labelled, args.repeats)
    if raw:
        report("KITTI seq 00 velodyne, fixed synthetic labels", raw, args.repeats)
    if drive:
        report(f"{args.log.name}: {len(drive)} clouds, every {args.every}th", drive, args.repeats, quiet=True)
    print("\ntarget: < 30 ms per scan")
    return 0


if __name__ == "__main__":
    sys.exit(main())
