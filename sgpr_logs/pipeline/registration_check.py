"""Registration-verified acceptance (`verification.registration`): each hypothesis that passed the
node check is refined by GICP on the two keyframes' verification clouds from the node RANSAC's
pose, and accepted on the evidence of the points, not the node count alone.

Evidence per hypothesis (query q, match m):

- `overlap`: the smaller share of either cloud with a point of the other within the overlap radius
  after alignment (`Registration.overlap`); a revisit reads 0.5-1, a look-alike street much less,
  since parked cars, poles and façade details differ even where the block's layout repeats.
- `rmse` of the matched pairs, `inliers` of the node check and their share of the smaller graph.
- `uniqueness`: 1 - (best overlap of the query's other registered hypotheses at a *different*
  place, i.e. implying query positions farther apart than the revisit radius) / (this overlap),
  clipped to [0, 1]; 1 when there is no rival. A look-alike street that happens to overlap as well as the true
  place cannot be told from it, so neither is trusted.

`confidence` is a logistic model of these features whose coefficients were fitted offline on the
simulator's validation drives by benchmarks/calibrate_confidence.py (see `CONFIDENCE_MODEL`).
"""

from __future__ import annotations

import itertools
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgpr_logs.config import DetectConfig

log = logging.getLogger(__name__)

# Rejection reasons (the `rejection` column; "" for accepted).
REJECT_FAILED = "registration_failed"
REJECT_OVERLAP = "overlap"
REJECT_CONFIDENCE = "confidence"

FEATURES = ("overlap", "rmse", "inlier_share", "log_inliers", "uniqueness")
# Logistic model: confidence = 1 / (1 + exp(-(intercept + sum w_f * feature_f))), features as
# `features` gives them. Fitted by `python benchmarks/calibrate_confidence.py fit` on the validation
# drives (simulator seeds 5100-5105, 32 beams, 1024 columns, 2 Hz, 1.5 km each; 5103-5105 with
# --label-noise 0.15, 5105 also with a 30 degree occluded sector): 591 registered hypotheses, 62 of
# them wrong (ground truth over 5 m apart or the pose more than 1 m / 3 degrees off), target "not
# wrong", IRLS with an L2 penalty of 1 on standardised features, written here unstandardised.
# Overlap carries it (true 0.51-0.91, wrong 0.22-0.56); the positive rmse weight is conditional on
# overlap (a wrong alignment that overlaps as much fits its few pairs tighter), not a preference.
CONFIDENCE_MODEL = {
    "intercept": -21.308,
    "overlap": 28.009,
    "rmse": 9.392,
    "inlier_share": 1.022,
    "log_inliers": 1.284,
    "uniqueness": 0.709,
}


def features(
    overlap: np.ndarray,
    rmse: np.ndarray,
    inliers: np.ndarray,
    nodes: np.ndarray,
    uniqueness: np.ndarray,
) -> np.ndarray:
    """(n, len(FEATURES)) feature matrix; `nodes` is the smaller graph's node count per row."""
    inliers = np.asarray(inliers, dtype=np.float64)
    share = inliers / np.maximum(np.asarray(nodes, dtype=np.float64), 1.0)
    rmse = np.where(np.isfinite(rmse), rmse, 1.0)
    return np.c_[
        np.nan_to_num(np.asarray(overlap, dtype=np.float64)),
        rmse,
        share,
        np.log(np.maximum(inliers, 1.0)),
        np.asarray(uniqueness, dtype=np.float64),
    ]


def confidence(x: np.ndarray, model: dict[str, float] | None = None) -> np.ndarray:
    """The calibrated confidence in [0, 1] of each feature row."""
    m = CONFIDENCE_MODEL if model is None else model
    w = np.asarray([m[f] for f in FEATURES])
    z = m["intercept"] + np.asarray(x, dtype=np.float64).reshape(-1, len(FEATURES)) @ w
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))


def uniqueness(query: np.ndarray, overlap: np.ndarray, implied: np.ndarray, radius_m: float) -> np.ndarray:
    """Per row: 1 - (best overlap among the same query's rows at a different place) / (this row's
    overlap), clipped to [0, 1]. Two rows are at a different place when the query positions they
    imply (the match's odometry pose times the registered T_query_match^-1, `implied` (n, 3))
    lie farther apart than `radius_m`: neighbouring keyframes of one earlier pass imply the same
    query position and are no rivals, a look-alike street elsewhere is. NaN overlaps (rows not
    registered) are no rivals and get NaN."""
    n = len(query)
    out = np.full(n, np.nan)
    ov = np.where(np.isfinite(overlap), overlap, 0.0)
    order = np.argsort(query, kind="stable")
    q = query[order]
    bounds = np.r_[0, np.flatnonzero(np.diff(q)) + 1, n]
    for a, b in itertools.pairwise(bounds):  # per query: a shortlist of a few rows
        rows = order[a:b]
        p = implied[rows]
        far = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1) > radius_m
        rival = np.where(far, ov[rows][None, :], 0.0).max(axis=1)
        mine = ov[rows]
        out[rows] = np.where(mine > 0, np.clip(1.0 - rival / np.maximum(mine, 1e-9), 0.0, 1.0), 0.0)
    out[~np.isfinite(overlap)] = np.nan
    return out


