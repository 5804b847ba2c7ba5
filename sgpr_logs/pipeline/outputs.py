"""Outputs: the candidate and keyframe tables, and the files of a results folder (the writers
themselves are in `sgpr_logs.writers`)."""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from sgpr_logs.config import dump_config
from sgpr_logs.detector import STATUS_ACCEPTED
from sgpr_logs.errors import ConfigError, printable
from sgpr_logs.pipeline.keyframes import Keyframes
from sgpr_logs.transforms import poses_from, poses_to_tq, relative_pose
from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, GT_COLUMNS, POSE_COLUMNS, REGISTRATION_COLUMNS

if TYPE_CHECKING:
    from sgpr_logs.pipeline.run import Run


def default_output_dir(path: Path) -> Path:
    """`<log stem>.sgpr/` beside the log (for a bag folder, beside the folder)."""
    path = Path(path)
    return path.parent / f"{path.stem if path.is_file() else path.name}.sgpr"


def input_mcap_path(path: Path) -> Path:
    """The MCAP file `--with-input` copies: the log itself, or the single .mcap of a ROS 2 bag folder."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".mcap":
        return path
    if path.is_dir():
        found = sorted(path.glob("*.mcap"))
        if len(found) == 1:
            return found[0]
    raise ConfigError(
        "--with-input copies MCAP logs only; this log is not one MCAP file "
        "(convert it first, e.g. `rosbags-convert`, or drop the option)",
        path=path,
        option="--with-input",
    )


def keyframe_frame(kfs: Keyframes) -> pd.DataFrame:
    """keyframes.csv's table (with the gt_* columns when every keyframe has ground truth)."""
    poses = np.asarray(kfs.poses).reshape(-1, 4, 4)
    df = pd.DataFrame(
        {
            "index": np.arange(len(kfs), dtype=np.int64),
            "stamp_ns": np.asarray(kfs.stamps_ns, dtype=np.int64),
            "scan_index": np.asarray(kfs.scan_index, dtype=np.int64),
        }
    )
    for name, value in zip(POSE_COLUMNS, _pose_columns(poses), strict=True):
        df[name] = value
    df["nodes"] = np.asarray([len(g.classes) for g in kfs.graphs], dtype=np.int64)
    df["points"] = np.asarray(kfs.points, dtype=np.int64)
    if kfs.has_gt:
        for name, value in zip(GT_COLUMNS, _pose_columns(np.asarray(kfs.gt_poses)), strict=True):
            df[name] = value
    return df


def _pose_columns(poses: np.ndarray) -> list[np.ndarray]:
    t, q = poses_to_tq(poses)
    return [t[:, 0], t[:, 1], t[:, 2], q[:, 0], q[:, 1], q[:, 2], q[:, 3]]


def pose_matrices(df: pd.DataFrame, prefix: str = "") -> np.ndarray:
    """(N, 4, 4) poses from a table's x y z qx qy qz qw columns (with a prefix: gt_x ...)."""
    values = df[[f"{prefix}{c}" for c in POSE_COLUMNS]].to_numpy(float)
    return poses_from(values[:, :3], values[:, 3:])


def candidate_frame(
    table,
    stamps: np.ndarray,
    pose: np.ndarray,
    inliers: np.ndarray,
    residual: np.ndarray,
    registration: Any = None,
) -> pd.DataFrame:
    """loop_candidates.csv's table from the decided rows and their geometric estimates; with a
    `registration_check.RegistrationChecked` also its columns (REGISTRATION_COLUMNS)."""
    df = pd.DataFrame(
        {
            "query_index": table.query.astype(np.int64),
            "query_stamp_ns": stamps[table.query].astype(np.int64),
            "match_index": table.match.astype(np.int64),
            "match_stamp_ns": stamps[table.match].astype(np.int64),
            "score": table.score.astype(np.float64),
            "accepted": table.status == STATUS_ACCEPTED,
        }
    )
    for k, name in enumerate(POSE_COLUMNS):
        df[name] = pose[:, k]
    df["inliers"] = pd.array(np.where(inliers >= 0, inliers, 0), dtype="Int64")
    df.loc[inliers < 0, "inliers"] = pd.NA
    df["residual"] = residual
    df["rank"] = table.rank.astype(np.int64)
    df["status"] = table.status.astype(str)
    if registration is None:
        return df[CANDIDATE_COLUMNS]
    for name in ("confidence", "overlap", "fitness", "rmse", "uniqueness"):
        df[name] = np.asarray(getattr(registration, name), dtype=np.float64)
    rejection = np.asarray(registration.rejection, dtype=object).copy()
    other = (rejection == "") & (df["status"].to_numpy() != STATUS_ACCEPTED)
    rejection[other] = df["status"].to_numpy()[other]  # not decided by registration: the status
    df["rejection"] = rejection.astype(str)
    return df[CANDIDATE_COLUMNS + REGISTRATION_COLUMNS]


