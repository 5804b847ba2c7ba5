"""Information matrices between the block orders of pose-graph tools.

`Registration.information` is rotation first (GTSAM Pose3's tangent order). g2o's EDGE_SE3:QUAT
lists translation first (as `sgpr_logs.writers.g2o` writes it). Both use the right perturbation,
in the frame of the edge's second vertex (the match), so a block swap is the whole conversion:
GTSAM's `readG2o` swaps the blocks back the same way, and the project's g2o constants are in
radians too. (g2o's own EdgeSE3 error uses the quaternion's vector part, about half the angle, so
g2o itself weighs the rotation block a quarter as much as GTSAM does; we follow the readers.)
"""

from __future__ import annotations

import numpy as np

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
