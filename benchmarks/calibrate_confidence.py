"""Calibrate and report registration-verified loops (`verification.registration`) on simulated drives.

    python benchmarks/calibrate_confidence.py fit     # validation seeds: fit the confidence model
    python benchmarks/calibrate_confidence.py report  # held-out seeds: figures, on and node-only

Drives (32 beams, 1024 columns, 2 Hz, 1.5 km; some with --label-noise 0.15 and a 30 degree
occluded sector) and detect runs are cached in --cache (delete a run's folder to redo it).

`fit` runs detect with registration on and every gate open (min overlap and confidence 0, the
information scale 1), labels every registered hypothesis by the ground truth (true: ground-truth
distance under 3 m and the estimated relative pose within 1 m and 3 degrees; wrong: over 5 m or
the pose off), fits the logistic model (target: not wrong) of
`pipeline.registration_check.FEATURES` (L2-regularised IRLS), picks the lowest confidence
threshold whose precision on validation is at least 0.995, and the information scale: the median
Mahalanobis distance^2 of the true loops' pose errors under the raw Hessian against chi2(6)'s
median (5.35), so that the scaled information's sigmas match the measured errors. It prints the
values to write into registration_check.CONFIDENCE_MODEL and the config tree.

`report` runs detect twice per held-out drive, registration on (the code's defaults) and off (the
node check alone, today's default), and prints for the accepted loops: true, false (ground-truth
distance over 5 m or the pose more than 1 m / 3 degrees off), precision, the share of revisited
places with an accepted true loop (a query with an earlier keyframe within 3 m outside the
retrieval windows, covered when an accepted true loop's query lies within the NMS radius of
travel), and the relative-pose error median / p95, same-direction and reverse revisits apart.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sgpr_logs.detector import travelled_distance  # noqa: E402
from sgpr_logs.pipeline.registration_check import FEATURES, features  # noqa: E402
from sgpr_logs.transforms import poses_from  # noqa: E402
from sgpr_logs.writers.csv_tables import read_candidates  # noqa: E402
from sgpr_logs.writers.g2o import from_g2o_information, read_g2o  # noqa: E402

VALIDATION = [5100, 5101, 5102, 5103, 5104, 5105]
HELD_OUT = [5200, 5201, 5202, 5203]
NOISY = {5103, 5104, 5105, 5202, 5203}
OCCLUDED = {5105, 5203}
POSE_COLS = ["x", "y", "z", "qx", "qy", "qz", "qw"]
TARGET_PRECISION = 0.995
CHI2_6_MEDIAN = 5.348
OPEN_GATES = [
    "--set",
    "verification.min_overlap=0",
    "--set",
    "verification.min_confidence=0",
    "--set",
    "verification.registration_information_scale=1",
]


def drive(seed: int, cache: Path) -> Path:
    path = cache / f"s{seed}.mcap"
    if not path.exists():
        cmd = [sys.executable, "-m", "sgpr_logs", "simulate", "-o", str(path), "--seed", str(seed)]
        cmd += ["--length", "1500", "--beams", "32", "--columns", "1024", "--rate", "2"]
        if seed in NOISY:
            cmd += ["--label-noise", "0.15"]
        if seed in OCCLUDED:
            cmd += ["--occlusion-deg", "30"]
        subprocess.run(cmd, check=True, cwd=ROOT)
    return path


def detect(log: Path, out: Path, args: list[str]) -> Path:
    if not (out / "loop_candidates.csv").exists():
        cmd = [sys.executable, "-m", "sgpr_logs", "detect", str(log), "-o", str(out), "-q", "--json", *args]
        res = subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, text=True)
        (out / "summary.stdout.json").write_text(res.stdout)
    return out


def labelled(out: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Candidates with gt distance, pose error (m, deg), heading difference (deg)."""
    c = read_candidates(out / "loop_candidates.csv")
    k = pd.read_csv(out / "keyframes.csv")
    G = poses_from(
        k[[f"gt_{p}" for p in POSE_COLS[:3]]].to_numpy(), k[[f"gt_{p}" for p in POSE_COLS[3:]]].to_numpy()
    )
    q, m = c["query_index"].to_numpy(), c["match_index"].to_numpy()
    T_gt = np.linalg.inv(G[q]) @ G[m]
    c["gt_distance"] = np.linalg.norm(G[q, :3, 3] - G[m, :3, 3], axis=1)
    est = c[POSE_COLS].to_numpy(float)
    ok = np.isfinite(est).all(axis=1)
    c["t_err"], c["r_err"] = np.nan, np.nan
    if ok.any():
        T_est = poses_from(est[ok, :3], est[ok, 3:])
        E = np.linalg.inv(T_est) @ T_gt[ok]
        c.loc[ok, "t_err"] = np.linalg.norm(E[:, :3, 3], axis=1)
        c.loc[ok, "r_err"] = np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude())
    heading = Rotation.from_matrix(T_gt[:, :3, :3]).as_euler("zyx")[:, 0]
    c["reverse"] = np.abs(np.degrees(heading)) > 90
    c["true"] = (c["gt_distance"] < 3) & (c["t_err"] <= 1) & (c["r_err"] <= 3)
    c["wrong"] = (c["gt_distance"] > 5) | ~((c["t_err"] <= 1) & (c["r_err"] <= 3))
    return c, k


