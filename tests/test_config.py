"""DetectConfig files: YAML and TOML, validation, unknown keys, the effective config round trip."""

from __future__ import annotations

import pytest

from sgpr_logs.config import DetectConfig, dump_config, load_config
from sgpr_logs.errors import ConfigError


def test_yaml_and_toml_give_the_same_config(tmp_path) -> None:
    y = tmp_path / "c.yaml"
    y.write_text("threshold: 0.7\ntop_k: 3\ngeometry_check: false\nread:\n  cloud_topic: /points\n")
    t = tmp_path / "c.toml"
    t.write_text('threshold = 0.7\ntop_k = 3\ngeometry_check = false\n[read]\ncloud_topic = "/points"\n')
    a, b = load_config(y), load_config(t)
    assert a == b
    assert (
        a.threshold == 0.7 and a.top_k == 3 and not a.geometry_check and a.read == {"cloud_topic": "/points"}
    )
    assert a.time_window_s == 30.0  # untouched defaults stay


def test_unknown_key_is_rejected_by_name_and_file(tmp_path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("threshhold: 0.7\n")
    with pytest.raises(ConfigError) as err:
        load_config(p)
    msg = err.value.one_line()
    assert "threshhold" in msg and "c.yaml" in msg
    p.write_text("read:\n  cloud_topik: /x\n")
    with pytest.raises(ConfigError, match=r"read\.cloud_topik"):
        load_config(p)


@pytest.mark.parametrize(
    "text, key",
    [
        ("threshold: 1.5\n", "threshold"),
        ("top_k: 0\n", "top_k"),
        ("top_k: 2.5\n", "top_k"),
        ("geometry_check: 'yes'\n", "geometry_check"),
        ("score_order: sideways\n", "score_order"),
        ("time_window_s: -1\n", "time_window_s"),
        ("keyframe_distance_m: 0\n", "keyframe_distance_m"),
        ("- a list\n", "mapping"),
    ],
)
def test_invalid_values_name_the_key(tmp_path, text: str, key: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert key in err.value.one_line() and "bad.yaml" in err.value.one_line()


def test_unparsable_and_wrong_suffix(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("threshold = = 1\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        load_config(p)
    q = tmp_path / "c.ini"
    q.write_text("x")
    with pytest.raises(ConfigError, match=r"\.yaml"):
        load_config(q)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_effective_config_round_trips(tmp_path) -> None:
    cfg = DetectConfig(threshold=0.61, top_k=2, weights="w.pt", read={"gt_file": "gt.txt"})
    p = tmp_path / "config.yaml"
    p.write_text(dump_config(cfg))
    assert load_config(p) == cfg
    assert dump_config(load_config(p)) == dump_config(cfg)


def test_replace_validates() -> None:
    with pytest.raises(ConfigError):
        DetectConfig().replace(threshold=-0.1)
    with pytest.raises(ConfigError, match="bogus"):
        DetectConfig().replace(bogus=1)
