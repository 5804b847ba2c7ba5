"""Registration-verified acceptance (`verification.registration`): the decision on synthetic clouds
(a revisit accepted, a look-alike place rejected with its reason) and the stage end to end on the
sample log (columns, g2o information, no spill files, byte-stable, nothing changed when off)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sgpr_logs.config import DetectConfig
from sgpr_logs.pipeline.registration_check import (
    REJECT_CONFIDENCE,
    REJECT_OVERLAP,
    check_registration,
    confidence,
    features,
    uniqueness,
)
from sgpr_logs.registration import RegistrationOptions, VerificationClouds

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_logs" / "town.mcap"


def block(width: float, depth: float, poles: np.ndarray, n: int = 60_000, seed: int = 0) -> np.ndarray:
    """Points of a street block seen from its middle: the road near the sensor, two façades
    `width` apart with a cross street at `depth`, and poles (k, 2): a revisit repeats all of it,
    a look-alike block of another size and other poles only the road. Sensor frame, float32."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(size=(n, 2))
    part = rng.integers(0, 5, n)
    x = np.where(part == 2, depth, np.where(part == 3, u[:, 0] * 20 - 10, u[:, 0] * 60 - 30))
    y = np.where(part == 0, -width / 2, np.where(part == 1, width / 2, u[:, 1] * width - width / 2))
    z = np.where(part == 3, -1.7, u[:, 1] * 6 - 1.7)
    pole = part == 4
    k = rng.integers(0, len(poles), n)
    ang = u[:, 0] * 2 * np.pi
    x = np.where(pole, poles[k, 0] + 0.3 * np.cos(ang), x)
    y = np.where(pole, poles[k, 1] + 0.3 * np.sin(ang), y)
    z = np.where(pole, u[:, 1] * 5 - 1.7, z)
    return np.c_[x, y, z].astype(np.float32)


def moved(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The points of `xyz` in a frame whose pose in xyz's frame is T."""
    return ((xyz.astype(np.float64) - T[:3, 3]) @ T[:3, :3]).astype(np.float32)


def test_a_revisit_is_accepted_and_a_look_alike_place_rejected_with_its_reason() -> None:
    cfg = DetectConfig().replace(verification={"registration": True})
    opts = RegistrationOptions.from_config(cfg.verification)
    poles = np.array([[5.0, 6.0], [-8.0, -6.0], [12.0, 6.0], [-20.0, 6.0]])
    here = block(16.0, 18.0, poles)
    T_true = np.eye(4)
    c, s = np.cos(np.radians(178)), np.sin(np.radians(178))  # a reverse revisit, 1.5 m off
    T_true[:2, :2] = [[c, -s], [s, c]]
    T_true[:3, 3] = [1.5, 0.4, 0.0]
    look_alike = block(30.0, -14.0, np.array([[2.0, -8.0], [-14.0, 8.0], [20.0, -8.0]]), seed=1)
    store = VerificationClouds(options=opts)
    store.add(0, block(16.0, 18.0, poles, seed=2))  # the first pass (other samples of the place)
    store.add(1, moved(look_alike, np.eye(4)))
    store.add(2, moved(here, T_true))  # the query, seen from T_true
    start = T_true.copy()
    start[:3, 3] += [0.4, -0.3, 0.0]  # the node RANSAC's rough pose
    T_query_match = np.stack([np.linalg.inv(start), np.eye(4)])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, 3] = [150.0, 40.0, 0.0]  # the look-alike street is elsewhere
    query, match = np.array([2, 2]), np.array([0, 1])
    inliers, nodes = np.array([10, 9]), np.array([20, 20, 20])
    reg = check_registration(store, query, match, np.ones(2, bool), T_query_match, inliers, nodes, poses, cfg)
    assert reg.registered.all()
    assert list(reg.passed) == [True, False]
    assert reg.rejection[0] == "" and reg.rejection[1] in (REJECT_OVERLAP, REJECT_CONFIDENCE)
    np.testing.assert_allclose(reg.T[0], np.linalg.inv(T_true), atol=0.05)
    assert reg.overlap[0] > 0.5 > reg.overlap[1]
    assert reg.confidence[0] > cfg.verification.min_confidence > reg.confidence[1]
    assert reg.uniqueness[0] > 0.3 and reg.uniqueness[1] == 0.0
    assert np.all(np.linalg.eigvalsh(reg.information[0]) > 0)


def test_uniqueness_counts_only_rivals_that_place_the_query_elsewhere() -> None:
    query = np.array([0, 0, 0, 1])
    overlap = np.array([0.8, 0.7, 0.4, 0.6])
    implied = np.array([[0, 0, 0], [1.0, 0, 0], [50.0, 0, 0], [0, 0, 0]])  # row 1: the same place
    u = uniqueness(query, overlap, implied, 3.0)
    np.testing.assert_allclose(u, [0.5, 1 - 0.4 / 0.7, 0.0, 1.0])
    assert np.isnan(uniqueness(query, np.array([0.8, np.nan, 0.4, 0.6]), implied, 3.0)[1])


