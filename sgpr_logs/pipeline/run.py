"""`run_detection`: the stages of `detect` in order, with `Run` carrying what they share."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sgpr_logs.config import DetectConfig, resolve_config
from sgpr_logs.detector import Matches, travelled_distance
from sgpr_logs.errors import SgprError, printable
from sgpr_logs.pipeline.collect import collect_keyframes
from sgpr_logs.pipeline.evaluate import evaluate_matches, no_evaluation_reason, pair_accumulator
from sgpr_logs.pipeline.keyframes import Keyframes
from sgpr_logs.pipeline.outputs import (
    candidate_frame,
    default_output_dir,
    input_mcap_path,
    keyframe_frame,
    versions,
    write_outputs,
)
from sgpr_logs.pipeline.retrieval import search, shortlist_size
from sgpr_logs.pipeline.stages import NoProgress, PlaceModel, Progress, Stages, Timer
from sgpr_logs.pipeline.verification import Verified, verify

log = logging.getLogger("sgpr_logs.pipeline")


@dataclass
class DetectionResult:
    candidates: pd.DataFrame
    keyframes: pd.DataFrame
    summary: dict
    output_dir: Path | None
    files: list[Path]
    evaluation: dict | None


def run_detection(
    path: str | Path,
    config: DetectConfig | str | Path | dict | None = None,
    output_dir: str | Path | None = None,
    *,
    write: bool = True,
    progress: Progress | None = None,
    stages: Stages | None = None,
    **overrides: Any,
) -> DetectionResult:
    """The whole run; `detect` returns only its candidate table.

    With `write`, the results folder is checked and staged before any work and swapped in whole at
    the end (`writers.results_dir`): an error or interrupt anywhere leaves the previous results.
    """
    from sgpr_logs.writers.results_dir import detect_inputs, stage_results

    path = Path(path)
    cfg = resolve_config(config, overrides)
    if not path.exists():
        raise SgprError("log not found", path=path)
    out_dir = Path(output_dir) if output_dir is not None else default_output_dir(path)
    input_mcap = input_mcap_path(path) if cfg.outputs.with_input else None
    run = Run(path, cfg, out_dir, input_mcap, progress or NoProgress(), stages or Stages())
    if not write:
        return run_stages(run)
    target = out_dir if output_dir is None else output_dir  # "" is refused there, not taken as "."
    with stage_results(target, "detect", detect_inputs(path, cfg, config), "-o/--output") as staged:
        run.stage_dir = staged.path
        result = run_stages(run)
        staged.commit()
    result.files = [out_dir / f.relative_to(staged.path) for f in result.files]
    return result


def run_stages(run: Run) -> DetectionResult:
    """The stages in order; each reads and fills `run` (files go to `run.stage_dir`, None: none).
    With `verification.registration` the verification clouds live in a temporary spill folder
    (in the staged results folder) removed before the results are committed."""
    store = None
    v = run.cfg.verification
    if v.registration and v.enabled:
        from sgpr_logs.pipeline.registration_check import CloudStore

        store = CloudStore(run.cfg, run.stage_dir)
    try:
        return _run_stages(run, store)
    finally:
        if store is not None:
            store.close()


def _run_stages(run: Run, store: Any) -> DetectionResult:
    with run.timer("model"):
        run.model = model = run.stages.load_model(run.cfg)
    clouds = None if store is None else store.clouds
    kfs, run.fixed_frame, cloud_topic = collect_keyframes(
        run.path, run.cfg, run.stages, model, run.timer, run.progress, clouds
    )
    run.take_keyframes(kfs, cloud_topic)
    with run.timer("score"):
        matches = search(
            model,
            run.E,
            run.stamps,
            run.travelled,
            run.cfg,
            run.pairs,
            run.progress,
            k=shortlist_size(run.cfg),
            usable=kfs.usable,
        )
    with run.timer("geometry"):
        found = verify(matches, kfs.graphs, run.travelled, run.cfg, run.progress, clouds, run.poses)
    if store is not None:
        store.close()  # before the results folder is written and committed
    run.make_tables(found)
    with run.timer("evaluate"):
        run.evaluate(matches, found)
    run.write_files()
    return run.result()


@dataclass
class Run:
    """What the stages of one detection share: its inputs, then each stage's results."""

    path: Path
    cfg: DetectConfig
    out_dir: Path
    input_mcap: Path | None
    progress: Progress
    stages: Stages
    stage_dir: Path | None = None  # the staged results folder; None: nothing is written
    timer: Timer = field(default_factory=Timer)
    model: PlaceModel | None = None  # set by the first stage
    fixed_frame: str = "map"
    kfs: Keyframes = field(default_factory=Keyframes)
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    E: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), dtype=np.float32))
    travelled: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gt: np.ndarray | None = None
    pairs: Any = None  # the pair protocol's accumulator, fed by the retrieval (None without gt)
    candidates: pd.DataFrame = field(default_factory=pd.DataFrame)
    keyframes: pd.DataFrame = field(default_factory=pd.DataFrame)
    report: Any = None
    evaluation: dict | None = None
    files: list[Path] = field(default_factory=list)
    loop_information: np.ndarray | None = None  # (candidates, 6, 6) rotation first, registration

    def take_keyframes(self, kfs: Keyframes, cloud_topic: str) -> None:
        """The arrays the later stages use; refuses stamps that go backwards."""
        n = len(kfs)
        self.kfs = kfs
        self.stamps = np.asarray(kfs.stamps_ns, dtype=np.int64)
        if n and np.any(np.diff(self.stamps) < 0):
            raise SgprError(
                "keyframe stamps go backwards", path=self.path, topic=cloud_topic, option="--stamp-source log"
            )
        self.poses = np.asarray(kfs.poses).reshape(-1, 4, 4)
        if kfs.embeddings:
            self.E = np.concatenate(kfs.embeddings)
        self.travelled = travelled_distance(self.poses[:, :3, 3])
        self.gt = np.asarray(kfs.gt_poses) if kfs.has_gt else None
        n_gt = sum(g is not None for g in kfs.gt_poses)
        if 0 < n_gt < n:
            log.warning(
                "%s: ground truth covers %d of %d keyframes; no evaluation (use --gt-file)",
                self.path,
                n_gt,
                n,
            )
        self.pairs = pair_accumulator(self.gt, self.stamps, self.cfg)

    def make_tables(self, found: Verified) -> None:
        self.candidates = candidate_frame(
            found.table, self.stamps, found.pose, found.inliers, found.residual, found.registration
        )
        if found.registration is not None:  # loop edges' information, by candidate row
            self.loop_information = found.registration.information
        if self.gt is None:  # why there is no evaluation, for the CLI to say (and API users to read)
            n_gt = sum(g is not None for g in self.kfs.gt_poses)
            self.candidates.attrs["no_evaluation"] = no_evaluation_reason(
                self.kfs.gt_name, n_gt, len(self.kfs)
            )
        self.keyframes = keyframe_frame(self.kfs)
        if found.verified_best is not None:
            # Each query's best match after the check, so `evaluate` can redo the verified protocol.
            self.keyframes["verified_match"] = found.verified_best[0].astype(np.int64)
            self.keyframes["verified_confidence"] = found.verified_best[1]

    def evaluate(self, matches: Matches, found: Verified) -> None:
        if self.gt is None:
            return
        self.report = evaluate_matches(
            matches,
            self.gt,
            self.stamps,
            self.travelled,
            self.cfg,
            self.pairs,
            self.candidates,
            found.verified_best,
        )
        self.evaluation = self.report.summary
        self.evaluation["ground_truth"] = self.kfs.gt_source

    def write_files(self) -> None:
        if self.stage_dir is None:
            return
        with self.timer("write"):
            self.files = write_outputs(self.stage_dir, self)
        if self.report is not None:
            with self.timer("evaluate"):
                self.files += self.report.write(self.stage_dir / "evaluation", self.cfg.retrieval.threshold)

    def result(self) -> DetectionResult:
        """The summary (written as run.json with the versions) and the result."""
        from sgpr_logs.evaluation import headline_f1

        n, write = len(self.kfs), self.stage_dir is not None
        summary = {
            "log": printable(self.path),
            "output_dir": str(self.out_dir) if write else None,
            "keyframes": n,
            "candidates": len(self.candidates),
            "accepted": int(self.candidates["accepted"].sum()),
            "seconds": {k: round(v, 3) for k, v in self.timer.seconds.items()},
            "f1_max": None if self.evaluation is None else headline_f1(self.evaluation),
            "log_duration_s": float((self.stamps[-1] - self.stamps[0]) * 1e-9) if n else 0.0,
            "ground_truth": self.kfs.gt_source,
        }
        if self.stage_dir is not None:
            from sgpr_logs.writers.results_dir import write_json

            self.files.append(write_json(self.stage_dir / "run.json", {**summary, "versions": versions()}))
        self.candidates.attrs["summary"] = summary
        out_dir = self.out_dir if write else None
        return DetectionResult(self.candidates, self.keyframes, summary, out_dir, self.files, self.evaluation)


def detect(
    path: str | Path,
    config: DetectConfig | str | Path | dict | None = None,
    output_dir: str | Path | None = None,
    **overrides: Any,
) -> pd.DataFrame:
    """Loop-closure candidates of a log as a DataFrame (columns as loop_candidates.csv).

    `config` is a DetectConfig, a YAML / TOML / JSON path or a nested mapping; keyword overrides
    follow `sgpr_logs.config.files`' rule: a unique leaf name (`threshold=0.8`, `gt_file="gt.txt"`),
    a section mapping (`verification={"seed": 1}`) or a top-level field. Outputs are written to
    `output_dir` (default `<log stem>.sgpr/` beside the log) unless `write=False`. The run's summary
    (keyframes, timings, F1-max) is in `df.attrs["summary"]`.
    """
    return run_detection(path, config, output_dir, **overrides).candidates
