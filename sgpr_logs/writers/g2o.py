"""posegraph.g2o: keyframe vertices, odometry edges and accepted loop edges (SE3, quaternions).

Format (g2o `types_slam3d`): `VERTEX_SE3:QUAT id x y z qx qy qz qw` and
`EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I66` where the measurement is T_i^-1 T_j and the
21 numbers are the upper triangle (row by row) of the 6x6 information matrix with the translation
block first, then rotation. GTSAM's `readG2o` reads this file but orders its own Pose3 tangent
space rotation first, and swaps the blocks on reading: do not reorder by hand when loading with it.
Loop edge (query q, match m) carries T_q^-1 T_m = the estimated pose of the match in the query frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgpr_logs.transforms import matrices_to_quats, pose_from, relative_pose
from sgpr_logs.writers.atomic_files import atomic_write

ODOMETRY_INFORMATION = np.diag([100.0, 100.0, 100.0, 1000.0, 1000.0, 1000.0])  # 0.1 m, ~1.8 deg
LOOP_INFORMATION = np.diag([10.0, 10.0, 10.0, 100.0, 100.0, 100.0])  # 0.3 m, ~5.7 deg

# Information matrices between the block orders of pose-graph tools, the one place they are
# converted. `Registration.information` is rotation first (GTSAM Pose3's tangent order). g2o's EDGE_SE3:QUAT
# lists translation first (as `sgpr_logs.writers.g2o` writes it). Both use the right perturbation,
# in the frame of the edge's second vertex (the match), so a block swap is the whole conversion:
# GTSAM's `readG2o` swaps the blocks back the same way, and the project's g2o constants are in
# radians too. (g2o's own EdgeSE3 error uses the quaternion's vector part, about half the angle, so
# g2o itself weighs the rotation block a quarter as much as GTSAM does; we follow the readers.)
_SWAP = np.r_[3:6, 0:3]  # (rotation, translation) <-> (translation, rotation): its own inverse


def _check(info: np.ndarray) -> np.ndarray:
    m = np.asarray(info, dtype=np.float64)
    if m.shape[-2:] != (6, 6):
        raise ValueError(f"an information matrix is 6x6, got shape {m.shape}")
    return m


def to_g2o_information(info: np.ndarray) -> np.ndarray:
    """Rotation-first (this package, GTSAM) to g2o's EDGE_SE3:QUAT order (x y z, then rx ry rz);
    works on stacks (..., 6, 6)."""
    m = _check(info)
    return m[..., _SWAP, :][..., :, _SWAP]


def from_g2o_information(info: np.ndarray) -> np.ndarray:
    """g2o's translation-first order back to rotation first."""
    return to_g2o_information(info)


def to_gtsam_information(info: np.ndarray) -> np.ndarray:
    """GTSAM Pose3's order (rx ry rz, then x y z): this package's own, so a checked copy, for a
    noise model such as `gtsam.noiseModel.Gaussian.Information`."""
    return _check(info).copy()


def _se3_text(T: np.ndarray) -> str:
    q = matrices_to_quats(T[:3, :3])  # w >= 0: one sign, so files are stable
    vals = list(T[:3, 3]) + list(q)
    return " ".join(f"{v:.9f}" for v in vals)


def _info_text(info: np.ndarray) -> str:
    iu = np.triu_indices(6)
    return " ".join(f"{v:.6f}" for v in info[iu])


def write_g2o(
    path: str | Path,
    poses: np.ndarray,
    loops: list[tuple],
    odometry_information: np.ndarray = ODOMETRY_INFORMATION,
    loop_information: np.ndarray = LOOP_INFORMATION,
) -> Path:
    """Vertices from keyframe poses (N, 4, 4); odometry edges i -> i+1; loop edges (q, m, T_q_m)
    with `loop_information`, or (q, m, T_q_m, information) with their own, rotation first (the
    registration's, GTSAM order), converted here by `to_g2o_information`."""
    lines = [f"VERTEX_SE3:QUAT {i} {_se3_text(T)}" for i, T in enumerate(poses)]
    for i in range(len(poses) - 1):
        rel = relative_pose(poses[i], poses[i + 1])
        lines.append(f"EDGE_SE3:QUAT {i} {i + 1} {_se3_text(rel)} {_info_text(odometry_information)}")
    for q, m, T, *own in loops:
        info = to_g2o_information(own[0]) if own else loop_information
        lines.append(f"EDGE_SE3:QUAT {int(q)} {int(m)} {_se3_text(T)} {_info_text(info)}")
    if len(poses):
        lines.append("FIX 0")
    with atomic_write(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return Path(path)


@dataclass(frozen=True)
class PoseGraph:
    vertices: dict[int, np.ndarray]  # id -> 4x4
    edges: list[tuple[int, int, np.ndarray, np.ndarray]]  # (i, j, T_i_j, 6x6 information)
    fixed: list[int]


def _se3(vals: list[float]) -> np.ndarray:
    return pose_from(vals[:3], vals[3:7])


def read_g2o(path: str | Path) -> PoseGraph:
    """Parse VERTEX_SE3:QUAT / EDGE_SE3:QUAT / FIX lines; anything else is an error."""
    vertices: dict[int, np.ndarray] = {}
    edges = []
    fixed: list[int] = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        tag, rest = parts[0], parts[1:]
        if tag == "VERTEX_SE3:QUAT" and len(rest) == 8:
            vertices[int(rest[0])] = _se3([float(v) for v in rest[1:]])
        elif tag == "EDGE_SE3:QUAT" and len(rest) == 2 + 7 + 21:
            info = np.zeros((6, 6))
            info[np.triu_indices(6)] = [float(v) for v in rest[9:]]
            info = info + np.triu(info, 1).T
            edges.append((int(rest[0]), int(rest[1]), _se3([float(v) for v in rest[2:9]]), info))
        elif tag == "FIX":
            fixed.extend(int(v) for v in rest)
        else:
            raise ValueError(f"{path}:{n}: unexpected g2o line {line[:60]!r}")
    return PoseGraph(vertices, edges, fixed)
