"""TUM and KITTI pose text files.

TUM: `stamp_s x y z qx qy qz qw` per line (`#` comments), stamped in seconds.
KITTI: 12 numbers per line (a row-major 3x4 matrix), one line per scan of the cloud topic,
in order; KITTI files carry no stamps, so they are matched by scan index.
Both give the pose of the LiDAR itself (KITTI's own ground truth is in the camera frame:
convert it with inv(Tr) @ P @ Tr first).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgpr_logs.errors import PoseError


@dataclass(frozen=True)
class PoseTable:
    """Poses from a file: stamps (ns) for TUM, None for KITTI (index-matched)."""

    path: Path
    format: str  # "tum" or "kitti"
    stamps_ns: np.ndarray | None  # (M,) int64
    translations: np.ndarray  # (M, 3) float64
    quaternions: np.ndarray  # (M, 4) float64 (x, y, z, w)


def read_pose_file(path: str | Path, option: str = "--pose-file") -> PoseTable:
    """Read a TUM (8 columns) or KITTI (12 columns) file; the column count decides."""
    from scipy.spatial.transform import Rotation

    p = Path(path).expanduser()
    if not p.is_file():
        raise PoseError("pose file not found", path=p, option=option)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseError(f"cannot read the pose file ({exc})", path=p, option=option) from None
    rows = []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].replace(",", " ").strip()
        if not text:
            continue
        try:
            rows.append([float(v) for v in text.split()])
        except ValueError:
            raise PoseError(f"line {number} is not numbers: {line[:60]!r}", path=p, option=option) from None
    if not rows:
        raise PoseError("the pose file holds no poses", path=p, option=option)
    widths = {len(r) for r in rows}
    if len(widths) != 1 or widths.pop() not in (8, 12):
        raise PoseError(
            "a pose file needs 8 columns on every line (TUM: t x y z qx qy qz qw) or 12 (KITTI 3x4)",
            path=p,
            option=option,
        )
    a = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(a).all():
        raise PoseError("the pose file holds non-finite numbers", path=p, option=option)
    if a.shape[1] == 8:
        order = np.argsort(a[:, 0], kind="stable")
        a = a[order]
        stamps = np.round(a[:, 0] * 1e9).astype(np.int64)
        quats = a[:, 4:8]
        norms = np.linalg.norm(quats, axis=1, keepdims=True)
        if (norms < 1e-9).any():
            raise PoseError("the pose file holds a zero quaternion", path=p, option=option)
        return PoseTable(p, "tum", stamps, a[:, 1:4].copy(), quats / norms)
    m = a.reshape(-1, 3, 4)
    quats = Rotation.from_matrix(m[:, :, :3]).as_quat()
    return PoseTable(p, "kitti", None, m[:, :, 3].copy(), quats)
