"""The real fixtures in ../shared/data/bags (skipped where absent). ROS 2 folders are copied first:
opening a .db3 may create -shm / -wal files beside it."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.sync import TfTree


@pytest.fixture()
def bags(shared_data, tmp_path):
    root = shared_data / "bags"
    if not root.is_dir():
        pytest.skip("no bags in the shared data")
    return root


def _copy(src, tmp_path):
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def test_luminar_bag_and_its_ros2_conversions_give_the_same_clouds(bags, tmp_path):
    embag = bags / "embag"
    paths = {
        "ros1": embag / "test.bag",
        "sqlite3": _copy(embag / "test_ros2_sqlite3", tmp_path),
        "mcap": _copy(embag / "test_ros2_mcap_zstd", tmp_path),
    }
    results = {}
    for name, path in paths.items():
        with open_log(path) as log:
            assert log.roles.cloud_topic == "/luminar_pointcloud"
            results[name] = list(log.scans())
    ref = results["ros1"]
    assert len(ref) == 5
    assert all(30_000 < s.num_points < 40_000 for s in ref)
    assert ref[0].frame_id == "luminar_lidar"
    for name in ("sqlite3", "mcap"):
        other = results[name]
        assert [s.num_points for s in other] == [s.num_points for s in ref]
        assert [s.stamp_ns for s in other] == [s.stamp_ns for s in ref]
        for a, b in zip(ref, other, strict=True):
            np.testing.assert_array_equal(a.xyz[:10], b.xyz[:10])
            np.testing.assert_array_equal(a.xyz[-1], b.xyz[-1])
    assert np.isfinite(ref[0].xyz).all() and np.abs(ref[0].xyz).max() < 500


def test_ros_numpy_unaligned_cloud_has_100_points(bags):
    with open_log(bags / "ros_numpy" / "test.bag") as log:
        info = log.info()
        scans = list(log.scans())
    assert info.point_step == 15
    assert len(scans) == 1 and scans[0].num_points == 100
    assert scans[0].xyz.dtype == np.float32 and np.isfinite(scans[0].xyz).all()
    assert scans[0].xyz.min() >= 0.0 and scans[0].xyz.max() <= 1.0  # ros_numpy's test fills rand()


def test_nav2_bare_mcap_odom_and_tf_poses(bags):
    path = bags / "evo" / "nav2_turtlebot.mcap"
    with open_log(path, ReadOptions(pose_topic="/odom"), strict=False) as log:
        assert log.kind == "mcap"
        odom = list(log.pose_samples(["/odom"]))
        tf = TfTree.from_samples(log.pose_samples(["/tf", "/tf_static"]))
    assert len(odom) == log.topics()["/odom"].count == 2639
    assert {(s.parent_frame, s.child_frame) for s in odom} == {("odom", "base_link")}
    assert tf.root_of("rplidar_link") == "map"
    assert tf.path_to_root("rplidar_link") == ["rplidar_link", "shell_link", "base_link", "odom", "map"]
    mid = odom[len(odom) // 2]
    # /tf carries the same odom -> base_link as /odom: at an odometry stamp they agree.
    T_tf = tf.transform("odom", "base_link", mid.stamp_ns, 0)
    np.testing.assert_allclose(T_tf, mid.matrix(), atol=1e-9)
    T_map_lidar = tf.transform("map", "rplidar_link", mid.stamp_ns, 100_000_000)
    assert T_map_lidar is not None
    np.testing.assert_allclose(T_map_lidar[:3, :3] @ T_map_lidar[:3, :3].T, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("which", ["bag", "ros2"])
def test_tf_example_resolves_a_chain(bags, tmp_path, which):
    src = bags / "evo" / ("tf_example.bag" if which == "bag" else "tf_example")
    path = src if which == "bag" else _copy(src, tmp_path)
    with open_log(path, strict=False) as log:
        tf = TfTree.from_samples(log.pose_samples(["/tf", "/tf_static"]))
    assert tf.path_to_root("base_link") == ["base_link", "base_footprint", "odom"]
    assert tf.edges["base_link"].static and not tf.edges["base_footprint"].static
    dyn = tf.edges["base_footprint"]
    t = int(dyn.stamps[100])
    T = tf.transform("odom", "base_link", t, 0)
    expected = dyn.at(t, 0) @ tf.edges["base_link"].at(t, 0)
    np.testing.assert_allclose(T, expected)
    assert np.linalg.norm(dyn.translations[-1] - dyn.translations[0]) > 0.5  # the robot moved