L2 = 1.0  # on standardised features: 1e-2 puts weights of 40-70 on collinear features (a step)


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = L2) -> tuple[float, np.ndarray]:
    mu, sd = X.mean(axis=0), X.std(axis=0) + 1e-9
    Z = np.c_[np.ones(len(X)), (X - mu) / sd]
    w = np.zeros(Z.shape[1])
    for _ in range(50):
        p = 1 / (1 + np.exp(-np.clip(Z @ w, -50, 50)))
        W = p * (1 - p) + 1e-9
        H = Z.T @ (Z * W[:, None]) + l2 * np.eye(len(w))
        step = np.linalg.solve(H, Z.T @ (y - p) - l2 * w)
        w += step
        if np.abs(step).max() < 1e-8:
            break
    coef = w[1:] / sd
    return float(w[0] - coef @ mu), coef


def registered_rows(c: pd.DataFrame, k: pd.DataFrame) -> tuple[pd.DataFrame, np.ndarray]:
    r = c[c["overlap"].notna()].copy()
    nodes = k["nodes"].to_numpy()
    nmin = np.minimum(nodes[r["query_index"]], nodes[r["match_index"]])
    X = features(r["overlap"], r["rmse"], r["inliers"].astype(float), nmin, r["uniqueness"])
    return r, X


def loop_information(out: Path) -> dict[tuple[int, int], np.ndarray]:
    g = read_g2o(out / "posegraph.g2o")
    return {(i, j): from_g2o_information(info) for i, j, _, info in g.edges if j != i + 1}


def fit(cache: Path) -> None:
    rows, Xs, d2 = [], [], []
    for seed in VALIDATION:
        out = detect(
            drive(seed, cache),
            cache / f"fit-{seed}",
            ["--registration", *OPEN_GATES],
        )
        c, k = labelled(out)
        r, X = registered_rows(c, k)
        r["seed"] = seed
        rows.append(r)
        Xs.append(X)
        info = loop_information(out)
        est = r[r["true"] & r["accepted"]]
        G = poses_from(
            k[[f"gt_{p}" for p in POSE_COLS[:3]]].to_numpy(), k[[f"gt_{p}" for p in POSE_COLS[3:]]].to_numpy()
        )
        for _, row in est.iterrows():
            q, m = int(row["query_index"]), int(row["match_index"])
            H = info.get((q, m))
            if H is None:
                continue
            T_est = poses_from(row[POSE_COLS[:3]].to_numpy(float), row[POSE_COLS[3:]].to_numpy(float))[0]
            E = np.linalg.inv(T_est) @ np.linalg.inv(G[q]) @ G[m]  # T_gt = T_est exp(xi)
            xi = np.r_[Rotation.from_matrix(E[:3, :3]).as_rotvec(), E[:3, 3]]
            d2.append(float(xi @ H @ xi))
    r = pd.concat(rows, ignore_index=True)
    X = np.concatenate(Xs)
    # The target is "not a wrong loop" (the acceptance's definition): a pose right within 1 m / 3
    # degrees at 3-5 m is a good pose-graph edge, neither true nor wrong by distance.
    y = (~r["wrong"]).to_numpy(float)
    b0, coef = fit_logistic(X, y)
    conf = 1 / (1 + np.exp(-(b0 + X @ coef)))
    n_true, n_wrong = int(r["true"].sum()), int(len(y) - y.sum())
    print(f"validation: {len(r)} registered hypotheses, {n_true} true, {n_wrong} wrong")
    print(
        "CONFIDENCE_MODEL =",
        json.dumps(
            {
                "intercept": round(b0, 3),
                **{f: round(float(w), 3) for f, w in zip(FEATURES, coef, strict=True)},
            }
        ),
    )
    order = np.argsort(-conf, kind="stable")
    tp = np.cumsum(y[order])
    prec = tp / np.arange(1, len(y) + 1)
    good = np.flatnonzero(prec >= TARGET_PRECISION)  # the lowest threshold keeping the precision
    if len(good):
        i = good[-1]
        thr = float(conf[order][i])
        kept = tp[i] / y.sum()
        print(f"min_confidence = {thr:.4f}: {i + 1} kept, precision {prec[i]:.4f}, good kept {kept:.3f}")
    for name in ("overlap", "uniqueness", "rmse"):
        t, f = r.loc[r["true"], name], r.loc[r["wrong"], name]
        print(
            f"{name}: true median {t.median():.3f} min {t.min():.3f}; false median {f.median():.3f}", end=""
        )
        print(f" max {f.max():.3f}")
    if d2:
        med = float(np.median(d2))
        print(f"information scale = {CHI2_6_MEDIAN / med:.4g}", end="")
        print(f" (median Mahalanobis^2 {med:.4g}, {len(d2)} true loops)")


