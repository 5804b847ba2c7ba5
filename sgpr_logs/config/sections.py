"""The configuration tree of `detect`: one section per stage, each the config its stage takes.

    read          the reader's options (sgpr_logs.reader.open_log takes this section)
    keyframes     keyframe spacing (sgpr_logs.keyframes.Keyframer takes this section)
    graph         scan -> semantic graph (sgpr_logs.semantic_graph.build_graph takes this section)
    model         weights and how SG-PR's two pair orders make one score
    retrieval     acceptance, shortlists, exclusion windows, duplicate suppression, scoring blocks
    verification  the geometric check of the shortlisted candidates
    outputs       what is written besides the tables
    evaluation    the ground-truth protocol
    workers       processes for graphs and the geometric check

Every field's `description` is its help text; `json_schema_extra={"flag": ...}` names the `detect`
flag that sets it (sgpr_logs/cli/ builds the command's overrides from these). All distances in
metres, times in seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, ClassVar

from pydantic import BeforeValidator, Field, ValidationInfo, field_validator
from pydantic.json_schema import JsonDict

from sgpr_logs.config.base import FloatTuple, IntTuple, PathStr, Section
from sgpr_logs.config.constants import (
    AUTHORS_MIN_POINTS,
    AUTHORS_TOLERANCE_M,
    DEFAULT_LABEL_FIELD,
    GEOMETRY_MODES,
    NODE_CLASS_NAMES,
    NUM_NODE_CLASSES,
    PAIR_ORDERS,
    STAMP_SOURCES,
    GeometryMode,
    PairOrder,
    StampSource,
)
from sgpr_logs.errors import ConfigError


def option(default: Any, description: str, flag: str | None = None, **constraints: Any) -> Any:
    """A field with its help text and, when it has one, the flag that sets it."""
    extra: JsonDict | None = {"flag": flag} if flag else None
    return Field(default, description=description, json_schema_extra=extra, **constraints)


def _section(cls: type[Section], description: str) -> Any:
    return Field(default_factory=cls, description=description)


class ReadOptions(Section):
    """How to read a log: topic roles, label field, pose and ground-truth sources, time stamps."""

    section: ClassVar[str] = "read"

    cloud_topic: str | None = option(
        None, "PointCloud2 topic of the LiDAR (default: the only one).", "--cloud-topic"
    )
    label_topic: str | None = option(
        None,
        "Second PointCloud2 topic with per-point labels (same stamps and point counts).",
        "--label-topic",
    )
    label_field: str = option(DEFAULT_LABEL_FIELD, "Name of the integer label field.", "--label-field")
    pose_topic: str | None = option(
        None,
        "Odometry / PoseStamped / PoseWithCovarianceStamped topic, or /tf (default: found).",
        "--pose-topic",
    )
    gt_topic: str | None = option(
        None, "Ground-truth pose topic (default: a topic named like ground truth).", "--gt-topic"
    )
    pose_file: PathStr | None = option(
        None,
        "TUM or KITTI pose file (of the LiDAR, or of --pose-frame), instead of a pose topic.",
        "--pose-file",
    )
    pose_frame: str | None = option(
        None,
        "TF frame of the --pose-file poses, e.g. base_link (default: the cloud frame, the LiDAR's).",
        "--pose-frame",
    )
    gt_file: PathStr | None = option(
        None, "TUM or KITTI ground-truth pose file (of the LiDAR, or of --gt-frame).", "--gt-file"
    )
    gt_frame: str | None = option(
        None,
        "TF frame of the --gt-file poses, e.g. base_link (default: the cloud frame, the LiDAR's).",
        "--gt-frame",
    )
    stamp_source: StampSource = option(
        "header",
        f"Which time stamps scans and poses: {' or '.join(STAMP_SOURCES)} "
        "(message header stamps, or the log's receive times).",
        "--stamp-source",
    )
    pose_tolerance_s: float = option(
        0.1, "A scan this far outside the pose range takes the end pose (further: skipped).", ge=0
    )
    verify_crc: bool = option(False, "Check MCAP chunk CRCs (finds flipped bits; costs about one more read).")


_POSITIVE_OR_OFF = {"gt": 0, "allow_inf_nan": False}


class KeyframeConfig(Section):
    """Keyframe spacing (each criterion null: off; all off: every scan is a keyframe)."""

    section: ClassVar[str] = "keyframes"

    distance_m: float | None = option(
        1.0, "Metres of travel between keyframes.", "--keyframe-distance", **_POSITIVE_OR_OFF
    )
    angle_deg: float | None = option(
        None,
        "Degrees of turn that also make a keyframe (default off).",
        "--keyframe-angle",
        **_POSITIVE_OR_OFF,
    )
    time_s: float | None = option(
        None, "Seconds that also make a keyframe (default off).", "--keyframe-time", **_POSITIVE_OR_OFF
    )


def _per_class(defaults: tuple[Any, ...]) -> BeforeValidator:
    """A per-class list, or a mapping {class name: value} over the authors' values."""

    def convert(value: Any) -> Any:
        if not isinstance(value, Mapping):
            return value
        out = list(defaults)
        for name, v in value.items():
            if name not in NODE_CLASS_NAMES:
                raise ValueError(
                    f"unknown node class {name!r}; expected one of {', '.join(NODE_CLASS_NAMES)}"
                )
            out[NODE_CLASS_NAMES.index(name)] = v
        return out

    return BeforeValidator(convert)


