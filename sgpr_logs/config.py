"""Options of `detect`: one validated dataclass, loadable from YAML or TOML, written with the results.

A config file holds the `DetectConfig` fields at its top level and, optionally, a `read` table with
the reader's options (`cloud_topic`, `gt_file`, ...). Unknown keys are rejected so that a typo never
silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from sgpr_logs.errors import ConfigError

SCORE_ORDERS = ("forward", "reverse", "mean", "min", "max")
GEOMETRY_MODES = ("2d", "3d")


@dataclass(frozen=True)
class DetectConfig:
    """Everything that decides which candidates `detect` reports (all distances in metres)."""

    # Acceptance of a candidate.
    threshold: float = 0.5
    top_k: int = 3  # best matches per query sent to the geometric check
    all_queries: bool = False
    # Exclusion window: a match must be at least this much earlier in time AND in travelled
    # distance, so that neither the previous keyframes nor standing still count as a loop.
    time_window_s: float = 30.0
    distance_window_m: float = 30.0
    # Near-duplicate suppression along the match trajectory (0 disables it): of two candidates
    # whose queries and whose matches both lie within this travelled distance, the weaker one goes.
    nms_radius_m: float = 5.0
    # Keyframe spacing (passed to the keyframer); None keeps the keyframer's default.
    keyframe_distance_m: float | None = 1.0
    keyframe_angle_deg: float | None = None
    keyframe_time_s: float | None = None
    # Taxonomy of the labels: None (SemanticKITTI), a built-in name or a YAML label map path.
    label_map: str | None = None
    # Model: weights path (None: the shipped default) and how the two pair orders are combined.
    weights: str | None = None
    score_order: str | None = None  # None: the model's own pair order (see the model section)
    block_size: int = 512
    workers: int = 2  # processes building graphs while the log is read, then checking (1: one process)
    # Geometric verification of candidates (relative pose from the two graphs).
    geometry_check: bool = True
    geometry_mode: str = "2d"
    geometry_min_inliers: int = 8
    geometry_min_inlier_ratio: float = 0.3  # of the smaller graph's nodes
    # Planar offset of the match: the 3 m revisit radius less 0.25 m for the error of the estimate
    # (at most 0.11 m on the validation log, seed 2500); None: any offset.
    geometry_max_offset_m: float | None = 2.75
    geometry_inlier_m: float = 1.0
    # RANSAC hypotheses per pair; 100 loses almost nothing against 300 (held-out log 3000,
    # verified F1-max 0.942 against 0.946) at a third of the cost, which matters with 20 per query.
    geometry_iterations: int = 100
    # Retrieval then verification: SG-PR's best `verify_top_k` matches per query are checked and
    # re-ranked by the check (0: check only the `top_k` above the threshold, no re-ranking).
    # 20 rather than 10: held-out log 3000 verified F1-max 0.942 against 0.896, with
    # `--label-noise 0.15` 0.860 against 0.775 (SG-PR puts the right place lower than 10th often).
    verify_top_k: int = 20
    seed: int = 0
    # Outputs.
    with_input: bool = False
    write_mcap: bool = True
    # Evaluation (ground truth): revisit / positive radius, negative radius, pair time gap.
    revisit_radius_m: float = 3.0
    negative_radius_m: float = 20.0
    pair_time_gap_s: float = 30.0
    # The reader's options (topics, label field, pose / gt files, stamp source), kept as a dict
    # so this module does not depend on the reader.
    read: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)

    def replace(self, **changes: Any) -> DetectConfig:
        """A copy with some fields changed (validated)."""
        unknown = sorted(set(changes) - field_names())
        if unknown:
            names = ", ".join(sorted(field_names()))
            raise ConfigError(f"unknown option {unknown[0]!r}", option=f"one of: {names}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for YAML / JSON (the effective configuration written with the results)."""
        out = dataclasses.asdict(self)
        out["read"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(self.read.items())}
        return out


def field_names() -> set[str]:
    return {f.name for f in fields(DetectConfig)}


# The `detect` flag of each field that has one (tests/test_cli_words.py checks them against the
# command); the other fields are set in a --config file.
CLI_FLAGS: dict[str, str] = {
    "threshold": "--threshold",
    "top_k": "--top-k",
    "all_queries": "--all-queries",
    "time_window_s": "--time-window",
    "distance_window_m": "--distance-window",
    "nms_radius_m": "--nms-radius",
    "keyframe_distance_m": "--keyframe-distance",
    "keyframe_angle_deg": "--keyframe-angle",
    "keyframe_time_s": "--keyframe-time",
    "label_map": "--label-map",
    "weights": "--weights",
    "score_order": "--score-order",
    "geometry_check": "--geometry-check",
    "verify_top_k": "--verify-top-k",
    "workers": "--workers",
    "with_input": "--with-input",
}


