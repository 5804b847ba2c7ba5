"""The authors' weights on real SemanticKITTI scans: rotation about z keeps the self-score, and two
places 308 m apart score low in both orders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sgpr_logs.model import SGPRModel
from sgpr_logs.semantic_graph import SemanticGraph, build_graph


def rotation_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def scan(root: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.fromfile(root / "velodyne" / f"{n:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    labels = np.fromfile(root / "labels" / f"{n:06d}.label", dtype=np.uint32)
    return xyz, labels


@pytest.fixture(scope="module")
def seq00(shared_data: Path) -> Path:
    return shared_data / "semantickitti" / "seq00"


@pytest.fixture(scope="module")
def authors(shared_data: Path) -> SGPRModel:
    return SGPRModel.load(shared_data / "sgpr_reference" / "model.pth")


@pytest.mark.parametrize("frame", [52, 88, 850])
def test_rotation_about_z_keeps_the_self_score(seq00: Path, authors: SGPRModel, frame: int) -> None:
    xyz, labels = scan(seq00, frame)
    graphs: list[SemanticGraph] = [build_graph(xyz, labels)]
    for deg in (90.0, 180.0, -148.0):
        graphs.append(build_graph((xyz @ rotation_z(deg).T).astype(np.float32), labels))
    assert len(graphs[0].classes) > 20
    e = authors.embed_graphs(graphs)
    forward = authors.score_matrix(e[:1], e, order="forward")[0]
    backward = authors.score_matrix(e, e[:1], order="forward")[:, 0]
    assert forward[0] > 0.99
    np.testing.assert_allclose(forward[1:], forward[0], atol=0.01)
    np.testing.assert_allclose(backward[1:], forward[0], atol=0.01)


def test_places_308_m_apart_score_low_in_both_orders(seq00: Path, authors: SGPRModel) -> None:
    e = authors.embed_graphs([build_graph(*scan(seq00, 88)), build_graph(*scan(seq00, 850))])
    s = authors.score_matrix(e, e, order="forward")
    assert s[0, 1] < 0.1 and s[1, 0] < 0.1
    assert s[0, 0] > 0.99 and s[1, 1] > 0.99  # and not because everything scores low
