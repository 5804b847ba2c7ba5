"""Rotations, quaternions and pose interpolation: the one place for this maths.

Quaternions are (x, y, z, w), scipy's order; poses are 4x4 homogeneous transforms (parent <- child).
Two paths on purpose: single poses in plain arithmetic (`quat_to_matrix`, `pose_matrix`, `slerp`,
`interpolate_pose`), because scipy's `Rotation` costs ~50 us a call and sync needs several per
scan; batches through scipy (`quats_to_matrices`, `matrices_to_quats`, `interpolate_poses`). Each
caller keeps the path it had, so written pose columns keep their digits.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

MIN_QUATERNION_NORM = 1e-9  # below this a quaternion holds no rotation (unset or damaged)


# --- single poses, plain arithmetic -----------------------------------------------------------


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """The 3x3 rotation of one quaternion, normalised first as scipy does (no zero check)."""
    x, y, z, w = (float(v) for v in np.asarray(q).reshape(4))
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(translation: ArrayLike, quat_xyzw: ArrayLike) -> np.ndarray:
    """The 4x4 transform of one (translation, quaternion) pair."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quat_xyzw)
    m[:3, 3] = translation
    return m


def slerp(qa: ArrayLike, qb: ArrayLike, w: float) -> np.ndarray:
    """Unit quaternion a fraction `w` of the way from qa to qb along the shorter arc (the rotation
    scipy's `Slerp` gives on that interval); linear then renormalised when they nearly coincide."""
    a = np.asarray(qa, dtype=np.float64) / np.linalg.norm(qa)
    b = np.asarray(qb, dtype=np.float64) / np.linalg.norm(qb)
    d = float(a @ b)
    if d < 0.0:
        b, d = -b, -d
    if d > 0.9999999:
        q = a + w * (b - a)
    else:
        theta = math.acos(d)
        q = (math.sin((1.0 - w) * theta) * a + math.sin(w * theta) * b) / math.sin(theta)
    return q / np.linalg.norm(q)


def interpolate_pose(ta: ArrayLike, qa: ArrayLike, tb: ArrayLike, qb: ArrayLike, w: float) -> np.ndarray:
    """The 4x4 pose a fraction `w` from (ta, qa) to (tb, qb): linear translation, slerp rotation."""
    T = np.eye(4)
    T[:3, 3] = (1.0 - w) * np.asarray(ta) + w * np.asarray(tb)
    T[:3, :3] = quat_to_matrix(slerp(qa, qb, w))
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform in closed form (R^T, -R^T t)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def normalise_quaternion(q: ArrayLike) -> np.ndarray | None:
    """One quaternion scaled to unit length; None when it is zero or not finite (no rotation).
    Components near 1e308 (a damaged message) are scaled down first: their norm would overflow."""
    quat = np.asarray(q, dtype=np.float64).reshape(4)
    if not np.isfinite(quat).all():
        return None
    biggest = float(np.abs(quat).max())
    if biggest > 1e150:
        quat = quat / biggest
    norm = float(np.linalg.norm(quat))
    if not np.isfinite(norm) or norm < MIN_QUATERNION_NORM:
        return None
    return quat / norm


# --- many poses, through scipy ------------------------------------------------------------------


def normalise_quaternions(q: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (N, 4) scaled to unit length and the norms they had. Rows whose norm is below
    `MIN_QUATERNION_NORM` or not finite come back NaN: the caller names them (see `bad_norms`)."""
    quats = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norms = np.linalg.norm(quats, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = quats / norms[:, None]
    unit[bad_norms(norms)] = np.nan
    return unit, norms


def bad_norms(norms: np.ndarray) -> np.ndarray:
    """Which quaternion norms hold no rotation (zero or not finite)."""
    norms = np.asarray(norms, dtype=np.float64)
    return ~np.isfinite(norms) | (norms < MIN_QUATERNION_NORM)


def quats_to_matrices(q: ArrayLike) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of quaternions (N, 4), or (3, 3) of one (scipy, normalising)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def matrices_to_quats(R: ArrayLike, *, positive_w: bool = True) -> np.ndarray:
    """Quaternions (N, 4) of rotation matrices (N, 3, 3), or (4,) of one (scipy). `positive_w`
    picks the sign with w >= 0, so written files are stable; False keeps scipy's own sign."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    if positive_w:
        q = np.where(q[..., 3:4] < 0, -q, q)
    return q


def poses_from(translations: ArrayLike, quats: ArrayLike) -> np.ndarray:
    """Transforms (N, 4, 4) from translations (N, 3) and quaternions (N, 4) (scipy rotations)."""
    t = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        T[:, :3, :3] = quats_to_matrices(np.asarray(quats, dtype=np.float64).reshape(-1, 4))
        T[:, :3, 3] = t
    return T


def pose_from(translation: ArrayLike, quat: ArrayLike) -> np.ndarray:
    """One 4x4 transform with scipy's rotation (where a caller's digits came from scipy)."""
    T = np.eye(4)
    T[:3, :3] = quats_to_matrices(np.asarray(quat, dtype=np.float64).reshape(4))
    T[:3, 3] = translation
    return T


def poses_to_tq(T: ArrayLike, *, positive_w: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Translations (N, 3) and quaternions (N, 4) of transforms (N, 4, 4)."""
    T = np.asarray(T)  # translations keep their dtype
    T = T.reshape(-1, 4, 4)
    if len(T) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    return T[:, :3, 3], matrices_to_quats(T[:, :3, :3], positive_w=positive_w)


def interpolate_poses(
    stamps_ns: ArrayLike, translations: ArrayLike, quats: ArrayLike, at_ns: ArrayLike
) -> np.ndarray:
    """Poses (M, 4, 4) at stamps `at_ns` from samples at increasing `stamps_ns` (at least two):
    linear translation, scipy's `Slerp` rotation; stamps outside the samples take the end pose
    (the caller decides how far outside is acceptable)."""
    from scipy.spatial.transform import Rotation, Slerp

    ts = np.asarray(stamps_ns, dtype=np.int64)
    at = np.asarray(at_ns, dtype=np.int64)
    t = np.asarray(translations, dtype=np.float64)
    if len(ts) < 2 or (np.diff(ts) <= 0).any():
        raise ValueError("interpolation needs at least two samples at increasing stamps")
    clipped = np.clip(at, ts[0], ts[-1])
    rel = (ts - ts[0]).astype(np.float64) * 1e-9  # seconds from the first sample: exact enough
    tq = (clipped - ts[0]).astype(np.float64) * 1e-9
    T = np.tile(np.eye(4), (len(at), 1, 1))
    for k in range(3):
        T[:, k, 3] = np.interp(tq, rel, t[:, k])
    T[:, :3, :3] = Slerp(rel, Rotation.from_quat(np.asarray(quats, dtype=np.float64)))(tq).as_matrix()
    return T


# --- relative poses and angles ------------------------------------------------------------------


def relative_pose(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """T_a^-1 T_b: the pose of b in a's frame (either may be a stack (N, 4, 4))."""
    return np.linalg.inv(T_a) @ T_b


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle in degrees of a rotation matrix (from its trace, clipped against rounding)."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def cos_angle_between(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """cos of the angle of the rotation taking R_a to R_b: (trace(R_a^T R_b) - 1) / 2, without the
    product (a per-scan test compares it with a limit, no arccos needed)."""
    return (float(np.sum(R_a * R_b)) - 1.0) / 2.0


def angle_between_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle in radians of the rotation taking R_a to R_b."""
    return float(np.arccos(min(1.0, max(-1.0, cos_angle_between(R_a, R_b)))))