_CLASSES = ", ".join(NODE_CLASS_NAMES)


class GraphConfig(Section):
    """How a labelled scan becomes nodes; defaults are the SG-PR authors' values.

    `max_points` is PCL's maximum cluster size, which the authors set to 50000 (larger clusters
    are dropped, not split). When a scan gives more than `max_nodes` nodes, the clusters with most
    points are kept (ties: nearer to the sensor, then class), a deterministic replacement for the
    authors' random subsampling.
    """

    section: ClassVar[str] = "graph"

    label_map: str | None = option(
        None,
        "Taxonomy of the labels: semantickitti (default), semantickitti-train, nuscenes-lidarseg, "
        "waymo-segmentation or a YAML file.",
        "--label-map",
    )
    tolerance_m: Annotated[FloatTuple, _per_class(AUTHORS_TOLERANCE_M)] = option(
        AUTHORS_TOLERANCE_M,
        f"Clustering tolerance per node class ({_CLASSES}), or a mapping {{class: value}}.",
    )
    min_points: Annotated[IntTuple, _per_class(AUTHORS_MIN_POINTS)] = option(
        AUTHORS_MIN_POINTS, "Fewest points of a cluster per node class, or a mapping {class: value}."
    )
    max_points: int | None = option(50000, "Largest cluster kept (null: any).", ge=1)
    instance_classes: IntTuple = option(
        (0, 1, 2), "Node classes split by instance id when the labels carry ids."
    )
    min_instance_points: int = option(21, "Fewest points of an instance (the authors keep > 20).", ge=1)
    max_nodes: int = option(100, "Most nodes per graph (the largest clusters are kept).", ge=1)
    ground_radius_m: float = option(
        20.0, "Horizontal radius of the ground-labelled points that fit the ground plane.", gt=0
    )
    ground_min_points: int = option(100, "Fewest ground points for a ground plane.", ge=1)
    ground_inlier_m: float = option(0.2, "Inlier distance of the ground plane fit.", gt=0)
    ground_max_tilt_deg: float = option(30.0, "Largest tilt of the ground plane.", gt=0, lt=90)
    seed: int = option(0, "Seed of the ground plane's RANSAC sampling.")

    @field_validator("tolerance_m", "min_points")
    @classmethod
    def _one_per_class(cls, value: tuple[Any, ...], info: ValidationInfo) -> tuple[Any, ...]:
        if len(value) != NUM_NODE_CLASSES:
            raise ValueError(f"needs {NUM_NODE_CLASSES} values (one per node class), got {len(value)}")
        floor = 1 if info.field_name == "min_points" else 0
        if not all(v > 0 and v >= floor for v in value):
            raise ValueError("values must be positive" if floor == 0 else "values must be at least 1")
        return value

    @field_validator("instance_classes")
    @classmethod
    def _node_classes(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not all(0 <= c < NUM_NODE_CLASSES for c in value):
            raise ValueError(f"node classes lie in 0..{NUM_NODE_CLASSES - 1}")
        return value

    @staticmethod
    def with_class(
        name: str, *, tolerance_m: float | None = None, min_points: int | None = None
    ) -> GraphConfig:
        """The default config with one class's tolerance or minimum size changed."""
        return GraphConfig().replace_class(name, tolerance_m=tolerance_m, min_points=min_points)

    def replace_class(
        self, name: str, *, tolerance_m: float | None = None, min_points: int | None = None
    ) -> GraphConfig:
        if name not in NODE_CLASS_NAMES:
            raise ConfigError(f"unknown node class {name!r}; expected one of {_CLASSES}")
        k = NODE_CLASS_NAMES.index(name)
        tol, mins = list(self.tolerance_m), list(self.min_points)
        if tolerance_m is not None:
            tol[k] = tolerance_m
        if min_points is not None:
            mins[k] = min_points
        return self.replace(tolerance_m=tuple(tol), min_points=tuple(mins))


class ModelConfig(Section):
    """The network: its weights and how the two pair orders of its head make one score."""

    section: ClassVar[str] = "model"

    weights: PathStr | None = Field(
        None,
        description="Model weights: ours or the authors' .pth (default: shipped).",
        json_schema_extra={"flag": "--weights", "absolute": True},
    )
    score_order: PairOrder | None = option(
        None, f"{', '.join(PAIR_ORDERS)} (default: the model's).", "--score-order"
    )


class RetrievalConfig(Section):
    """Which earlier keyframes a query is compared with and which matches become candidates."""

    section: ClassVar[str] = "retrieval"

    threshold: float = option(0.5, "Score a candidate needs.", "--threshold", ge=0, le=1)
    top_k: int = option(3, "Matches kept per query.", "--top-k", ge=1)
    # 20 rather than 10: held-out log 3000 verified F1-max 0.942 against 0.896, with
    # `--label-noise 0.15` 0.860 against 0.775 (SG-PR puts the right place lower than 10th often).
    verify_top_k: int = option(
        20,
        "SG-PR matches per query checked geometrically and re-ranked (0: only top-k).",
        "--verify-top-k",
        ge=0,
    )
    all_queries: bool = option(
        False, "Also write each query's best match below the threshold.", "--all-queries"
    )
    # A match must be this much earlier in time AND in travelled distance, so that neither the
    # previous keyframes nor standing still count as a loop.
    time_window_s: float = option(30.0, "Seconds a match must lie in the past.", "--time-window", ge=0)
    distance_window_m: float = option(
        30.0, "Metres of travel a match must lie behind.", "--distance-window", ge=0
    )
    nms_radius_m: float = option(
        5.0,
        "Metres of travel within which weaker duplicate loops are suppressed (0: off).",
        "--nms-radius",
        ge=0,
    )
    block_size: int = option(512, "Queries scored per block.", ge=1)


class VerificationConfig(Section):
    """The geometric check: a relative pose from the two graphs' nodes, RANSAC over node pairs."""

    section: ClassVar[str] = "verification"

    enabled: bool = option(True, "Verify candidates by node layout.", "--geometry-check")
    mode: GeometryMode = option("2d", f"Relative pose model: {' or '.join(GEOMETRY_MODES)}.")
    min_inliers: int = option(8, "Fewest inlier node pairs of a verified match.", ge=2)
    min_inlier_ratio: float = option(
        0.3, "Fewest inliers as a share of the smaller graph's nodes.", ge=0, le=1
    )
    # The 3 m revisit radius less 0.25 m for the error of the estimate (at most 0.11 m on the
    # validation log, seed 2500).
    max_offset_m: float | None = option(2.75, "Largest planar offset of a verified match (null: any).", gt=0)
    inlier_m: float = option(1.0, "Distance within which a node pair is an inlier.", gt=0)
    # 100 loses almost nothing against 300 (held-out log 3000, verified F1-max 0.942 against
    # 0.946) at a third of the cost, which matters with 20 per query.
    iterations: int = option(100, "RANSAC hypotheses per pair.", ge=1)
    seed: int = option(0, "Seed of the RANSAC sampling.")
    # Registration of the hypotheses that pass the node check (sgpr_logs.registration; the why of
    # each default is in registration/options.py, measured on real KITTI scans). Off by default:
    # see docs/internals.md "Registration-verified loops" for the held-out figures.
    registration: bool = option(
        False, "Refine and accept loops by GICP registration of the two scans.", "--registration"
    )
    registration_voxel_m: float = option(0.4, "Voxel of the verification clouds.", gt=0)
    registration_max_points: int = option(5000, "Most points of a verification cloud.", ge=1)
    registration_max_correspondence_m: float = option(1.0, "Farthest point pair GICP matches.", gt=0)
    registration_overlap_radius_m: float = option(
        0.5, "Distance within which a point overlaps the other scan.", gt=0
    )
    registration_iterations: int = option(20, "Most GICP iterations per hypothesis.", ge=1)
    # benchmarks/calibrate_confidence.py: the median Mahalanobis distance^2 of the validation loops'
    # pose errors under the raw Hessian is 8.38 (241 loops), chi2(6)'s median 5.35: 5.35 / 8.38.
    registration_information_scale: float = option(
        0.64, "Factor on the registration's Hessian for a loop edge's information.", gt=0
    )
    registration_memory_mb: float = option(
        256.0, "Verification clouds kept in memory (MiB); the rest is spilled to a temporary folder.", ge=0
    )
    min_overlap: float = option(
        0.3, "Fewest overlap (share of points within the radius) of an accepted loop.", ge=0, le=1
    )
    # benchmarks/calibrate_confidence.py: the lowest threshold with a precision of 0.995 on the
    # validation seeds 5100-5105 is 0.708 (529 of 531 registered hypotheses kept, 2 wrong).
    min_confidence: float = option(
        0.71, "Fewest calibrated confidence of an accepted loop.", "--min-confidence", ge=0, le=1
    )


class OutputsConfig(Section):
    """What a run writes besides the tables, the pose graph and the embeddings."""

    section: ClassVar[str] = "outputs"

    with_input: bool = option(
        False, "Also write a copy of the input MCAP with the result channels.", "--with-input"
    )
    write_mcap: bool = option(True, "Write loops.mcap (the result channels for Foxglove).")


class EvaluationConfig(Section):
    """The ground-truth protocol."""

    section: ClassVar[str] = "evaluation"

    revisit_radius_m: float = option(3.0, "Distance within which a match is a true revisit.", gt=0)
    negative_radius_m: float = option(20.0, "Distance beyond which a pair is a true negative.", gt=0)
    pair_time_gap_s: float = option(30.0, "Seconds between the two keyframes of an evaluated pair.", ge=0)

    @field_validator("negative_radius_m")
    @classmethod
    def _beyond_revisit(cls, value: float, info: ValidationInfo) -> float:
        revisit = info.data.get("revisit_radius_m")
        if revisit is not None and value <= revisit:
            raise ValueError(f"must be larger than revisit_radius_m ({revisit:g}), got {value:g}")
        return value


class DetectConfig(Section):
    """Everything that decides what `detect` reports: the root of the tree, written with the
    results as config.yaml."""

    # Old flat keys whose leaf name changed (the others are found by their leaf name).
    renamed: ClassVar[dict[str, str]] = {
        "keyframe_distance_m": "keyframes.distance_m",
        "keyframe_angle_deg": "keyframes.angle_deg",
        "keyframe_time_s": "keyframes.time_s",
        "geometry_check": "verification.enabled",
        "geometry_mode": "verification.mode",
        "geometry_min_inliers": "verification.min_inliers",
        "geometry_min_inlier_ratio": "verification.min_inlier_ratio",
        "geometry_max_offset_m": "verification.max_offset_m",
        "geometry_inlier_m": "verification.inlier_m",
        "geometry_iterations": "verification.iterations",
        "seed": "verification.seed",
    }

    read: ReadOptions = _section(ReadOptions, ReadOptions.__doc__ or "")
    keyframes: KeyframeConfig = _section(KeyframeConfig, KeyframeConfig.__doc__ or "")
    graph: GraphConfig = _section(GraphConfig, "How a labelled scan becomes nodes.")
    model: ModelConfig = _section(ModelConfig, ModelConfig.__doc__ or "")
    retrieval: RetrievalConfig = _section(RetrievalConfig, RetrievalConfig.__doc__ or "")
    verification: VerificationConfig = _section(VerificationConfig, VerificationConfig.__doc__ or "")
    outputs: OutputsConfig = _section(OutputsConfig, OutputsConfig.__doc__ or "")
    evaluation: EvaluationConfig = _section(EvaluationConfig, EvaluationConfig.__doc__ or "")
    workers: int = option(2, "Processes for graphs and the geometric check (1: one).", "--workers", ge=1)
