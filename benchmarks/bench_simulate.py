"""Simulator throughput: sweeps per second for the default 64-beam sensor (ray casting only, and
with writing an MCAP log), plus the 1024-column variant. Prints what it measured.

    python benchmarks/bench_simulate.py [--scans 30]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from sgpr_logs.simulation import DriveConfig, LidarConfig, SimConfig, build_world, simulate
from sgpr_logs.simulation.simulator import sweeps


def cast_rate(config: SimConfig, scans: int) -> tuple[float, float, float]:
    t0 = time.perf_counter()
    world = build_world(config)
    t_world = time.perf_counter() - t0
    idx = np.linspace(0, len(world.drive.scan_index) - 1, scans).astype(int)
    points = 0
    t0 = time.perf_counter()
    for _, pts in sweeps(world, idx):
        points += pts.xyz.shape[0]
    dt = time.perf_counter() - t0
    return scans / dt, points / scans, t_world


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=30)
    args = ap.parse_args()
    base = SimConfig(seed=1000)
    for name, cfg in (
        ("64 x 2048 (default)", base),
        ("64 x 1024", replace(base, lidar=LidarConfig(columns=1024))),
        ("64 x 2048, label noise 0.15", replace(base, label_noise=0.15)),
        ("32 x 1024 (sample log sensor)", replace(base, lidar=LidarConfig(beams=32, columns=1024))),
    ):
        rate, pts, t_world = cast_rate(cfg, args.scans)
        print(
            f"{name:32s} {rate:6.2f} scans/s  {1000 / rate:6.0f} ms/scan  {pts:8.0f} points/scan  "
            f"(town + drive built in {t_world:.2f} s)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        cfg = replace(base, drive=DriveConfig(length_m=30.0))
        t0 = time.perf_counter()
        summary = simulate(cfg, Path(tmp) / "bench.mcap")
        dt = time.perf_counter() - t0
        size = (Path(tmp) / "bench.mcap").stat().st_size
        print(
            f"{'write MCAP, 64 x 2048':32s} {summary.scans / dt:6.2f} scans/s  ({summary.scans} scans, "
            f"{size / summary.scans / 1e6:.2f} MB/scan, whole command incl. town)"
        )


if __name__ == "__main__":
    main()
