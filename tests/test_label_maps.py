"""Label maps: SemanticKITTI as the authors map it, training ids, user YAML files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sgpr_logs.errors import ConfigError, LabelError
from sgpr_logs.label_maps import EXAMPLES_DIR, NODE_CLASS_NAMES, LabelMap


def node(name: str) -> int:
    return NODE_CLASS_NAMES.index(name)


def test_twelve_node_classes_in_the_authors_order():
    assert NODE_CLASS_NAMES[0] == "car" and NODE_CLASS_NAMES[11] == "traffic-sign"
    assert len(NODE_CLASS_NAMES) == 12


def test_semantickitti_map_follows_the_authors():
    m = LabelMap.semantickitti()
    expected = {
        10: "car", 252: "car", 18: "truck", 258: "truck",
        13: "other-vehicle", 16: "other-vehicle", 20: "other-vehicle",
        256: "other-vehicle", 257: "other-vehicle", 259: "other-vehicle",
        48: "sidewalk", 49: "other-ground", 50: "building", 51: "fence", 70: "vegetation",
        71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign",
    }  # fmt: skip
    raw = np.array(sorted(expected), dtype=np.uint32)
    np.testing.assert_array_equal(m.node_classes(raw), [node(expected[r]) for r in sorted(expected)])
    dropped = np.array([0, 1, 11, 15, 30, 31, 32, 40, 44, 52, 60, 99, 253, 254, 255], dtype=np.uint32)
    assert (m.node_classes(dropped) == -1).all()
    # every raw id not listed is dropped too
    assert int((m.node_table >= 0).sum()) == len(expected)


def test_instance_bits_are_ignored_for_the_class_and_returned_as_instances():
    m = LabelMap.semantickitti()
    labels = np.array([10 | (7 << 16), 50 | (3 << 16), 40], dtype=np.uint32)
    np.testing.assert_array_equal(m.node_classes(labels), [node("car"), node("building"), -1])
    cls, inst = m.split(labels)
    np.testing.assert_array_equal(cls, [10, 50, 40])
    np.testing.assert_array_equal(inst, [7, 3, 0])


def test_ground_classes_include_road_and_parking_but_not_buildings():
    m = LabelMap.semantickitti()
    ground = m.is_ground(np.array([40, 44, 48, 49, 72, 50, 10, 70], dtype=np.uint32))
    np.testing.assert_array_equal(ground, [True] * 5 + [False] * 3)


def test_training_ids():
    m = LabelMap.semantickitti_training()
    ids = np.arange(20, dtype=np.uint16)
    got = m.node_classes(ids)
    expected = [-1, 0, -1, -1, 1, 2, -1, -1, -1, -1, -1, 3, 4, 5, 6, 7, 8, 9, 10, 11]
    np.testing.assert_array_equal(got, expected)
    assert m.is_ground(np.array([9, 10, 13]))[:2].all() and not m.is_ground(np.array([13]))[0]
    assert not m.instances


def test_semantickitti_yaml_learning_map_agrees_with_training_ids(shared_data: Path):
    """raw -> training id (the dataset's own learning_map) -> node == raw -> node."""
    import yaml

    cfg = yaml.safe_load((shared_data / "semantickitti" / "semantic-kitti.yaml").read_text())
    raw = np.array(sorted(cfg["learning_map"]), dtype=np.uint32)
    train = np.array([cfg["learning_map"][int(r)] for r in raw], dtype=np.uint32)
    via_train = LabelMap.semantickitti_training().node_classes(train)
    direct = LabelMap.semantickitti().node_classes(raw)
    np.testing.assert_array_equal(via_train, direct)


def test_label_arrays_are_checked():
    m = LabelMap.semantickitti()
    with pytest.raises(LabelError):
        m.node_classes(np.zeros((3, 2), dtype=np.uint32))
    with pytest.raises(LabelError):
        m.node_classes(np.zeros(3, dtype=np.float32))
    with pytest.raises(LabelError):
        m.node_classes(np.array([-1, 3], dtype=np.int32))
    np.testing.assert_array_equal(m.node_classes(np.array([10, 40], dtype=np.int64)), [0, -1])


@pytest.mark.parametrize("path", sorted(EXAMPLES_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_examples_load(path: Path):
    m = LabelMap.from_yaml(path)
    assert m.name == path.stem
    assert (m.node_table >= 0).sum() >= 8
    assert m.ground_table.sum() >= 3
    assert LabelMap.resolve(path.stem).name == m.name


def test_nuscenes_example_maps_cars_and_drops_people():
    m = LabelMap.resolve("nuscenes-lidarseg")
    got = m.node_classes(np.array([17, 23, 2, 24, 28, 30], dtype=np.uint8))
    np.testing.assert_array_equal(
        got, [node("car"), node("truck"), -1, -1, node("building"), node("vegetation")]
    )
    assert m.is_ground(np.array([24]))[0]


def test_user_yaml(tmp_path: Path):
    p = tmp_path / "mine.yaml"
    p.write_text(
        "name: mine\ninstances: true\nnodes:\n  1: car\n  2: 5\n  3: drop\n  4: Traffic_Sign\nground: [7]\n"
    )
    m = LabelMap.from_yaml(p)
    np.testing.assert_array_equal(m.node_classes(np.array([1, 2, 3, 4, 7])), [0, 5, -1, 11, -1])
    assert m.is_ground(np.array([7]))[0] and m.instances


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("nodes: {1: spaceship}\n", "unknown node class"),
        ("nodes: {1: 12}\n", "outside"),
        ("nodes: {-3: car}\n", "raw label id"),
        ("nodes: {1: car}\nground: 4\n", "list"),
        ("nodes: {1: car}\ncolour: red\n", "unknown key"),
        ("nodes: {}\n", "non-empty"),
        ("- 1\n- 2\n", "mapping"),
        ("nodes: {1: car\n", "not valid YAML"),
    ],
)
def test_bad_yaml_is_a_config_error_naming_file_and_option(tmp_path: Path, text: str, words: str):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        LabelMap.from_yaml(p)
    assert words in str(err.value)
    assert str(p) in str(err.value) and "--label-map" in str(err.value)


def test_binary_label_map_is_a_config_error_naming_file_and_option(tmp_path: Path):
    p = tmp_path / "map.bin"
    p.write_bytes(b"nodes: {1: car}\n\xff\xfe\x00\x81 binary")
    with pytest.raises(ConfigError) as err:
        LabelMap.resolve(p)
    text = str(err.value)
    assert "not UTF-8" in text and str(p) in text and text.endswith("(use --label-map)") and "\n" not in text


def test_unknown_map_name_lists_the_choices():
    with pytest.raises(ConfigError, match="semantickitti-train"):
        LabelMap.resolve("no-such-taxonomy")
    assert LabelMap.resolve(None).name == "semantickitti"
    assert LabelMap.resolve("semantickitti-train").name == "semantickitti-train"
