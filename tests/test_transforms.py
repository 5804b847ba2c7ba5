"""sgpr_logs.transforms against scipy's Rotation / Slerp as the oracle."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from sgpr_logs import transforms as tf

RNG_SEED = 7


def _random(n: int, seed: int = RNG_SEED) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)) * 10.0, Rotation.random(n, random_state=rng).as_quat()


def _same_rotation(qa: np.ndarray, qb: np.ndarray, atol: float = 1e-9) -> bool:
    """q and -q are one rotation."""
    return bool(np.allclose(qa, qb, atol=atol) or np.allclose(qa, -qb, atol=atol))


def test_single_quaternion_to_matrix_matches_scipy_and_normalises():
    _, q = _random(200)
    for k, quat in enumerate(q):
        scale = 0.5 + k / 100  # not unit: both normalise first
        np.testing.assert_allclose(
            tf.quat_to_matrix(quat * scale), Rotation.from_quat(quat).as_matrix(), atol=1e-12
        )
        np.testing.assert_allclose(tf.quat_to_matrix(-quat), tf.quat_to_matrix(quat), atol=0)


def test_batch_and_single_paths_agree():
    t, q = _random(100)
    batch = tf.poses_from(t, q)
    single = np.stack([tf.pose_matrix(a, b) for a, b in zip(t, q, strict=True)])
    scipy_single = np.stack([tf.pose_from(a, b) for a, b in zip(t, q, strict=True)])
    np.testing.assert_allclose(batch, single, atol=1e-12)
    np.testing.assert_array_equal(batch, scipy_single)
    assert tf.poses_from(np.zeros((0, 3)), np.zeros((0, 4))).shape == (0, 4, 4)


def test_matrix_quaternion_round_trip_and_sign():
    t, q = _random(300)
    T = tf.poses_from(t, q)
    t2, q2 = tf.poses_to_tq(T)
    np.testing.assert_array_equal(t2, t)
    assert (q2[:, 3] >= 0).all()
    for a, b in zip(q, q2, strict=True):
        assert _same_rotation(a, b)
    np.testing.assert_allclose(tf.poses_from(t2, q2), T, atol=1e-12)
    raw = tf.matrices_to_quats(T[:, :3, :3], positive_w=False)
    np.testing.assert_array_equal(raw, Rotation.from_matrix(T[:, :3, :3]).as_quat())
    one = tf.matrices_to_quats(T[0, :3, :3])
    assert one.shape == (4,) and one[3] >= 0
    t0, q0 = tf.poses_to_tq(np.zeros((0, 4, 4)))
    assert t0.shape == (0, 3) and q0.shape == (0, 4)


def test_poses_to_tq_keeps_the_translation_dtype():
    T = tf.poses_from(*_random(3)).astype(np.float32)
    t, q = tf.poses_to_tq(T)
    assert t.dtype == np.float32 and q.dtype == np.float64


@pytest.mark.parametrize("w", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_slerp_matches_scipy(w):
    _, q = _random(100, seed=3)
    for qa, qb in zip(q[::2], q[1::2], strict=True):
        expected = Slerp([0.0, 1.0], Rotation.from_quat([qa, qb]))([w]).as_quat()[0]
        got = tf.slerp(qa, qb, w)
        assert abs(np.linalg.norm(got) - 1.0) < 1e-12
        assert _same_rotation(got, expected, atol=1e-9)


def test_slerp_takes_the_shorter_arc_and_hits_the_endpoints():
    qa = Rotation.from_euler("z", 10, degrees=True).as_quat()
    qb = -Rotation.from_euler("z", 50, degrees=True).as_quat()  # the same rotation, other sign
    mid = Rotation.from_quat(tf.slerp(qa, qb, 0.5)).as_euler("xyz", degrees=True)
    np.testing.assert_allclose(mid, [0, 0, 30], atol=1e-9)
    assert _same_rotation(tf.slerp(qa, qb, 0.0), qa) and _same_rotation(tf.slerp(qa, qb, 1.0), qb)
    near = Rotation.from_euler("z", 1e-5, degrees=True).as_quat()  # the linear branch
    np.testing.assert_allclose(
        tf.slerp(np.array([0.0, 0.0, 0.0, 1.0]), near, 0.5),
        Rotation.from_euler("z", 5e-6, degrees=True).as_quat(),
        atol=1e-12,
    )


def test_interpolate_pose_and_batch_interpolation_agree_with_scipy():
    t, q = _random(6, seed=11)
    stamps = np.array([0, 1, 3, 4, 7, 9], dtype=np.int64) * 100_000_000 + 1_600_000_000_000_000_000
    at = np.linspace(stamps[0], stamps[-1], 41).astype(np.int64)
    batch = tf.interpolate_poses(stamps, t, q, at)
    rel = (stamps - stamps[0]) * 1e-9
    expected_r = Slerp(rel, Rotation.from_quat(q))((at - stamps[0]) * 1e-9).as_matrix()
    np.testing.assert_allclose(batch[:, :3, :3], expected_r, atol=1e-12)
    for k, s in enumerate(at):
        i = int(np.clip(np.searchsorted(stamps, s, side="right"), 1, len(stamps) - 1))
        w = (s - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
        single = tf.interpolate_pose(t[i - 1], q[i - 1], t[i], q[i], float(w))
        np.testing.assert_allclose(single, batch[k], atol=1e-9)
    np.testing.assert_allclose(batch[0], tf.poses_from(t[:1], q[:1])[0], atol=1e-12)
    np.testing.assert_allclose(batch[-1], tf.poses_from(t[-1:], q[-1:])[0], atol=1e-12)
    outside = tf.interpolate_poses(stamps, t, q, [stamps[0] - 5, stamps[-1] + 5])  # clamped
    np.testing.assert_allclose(outside, tf.poses_from(t[[0, -1]], q[[0, -1]]), atol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        tf.interpolate_poses(stamps[::-1], t, q, at)


def test_normalisation_checks():
    unit, norms = tf.normalise_quaternions([[0, 0, 0, 2.0], [0, 0, 0, 0], [np.nan, 0, 0, 1], [1, 1, 1, 1]])
    np.testing.assert_allclose(unit[0], [0, 0, 0, 1])
    np.testing.assert_allclose(unit[3], [0.5, 0.5, 0.5, 0.5])
    assert np.isnan(unit[1]).all() and np.isnan(unit[2]).all()
    np.testing.assert_array_equal(tf.bad_norms(norms), [False, True, True, False])
    assert tf.normalise_quaternion([0, 0, 0, 0]) is None
    assert tf.normalise_quaternion([np.inf, 0, 0, 1]) is None
    np.testing.assert_allclose(tf.normalise_quaternion([0, 3.0, 0, 4.0]), [0, 0.6, 0, 0.8])


def test_relative_pose_invert_and_angles():
    t, q = _random(20, seed=5)
    T = tf.poses_from(t, q)
    for a, b in itertools.pairwise(T):
        rel = tf.relative_pose(a, b)
        np.testing.assert_allclose(a @ rel, b, atol=1e-9)
        np.testing.assert_allclose(tf.invert(a), np.linalg.inv(a), atol=1e-12)
        expected = np.degrees(Rotation.from_matrix(rel[:3, :3]).magnitude())
        assert abs(tf.rotation_angle_deg(rel[:3, :3]) - expected) < 1e-5
        assert abs(np.degrees(tf.angle_between_rad(a[:3, :3], b[:3, :3])) - expected) < 1e-5
        assert abs(tf.cos_angle_between(a[:3, :3], b[:3, :3]) - np.cos(np.radians(expected))) < 1e-9
    assert tf.rotation_angle_deg(np.eye(3)) == 0.0
    assert abs(tf.rotation_angle_deg(Rotation.from_euler("y", 180, degrees=True).as_matrix()) - 180) < 1e-6
