"""Evaluation: the protocols of `sgpr_logs.evaluation` on a run (in `detect`) or on a results
folder (`evaluate_results`), the window and the `evaluate` call built in one place."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from sgpr_logs.config import DetectConfig, load_run_config
from sgpr_logs.detector import Matches, travelled_distance
from sgpr_logs.errors import ConfigError, PoseError, SgprError
from sgpr_logs.pipeline.outputs import pose_matrices
from sgpr_logs.pipeline.retrieval import search
from sgpr_logs.pipeline.stages import PlaceModel, load_model


def pair_accumulator(gt: np.ndarray | None, stamps: np.ndarray, cfg: DetectConfig):
    """The pair protocol's accumulator the retrieval feeds (None without ground truth)."""
    from sgpr_logs.evaluation import PairAccumulator, Window

    if gt is None:
        return None
    window = Window(
        cfg.retrieval.time_window_s,
        cfg.retrieval.distance_window_m,
        cfg.evaluation.revisit_radius_m,
        cfg.evaluation.negative_radius_m,
        cfg.evaluation.pair_time_gap_s,
    )
    return PairAccumulator(gt[:, :3, 3], stamps, window)


def evaluate_matches(
    matches: Matches,
    gt: np.ndarray,
    stamps: np.ndarray,
    travelled: np.ndarray,
    cfg: DetectConfig,
    pairs,
    candidates: pd.DataFrame,
    verified: tuple[np.ndarray, np.ndarray] | None,
):
    """The evaluation report of a search's best match per query against the ground truth."""
    from sgpr_logs.evaluation import evaluate

    best, best_score = matches.best_per_query(len(stamps))
    return evaluate(
        best,
        best_score,
        gt,
        stamps,
        travelled,
        pairs.window,
        pairs=pairs,
        candidates=candidates,
        threshold=cfg.retrieval.threshold,
        cover_m=max(cfg.retrieval.nms_radius_m, 1.0),
        verified=verified,
    )


def no_evaluation_reason(gt_source: str | None, n_gt: int, n: int) -> str:
    if gt_source is None and n_gt == 0:
        return "no ground truth in the log: pass --gt-topic or --gt-file for the evaluation report"
    where = gt_source or "the ground truth"
    return (
        f"no evaluation: {where} covers {n_gt} of the {n} keyframes; pass a --gt-file (or --gt-topic) "
        "that covers the whole drive"
    )


def evaluate_results(
    results_dir: str | Path,
    gt_file: str | Path | None = None,
    model: PlaceModel | None = None,
    write: bool = True,
    *,
    gt_frame: str | None = None,
    log: str | Path | None = None,
) -> dict:
    """Re-evaluate a results folder (keyframes.csv, embeddings.npy, config.yaml) without detection.

    Ground truth from `gt_file` (poses of `gt_frame`, taken to the LiDAR by the TF of `log`,
    default the run's log), else the gt_* columns that detect wrote into keyframes.csv. The
    verified protocol uses the best verified match per keyframe that detect wrote there.
    """
    from sgpr_logs import ground_truth
    from sgpr_logs.writers.csv_tables import read_candidates

    d = Path(results_dir)
    needed = ["keyframes.csv", "embeddings.npy", "config.yaml", "loop_candidates.csv"]
    missing = [n for n in needed if not (d / n).is_file()]
    if missing:
        raise SgprError(
            f"not a complete detect results folder (missing {', '.join(missing)})",
            path=d,
            option="RESULTS_DIR written by `sgpr-logs detect`",
        )
    if write:
        from sgpr_logs.writers.results_dir import check_output

        check_output(d, "detect", [gt_file], "RESULTS_DIR")  # before the work, and again at the end
    cfg = load_run_config(d / "config.yaml")
    keyframes = pd.read_csv(d / "keyframes.csv")
    if gt_file is not None and gt_frame is None and str(gt_file) == str(cfg.read.gt_file):
        gt_frame = cfg.read.gt_frame  # the run's own file: in the frame the run said
    if gt_frame and gt_file is None:
        raise ConfigError("--gt-frame names the frame of a --gt-file, and there is none", option="--gt-file")
    if gt_file is not None:
        gt, gt_info = ground_truth.file_ground_truth(
            Path(gt_file), keyframes, frame=gt_frame, results_dir=d, read=cfg.read, log=log
        )
    elif "gt_x" in keyframes.columns:
        gt, gt_info = pose_matrices(keyframes, "gt_"), ground_truth.recorded_ground_truth(d)
    else:
        raise PoseError("no ground truth: the run had none", path=d, option="--gt-file")
    E = np.load(d / "embeddings.npy", allow_pickle=False)
    if len(E) != len(keyframes):
        raise SgprError("embeddings.npy and keyframes.csv disagree in length", path=d)
    stamps = keyframes["stamp_ns"].to_numpy(np.int64)
    travelled = travelled_distance(keyframes[["x", "y", "z"]].to_numpy(float))
    if model is None:
        model = load_model(cfg)
    pairs = pair_accumulator(gt, stamps, cfg)
    usable = keyframes["nodes"].to_numpy() > 0 if "nodes" in keyframes.columns else None
    matches = search(model, E, stamps, travelled, cfg, pairs, usable=usable)  # as detect searched
    verified = None
    if {"verified_match", "verified_confidence"} <= set(keyframes.columns):
        verified = (
            keyframes["verified_match"].to_numpy(np.int64),
            keyframes["verified_confidence"].to_numpy(np.float64),
        )
    candidates = read_candidates(d / "loop_candidates.csv")
    report = evaluate_matches(matches, gt, stamps, travelled, cfg, pairs, candidates, verified)
    report.summary["ground_truth"] = gt_info
    if write:
        from sgpr_logs.writers.results_dir import stage_results

        with stage_results(d, "detect", [gt_file], "RESULTS_DIR") as staged:
            staged.keep_from_final(lambda f: not f.startswith("evaluation/"))
            report.write(staged.path / "evaluation", cfg.retrieval.threshold)
            staged.commit({"evaluated": {"gt_file": None if gt_file is None else str(gt_file)}})
    return report.summary
