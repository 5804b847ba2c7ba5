"""Absolute trajectory error as `evo_ape tum ref.tum est.tum -a` (align) reports it: the estimate is
moved onto the reference by the least-squares rigid motion of its positions (Umeyama 1991, no
scale, evo's `umeyama_alignment`), then the RMSE of the position differences is taken."""

from __future__ import annotations

import numpy as np


def umeyama(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """R (3, 3), t (3,) and scale c minimising sum |target - (c R source + t)|^2 over (N, 3) points."""
    x = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if len(x) != len(y) or len(x) < 3:
        raise ValueError("alignment needs two trajectories of the same length, at least 3 poses")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    cov = (y - my).T @ (x - mx) / len(x)
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1.0  # a reflection is no rotation
    R = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / ((x - mx) ** 2).sum(axis=1).mean()) if with_scale else 1.0
    return R, my - c * R @ mx, c


def ate_rmse(estimate: np.ndarray, reference: np.ndarray) -> float:
    """RMSE (m) of the positions of `estimate` (N, 4, 4) after SE(3) alignment onto `reference`."""
    est = np.asarray(estimate)[:, :3, 3]
    ref = np.asarray(reference)[:, :3, 3]
    R, t, _ = umeyama(est, ref)
    err = ref - (est @ R.T + t)
    return float(np.sqrt((err**2).sum(axis=1).mean()))