def figures(c: pd.DataFrame, k: pd.DataFrame, nms_m: float = 5.0) -> dict:
    acc = c[c["accepted"]]
    out = {"accepted": len(acc), "true": int(acc["true"].sum()), "false": int(acc["wrong"].sum())}
    out["precision"] = round(1 - out["false"] / max(len(acc), 1), 4)
    G = k[["gt_x", "gt_y", "gt_z"]].to_numpy()
    stamps = k["stamp_ns"].to_numpy() * 1e-9
    trav = travelled_distance(k[["x", "y", "z"]].to_numpy())
    d = np.linalg.norm(G[:, None] - G[None], axis=-1)
    earlier = (stamps[:, None] - stamps[None] >= 30) & (trav[:, None] - trav[None] >= 30)
    revisited = np.flatnonzero((earlier & (d < 3)).any(axis=1))
    good_q = acc.loc[acc["true"], "query_index"].to_numpy()
    covered = [bool(len(good_q) and np.abs(trav[good_q] - trav[q]).min() <= nms_m) for q in revisited]
    out["revisited"] = len(revisited)
    out["covered"] = round(float(np.mean(covered)) if covered else float("nan"), 3)
    for name, sel in (("same", ~acc["reverse"]), ("reverse", acc["reverse"])):
        t = acc[sel & acc["true"]]
        out[name] = {
            "accepted": int(sel.sum()),
            "false": int((sel & acc["wrong"]).sum()),
            "t_med_m": round(float(t["t_err"].median()), 3) if len(t) else None,
            "t_p95_m": round(float(t["t_err"].quantile(0.95)), 3) if len(t) else None,
            "r_med_deg": round(float(t["r_err"].median()), 3) if len(t) else None,
            "r_p95_deg": round(float(t["r_err"].quantile(0.95)), 3) if len(t) else None,
        }
    return out


def report(cache: Path, seeds: list[int], tag: str) -> None:
    for seed in seeds:
        log = drive(seed, cache)
        for mode, args in (("node-only", ["--no-registration"]), ("registration", ["--registration"])):
            out = detect(log, cache / f"{tag}-{mode}-{seed}", args)
            c, k = labelled(out)
            t = json.loads((out / "summary.stdout.json").read_text())["seconds"]
            f = figures(c, k)
            f["geometry_s"] = t.get("geometry")
            f["clouds_s"] = t.get("clouds")
            f["candidates"] = len(c)
            print(f"seed {seed} {mode}: {json.dumps(f)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["fit", "report", "report-validation"])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/sgpr-calibration"))
    a = ap.parse_args()
    a.cache.mkdir(parents=True, exist_ok=True)
    if a.mode == "fit":
        fit(a.cache)
    elif a.mode == "report":
        report(a.cache, HELD_OUT, "heldout")
    else:
        report(a.cache, VALIDATION, "validation")


if __name__ == "__main__":
    main()
