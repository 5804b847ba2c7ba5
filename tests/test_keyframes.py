"""Keyframes: distance, angle and time criteria, source indices, bad input."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError
from sgpr_logs.keyframes import KeyframeConfig, Keyframer, select_keyframes
from sgpr_logs.records import PosedScan, Scan


def pose(x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    m[:3, 3] = (x, y, 0.0)
    return m


def stamps(n: int, hz: float = 10.0) -> list[int]:
    return [int(i * 1e9 / hz) for i in range(n)]


def test_default_is_one_keyframe_per_metre_of_displacement():
    # 0.25 m per scan along x: keyframes at scans 0, 4, 8, ...
    xs = np.arange(41) * 0.25
    kfs = select_keyframes(stamps(41), [pose(x) for x in xs])
    assert [k.scan_index for k in kfs] == list(range(0, 41, 4))
    assert [k.index for k in kfs] == list(range(len(kfs)))
    assert kfs[3].stamp_ns == stamps(41)[12]
    np.testing.assert_allclose(kfs[3].pose[:3, 3], [3.0, 0, 0])


def test_first_scan_is_always_a_keyframe_and_standing_still_adds_none():
    rng = np.random.default_rng(0)
    jitter = [pose(*rng.normal(0, 0.01, 2)) for _ in range(200)]
    kfs = select_keyframes(stamps(200), jitter)
    assert [k.scan_index for k in kfs] == [0]


def test_angle_criterion_turning_on_the_spot():
    poses = [pose(yaw_deg=5.0 * i) for i in range(37)]
    assert len(select_keyframes(stamps(37), poses)) == 1
    kfs = select_keyframes(stamps(37), poses, KeyframeConfig(angle_deg=30.0))
    assert [k.scan_index for k in kfs] == list(range(0, 37, 6))


def test_time_criterion():
    poses = [pose() for _ in range(50)]
    kfs = select_keyframes(stamps(50, hz=10), poses, KeyframeConfig(distance_m=None, time_s=1.0))
    assert [k.scan_index for k in kfs] == [0, 10, 20, 30, 40]


def test_all_criteria_off_keeps_every_scan():
    cfg = KeyframeConfig(distance_m=None, angle_deg=None, time_s=None)
    assert len(select_keyframes(stamps(7), [pose()] * 7, cfg)) == 7


def test_distance_is_three_dimensional_and_threshold_inclusive():
    p = pose()
    p[2, 3] = 2.0
    kfs = select_keyframes(stamps(2), [pose(), p], KeyframeConfig(distance_m=2.0))
    assert len(kfs) == 2


def test_streaming_accept_keeps_given_scan_indices_and_skips_bad_input(caplog):
    k = Keyframer()
    assert k.accept(100, pose(), scan_index=7).scan_index == 7
    with caplog.at_level(logging.WARNING):
        assert k.accept(50, pose(5.0), scan_index=8) is None  # earlier than the last keyframe
        bad = pose(9.0)
        bad[0, 3] = np.nan
        assert k.accept(200, bad, scan_index=9) is None
    assert "earlier" in caplog.text and "no valid pose" in caplog.text
    kf = k.accept(300, pose(5.0), scan_index=10)
    assert kf.index == 1 and k.count == 2


def test_select_uses_the_scans_own_index():
    scans = [
        PosedScan(Scan(i * 100, "lidar", np.zeros((1, 3), np.float32), None, index=i + 3), pose(0.6 * i))
        for i in range(6)
    ]
    got = [(kf.index, kf.scan_index, ps.scan.stamp_ns) for kf, ps in Keyframer().select(scans)]
    assert got == [(0, 3, 0), (1, 5, 200), (2, 7, 400)]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_config(bad):
    with pytest.raises(ConfigError, match="--keyframe-distance"):
        KeyframeConfig(distance_m=bad)
