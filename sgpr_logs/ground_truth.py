"""Which ground truth an evaluation used, in which frame, and how it became LiDAR poses.

Ground truth is compared with the LiDAR (cloud frame) poses. A ground-truth topic names its
child frame (e.g. base_link) and is taken through the log's TF extrinsic child -> cloud frame. A
TUM / KITTI file names no frame: it is the cloud frame's unless `--gt-frame` says otherwise,
and then the same TF code (`sync`) gives the extrinsic, at `detect` and at `evaluate`. Every
summary (summary.json, run.json, the summary table) says which of these happened, so a file in
another frame never silently changes the evaluation.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sgpr_logs.config import ReadOptions
from sgpr_logs.errors import PoseError, SgprError
from sgpr_logs.transforms import interpolate_poses, quats_to_matrices

OPTION = "--gt-frame"


def _extrinsic_text(tf, body: str, frame: str) -> tuple[str, list[str]]:
    links = tf.links(body, frame)
    sources = sorted({e.source or "TF" for e in links})
    return f"extrinsic {body}->{frame} from {' and '.join(sources)}", sources


def describe_source(src, cloud_frame: str, fmt: str | None = None) -> dict[str, Any]:
    """A sync.sources.PoseSource of ground truth described for the summaries (`text` for people)."""
    cloud = cloud_frame or ""
    tf = src.tf
    info: dict[str, Any] = {"cloud_frame": cloud, "extrinsic": None, "extrinsic_from": []}
    if src.fixed_frame == "file":
        path = src.name.removeprefix("ground-truth file ").strip()
        fmt = fmt or ("KITTI" if src.by_index is not None else "TUM")
        frame = src.file_frame or cloud
        info.update(source="file", file=path, format=fmt.lower(), frame=frame)
        info["frame_declared"] = bool(src.file_frame)
        head = f"{path} ({fmt})"
        if not src.file_frame:
            info["text"] = f"{head}, assumed in the cloud frame {cloud!r} (no {OPTION})"
            return info
        body = src.file_frame
        head = f"{head} in {body}"
    else:
        topic = src.track.source if src.track is not None else src.name
        body = src.track.child if src.track is not None else ""
        info.update(source="topic", topic=topic, frame=body or cloud)
        head = f"topic {topic} ({src.track.parent if src.track is not None else '?'}->{body or '?'})"
        if not body:
            info["text"] = f"{head}, no child frame: taken as the pose of the cloud frame {cloud!r}"
            return info
    if body == cloud or not cloud:
        info["text"] = f"{head}: {body} is the cloud frame, no extrinsic"
        return info
    if body in tf.frames and cloud in tf.frames and tf.connected(body, cloud):
        text, sources = _extrinsic_text(tf, body, cloud)
        info.update(extrinsic=f"{body}->{cloud}", extrinsic_from=sources)
        info["text"] = f"{head}, {text}"
    else:
        info["text"] = f"{head}; TF does not link {body} to {cloud!r}: taken as the LiDAR pose"
    return info


def interpolate_file(gt_file: Path, keyframes: pd.DataFrame):
    """Poses of a TUM (by stamp, interpolated) or KITTI (by scan index) file at the keyframes,
    and the table read."""
    from sgpr_logs.reader.pose_files import read_pose_file

    table = read_pose_file(gt_file, option="--gt-file")
    n = len(keyframes)
    T = np.tile(np.eye(4), (n, 1, 1))
    if table.stamps_ns is None:
        idx = keyframes["scan_index"].to_numpy(int)
        if idx.max(initial=-1) >= len(table.translations):
            raise PoseError(
                f"the KITTI file has {len(table.translations)} poses but keyframe scans reach "
                f"index {idx.max()}",
                path=gt_file,
                option="--gt-file",
            )
        T[:, :3, :3] = quats_to_matrices(table.quaternions[idx])
        T[:, :3, 3] = table.translations[idx]
        return T, table
    ts = table.stamps_ns.astype(np.int64)  # increasing: the reader checks
    stamps = keyframes["stamp_ns"].to_numpy(np.int64)
    if len(ts) < 2 or stamps.min() < ts[0] - 100_000_000 or stamps.max() > ts[-1] + 100_000_000:
        raise PoseError(
            "the ground-truth file does not cover the keyframe stamps", path=gt_file, option="--gt-file"
        )
    return interpolate_poses(ts, table.translations, table.quaternions, stamps), table


def run_log(results_dir: Path, log: str | Path | None) -> Path:
    """The log a results folder came from: `log`, else run.json's (as given, or beside the folder)."""
    if log is not None:
        p = Path(log).expanduser()
        if not p.exists():
            raise SgprError("log not found", path=p, option="--log")
        return p
    recorded = None
    with contextlib.suppress(OSError, ValueError, AttributeError):
        recorded = json.loads((results_dir / "run.json").read_text()).get("log")
    if recorded:
        for p in (Path(recorded), results_dir.parent / Path(recorded).name):
            if p.exists():
                return p
    raise SgprError(
        f"{OPTION} takes the extrinsic from the log's TF, and the log of this run "
        f"({recorded or 'not in run.json'}) is not found",
        path=results_dir,
        option="--log",
    )


