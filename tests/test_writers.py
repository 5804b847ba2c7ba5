"""CSV tables, g2o and atomic files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.writers.atomic_files import atomic_path, atomic_write
from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, read_candidates, write_candidates
from sgpr_logs.writers.g2o import read_g2o, write_g2o


def _candidates() -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "query_index": [40, 41],
            "query_stamp_ns": [4_000_000_001, 4_100_000_002],
            "match_index": [3, 7],
            "match_stamp_ns": [300_000_000, 700_000_000],
            "score": [0.987654321012, 0.4],
            "accepted": [True, False],
            "x": [1.25, np.nan],
            "y": [-0.5, np.nan],
            "z": [0.0, np.nan],
            "qx": [0.0, np.nan],
            "qy": [0.0, np.nan],
            "qz": [0.38268343236, np.nan],
            "qw": [0.92387953251, np.nan],
            "inliers": pd.array([17, None], dtype="Int64"),
            "residual": [0.123456789, np.nan],
            "rank": [0, 0],
            "status": ["accepted", "below_threshold"],
        }
    )
    return df[CANDIDATE_COLUMNS]


def test_candidate_csv_columns_format_and_round_trip(tmp_path) -> None:
    p = write_candidates(tmp_path / "loop_candidates.csv", _candidates())
    text = p.read_text()
    lines = text.splitlines()
    assert lines[0].split(",")[:6] == [
        "query_index",
        "query_stamp_ns",
        "match_index",
        "match_stamp_ns",
        "score",
        "accepted",
    ]
    assert lines[0].split(",")[6:15] == ["x", "y", "z", "qx", "qy", "qz", "qw", "inliers", "residual"]
    assert lines[1] == (
        "40,4000000001,3,300000000,0.987654321,true,1.250000,-0.500000,0.000000,0.000000000,"
        "0.000000000,0.382683432,0.923879533,17,0.123457,0,accepted"
    )
    assert lines[2] == "41,4100000002,7,700000000,0.400000000,false,,,,,,,,,,0,below_threshold"
    back = read_candidates(p)
    assert back["accepted"].tolist() == [True, False]
    assert back["query_stamp_ns"].tolist() == [4_000_000_001, 4_100_000_002]
    assert back["inliers"].tolist()[0] == 17 and pd.isna(back["inliers"].tolist()[1])
    # Same data, same bytes.
    p2 = write_candidates(tmp_path / "again.csv", read_candidates(p))
    assert p2.read_bytes() == p.read_bytes()


def test_atomic_write_leaves_nothing_when_interrupted(tmp_path) -> None:
    target = tmp_path / "out.csv"
    target.write_text("previous complete file\n")
    with pytest.raises(RuntimeError), atomic_write(target, "w") as f:
        f.write("half of the new")
        raise RuntimeError("crash midway")
    assert target.read_text() == "previous complete file\n"  # the old one, untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]  # no temporary left
    fresh = tmp_path / "never.csv"
    with pytest.raises(KeyboardInterrupt), atomic_path(fresh) as tmp:
        tmp.write_bytes(b"x" * 100)
        raise KeyboardInterrupt
    assert not fresh.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    with atomic_write(target, "w") as f:
        f.write("new\n")
        assert target.read_text() == "previous complete file\n"  # not visible before the close
    assert target.read_text() == "new\n"


def _poses(n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.linspace(0, 3, n)
    T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    T[:, 0, 3] = np.cos(yaw) * 20
    T[:, 1, 3] = np.sin(yaw) * 20
    T[:, 2, 3] = np.linspace(0, 1, n)
    return T


def test_g2o_reads_back(tmp_path) -> None:
    poses = _poses(10)
    loop = np.linalg.inv(poses[9]) @ poses[1]
    p = write_g2o(tmp_path / "posegraph.g2o", poses, [(9, 1, loop)])
    lines = p.read_text().splitlines()
    assert sum(ln.startswith("VERTEX_SE3:QUAT ") for ln in lines) == 10
    assert sum(ln.startswith("EDGE_SE3:QUAT ") for ln in lines) == 10  # 9 odometry + 1 loop
    assert all(len(ln.split()) == 31 for ln in lines if ln.startswith("EDGE"))
    g = read_g2o(p)
    assert sorted(g.vertices) == list(range(10)) and g.fixed == [0]
    for i, T in g.vertices.items():
        assert np.allclose(T, poses[i], atol=1e-6)
    for i, j, T, info in g.edges:
        # Every edge's measurement agrees with its vertices: T_i^-1 T_j.
        assert np.allclose(np.linalg.inv(g.vertices[i]) @ g.vertices[j], T, atol=1e-6)
        assert np.allclose(info, info.T) and np.all(np.linalg.eigvalsh(info) > 0)
    (i, j, _, info) = g.edges[-1]
    assert (i, j) == (9, 1)
    # Translation block first: the loop edge's translation information is the smaller one (0.3 m).
    assert info[0, 0] == 10.0 and info[3, 3] == 100.0
