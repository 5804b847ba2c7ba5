"""Keyframe trajectories as TUM files, the format evo, rpg_trajectory_evaluation and most SLAM
tools read: `stamp_s x y z qx qy qz qw` per line, the stamp exact to the nanosecond (`%d.%09d`),
the pose numbers as keyframes.csv writes them (so the two files agree digit for digit)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.writers.atomic_files import atomic_write
from sgpr_logs.writers.csv_tables import GT_COLUMNS, POSE_COLUMNS

FORMATS = ("%.6f",) * 3 + ("%.9f",) * 4  # keyframes.csv's


def tum_text(stamps_ns: np.ndarray, values: np.ndarray, header: str = "") -> str:
    """TUM lines for (N,) integer ns stamps and (N, 7) x y z qx qy qz qw."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64).reshape(-1, 7)
    sec, ns = np.divmod(np.abs(stamps), 1_000_000_000)
    sign = np.where(stamps < 0, "-", "")
    lines = [f"# {header}"] if header else []
    body = np.char.add(np.char.add(np.char.add(sign, np.char.mod("%d", sec)), "."), np.char.mod("%09d", ns))
    for k, fmt in enumerate(FORMATS):
        body = np.char.add(np.char.add(body, " "), np.char.mod(fmt, values[:, k]))
    lines.extend(body.tolist())
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, stamps_ns: np.ndarray, values: np.ndarray, header: str = "") -> Path:
    with atomic_write(path, "w") as f:
        f.write(tum_text(stamps_ns, values, header))
    return Path(path)


def write_keyframe_trajectories(out_dir: str | Path, keyframes: pd.DataFrame) -> list[Path]:
    """keyframes.tum (the poses detection used) and, with ground truth, keyframes_gt.tum."""
    out = Path(out_dir)
    stamps = keyframes["stamp_ns"].to_numpy(np.int64)
    files = [
        write_tum(
            out / "keyframes.tum",
            stamps,
            keyframes[POSE_COLUMNS].to_numpy(np.float64),
            "keyframe poses of the LiDAR (as keyframes.csv): stamp_s x y z qx qy qz qw",
        )
    ]
    gt = GT_COLUMNS
    if set(gt) <= set(keyframes.columns):
        files.append(
            write_tum(
                out / "keyframes_gt.tum",
                stamps,
                keyframes[gt].to_numpy(np.float64),
                "ground-truth poses of the LiDAR at the keyframes: stamp_s x y z qx qy qz qw",
            )
        )
    return files