def versions() -> dict[str, str]:
    import mcap

    from sgpr_logs import __version__

    out = {
        "sgpr-logs": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pandas": pd.__version__,
        "mcap": getattr(mcap, "__version__", ""),
    }
    try:
        import torch

        out["torch"] = torch.__version__
    except ImportError:
        pass
    return out


def write_outputs(out_dir: Path, run: Run) -> list[Path]:
    """The files of a results folder from a finished run, into `out_dir` (the staged folder)."""
    from sgpr_logs.writers.atomic_files import atomic_write
    from sgpr_logs.writers.csv_tables import write_candidates, write_keyframes
    from sgpr_logs.writers.g2o import write_g2o
    from sgpr_logs.writers.trajectory import write_keyframe_trajectories

    cfg, candidates, poses, fixed_frame = run.cfg, run.candidates, run.poses, run.fixed_frame
    config_text = dump_config(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    with atomic_write(out_dir / "config.yaml", "w") as f:
        f.write(config_text)
    files.append(out_dir / "config.yaml")
    files.append(write_candidates(out_dir / "loop_candidates.csv", candidates))
    files.append(write_keyframes(out_dir / "keyframes.csv", run.keyframes))
    files += write_keyframe_trajectories(out_dir, run.keyframes)  # keyframes.tum, keyframes_gt.tum
    with atomic_write(out_dir / "embeddings.npy", "wb") as f:
        np.save(f, run.E, allow_pickle=False)
    files.append(out_dir / "embeddings.npy")
    acc = candidates[candidates["accepted"]]
    loops: list[tuple] = []
    rows = np.flatnonzero(candidates["accepted"].to_numpy())
    cols = ["query_index", "match_index", *POSE_COLUMNS]
    for row, (q, m, *vals) in zip(rows, acc[cols].itertuples(index=False), strict=True):
        if np.isfinite(vals).all():
            T = pose_matrices(pd.DataFrame([vals], columns=POSE_COLUMNS))[0]
        else:  # no geometric estimate: the odometry's relative pose is the best guess
            T = relative_pose(poses[q], poses[m])
        info = None if run.loop_information is None else run.loop_information[row]
        if info is not None and np.isfinite(info).all():  # the registration's (rotation first)
            loops.append((int(q), int(m), T, info))
        else:
            loops.append((int(q), int(m), T))
    files.append(write_g2o(out_dir / "posegraph.g2o", poses, loops))
    if cfg.outputs.write_mcap or run.input_mcap is not None:
        from sgpr_logs.writers.mcap_channels import write_loops_mcap

        assert run.model is not None  # loaded by the first stage
        metadata = {
            "config": config_text,
            "versions": json.dumps(versions(), sort_keys=True),
            "input": printable(run.path),
            "model": str(run.model.source or cfg.model.weights or "default"),
            "frame_id": fixed_frame,
        }
        common: dict[str, Any] = dict(
            frame_id=fixed_frame,
            stamps_ns=run.stamps,
            poses=poses,
            graphs=run.kfs.graphs,
            candidates=candidates,
            metadata=metadata,
            summary=run.evaluation,
        )
        if cfg.outputs.write_mcap:
            files.append(write_loops_mcap(out_dir / "loops.mcap", **common))
        if run.input_mcap is not None:
            files.append(
                write_loops_mcap(
                    out_dir / f"{run.input_mcap.stem}.with_loops.mcap", input_mcap=run.input_mcap, **common
                )
            )
    return files
