"""CSV tables with fixed float formatting, so the same run gives byte-identical files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.writers.atomic_files import atomic_write

POSE_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw"]  # a pose: translation, quaternion x y z w
CANDIDATE_COLUMNS = [
    "query_index",
    "query_stamp_ns",
    "match_index",
    "match_stamp_ns",
    "score",
    "accepted",
    *POSE_COLUMNS,
    "inliers",
    "residual",
    "rank",
    "status",
]
# Written after CANDIDATE_COLUMNS when `verification.registration` is on (pipeline.registration_check):
# the calibrated confidence, the fit's overlap / fitness / rmse, the uniqueness against the best
# hypothesis at another place, and why a row was not accepted ("" when it was).
REGISTRATION_COLUMNS = ["confidence", "overlap", "fitness", "rmse", "uniqueness", "rejection"]
KEYFRAME_COLUMNS = ["index", "stamp_ns", "scan_index", *POSE_COLUMNS, "nodes", "points"]
GT_COLUMNS = [f"gt_{c}" for c in POSE_COLUMNS]
VERIFIED_COLUMNS = ["verified_match", "verified_confidence"]  # with the geometric check

FORMATS = {
    "score": "%.9f",
    "x": "%.6f",
    "y": "%.6f",
    "z": "%.6f",
    "residual": "%.6f",
    "qx": "%.9f",
    "qy": "%.9f",
    "qz": "%.9f",
    "qw": "%.9f",
    **{c: ("%.9f" if c.startswith("gt_q") else "%.6f") for c in GT_COLUMNS},
    "verified_confidence": "%.9f",
}


def _format_column(values: pd.Series, fmt: str | None) -> np.ndarray:
    v = values.to_numpy()
    if v.dtype == bool:
        return np.where(v, "true", "false")
    if np.issubdtype(v.dtype, np.integer):
        return v.astype(str)
    if np.issubdtype(v.dtype, np.floating):
        finite = np.isfinite(v)
        out = np.full(len(v), "", dtype=object)
        if finite.any():
            out[finite] = np.char.mod(fmt or "%.9g", v[finite])
        return out.astype(str)
    # Nullable integers / objects: empty for missing values, str() otherwise.
    return np.array(["" if pd.isna(x) else str(x) for x in v], dtype=str)


def format_frame(df: pd.DataFrame, formats: dict[str, str] | None = None) -> str:
    """The frame as CSV text: header, one line per row, '\\n' endings, empty cells for NaN."""
    formats = {**FORMATS, **(formats or {})}
    cols = [_format_column(df[c], formats.get(c)) for c in df.columns]
    lines = [",".join(df.columns)]
    lines.extend(",".join(row) for row in zip(*cols, strict=True))
    return "\n".join(lines) + "\n"


def write_csv(path: str | Path, df: pd.DataFrame, formats: dict[str, str] | None = None) -> Path:
    with atomic_write(path, "w") as f:
        f.write(format_frame(df, formats))
    return Path(path)


def write_candidates(path: str | Path, candidates: pd.DataFrame) -> Path:
    """loop_candidates.csv: the documented leading columns first, in this order."""
    missing = [c for c in CANDIDATE_COLUMNS if c not in candidates.columns]
    if missing:
        raise ValueError(f"candidate table lacks columns {missing}")
    extra = [c for c in REGISTRATION_COLUMNS if c in candidates.columns]
    return write_csv(path, candidates[CANDIDATE_COLUMNS + extra])


def write_keyframes(path: str | Path, keyframes: pd.DataFrame) -> Path:
    cols = KEYFRAME_COLUMNS + [c for c in GT_COLUMNS + VERIFIED_COLUMNS if c in keyframes.columns]
    return write_csv(path, keyframes[cols])


def read_candidates(path: str | Path) -> pd.DataFrame:
    """loop_candidates.csv back as typed columns (accepted as bool, inliers as nullable int)."""
    df = pd.read_csv(path, dtype={"status": str, "rejection": str}, keep_default_na=False, na_values=[""])
    df["accepted"] = df["accepted"].astype(str).str.lower() == "true"
    if "rejection" in df.columns:
        df["rejection"] = df["rejection"].fillna("")
    df["inliers"] = df["inliers"].astype("Int64")
    return df
