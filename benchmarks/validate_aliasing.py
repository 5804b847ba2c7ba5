"""Baseline of today's `detect` defaults across look-alike streets (`simulate --aliasing`).

Simulates held-out drives (seeds 4100-4105: not training 1000-1999, validation 2000-2999,
evaluation 3000-3999, the test seeds in tests/ nor bench_detect's 4242), at aliasing 0, 0.25 and
0.5, clean and with `--label-noise 0.15 --occlusion-deg 30`, runs `sgpr-logs detect` with its
defaults on each and judges the accepted loops against the ground truth in the results:

- a wrong loop: ground-truth distance over 5 m, or the relative pose more than 1 m or 3 degrees off;
- a false loop is "beside a same-layout block" when its two places each lie within 15 m of two
  different blocks of one layout (a town copy or a library design);
- revisits covered: `accepted.revisits_covered` of evaluation/summary.json (share of revisit
  queries with a true accepted loop within 5 m of travel; "true" there is by distance alone).

Prints one row per log and the spread (min / median / max over seeds) per setting. Logs and
results are cached in scratch/validate_aliasing/, so a rerun only prints.

    python benchmarks/validate_aliasing.py
    python benchmarks/validate_aliasing.py --seeds 4100-4101 --settings clean   # a quick look
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.simulation.town import Town, TownConfig, build_town
from sgpr_logs.transforms import quats_to_matrices, relative_pose, rotation_angle_deg

REPO = Path(__file__).resolve().parents[1]
SCRATCH = REPO / "scratch" / "validate_aliasing"
SIM_ARGS = ["--beams", "32", "--columns", "1024", "--rate", "2", "--length", "1000"]
SETTINGS = {"clean": [], "noisy": ["--label-noise", "0.15", "--occlusion-deg", "30"]}
ALIASING = (0.0, 0.25, 0.5)
MAX_DIST_M, MAX_T_M, MAX_R_DEG = 5.0, 1.0, 3.0


def _cli(*args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "sgpr_logs", *args], check=True, cwd=REPO, stdout=subprocess.DEVNULL
    )


def run_one(seed: int, aliasing: float, setting: str) -> Path:
    """Simulate and detect once (cached); the results folder."""
    tag = f"{setting}_a{aliasing:g}_s{seed}"
    log, out = SCRATCH / f"{tag}.mcap", SCRATCH / f"{tag}_out"
    if not (out / "evaluation" / "summary.json").exists():
        SCRATCH.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        sim = ["simulate", "-o", str(log), "--seed", str(seed), "--aliasing", f"{aliasing:g}"]
        _cli(*sim, *SIM_ARGS, *SETTINGS[setting])
        _cli("detect", str(log), "-o", str(out), "-q")
        log.unlink()  # the results are what is measured; the log is cheap to make again
        print(f"  {tag}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return out


def _blocks_near(town: Town, xy: np.ndarray, within_m: float = 15.0) -> dict[int, tuple[int, int]]:
    """Layout seed -> block index of the blocks within `within_m` of a point (on their street)."""
    out = {}
    for i in range(town.block_templates.shape[0]):
        for j in range(town.block_templates.shape[1]):
            dx = xy[0] - np.clip(xy[0], town.xs[i], town.xs[i + 1])
            dy = xy[1] - np.clip(xy[1], town.ys[j], town.ys[j + 1])
            if np.hypot(dx, dy) < within_m:
                out[int(town.block_templates[i, j])] = (i, j)
    return out


def look_alike(town: Town, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two places lie beside two different blocks of the same layout."""
    near_a, near_b = _blocks_near(town, a), _blocks_near(town, b)
    return any(k in near_b and near_b[k] != ij for k, ij in near_a.items())


