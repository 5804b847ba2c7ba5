"""The config tree: YAML / TOML / JSON files, strict validation, unknown and old keys, overrides,
the effective config round trip."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from sgpr_logs.config import (
    DetectConfig,
    GraphConfig,
    KeyframeConfig,
    ReadOptions,
    dump_config,
    load_config,
    load_run_config,
    resolve_config,
)
from sgpr_logs.config.constants import AUTHORS_TOLERANCE_M, PAIR_ORDERS
from sgpr_logs.config.training import TrainConfig
from sgpr_logs.errors import ConfigError


def _error(fn, *args, **kwargs) -> str:
    with pytest.raises(ConfigError) as err:
        fn(*args, **kwargs)
    return err.value.one_line()


def test_yaml_toml_and_json_give_the_same_config(tmp_path) -> None:
    y = tmp_path / "c.yaml"
    y.write_text(
        "retrieval:\n  threshold: 0.7\n  top_k: 3\nverification:\n  enabled: false\n"
        "read:\n  cloud_topic: /points\n"
    )
    t = tmp_path / "c.toml"
    t.write_text(
        "[retrieval]\nthreshold = 0.7\ntop_k = 3\n[verification]\nenabled = false\n"
        '[read]\ncloud_topic = "/points"\n'
    )
    j = tmp_path / "c.json"
    j.write_text(
        '{"retrieval": {"threshold": 0.7, "top_k": 3}, "verification": {"enabled": false},'
        ' "read": {"cloud_topic": "/points"}}'
    )
    a, b, c = load_config(y), load_config(t), load_config(j)
    assert a == b == c
    assert a.retrieval.threshold == 0.7 and a.retrieval.top_k == 3 and not a.verification.enabled
    assert a.read == ReadOptions(cloud_topic="/points")
    assert a.retrieval.time_window_s == 30.0  # untouched defaults stay


def test_unknown_key_is_rejected_by_dotted_name_and_file(tmp_path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("retrieval:\n  threshhold: 0.7\n")
    msg = _error(load_config, p)
    assert "unknown key 'retrieval.threshhold'" in msg and "c.yaml" in msg and "threshold" in msg
    p.write_text("read:\n  cloud_topik: /x\n")
    assert "read.cloud_topik" in _error(load_config, p)
    p.write_text("bogus: 1\n")
    assert "unknown key 'bogus'" in _error(load_config, p)


@pytest.mark.parametrize(
    ("text", "new"),
    [
        ("threshold: 0.7\n", "retrieval.threshold"),
        ("geometry_min_inliers: 4\n", "verification.min_inliers"),
        ("keyframe_distance_m: 2\n", "keyframes.distance_m"),
        ("seed: 3\n", "verification.seed"),
        ("label_map: nuscenes-lidarseg\n", "graph.label_map"),
    ],
)
def test_old_flat_keys_name_their_new_place(tmp_path, text: str, new: str) -> None:
    p = tmp_path / "old.yaml"
    p.write_text(text)
    old = text.split(":")[0]
    msg = _error(load_config, p)
    assert f"unknown key '{old}': it is now '{new}'" in msg and "old.yaml" in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("retrieval:\n  threshold: 1.5\n", "retrieval.threshold: must be at most 1, got 1.5"),
        ("retrieval:\n  top_k: 0\n", "retrieval.top_k: must be at least 1, got 0"),
        ("retrieval:\n  top_k: 2.5\n", "retrieval.top_k: expected an integer"),
        ("retrieval:\n  top_k: '3'\n", "retrieval.top_k: expected an integer, got '3'"),
        ("retrieval:\n  top_k: true\n", "retrieval.top_k: expected an integer, got True"),
        ("verification:\n  enabled: 'yes'\n", "verification.enabled: expected true or false"),
        ("verification:\n  enabled: 1\n", "verification.enabled: expected true or false"),
        ("verification:\n  min_inliers: 1\n", "verification.min_inliers: must be at least 2, got 1"),
        ("model:\n  score_order: sideways\n", "model.score_order: must be one of"),
        ("retrieval:\n  time_window_s: -1\n", "retrieval.time_window_s: must be at least 0"),
        ("keyframes:\n  distance_m: 0\n", "keyframes.distance_m: must be positive, got 0"),
        ("evaluation:\n  negative_radius_m: 2\n", "evaluation.negative_radius_m: must be larger"),
        ("graph:\n  tolerance_m: [1, 2]\n", "graph.tolerance_m: needs 12 values"),
        ("graph:\n  tolerance_m: {cat: 1}\n", "unknown node class 'cat'"),
        ("read:\n  stamp_source: radio\n", "read.stamp_source: must be one of"),
        ("retrieval: 3\n", "retrieval: expected a mapping"),
        ("- a list\n", "mapping"),
    ],
)
def test_invalid_values_name_the_key(tmp_path, text: str, key: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    msg = _error(load_config, p)
    assert key in msg and "bad.yaml" in msg, msg
    assert "\n" not in msg


def test_errors_name_the_option_that_fixes_them(tmp_path) -> None:
    assert _error(resolve_config, None, {"top_k": 0}).endswith("(use --top-k)")
    assert _error(resolve_config, None, {"min_inliers": 1}).endswith(
        "(use verification.min_inliers in a --config file)"
    )
    p = tmp_path / "c.yaml"
    p.write_text("retrieval:\n  top_k: 0\n")
    assert _error(load_config, p).endswith("(use retrieval.top_k in the config file or --top-k)")


def test_scalars_are_strict_but_ints_are_floats_and_lists_are_tuples() -> None:
    cfg = resolve_config(None, {"threshold": 1, "tolerance_m": [1] * 12, "instance_classes": [0, 1]})
    assert cfg.retrieval.threshold == 1.0 and isinstance(cfg.retrieval.threshold, float)
    assert cfg.graph.tolerance_m == (1.0,) * 12 and cfg.graph.instance_classes == (0, 1)
    assert resolve_config(None, {"pose_file": Path("p.txt")}).read.pose_file == "p.txt"


def test_per_class_values_as_a_mapping_over_the_defaults() -> None:
    cfg = resolve_config(None, {"graph": {"tolerance_m": {"car": 0.7}, "min_points": {"pole": 10}}})
    assert cfg.graph.tolerance_m == (0.7, *AUTHORS_TOLERANCE_M[1:])
    assert cfg.graph == GraphConfig.with_class("car", tolerance_m=0.7).replace_class("pole", min_points=10)


def test_override_rule_leaf_section_path_and_ambiguity() -> None:
    cfg = resolve_config(
        None,
        {
            "threshold": 0.6,
            "cloud_topic": "/p",
            "verification": {"seed": 4},
            "graph.max_nodes": 80,
            "workers": 1,
        },
    )
    assert cfg.retrieval.threshold == 0.6 and cfg.read.cloud_topic == "/p" and cfg.verification.seed == 4
    assert cfg.graph.max_nodes == 80 and cfg.workers == 1 and cfg.graph.seed == 0
    msg = _error(resolve_config, None, {"seed": 1})
    assert "ambiguous option 'seed'" in msg and "verification=" in msg and "graph=" in msg
    assert "it is now 'keyframes.distance_m'" in _error(resolve_config, None, {"keyframe_distance_m": 2.0})
    assert "unknown option 'bogus'" in _error(resolve_config, None, {"bogus": 1})
    # A section mapping merges over the config's section, it does not reset the rest of it.
    base = resolve_config(None, {"verification": {"iterations": 50}})
    assert resolve_config(base, {"verification": {"seed": 2}}).verification.iterations == 50


def test_unparsable_and_wrong_suffix(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("threshold = = 1\n")
    assert "cannot parse" in _error(load_config, p)
    q = tmp_path / "c.ini"
    q.write_text("x")
    assert ".yaml" in _error(load_config, q)
    assert "cannot read" in _error(load_config, tmp_path / "missing.yaml")


def test_effective_config_round_trips(tmp_path) -> None:
    cfg = resolve_config(
        None,
        {
            "threshold": 0.61,
            "top_k": 2,
            "weights": "w.pt",
            "gt_file": "gt.txt",
            "graph": {"tolerance_m": {"car": 0.7}},
            "angle_deg": 10.0,
        },
    )
    p = tmp_path / "config.yaml"
    p.write_text(dump_config(cfg))
    assert load_config(p) == cfg
    assert dump_config(load_config(p)) == dump_config(cfg)
    assert list(cfg.to_dict()) == [*DetectConfig.model_fields]  # the tree's order, not sorted


def test_replace_and_direct_construction_validate() -> None:
    assert "retrieval.threshold" in _error(DetectConfig().replace, retrieval={"threshold": -0.1})
    assert "bogus" in _error(DetectConfig().replace, bogus=1)
    assert _error(KeyframeConfig, distance_m=-1.0).startswith("keyframes.distance_m: must be positive")
    assert "graph.max_nodes" in _error(GraphConfig, max_nodes=0)
    with pytest.raises(ValidationError, match="frozen"):
        DetectConfig().workers = 3  # type: ignore[misc]


def test_training_config_same_style_and_old_checkpoints() -> None:
    assert _error(TrainConfig, coordinates="polar").startswith("coordinates: must be one of")
    assert _error(TrainConfig, epochs=0).endswith("(use --epochs)")
    assert _error(TrainConfig, scale_min=2.0, scale_max=1.0).startswith("scale_max: must be at least")
    stored = {**TrainConfig(seed=3).to_dict(), "retired_option": 1}  # a key an older version wrote
    assert TrainConfig.from_dict(stored) == TrainConfig(seed=3)
    assert set(
        TrainConfig.model_fields["pair_order"].description.split(": ")[1].rstrip(".").split(", ")
    ) == set(PAIR_ORDERS)


def test_a_run_folder_written_flat_by_an_older_version_still_loads(tmp_path) -> None:
    """`evaluate` reads a results folder's own config.yaml: one written before the tree moves its
    flat keys to their place (a user's --config file with them is refused, see above)."""
    p = tmp_path / "config.yaml"
    p.write_text(
        "all_queries: true\ngeometry_min_inliers: 6\nkeyframe_distance_m: 2.0\nread:\n  gt_file: gt.txt\n"
        "seed: 4\nthreshold: 0.7\nworkers: 1\n"
    )
    cfg = load_run_config(p)
    assert cfg == resolve_config(
        None,
        {"all_queries": True, "min_inliers": 6, "distance_m": 2.0, "gt_file": "gt.txt"}
        | {"verification": {"seed": 4, "min_inliers": 6}, "threshold": 0.7, "workers": 1},
    )
    p.write_text(dump_config(cfg))
    assert load_run_config(p) == cfg
    p.write_text("thresold: 0.7\n")
    assert "unknown key 'thresold'" in _error(load_run_config, p)
