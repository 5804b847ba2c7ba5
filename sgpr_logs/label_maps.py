"""Taxonomies -> the 12 SG-PR node classes, as one vectorised lookup table.

A raw per-point label is read SemanticKITTI style: the class id in the low 16 bits, an instance id
in the high 16 (a label without instance bits is simply a class id below 65536). The class id
indexes a 65536-entry table giving the node class (0..11) or -1 for classes that make no node
(road, people, two-wheelers, unlabelled, ...). A second table marks the classes that lie on the
ground; they are used for the ground plane under the sensor, not for nodes.

Maps shipped:
- `semantickitti`: SemanticKITTI raw ids exactly as the SG-PR authors map them (default).
- `semantickitti-train`: SemanticKITTI's 20-class training ids (0 unlabelled, 1 car, ... 19
  traffic-sign), what RangeNet++-style segmenters output.
- YAML files for other taxonomies (`LabelMap.from_yaml`); examples for nuScenes-lidarseg and Waymo
  in `sgpr_logs/data/label_maps/`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sgpr_logs.config.constants import NODE_CLASS_NAMES, NUM_NODE_CLASSES
from sgpr_logs.errors import ConfigError, LabelError
from sgpr_logs.records import Scan

TABLE_SIZE = 1 << 16
CLASS_MASK = 0xFFFF
INSTANCE_SHIFT = 16
BUILTIN_MAPS: tuple[str, ...] = ("semantickitti", "semantickitti-train")
LABEL_MAP_OPTION = "--label-map"
EXAMPLES_DIR = Path(__file__).resolve().parent / "data" / "label_maps"

# The authors' map (SG_PR data_process/gen_label_graph.py: learning_map then node_map). Moving
# classes join their static class; bus (13), on-rails (16) and their moving forms are other-vehicle.
_SEMANTICKITTI_NODES: dict[int, int] = {
    10: 0, 252: 0,  # car, moving-car
    18: 1, 258: 1,  # truck, moving-truck
    13: 2, 16: 2, 20: 2, 256: 2, 257: 2, 259: 2,  # bus, on-rails, other-vehicle (+ moving)
    48: 3,  # sidewalk
    49: 4,  # other-ground
    50: 5,  # building
    51: 6,  # fence
    70: 7,  # vegetation
    71: 8,  # trunk
    72: 9,  # terrain
    80: 10,  # pole
    81: 11,  # traffic-sign
}  # fmt: skip
# Road, lane-marking, parking, sidewalk, other-ground, terrain: the surface the vehicle stands on.
_SEMANTICKITTI_GROUND: tuple[int, ...] = (40, 44, 48, 49, 60, 72)

# SemanticKITTI training ids (semantic-kitti.yaml learning_map values); bicycle (2), motorcycle (3),
# person (6), bicyclist (7), motorcyclist (8), road (9) and parking (10) make no node.
_TRAIN_NODES: dict[int, int] = {
    1: 0,
    4: 1,
    5: 2,
    11: 3,
    12: 4,
    13: 5,
    14: 6,
    15: 7,
    16: 8,
    17: 9,
    18: 10,
    19: 11,
}
_TRAIN_GROUND: tuple[int, ...] = (9, 10, 11, 12, 17)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LabelMap:
    """Raw label ids -> node class (-1: no node) and ground flags, as lookup tables."""

    name: str
    node_table: np.ndarray  # (65536,) int8, node class or -1
    ground_table: np.ndarray  # (65536,) bool
    instances: bool = True  # the high 16 bits carry instance ids

    # -- construction ---------------------------------------------------------------------------

    @staticmethod
    def from_mapping(
        nodes: Mapping[int, int],
        ground: Iterable[int] = (),
        *,
        name: str = "custom",
        instances: bool = True,
    ) -> LabelMap:
        """A map from {raw class id: node class index}; ids not listed make no node."""
        table = np.full(TABLE_SIZE, -1, dtype=np.int8)
        for raw, node in nodes.items():
            if not 0 <= int(raw) < TABLE_SIZE:
                raise ConfigError(f"label map {name}: raw id {raw} outside 0..{TABLE_SIZE - 1}")
            if not 0 <= int(node) < NUM_NODE_CLASSES:
                raise ConfigError(f"label map {name}: node class {node} outside 0..{NUM_NODE_CLASSES - 1}")
            table[int(raw)] = int(node)
        ground_table = np.zeros(TABLE_SIZE, dtype=bool)
        ground_ids = [int(g) for g in ground]
        if any(not 0 <= g < TABLE_SIZE for g in ground_ids):
            raise ConfigError(f"label map {name}: ground ids must lie in 0..{TABLE_SIZE - 1}")
        ground_table[ground_ids] = True
        return LabelMap(name, _readonly(table), _readonly(ground_table), bool(instances))

    @staticmethod
    def semantickitti() -> LabelMap:
        """SemanticKITTI raw ids (`.label` files, the simulator's labels) as the authors map them."""
        return LabelMap.from_mapping(_SEMANTICKITTI_NODES, _SEMANTICKITTI_GROUND, name="semantickitti")

    @staticmethod
    def semantickitti_training() -> LabelMap:
        """SemanticKITTI's 20-class training ids (segmenter output); they carry no instances."""
        return LabelMap.from_mapping(_TRAIN_NODES, _TRAIN_GROUND, name="semantickitti-train", instances=False)

    @staticmethod
    def from_yaml(path: str | Path) -> LabelMap:
        """A user map; see `sgpr_logs/data/label_maps/*.yaml` for the documented format."""
        import yaml

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(
                f"cannot read label map: {exc.strerror}", path=path, option=LABEL_MAP_OPTION
            ) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(
                f"label map is not UTF-8 text (byte {exc.start}): give a YAML file",
                path=path,
                option=LABEL_MAP_OPTION,
            ) from None
        except yaml.YAMLError as exc:
            raise ConfigError(
                f"label map is not valid YAML: {exc}", path=path, option=LABEL_MAP_OPTION
            ) from exc
        return _from_document(data, path)

    @staticmethod
    def resolve(spec: str | Path | None) -> LabelMap:
        """`None` / a built-in name / a shipped example name / a YAML path -> the map (CLI option)."""
        if spec is None or str(spec) == "semantickitti":
            return LabelMap.semantickitti()
        text = str(spec)
        if text in ("semantickitti-train", "semantickitti_train"):
            return LabelMap.semantickitti_training()
        path = Path(text)
        if not path.exists() and (EXAMPLES_DIR / f"{text}.yaml").is_file():
            path = EXAMPLES_DIR / f"{text}.yaml"
        if not path.exists():
            shipped = sorted(p.stem for p in EXAMPLES_DIR.glob("*.yaml"))
            known = ", ".join([*BUILTIN_MAPS, *shipped])
            raise ConfigError(
                f"no label map {text!r}: give a YAML file or one of {known}", option=LABEL_MAP_OPTION
            )
        return LabelMap.from_yaml(path)

    # -- lookup ---------------------------------------------------------------------------------

    def split(self, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw labels -> (class ids, instance ids), both uint32 (instances 0 when not carried)."""
        raw = _as_label_array(labels)
        cls = raw & np.uint32(CLASS_MASK)
        if not self.instances:
            return cls, np.zeros_like(raw)
        return cls, raw >> np.uint32(INSTANCE_SHIFT)

    def node_classes(self, labels: np.ndarray) -> np.ndarray:
        """(N,) int8 node class per point, -1 where the point makes no node."""
        cls, _ = self.split(labels)
        return self.node_table[cls]

    def is_ground(self, labels: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies on a ground class (road, sidewalk, terrain, ...)."""
        cls, _ = self.split(labels)
        return self.ground_table[cls]

    def raw_ids(self, node_class: int) -> np.ndarray:
        """The raw class ids that map to `node_class` (for documentation and tests)."""
        return np.flatnonzero(self.node_table == node_class)


def _as_label_array(labels: np.ndarray) -> np.ndarray:
    a = np.asarray(labels)
    if a.ndim != 1:
        raise LabelError(f"labels must be one id per point, got shape {a.shape}")
    if a.dtype.kind not in "iu":
        raise LabelError(f"labels must be integers, got {a.dtype}", option="--label-field")
    if a.dtype == np.uint32:
        return a
    if a.dtype.kind == "i" and a.size and a.min() < 0:
        raise LabelError("labels must be non-negative", option="--label-field")
    return a.astype(np.uint32)


def _class_index(value: Any, where: str, path: Path) -> int | None:
    """A node class given by name or index; None / 'drop' for an explicitly dropped id."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("drop", "none", "")):
        return None
    if isinstance(value, bool):
        raise ConfigError(
            f"{where}: expected a node class, got {value!r}", path=path, option=LABEL_MAP_OPTION
        )
    if isinstance(value, int):
        if 0 <= value < NUM_NODE_CLASSES:
            return value
        raise ConfigError(
            f"{where}: node class {value} outside 0..{NUM_NODE_CLASSES - 1}",
            path=path,
            option=LABEL_MAP_OPTION,
        )
    if isinstance(value, str):
        name = value.strip().lower().replace("_", "-").replace(" ", "-")
        if name in NODE_CLASS_NAMES:
            return NODE_CLASS_NAMES.index(name)
    names = ", ".join(NODE_CLASS_NAMES)
    raise ConfigError(
        f"{where}: unknown node class {value!r}; expected one of {names} or drop",
        path=path,
        option=LABEL_MAP_OPTION,
    )


def _raw_id(value: Any, where: str, path: Path) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < TABLE_SIZE:
        raise ConfigError(
            f"{where}: raw label id must be an integer in 0..{TABLE_SIZE - 1}, got {value!r}",
            path=path,
            option=LABEL_MAP_OPTION,
        )
    return value


def _from_document(data: Any, path: Path) -> LabelMap:
    if not isinstance(data, dict):
        raise ConfigError(
            "label map must be a YAML mapping with a 'nodes' table", path=path, option=LABEL_MAP_OPTION
        )
    unknown = sorted(set(data) - {"name", "description", "nodes", "ground", "instances"})
    if unknown:
        raise ConfigError(
            f"unknown key {unknown[0]!r} in label map (expected name, description, nodes, ground, instances)",
            path=path,
            option=LABEL_MAP_OPTION,
        )
    nodes_doc = data.get("nodes")
    if not isinstance(nodes_doc, dict) or not nodes_doc:
        raise ConfigError(
            "label map needs a non-empty 'nodes' table {raw id: node class}",
            path=path,
            option=LABEL_MAP_OPTION,
        )
    nodes: dict[int, int] = {}
    for raw, value in nodes_doc.items():
        rid = _raw_id(raw, "nodes", path)
        node = _class_index(value, f"nodes[{rid}]", path)
        if node is not None:
            nodes[rid] = node
    ground_doc = data.get("ground", [])
    if not isinstance(ground_doc, list):
        raise ConfigError("'ground' must be a list of raw label ids", path=path, option=LABEL_MAP_OPTION)
    ground = [_raw_id(g, "ground", path) for g in ground_doc]
    instances = data.get("instances", False)
    if not isinstance(instances, bool):
        raise ConfigError("'instances' must be true or false", path=path, option=LABEL_MAP_OPTION)
    name = str(data.get("name", path.stem))
    return LabelMap.from_mapping(nodes, ground, name=name, instances=instances)


def scan_labels(scan: Scan, path: str | Path | None, topic: str | None = None) -> np.ndarray:
    """The scan's raw per-point labels; a LabelError naming the log and the cloud topic (`topic`
    when the scan names none) if its clouds carry none."""
    if scan.labels is None:
        raise LabelError(
            "the clouds carry no per-point labels",
            path=path,
            topic=scan.topic or topic,
            option="--label-field or --label-topic",
        )
    return scan.labels