def frame_extrinsics(
    log_path: Path, read: ReadOptions, frame: str, stamps_ns: np.ndarray, gt_file: Path, fmt: str
) -> tuple[np.ndarray, dict[str, Any]]:
    """(N, 4, 4) T_frame_lidar at the stamps from the log's TF (the code detect uses), and the
    description of the chain."""
    from sgpr_logs.reader import open_log
    from sgpr_logs.sync.sources import PoseSource
    from sgpr_logs.sync.tf_tree import TfTree

    keep = read.replace(gt_file=None, gt_frame=None, gt_topic=None, pose_file=None)
    frame = frame.lstrip("/")
    with open_log(log_path, keep) as the_log:
        tf = TfTree.from_samples(the_log.pose_samples(the_log.roles.tf_topics))
        cloud = the_log.cloud_frame() or ""
        tol_ns = round(the_log.options.pose_tolerance_s * 1e9)
    name = f"ground-truth file {gt_file}"
    src = PoseSource(name, "file", None, tf, tol_ns, file_frame=frame, frame_option=OPTION)
    out = np.empty((len(stamps_ns), 4, 4))
    for k, stamp in enumerate(np.asarray(stamps_ns, dtype=np.int64)):
        try:
            E = src._extrinsic(frame, cloud, int(stamp))
        except PoseError as exc:
            raise PoseError(exc.message, path=log_path, option=OPTION) from None
        if E is None:
            raise PoseError(
                f"the TF chain {frame} -> {cloud} does not cover keyframe stamp {int(stamp)} ns",
                path=log_path,
                option=OPTION,
            )
        out[k] = E
    return out, describe_source(src, cloud, fmt)


def file_ground_truth(
    gt_file: Path,
    keyframes: pd.DataFrame,
    *,
    frame: str | None,
    results_dir: Path,
    read: ReadOptions,
    log: str | Path | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """LiDAR ground truth at the keyframes from a file (of `frame`, else of the cloud frame)."""
    T, table = interpolate_file(gt_file, keyframes)
    fmt = table.format.upper()
    if not frame:
        text = f"{gt_file} ({fmt}), assumed in the cloud frame (no {OPTION})"
        return T, {
            "source": "file",
            "file": str(gt_file),
            "format": table.format,
            "frame_declared": False,
            "text": text,
        }
    log_path = run_log(results_dir, log)
    stamps = keyframes["stamp_ns"].to_numpy(np.int64)
    E, info = frame_extrinsics(log_path, read, frame, stamps, gt_file, fmt)
    info["log"] = str(log_path)
    return T @ E, info


def recorded_ground_truth(results_dir: Path) -> dict[str, Any]:
    """What detect said of the gt_* columns it wrote (run.json), or the plain fact of them."""
    try:
        gt = json.loads((results_dir / "run.json").read_text()).get("ground_truth")
    except (OSError, ValueError, AttributeError):
        gt = None
    if isinstance(gt, dict) and gt.get("text"):
        return {**gt, "text": f"{gt['text']} (the gt_* columns of keyframes.csv)"}
    return {
        "source": "keyframes.csv",
        "text": "the gt_* columns of keyframes.csv (LiDAR poses, as detect took them)",
    }