def help_default(name: str) -> str:
    """A field's default as the commands' help shows it ("default 0.5", "default off"), so that
    help texts follow DetectConfig instead of repeating its numbers."""
    value = next(f.default for f in fields(DetectConfig) if f.name == name)
    if value is None:
        return "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


def option_hint(name: str, path: str | Path | None = None) -> str:
    """What sets field `name`: its flag, or its key in a config file (named when it came from one)."""
    flag = CLI_FLAGS.get(name)
    if path is not None:
        return f"{name} in the config file" + (f" or {flag}" if flag else "")
    return flag or f"{name} in a --config file"


def _check(ok: bool, name: str, message: str, path: str | Path | None) -> None:
    if not ok:
        raise ConfigError(f"{name}: {message}", path=path, option=option_hint(name, path))


def validate(cfg: DetectConfig, path: str | Path | None = None) -> None:
    """Raise ConfigError for values that cannot work (types and ranges)."""
    types: dict[str, tuple[type, ...]] = {
        "threshold": (int, float),
        "top_k": (int,),
        "all_queries": (bool,),
        "time_window_s": (int, float),
        "distance_window_m": (int, float),
        "nms_radius_m": (int, float),
        "block_size": (int,),
        "workers": (int,),
        "geometry_check": (bool,),
        "geometry_mode": (str,),
        "geometry_min_inliers": (int,),
        "geometry_min_inlier_ratio": (int, float),
        "geometry_inlier_m": (int, float),
        "geometry_iterations": (int,),
        "verify_top_k": (int,),
        "seed": (int,),
        "with_input": (bool,),
        "write_mcap": (bool,),
        "revisit_radius_m": (int, float),
        "negative_radius_m": (int, float),
        "pair_time_gap_s": (int, float),
        "read": (dict,),
    }
    optional = {
        "keyframe_distance_m",
        "keyframe_angle_deg",
        "keyframe_time_s",
        "weights",
        "label_map",
        "geometry_max_offset_m",
    }
    for name, allowed in types.items():
        value = getattr(cfg, name)
        bad_bool = isinstance(value, bool) and bool not in allowed
        _check(
            isinstance(value, allowed) and not bad_bool,
            name,
            f"expected {' or '.join(t.__name__ for t in allowed)}, got {value!r}",
            path,
        )
    for name in optional:
        value = getattr(cfg, name)
        if value is None:
            continue
        if name in ("weights", "label_map"):
            _check(isinstance(value, (str, Path)), name, f"expected a path, got {value!r}", path)
        else:
            _check(
                isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0,
                name,
                f"expected a positive number or null, got {value!r}",
                path,
            )
    _check(0.0 <= cfg.threshold <= 1.0, "threshold", f"must lie in [0, 1], got {cfg.threshold}", path)
    _check(cfg.top_k >= 1, "top_k", f"must be at least 1, got {cfg.top_k}", path)
    _check(cfg.verify_top_k >= 0, "verify_top_k", f"must be at least 0, got {cfg.verify_top_k}", path)
    for name in ("time_window_s", "distance_window_m", "nms_radius_m", "pair_time_gap_s"):
        _check(getattr(cfg, name) >= 0, name, f"must not be negative, got {getattr(cfg, name)}", path)
    for name in ("geometry_inlier_m", "revisit_radius_m", "negative_radius_m"):
        _check(getattr(cfg, name) > 0, name, f"must be positive, got {getattr(cfg, name)}", path)
    _check(
        cfg.score_order is None or cfg.score_order in SCORE_ORDERS,
        "score_order",
        f"must be one of {', '.join(SCORE_ORDERS)}, got {cfg.score_order!r}",
        path,
    )
    _check(
        cfg.geometry_mode in GEOMETRY_MODES,
        "geometry_mode",
        f"must be one of {', '.join(GEOMETRY_MODES)}, got {cfg.geometry_mode!r}",
        path,
    )
    _check(cfg.block_size >= 1, "block_size", f"must be at least 1, got {cfg.block_size}", path)
    _check(cfg.workers >= 1, "workers", f"must be at least 1, got {cfg.workers}", path)
    _check(cfg.geometry_min_inliers >= 2, "geometry_min_inliers", "must be at least 2", path)
    _check(
        0.0 <= cfg.geometry_min_inlier_ratio <= 1.0, "geometry_min_inlier_ratio", "must lie in [0, 1]", path
    )
    _check(cfg.geometry_iterations >= 1, "geometry_iterations", "must be at least 1", path)
    _check(
        cfg.revisit_radius_m < cfg.negative_radius_m,
        "negative_radius_m",
        "must be larger than revisit_radius_m",
        path,
    )


