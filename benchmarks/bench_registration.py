"""Time the registration building blocks on the real KITTI / SemanticKITTI scans in ../shared/data.

    python benchmarks/bench_registration.py              # defaults (RegistrationOptions())
    python benchmarks/bench_registration.py --repeats 5  # more samples per pair

Per keyframe: building the verification cloud from a raw scan (ms), its size (float32 bytes and
points), preparing it for small_gicp (covariances + KD-tree, ms) and what a prepared cloud costs in
memory (resident set growth over many prepared clouds, bytes per point: the store's
PREPARED_BYTES_PER_POINT is set from it). Per pair, with prepared clouds: ms per registration
(median, p95) on 1 and 2 threads, for true hypotheses (each scan against itself moved by yaw 0, 90,
180, -148 degrees and a few metres, started 0.5 m / 5 degrees off) and for wrong ones (two places
308 m apart, which run to the iteration cap), and `register_pairs` on a cold cache (preparation
included) per pair.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sgpr_logs.registration import (
    RegistrationOptions,
    VerificationClouds,
    build_cloud,
    prepare,
    register_pairs,
    register_prepared,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
YAWS = (0.0, 90.0, 180.0, -148.0)


def scans() -> dict[str, np.ndarray]:
    files = sorted((DATA / "semantickitti" / "seq00" / "velodyne").glob("*.bin"))
    files += sorted((DATA / "kitti" / "seq00" / "velodyne").glob("*.bin"))
    out = {}
    for f in files:
        xyz = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3]
        if len(xyz):
            out[f"{f.parent.parent.parent.name}/{f.stem}"] = xyz
    if not out:
        raise SystemExit(f"no real scans under {DATA}")
    return out


def pose(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [1.5, -1.0, yaw_deg], degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def perturbation(rng: np.random.Generator) -> np.ndarray:
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.radians(5.0) * axis / np.linalg.norm(axis)).as_matrix()
    P[:3, 3] = 0.5 * direction / np.linalg.norm(direction)
    return P


def ms(times: list[float]) -> str:
    a = np.asarray(times) * 1e3
    return f"median {np.median(a):6.2f} ms  p95 {np.percentile(a, 95):6.2f} ms  (n={len(a)})"


def pose_error(T_true: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def cpu_timed(fn, *args, **kwargs):
    """(result, wall s, process CPU s): CPU time is what a shared machine's load does not inflate."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="registrations timed per pair")
    args = ap.parse_args()
    opts = RegistrationOptions()
    raw = scans()
    print(f"{len(raw)} real scans, {statistics.mean(len(x) for x in raw.values()):.0f} points each; {opts}")

    # Per keyframe: build, size, prepare.
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    build_t, prep_t, clouds = [], [], {}
    for name, xyz in raw.items():
        for _ in range(args.repeats):
            clouds[name], t = timed(build_cloud, xyz, opts)
            build_t.append(t)
        for _ in range(args.repeats):
            _, t = timed(prepare, clouds[name], opts)
            prep_t.append(t)
    sizes = [c.nbytes for c in clouds.values()]
    points = [len(c) for c in clouds.values()]
    print(f"cloud build per keyframe:   {ms(build_t)}")
    print(f"cloud bytes per keyframe:   mean {np.mean(sizes):.0f} B, {np.mean(points):.0f} points (float32)")
    print(f"prepare per keyframe (1 thread, covariances + KD-tree): {ms(prep_t)}")
    before = rss_bytes()
    kept = [prepare(c, opts) for _ in range(200 // len(clouds) + 1) for c in clouds.values()]
    grown = rss_bytes() - before
    n_pts = sum(len(p.points) for p in kept)
    print(
        f"prepared cloud memory:      {grown / n_pts:.0f} B/point, "
        f"{grown / len(kept) / 1e3:.0f} kB per keyframe"
    )
    del kept

    # Pairs: true hypotheses (moved copies) and wrong ones (places 308 m apart).
    rng = np.random.default_rng(0)
    true_pairs = []
    for name, xyz in raw.items():
        for yaw in YAWS:
            T = pose(yaw, (3.0, -2.0, 0.2))
            src = build_cloud((xyz.astype(np.float64) - T[:3, 3]) @ T[:3, :3], opts)
            true_pairs.append((clouds[name], src, T @ perturbation(rng), T))
    wrong_pairs = []
    a, b = "semantickitti/000088", "semantickitti/000850"
    if a in clouds and b in clouds:
        for yaw in YAWS:
            start = pose(yaw, (0.0, 0.0, 0.0))
            wrong_pairs += [(clouds[a], clouds[b], start, None), (clouds[b], clouds[a], start, None)]
    for threads in (1, 2):
        for label, pairs in (("true hypotheses", true_pairs), ("wrong hypotheses", wrong_pairs)):
            if not pairs:
                continue
            prepared = [
                (prepare(t, opts, threads), prepare(s, opts, threads), T0, T) for t, s, T0, T in pairs
            ]
            times, cpu, iters, errors = [], [], [], []
            for tgt, src, T0, T in prepared:
                for _ in range(args.repeats):
                    r, t, c = cpu_timed(register_prepared, tgt, src, T0, opts, threads)
                    times.append(t)
                    cpu.append(c)
                iters.append(r.iterations)
                if T is not None:
                    errors.append(pose_error(T, r.T_target_source))
            print(
                f"register, {threads} thread(s), {label:16s}: wall {ms(times)}; CPU median "
                f"{np.median(cpu) * 1e3:.2f} ms; iterations median {np.median(iters):.0f} max {max(iters)}"
            )
            if errors and threads == 1:
                e = np.asarray(errors)
                print(
                    f"  pose error: max {e[:, 0].max():.4f} m, {e[:, 1].max():.4f} deg; "
                    f"median {np.median(e[:, 0]):.4f} m, {np.median(e[:, 1]):.4f} deg"
                )

    # register_pairs as the pipeline calls it: one block, a cold cache (each keyframe prepared once).
    for threads in (1, 2):
        store = VerificationClouds(options=opts)
        idx, init = [], []
        for k, (t, s, T0, _) in enumerate(true_pairs):
            store.put(2 * k, t)
            store.put(2 * k + 1, s)
            idx.append((2 * k, 2 * k + 1))
            init.append(T0)
        _, t, c = cpu_timed(register_pairs, store, np.array(idx), np.stack(init), opts, threads)
        n = len(idx)
        print(
            f"register_pairs, {threads} thread(s), cold cache: wall {t / n * 1e3:6.2f} ms, "
            f"CPU {c / n * 1e3:6.2f} ms per pair (n={n})"
        )


if __name__ == "__main__":
    main()