@dataclass
class RegistrationChecked:
    """Per candidate row (aligned with the rows given): the registration's evidence, its pose
    T_query_match (NaN where not registered), information (rotation first) and the decision."""

    registered: np.ndarray  # (n,) bool: registration ran on this row
    passed: np.ndarray  # (n,) bool: accepted by the registration's evidence
    T: np.ndarray  # (n, 4, 4)
    information: np.ndarray  # (n, 6, 6)
    overlap: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    uniqueness: np.ndarray
    confidence: np.ndarray
    rejection: np.ndarray  # (n,) object: "" or REJECT_*


def check_registration(
    clouds,
    query: np.ndarray,
    match: np.ndarray,
    todo: np.ndarray,
    T_node: np.ndarray,
    inliers: np.ndarray,
    nodes: np.ndarray,
    poses: np.ndarray,
    cfg: DetectConfig,
) -> RegistrationChecked:
    """Register the rows `todo` (bool) from their node poses `T_node` (n, 4, 4), then decide;
    `nodes` per keyframe, `poses` (keyframes, 4, 4) the odometry."""
    from sgpr_logs.registration import RegistrationOptions, register_pairs

    n = len(query)
    v = cfg.verification
    nan = np.full(n, np.nan)
    T = np.full((n, 4, 4), np.nan)
    info = np.full((n, 6, 6), np.nan)
    overlap, fitness, rmse = nan.copy(), nan.copy(), nan.copy()
    registered = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(todo)
    idx = idx[np.lexsort((match[idx], query[idx]))]  # by query: its cloud stays prepared
    opts = RegistrationOptions.from_config(v)
    regs = register_pairs(clouds, np.c_[query[idx], match[idx]], T_node[idx], opts, num_threads=1)
    for i, r in zip(idx, regs, strict=True):
        if not r.ok:
            continue
        registered[i] = True
        T[i], info[i] = r.T_target_source, r.information
        overlap[i], fitness[i], rmse[i] = r.overlap, r.fitness, r.rmse
    implied = np.full((n, 3), np.nan)
    if registered.any():  # the query's position as each registered hypothesis places it
        implied[registered] = (poses[match[registered]] @ np.linalg.inv(T[registered]))[:, :3, 3]
    uniq = uniqueness(query, np.where(registered, overlap, np.nan), implied, cfg.evaluation.revisit_radius_m)
    nodes_min = np.minimum(nodes[query], nodes[match])
    conf = np.where(registered, confidence(features(overlap, rmse, inliers, nodes_min, uniq)), np.nan)
    rejection = np.full(n, "", dtype=object)
    rejection[todo & ~registered] = REJECT_FAILED
    low_overlap = registered & ~(overlap >= v.min_overlap)
    rejection[low_overlap] = REJECT_OVERLAP
    rejection[registered & ~low_overlap & ~(conf >= v.min_confidence)] = REJECT_CONFIDENCE
    passed = registered & (rejection == "")
    return RegistrationChecked(registered, passed, T, info, overlap, fitness, rmse, uniq, conf, rejection)


class CloudStore:
    """The run's `VerificationClouds` with its spill folder: a temporary folder (inside the staged
    results folder when there is one, so it lives on the output's disk) removed by `close`, so
    no results folder keeps spill files."""

    def __init__(self, cfg: DetectConfig, parent: Path | None) -> None:
        from sgpr_logs.registration import RegistrationOptions, VerificationClouds

        if parent is not None:
            parent.mkdir(parents=True, exist_ok=True)
        self.spill_dir = Path(tempfile.mkdtemp(prefix=".verification-clouds-", dir=parent))
        v = cfg.verification
        self.clouds = VerificationClouds(
            self.spill_dir,
            memory_budget_bytes=int(v.registration_memory_mb * 2**20),
            options=RegistrationOptions.from_config(v),
        )

    def close(self) -> None:
        self.clouds.remove_spilled()
        self.clouds.clear_prepared()
        shutil.rmtree(self.spill_dir, ignore_errors=True)
