"""`detect()`: read -> posed scans -> keyframes -> graphs -> embeddings -> scores -> candidates ->
geometric check -> outputs -> evaluation (`run.run_stages` lists them in order).

Streaming with bounded memory: a cloud lives only until its keyframe's graph is built; per keyframe
only its graph (at most 100 nodes), its 32-d embedding, pose and stamp are kept, and pairs are
scored in blocks of query rows, so memory grows with the number of keyframes times the block size,
never with the points.

Modules: `stages` (the other modules' entry points and the protocols of what they exchange,
progress, timer), `keyframes` (`Keyframes`), `collect` (streaming keyframe collection), `workers`
(all parallelism), `retrieval`, `verification`, `outputs`, `evaluate`, `run`.
"""

from sgpr_logs.config import resolve_config
from sgpr_logs.pipeline.collect import KeyframeCollector, collect_keyframes
from sgpr_logs.pipeline.evaluate import evaluate_results
from sgpr_logs.pipeline.keyframes import Keyframes
from sgpr_logs.pipeline.outputs import default_output_dir, input_mcap_path, versions
from sgpr_logs.pipeline.retrieval import score_blocks, search
from sgpr_logs.pipeline.run import DetectionResult, Run, detect, run_detection, run_stages
from sgpr_logs.pipeline.stages import (
    STAGES,
    GraphBuilder,
    NoProgress,
    PlaceModel,
    Progress,
    ScanFilter,
    ScanLog,
    Stages,
)
from sgpr_logs.pipeline.verification import geometry_options

__all__ = [
    "STAGES",
    "DetectionResult",
    "GraphBuilder",
    "KeyframeCollector",
    "Keyframes",
    "NoProgress",
    "PlaceModel",
    "Progress",
    "Run",
    "ScanFilter",
    "ScanLog",
    "Stages",
    "collect_keyframes",
    "default_output_dir",
    "detect",
    "evaluate_results",
    "geometry_options",
    "input_mcap_path",
    "resolve_config",
    "run_detection",
    "run_stages",
    "score_blocks",
    "search",
    "versions",
]
