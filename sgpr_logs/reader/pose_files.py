"""TUM and KITTI pose text files.

TUM: `stamp_s x y z qx qy qz qw` per line (`#` comments), stamped in seconds (read exactly to the
nanosecond, so `%d.%09d` stamps round-trip); the stamps must increase. Quaternions are
normalised; one further than QUATERNION_TOLERANCE from unit length is a warning (a rounding
error is far smaller; a larger one is usually a wrong column order).
KITTI: 12 numbers per line (a row-major 3x4 matrix), one line per scan of the cloud topic,
in order; KITTI files carry no stamps, so they are matched by scan index. A matrix whose
rotation block is further than ROTATION_TOLERANCE from a rotation (orthogonality or
determinant) is an error; within it, the nearest rotation is taken (KITTI's own files are
within 3e-7).
By default both give the pose of the LiDAR itself (the cloud frame); `--gt-frame` /
`ReadOptions.gt_frame` names another frame of the log's TF (KITTI's own ground truth is in the
camera frame, which no log's TF holds: convert it with inv(Tr) @ P @ Tr first).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from sgpr_logs.errors import PoseError
from sgpr_logs.transforms import bad_norms, matrices_to_quats, normalise_quaternions

log = logging.getLogger(__name__)

ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| and |det R - 1| of a KITTI rotation block
QUATERNION_TOLERANCE = 1e-2  # | |q| - 1 | beyond which a TUM quaternion is warned about


@dataclass(frozen=True)
class PoseTable:
    """Poses from a file: stamps (ns) for TUM, None for KITTI (index-matched)."""

    path: Path
    format: str  # "tum" or "kitti"
    stamps_ns: np.ndarray | None  # (M,) int64
    translations: np.ndarray  # (M, 3) float64
    quaternions: np.ndarray  # (M, 4) float64 (x, y, z, w)


def file_noun(option: str) -> str:
    """How errors name the file: the ground truth or the pose file, after the option given."""
    return "ground-truth file" if option in ("--gt-file", "--gt-frame") else "pose file"


def _stamp_ns(text: str) -> int:
    """Seconds as written, to integer nanoseconds without float rounding."""
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


def _rows(p: Path, option: str) -> tuple[list[int], list[list[str]]]:
    noun = file_noun(option)
    if not p.is_file():
        raise PoseError(f"{noun} not found", path=p, option=option)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseError(f"cannot read the {noun} ({exc})", path=p, option=option) from None
    numbers, rows = [], []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].replace(",", " ").strip()
        if text:
            numbers.append(number)
            rows.append(text.split())
    if not rows:
        raise PoseError(f"the {noun} holds no poses (no line of numbers)", path=p, option=option)
    width = len(rows[0])
    if width not in (8, 12):
        raise PoseError(
            f"line {numbers[0]} has {width} columns; a {noun} needs 8 columns on every line "
            "(TUM: t x y z qx qy qz qw) or 12 (KITTI 3x4)",
            path=p,
            option=option,
        )
    for number, row in zip(numbers, rows, strict=True):
        if len(row) != width:
            raise PoseError(
                f"line {number} has {len(row)} columns, the first line {width}", path=p, option=option
            )
    return numbers, rows


def read_pose_file(path: str | Path, option: str = "--pose-file") -> PoseTable:
    """Read a TUM (8 columns) or KITTI (12 columns) file; the column count decides.

    Every fault is a PoseError naming the file, the line and `option`."""
    p = Path(path).expanduser()
    noun = file_noun(option)
    numbers, rows = _rows(p, option)
    try:
        a = np.asarray(rows, dtype=np.float64)
    except ValueError:
        for number, row in zip(numbers, rows, strict=True):
            try:
                [float(v) for v in row]
            except ValueError:
                raise PoseError(
                    f"line {number} is not numbers: {' '.join(row)[:60]!r}", path=p, option=option
                ) from None
        raise
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise PoseError(
            f"line {numbers[k]} holds a non-finite number (NaN or inf): {' '.join(rows[k])[:60]!r}",
            path=p,
            option=option,
        )
    if a.shape[1] == 8:
        return _tum(p, option, noun, numbers, rows, a)
    return _kitti(p, option, noun, numbers, a)


def _tum(p: Path, option: str, noun: str, numbers: list[int], rows: list[list[str]], a: np.ndarray):
    try:
        stamps = np.array([_stamp_ns(r[0]) for r in rows], dtype=np.int64)
    except (InvalidOperation, OverflowError):
        raise PoseError(f"a stamp of the {noun} is out of range", path=p, option=option) from None
    back = np.flatnonzero(np.diff(stamps) <= 0)
    if len(back):
        k = int(back[0]) + 1
        raise PoseError(
            f"line {numbers[k]}: stamp {rows[k][0]} s does not follow the previous one ({rows[k - 1][0]} s); "
            "TUM stamps must increase",
            path=p,
            option=option,
        )
    quats, norms = normalise_quaternions(a[:, 4:8])
    zero = bad_norms(norms)
    if zero.any():
        k = int(np.argmax(zero))
        raise PoseError(f"line {numbers[k]} holds a zero quaternion", path=p, option=option)
    far = np.abs(norms - 1.0) > QUATERNION_TOLERANCE
    if far.any():
        k = int(np.argmax(far))
        log.warning(
            "%s: %d quaternions are not unit (line %d: norm %.4g); normalised, but check the column "
            "order is t x y z qx qy qz qw",
            p,
            int(far.sum()),
            numbers[k],
            norms[k],
        )
    return PoseTable(p, "tum", stamps, a[:, 1:4].copy(), quats)


def _kitti(p: Path, option: str, noun: str, numbers: list[int], a: np.ndarray) -> PoseTable:
    m = a.reshape(-1, 3, 4)
    r = m[:, :, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    bad = (ortho > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE)
    if bad.any():
        k, n_bad = int(np.argmax(bad)), int(bad.sum())
        raise PoseError(
            f"line {numbers[k]}: the 3x3 block is not a rotation (det {det[k]:.6g}, max |R^T R - I| "
            f"{ortho[k]:.3g}; tolerance {ROTATION_TOLERANCE:g}); "
            f"{n_bad} such line{'s' * (n_bad != 1)} in the {noun}",
            path=p,
            option=option,
        )
    quats = matrices_to_quats(r, positive_w=False)
    return PoseTable(p, "kitti", None, m[:, :, 3].copy(), quats)
