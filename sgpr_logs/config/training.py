"""The training run's configuration, in the tree's validation style; stored inside every checkpoint."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import ValidationInfo, field_validator

from sgpr_logs.config.base import PathStr, Section
from sgpr_logs.config.constants import COORDINATE_MODES, PAIR_ORDERS, CoordinateMode, PairOrder
from sgpr_logs.config.sections import option


class TrainConfig(Section):
    """Everything that decides a training run (the flags are `sgpr-logs train`'s)."""

    in_config_file: ClassVar[bool] = False

    epochs: int = option(40, "Planned epochs (the learning rate decays over them).", "--epochs", ge=1)
    anchors_per_batch: int = option(32, "Anchor keyframes per batch (3x graphs).", "--anchors", ge=2)
    anchors_per_epoch: int = option(
        0, "Anchors drawn per epoch (0: all keyframes).", "--anchors-per-epoch", ge=0
    )
    learning_rate: float = option(1e-3, "Adam learning rate (cosine decay).", "--learning-rate", gt=0)
    weight_decay: float = option(5e-4, "Adam weight decay.", ge=0)
    positive_m: float = option(3.0, "Distance within which two keyframes are the same place.", gt=0)
    negative_m: float = option(20.0, "Distance beyond which two keyframes are different places.", gt=0)
    time_gap_s: float = option(30.0, "Seconds between an anchor and a revisit.", ge=0)
    coordinates: CoordinateMode = option(
        "gravity", f"Node coordinates: {' or '.join(COORDINATE_MODES)}.", "--coordinates"
    )
    pair_order: PairOrder = option(
        "mean", f"How the two score orders combine: {', '.join(PAIR_ORDERS)}.", "--pair-order"
    )
    seed: int = option(0, "Seed of sampling, augmentation and init.", "--seed")
    hard_negatives: int = option(10, "Candidates kept per anchor at each mining pass.", ge=1)
    revisit_positive: float = option(
        0.7, "Share of positives from another visit when there is one.", ge=0, le=1
    )
    same_scan_positive: float = option(
        0.15, "Share of positives that are the same scan augmented.", ge=0, le=1
    )
    negative_weight: float = option(2.0, "Weight of negative pairs in the BCE loss.", ge=0)
    # > 0: each anchor also gets a keyframe 1.5 x positive_m .. near_negative_m away (another
    # visit when there is one), and the ranking term puts every pair beyond 1.5 x positive_m
    # below the row's positives: the top-1 match must be the nearest place, not the next one.
    near_negative_m: float = option(
        0.0, "Also rank places 1.5 x 3 m .. this far below positives (0: off).", "--near-negative", ge=0
    )
    ranking_weight: float = option(1.0, "Weight of the per-row ranking term.", ge=0)
    mirror: bool = option(True, "Augment by mirroring x.")
    rotate: bool = option(True, "Augment by rotating about z.")
    jitter_m: float = option(0.05, "Node position jitter.", ge=0)
    scale_min: float = option(0.8, "Smallest augmentation scale.", gt=0)
    scale_max: float = option(1.25, "Largest augmentation scale.", gt=0)
    shift_m: float = option(0.3, "Largest augmentation shift.", ge=0)
    node_drop_max: float = option(0.2, "Largest share of nodes dropped.", ge=0, le=1)
    occlusion_probability: float = option(0.3, "Probability of a sector occlusion.", ge=0, le=1)
    occlusion_deg_min: float = option(30.0, "Smallest occluded sector.", ge=0)
    occlusion_deg_max: float = option(90.0, "Largest occluded sector.", ge=0)
    time_budget_s: float = option(
        0.0, "Stop before an epoch would end past it (0: no limit; --time-budget is in minutes).", ge=0
    )
    init_weights: PathStr | None = option(
        None, "Start from these weights instead of a random init.", "--init-weights"
    )

    @field_validator("scale_max")
    @classmethod
    def _ordered(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get("scale_min")
        if low is not None and value < low:
            raise ValueError(f"must be at least scale_min ({low:g}), got {value:g}")
        return value

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config a checkpoint stored: keys this version does not know are ignored (the
        checkpoints are files we wrote, possibly with an older or newer set of fields)."""
        return cls.build({k: v for k, v in d.items() if k in cls.model_fields})