def test_confidence_is_a_probability_increasing_with_overlap() -> None:
    ov = np.linspace(0, 1, 11)
    x = features(ov, np.full(11, 0.35), np.full(11, 10), np.full(11, 20), np.ones(11))
    c = confidence(x)
    assert np.all((c >= 0) & (c <= 1)) and np.all(np.diff(c) > 0)


# -- the stage on the sample log ---------------------------------------------------------------


@pytest.fixture(scope="module")
def sample_runs(tmp_path_factory) -> dict[str, Path]:
    from sgpr_logs.pipeline import run_detection

    if not SAMPLE.is_file():
        pytest.fail(f"{SAMPLE} is part of the repository")
    root = tmp_path_factory.mktemp("registration")
    out = {}
    for name, on in (("on", True), ("again", True), ("off", False)):
        out[name] = root / name
        run_detection(SAMPLE, output_dir=out[name], registration=on, workers=1)
    return out


def _candidates(path: Path) -> pd.DataFrame:
    from sgpr_logs.writers.csv_tables import read_candidates

    return read_candidates(path / "loop_candidates.csv")


def test_registration_columns_are_written_and_consistent(sample_runs: dict[str, Path]) -> None:
    from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS, REGISTRATION_COLUMNS

    c = _candidates(sample_runs["on"])
    assert list(c.columns) == CANDIDATE_COLUMNS + REGISTRATION_COLUMNS
    acc = c[c["accepted"]]
    assert len(acc) > 10
    assert (acc["rejection"] == "").all() and (c.loc[~c["accepted"], "rejection"] != "").all()
    cfg = DetectConfig()
    assert (acc["confidence"] >= cfg.verification.min_confidence).all()
    assert (acc["overlap"] >= cfg.verification.min_overlap).all()
    reg = c["overlap"].notna()
    for name in ("overlap", "fitness", "confidence", "uniqueness"):
        assert c.loc[reg, name].between(0, 1).all(), name
    assert (c.loc[reg, "rmse"] > 0).all() and (c.loc[reg, "rmse"] <= 1.0).all()
    assert not c.loc[c["status"] == "geometry_rejected", "overlap"].notna().any()  # never registered
    # Rows the registration turned down say why, in both columns.
    down = c["status"] == "registration_rejected"
    assert c.loc[down, "rejection"].isin(["registration_failed", "overlap", "confidence"]).all()


def test_loop_edges_carry_positive_definite_information_from_the_fit(sample_runs: dict[str, Path]) -> None:
    from sgpr_logs.writers.g2o import LOOP_INFORMATION, from_g2o_information, read_g2o

    c = _candidates(sample_runs["on"])
    loops = [e for e in read_g2o(sample_runs["on"] / "posegraph.g2o").edges if e[1] != e[0] + 1]
    assert len(loops) == int(c["accepted"].sum())
    infos = np.stack([from_g2o_information(e[3]) for e in loops])
    assert np.all(np.linalg.eigvalsh(infos) > 0)
    assert not np.allclose(infos, infos[0])  # one per fit, not one constant
    assert not np.allclose(infos[0], from_g2o_information(LOOP_INFORMATION))


def test_no_spill_files_are_left_and_runs_are_byte_identical(sample_runs: dict[str, Path]) -> None:
    for run in sample_runs.values():
        assert not [p for p in run.rglob("*.npy") if p.name != "embeddings.npy"]
        assert not [p for p in run.iterdir() if p.name.startswith(".verification-clouds")]
    a, b = sample_runs["on"], sample_runs["again"]
    for name in ("loop_candidates.csv", "keyframes.csv", "posegraph.g2o", "embeddings.npy", "config.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_registration_off_writes_what_it_wrote_before(sample_runs: dict[str, Path]) -> None:
    from sgpr_logs.writers.csv_tables import CANDIDATE_COLUMNS
    from sgpr_logs.writers.g2o import LOOP_INFORMATION, read_g2o

    on, off = _candidates(sample_runs["on"]), _candidates(sample_runs["off"])
    assert list(off.columns) == CANDIDATE_COLUMNS
    loops = [e for e in read_g2o(sample_runs["off"] / "posegraph.g2o").edges if e[1] != e[0] + 1]
    assert loops and all(np.allclose(e[3], LOOP_INFORMATION) for e in loops)
    for name in ("keyframes.csv", "embeddings.npy"):
        assert (sample_runs["on"] / name).read_bytes() == (sample_runs["off"] / name).read_bytes(), name
    # The same rows; registration only turns node-checked rows down, and refines their poses.
    key = ["query_index", "match_index", "score", "rank", "inliers", "residual"]
    pd.testing.assert_frame_equal(on[key], off[key])
    down = on["status"] == "registration_rejected"
    assert off.loc[down, "status"].isin(["accepted", "suppressed"]).all()
    # Elsewhere the same, but that a loop turned down no longer suppresses a weaker duplicate.
    differ = ~down & (on["status"] != off["status"])
    assert (off.loc[differ, "status"] == "suppressed").all()
    assert (on.loc[differ, "status"] == "accepted").all()