def judge(out: Path, town: Town) -> dict:
    """Accepted loops of one results folder against its ground truth."""
    kf = pd.read_csv(out / "keyframes.csv")
    gt = np.tile(np.eye(4), (len(kf), 1, 1))
    gt[:, :3, :3] = quats_to_matrices(kf[["gt_qx", "gt_qy", "gt_qz", "gt_qw"]].to_numpy(float))
    gt[:, :3, 3] = kf[["gt_x", "gt_y", "gt_z"]].to_numpy(float)
    cand = pd.read_csv(out / "loop_candidates.csv")
    acc = cand[cand["accepted"].astype(str).str.lower() == "true"]
    q, m = acc["query_index"].to_numpy(int), acc["match_index"].to_numpy(int)
    dist = np.linalg.norm(gt[q, :2, 3] - gt[m, :2, 3], axis=1)
    t_err, r_err = np.full(len(acc), np.inf), np.full(len(acc), np.inf)
    est = acc[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(float)
    for k in range(len(acc)):
        rel = relative_pose(gt[q[k]], gt[m[k]])
        t_err[k] = np.linalg.norm(rel[:3, 3] - est[k, :3])
        r_err[k] = rotation_angle_deg(rel[:3, :3].T @ quats_to_matrices(est[k, 3:]))
    wrong = (dist > MAX_DIST_M) | (t_err > MAX_T_M) | (r_err > MAX_R_DEG)
    summary = json.loads((out / "evaluation" / "summary.json").read_text())
    inl = acc["inliers"].to_numpy(int)
    return {
        "accepted": len(acc),
        "true": int((~wrong).sum()),
        "false": int(wrong.sum()),
        "false_pose_only": int((wrong & (dist <= MAX_DIST_M)).sum()),
        "precision": float((~wrong).mean()) if len(acc) else float("nan"),
        "covered": summary["accepted"].get("revisits_covered"),
        "revisits": summary["retrieval"]["revisit_queries"],
        "false_look_alike": sum(
            look_alike(town, gt[q[k], :2, 3], gt[m[k], :2, 3]) for k in np.flatnonzero(wrong)
        ),
        "false_dist_m": dist[wrong].tolist(),
        "false_inliers": inl[wrong].tolist(),
        "true_inliers": inl[~wrong].tolist(),
    }


def _spread(v: list[float], fmt: str = "{:.3f}") -> str:
    v = [x for x in v if x is not None and np.isfinite(x)]
    if not v:
        return "-"
    return " / ".join(fmt.format(x) for x in (min(v), float(np.median(v)), max(v)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="4100-4105", help="FIRST-LAST")
    ap.add_argument("--settings", default="clean,noisy", help="comma-separated: clean, noisy")
    args = ap.parse_args()
    a, b = (int(x) for x in args.seeds.split("-"))
    seeds = list(range(a, b + 1))
    settings = [s for s in args.settings.split(",") if s]
    rows = []
    t0 = time.perf_counter()
    for setting in settings:
        for aliasing in ALIASING:
            for seed in seeds:
                town = build_town(seed, TownConfig(repeated_block_share=aliasing))
                r = judge(run_one(seed, aliasing, setting), town)
                r["repeated"] = town.repeated_share  # of the whole town, not only the route's blocks
                rows.append({"setting": setting, "aliasing": aliasing, "seed": seed, **r})
    print(f"measured in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    df = pd.DataFrame(rows)
    cols = [
        "setting",
        "aliasing",
        "seed",
        "repeated",
        "accepted",
        "true",
        "false",
        "false_pose_only",
        "false_look_alike",
        "precision",
        "revisits",
        "covered",
    ]
    print(df[cols].to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    print()
    print(
        "| setting | aliasing | accepted | true | false (pose only) | precision | pooled precision "
        "| revisit queries | revisits covered | false loops: GT distance m, node inliers "
        "| true loops: node inliers |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (setting, aliasing), g in df.groupby(["setting", "aliasing"], sort=False):
        fd = [x for v in g["false_dist_m"] for x in v]
        fi = [x for v in g["false_inliers"] for x in v]
        ti = [x for v in g["true_inliers"] for x in v]
        false_txt = (
            f"{len(fd)} ({g['false_look_alike'].sum()} beside a same-layout block): "
            f"{_spread(fd, '{:.0f}')} m; {_spread(fi, '{:.0f}')} inliers"
            if fd
            else "none"
        )
        pooled = g["true"].sum() / max(g["accepted"].sum(), 1)
        print(
            f"| {setting} | {aliasing:g} | {_spread(g['accepted'].tolist(), '{:.0f}')} "
            f"| {_spread(g['true'].tolist(), '{:.0f}')} | {_spread(g['false'].tolist(), '{:.0f}')} "
            f"({g['false_pose_only'].sum()}) | {_spread(g['precision'].tolist())} | {pooled:.3f} "
            f"| {_spread(g['revisits'].tolist(), '{:.0f}')} | {_spread(g['covered'].tolist())} "
            f"| {false_txt} | {_spread(ti, '{:.0f}')} |"
        )
    print("\n(min / median / max over seeds; false loops pooled over seeds)")


if __name__ == "__main__":
    main()