def load_config(path: str | Path, base: DetectConfig | None = None) -> DetectConfig:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file over `base` (default: the defaults)."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file: {exc.strerror}", path=path, option="--config") from exc
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            if sys.version_info >= (3, 11):
                import tomllib
            else:  # Python 3.10
                import tomli as tomllib
            data = tomllib.loads(text.decode("utf-8"))
        elif suffix in (".yaml", ".yml", ".json"):
            import yaml

            data = yaml.safe_load(text.decode("utf-8"))
        else:
            raise ConfigError("config file must end in .yaml, .yml or .toml", path=path, option="--config")
    except ConfigError:
        raise
    except Exception as exc:  # any parser error is the user's file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"cannot parse config file: {first}", path=path, option="--config") from exc
    return config_from_mapping(data or {}, base=base, path=path)


def config_from_mapping(
    data: Any, base: DetectConfig | None = None, path: str | Path | None = None
) -> DetectConfig:
    """Build a config from plain data, rejecting unknown keys by name."""
    if not isinstance(data, dict):
        raise ConfigError("config must be a mapping of option names to values", path=path, option="--config")
    names = field_names()
    for key in data:
        if key not in names:
            raise ConfigError(f"unknown key {key!r}", path=path, option=f"one of: {', '.join(sorted(names))}")
    read = data.get("read", {})
    if read is None:
        read = {}
    if not isinstance(read, dict):
        raise ConfigError("'read' must be a table of reader options", path=path, option="--config")
    allowed_read = reader_option_names()
    if allowed_read is not None:
        for key in read:
            if key not in allowed_read:
                raise ConfigError(
                    f"unknown key 'read.{key}'",
                    path=path,
                    option=f"one of: {', '.join(sorted(allowed_read))}",
                )
    base = base or DetectConfig()
    merged = {**dataclasses.asdict(base), **data}
    merged["read"] = {**base.read, **read}
    try:
        cfg = DetectConfig(**merged)
    except ConfigError as exc:  # a value of the file: name its key there (validate names the field first)
        name = exc.message.split(":", 1)[0]
        option = option_hint(name, path) if name in names and path is not None else exc.option
        raise ConfigError(exc.message, path=path, option=option) from exc
    return cfg


def reader_option_names() -> set[str] | None:
    """Field names of the reader's ReadOptions, or None while the reader is not importable."""
    try:
        from sgpr_logs.reader import ReadOptions
    except ImportError:
        return None
    if dataclasses.is_dataclass(ReadOptions):
        return {f.name for f in fields(ReadOptions)}
    return None


def dump_config(cfg: DetectConfig) -> str:
    """The effective configuration as YAML, stable key order, loadable with `--config`."""
    import yaml

    return yaml.safe_dump(cfg.to_dict(), sort_keys=True, default_flow_style=False)


def resolve_config(
    config: DetectConfig | str | Path | dict | None, overrides: dict[str, Any]
) -> DetectConfig:
    """A DetectConfig from a config object / file / mapping plus keyword overrides.

    Overrides named like a DetectConfig field set it; any other name is taken as a reader option
    (`cloud_topic`, `gt_file`, ...) and goes into `read`.
    """
    if config is None:
        cfg = DetectConfig()
    elif isinstance(config, DetectConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = config_from_mapping(config)
    else:
        cfg = load_config(config)
    names = field_names()
    direct = {k: v for k, v in overrides.items() if k in names and k != "read"}
    read = {k: v for k, v in overrides.items() if k not in names}
    allowed = reader_option_names()
    if allowed is not None:
        for key in read:
            if key not in allowed:
                raise ConfigError(
                    f"unknown option {key!r}",
                    option=f"a DetectConfig field or one of: {', '.join(sorted(allowed))}",
                )
    if "read" in overrides:
        read = {**overrides["read"], **read}
    cfg = cfg.replace(**direct) if direct else cfg
    if read:
        cfg = cfg.replace(read={**cfg.read, **{k: v for k, v in read.items() if v is not None}})
    return cfg
