"""posed_scans on a simulator-like log: pose = T_odom_base(t) @ T_base_lidar, gt from map."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from reader_log_fixtures import (
    FORMATS,
    ODOM,
    T_BASE_LIDAR,
    TFM,
    Msg,
    base_pose,
    odom_msg,
    sim_messages,
    suffix,
    tf_msg,
    write_log,
)

from sgpr_logs.errors import PoseError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.sync import PoseTrack, TfTree, posed_scans

T0 = 1_700_000_000_000_000_000


def _expected(stamp_ns: int, drift: float) -> np.ndarray:
    return base_pose((stamp_ns - T0) * 1e-9, drift=drift) @ T_BASE_LIDAR


@pytest.mark.parametrize("fmt", FORMATS)
def test_sim_log_pose_and_gt_of_the_lidar(tmp_path, fmt):
    path = write_log(tmp_path / f"sim{suffix(fmt)}", fmt, sim_messages(n_scans=4))
    with open_log(path) as log:
        assert log.roles.pose_topic == "/odom"
        assert log.roles.gt_topic == "/ground_truth/odom"
        out = list(posed_scans(log))
    assert len(out) == 4
    for ps in out:
        # Odometry sampled every 20 ms along a 20 m circle: linear interpolation is within 0.1 mm.
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
        np.testing.assert_allclose(ps.gt_pose, _expected(ps.scan.stamp_ns, 0.0), atol=2e-4)
        gt = ps.extras.pop("ground_truth")
        assert ps.extras == {"fixed_frame": "odom", "gt_frame": "map"}
        assert (
            gt["text"]
            == "topic /ground_truth/odom (map->base_link), extrinsic base_link->lidar from /tf_static"
        )
        assert ps.scan.frame_id == "lidar"
        assert ps.scan.labels is not None and ps.scan.labels.shape == (200,)
    # The extrinsic matters: without it the pose would be off by the 1.8 m mount height.
    assert abs(out[0].pose[2, 3] - 1.8) < 1e-6


def test_tf_role_resolves_chain_to_the_root(tmp_path):
    msgs = [m for m in sim_messages(n_scans=3) if m.topic not in ("/odom", "/ground_truth/odom")]
    # map -> odom on /tf as well: the root of the lidar's tree is then map.
    T_map_odom = np.eye(4)
    T_map_odom[:3, 3] = [100.0, -5.0, 0.0]
    msgs.append(Msg("/tf_static", TFM, T0 + 10, tf_msg([(T0, "map", "odom", T_map_odom)])))
    path = write_log(tmp_path / "tf.mcap", "mcap", msgs)
    with open_log(path) as log:
        assert log.roles.pose_source == "tf"
        out = list(posed_scans(log))
    assert len(out) == 3
    for ps in out:
        np.testing.assert_allclose(ps.pose, T_map_odom @ _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
        assert ps.extras["fixed_frame"] == "map"
        assert ps.gt_pose is None


def test_scan_outside_pose_range_is_skipped_with_warning(tmp_path, caplog):
    msgs = sim_messages(n_scans=3)
    # Odometry stops 150 ms after the start: later scans have no pose.
    msgs = [m for m in msgs if m.topic != "/odom" or m.log_time_ns < T0 + 150_000_000]
    path = write_log(tmp_path / "short.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions(pose_tolerance_s=0.01)) as log:
        out = list(posed_scans(log))
    assert [ps.scan.index for ps in out] == [0]
    assert "outside" in caplog.text and "not extrapolated" in caplog.text


def test_pose_track_interpolates_with_slerp_and_clamps_within_tolerance():
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("z", [[0], [90]], degrees=True).as_quat()
    tr = PoseTrack("a", "b", np.array([0, 1_000]), np.array([[0, 0, 0], [2, 0, 0]], float), q)
    mid = tr.at(500, tolerance_ns=0)
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0])
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_euler("xyz", degrees=True), [0, 0, 45])
    assert tr.at(1_050, tolerance_ns=100) is not None
    assert tr.at(1_200, tolerance_ns=100) is None
    assert tr.at(-200, tolerance_ns=100) is None


def test_tf_tree_between_branches_and_unconnected_frames():
    def track(parent, child, x):
        return PoseTrack(
            parent,
            child,
            np.array([0]),
            np.array([[x, 0, 0]], float),
            np.array([[0, 0, 0, 1.0]]),
            static=True,
        )

    tree = TfTree([track("base", "lidar", 1.0), track("base", "imu", -2.0), track("odom", "base", 10.0)])
    assert tree.root_of("lidar") == "odom"
    np.testing.assert_allclose(tree.transform("imu", "lidar", 0, 0)[:3, 3], [3.0, 0, 0])
    np.testing.assert_allclose(tree.transform("odom", "lidar", 0, 0)[:3, 3], [11.0, 0, 0])
    tree2 = TfTree([track("base", "lidar", 1.0), track("world", "other", 1.0)])
    with pytest.raises(PoseError):
        tree2.transform("world", "lidar", 0, 0)


def test_no_pose_source_is_pose_error(tmp_path):
    msgs = [m for m in sim_messages(n_scans=2) if m.topic == "/lidar/points"]
    path = write_log(tmp_path / "clouds.mcap", "mcap", msgs)
    with open_log(path) as log, pytest.raises(PoseError, match="--pose-topic"):
        list(posed_scans(log))


def test_odometry_child_not_linked_to_cloud_frame_warns_and_uses_identity(tmp_path, caplog):
    msgs = [m for m in sim_messages(n_scans=2) if m.topic in ("/lidar/points",)]
    msgs += [
        Msg("/odom", ODOM, T0 + k * 50_000_000, odom_msg(T0 + k * 50_000_000, "odom", "base", np.eye(4)))
        for k in range(10)
    ]
    path = write_log(tmp_path / "noext.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        out = list(posed_scans(log))
    assert len(out) == 2
    np.testing.assert_allclose(out[0].pose, np.eye(4))
    assert "does not link" in caplog.text


def test_empty_cloud_is_a_scan_but_not_a_posed_scan(tmp_path, caplog):
    from reader_log_fixtures import PC2, xyz_label_cloud

    msgs = sim_messages(n_scans=3)
    stamp = T0 + 250_000_000
    empty = xyz_label_cloud(stamp, "lidar", np.zeros((0, 3), np.float32), np.zeros(0, np.uint32))
    msgs.append(Msg("/lidar/points", PC2, stamp + 5000, empty))
    path = write_log(tmp_path / "e.mcap", "mcap", msgs)
    with open_log(path) as log:
        scans = list(log.scans())
        with caplog.at_level(logging.WARNING):
            posed = list(posed_scans(log))
    assert [s.num_points for s in scans].count(0) == 1 and len(scans) == 4
    assert len(posed) == 3 and all(p.scan.num_points == 200 for p in posed)
    assert "1 empty clouds skipped" in caplog.text


def test_zero_pose_stamps_take_log_time_with_one_warning(tmp_path, caplog):
    from dataclasses import replace

    from reader_log_fixtures import header

    msgs = []
    for m in sim_messages(n_scans=4):
        if m.topic == "/odom":
            m = Msg(m.topic, m.msgtype, m.log_time_ns, replace(m.msg, header=header(0, "odom")))
        msgs.append(m)
    path = write_log(tmp_path / "zero.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        out = list(posed_scans(log))
    assert len(out) == 4
    for ps in out:  # odometry log time is its stamp + 1 us: the pose is the same within 0.2 mm
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
    zero = [r.getMessage() for r in caplog.records if "zero header stamps" in r.getMessage()]
    assert len(zero) == 1 and "/odom" in zero[0]


def test_stamp_source_log_stamps_poses_by_log_time(tmp_path):
    path = write_log(tmp_path / "s.mcap", "mcap", sim_messages(n_scans=2))
    with open_log(path, ReadOptions(stamp_source="log")) as log:
        stamps = [s.stamp_ns for s in log.pose_samples(["/odom"])]
    assert stamps and all(s % 1_000_000 == 1000 for s in stamps)  # odometry log time: stamp + 1 us


def test_namespaced_tf_pose_topic_reads_it_and_its_static_sibling(tmp_path):
    msgs = []
    for m in sim_messages(n_scans=3):
        if m.topic in ("/odom", "/ground_truth/odom"):
            continue
        if m.topic in ("/tf", "/tf_static"):
            m = Msg("/robot1" + m.topic, m.msgtype, m.log_time_ns, m.msg)
        msgs.append(m)
    # Another robot's tree on the global /tf: not part of robot1's.
    msgs.append(Msg("/tf", TFM, T0 + 5, tf_msg([(T0, "r2/odom", "r2/base_link", np.eye(4))])))
    path = write_log(tmp_path / "ns.mcap", "mcap", msgs)
    with open_log(path, ReadOptions(pose_topic="/robot1/tf")) as log:
        assert log.roles.pose_source == "tf"
        assert log.roles.tf_topics == ("/robot1/tf", "/robot1/tf_static")
        out = list(posed_scans(log))
    assert len(out) == 3
    for ps in out:
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
        assert ps.extras["fixed_frame"] == "odom"


def _delayed(msgs: list[Msg], topics: set[str], delay_ns: int) -> list[Msg]:
    """The same messages with some topics received `delay_ns` late (header stamps unchanged)."""
    late = [Msg(m.topic, m.msgtype, m.log_time_ns + delay_ns, m.msg) for m in msgs]
    return [d if m.topic in topics else m for m, d in zip(msgs, late, strict=True)]


@pytest.mark.parametrize("fmt", ["mcap-zstd", "ros1"])
@pytest.mark.parametrize("window_s", [2.0, 0.25])  # the log fits in the window / it does not
def test_one_pass_waits_for_late_pose_samples_and_a_late_static_extrinsic(
    tmp_path, fmt, window_s, caplog, monkeypatch
):
    import sgpr_logs.sync.stream as sync

    monkeypatch.setattr(sync, "PENDING_SECONDS", window_s)
    # Odometry 0.35 s late, and /tf_static only after the last cloud: every pose is still exact.
    msgs = _delayed(sim_messages(n_scans=8), {"/odom", "/ground_truth/odom", "/tf"}, 350_000_000)
    msgs = _delayed(msgs, {"/tf_static"}, 5_000_000_000)
    path = write_log(tmp_path / f"late{suffix(fmt)}", fmt, msgs)
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        out = list(posed_scans(log))
    assert [ps.scan.index for ps in out] == list(range(8))
    for ps in out:
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
        np.testing.assert_allclose(ps.gt_pose, _expected(ps.scan.stamp_ns, 0.0), atol=2e-4)
    assert abs(out[0].pose[2, 3] - 1.8) < 1e-6  # the extrinsic that came last was applied
    assert "behind the clouds" not in caplog.text and "does not link" not in caplog.text


def test_one_pass_gives_the_two_pass_poses(tmp_path, monkeypatch, caplog):
    import sgpr_logs.sync.stream as sync

    msgs = _delayed(sim_messages(n_scans=6), {"/odom"}, 120_000_000)
    path = write_log(tmp_path / "same.mcap", "mcap", msgs)
    with open_log(path) as log:
        one = list(posed_scans(log))
    monkeypatch.setattr(sync, "PENDING_CLOUDS", 0)  # no cloud may wait: poses first, then clouds
    with caplog.at_level(logging.INFO), open_log(path) as log:
        two = list(posed_scans(log))
    assert "reading the poses first" in caplog.text
    assert len(one) == len(two) == 6
    for a, b in zip(one, two, strict=True):
        assert a.scan.stamp_ns == b.scan.stamp_ns and a.extras == b.extras
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
        np.testing.assert_allclose(a.gt_pose, b.gt_pose, atol=1e-12)
        np.testing.assert_array_equal(a.scan.xyz, b.scan.xyz)


def test_keep_decodes_only_the_kept_clouds(tmp_path, monkeypatch):
    from sgpr_logs.reader.log import Log

    path = write_log(tmp_path / "keep.mcap", "mcap", sim_messages(n_scans=6))
    with open_log(path) as log:
        every = list(posed_scans(log))
    decoded: list[int] = []
    real = Log.scan_of

    def counting(self, cloud):
        decoded.append(cloud.index)
        return real(self, cloud)

    monkeypatch.setattr(Log, "scan_of", counting)
    asked: list[int] = []

    class EverySecond:
        def __call__(self, stamp_ns, pose, index):
            asked.append(index)
            np.testing.assert_allclose(pose, every[index].pose, atol=1e-12)  # placed before decoding
            return index % 2 == 0

        def retract(self):
            raise AssertionError("no kept cloud decodes empty here")

    with open_log(path) as log:
        kept = list(posed_scans(log, EverySecond()))
    assert asked == list(range(6))
    assert decoded == [0, 2, 4] == [ps.scan.index for ps in kept]
    np.testing.assert_array_equal(kept[1].scan.xyz, every[2].scan.xyz)


def test_pose_samples_later_than_the_cloud_window_read_the_poses_first(tmp_path, monkeypatch, caplog):
    import sgpr_logs.sync.stream as sync

    monkeypatch.setattr(sync, "PENDING_CLOUDS", 2)
    # Odometry 1 s late: more than 2 clouds (0.2 s) behind, so the clouds cannot wait for it.
    msgs = _delayed(sim_messages(n_scans=8), {"/odom"}, 1_000_000_000)
    path = write_log(tmp_path / "lag.mcap", "mcap", msgs)
    with caplog.at_level(logging.INFO), open_log(path) as log:
        out = list(posed_scans(log))
    assert [ps.scan.index for ps in out] == list(range(8))  # nothing lost, nothing twice
    for ps in out:
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
    assert "reading the poses first" in caplog.text


def test_a_ground_truth_that_ends_early_stops_the_waiting_within_the_window(tmp_path, monkeypatch, caplog):
    import re

    import sgpr_logs.sync.stream as sync

    monkeypatch.setattr(sync, "PENDING_SECONDS", 0.25)
    # Ground truth stops after 0.3 s: it never covers the later clouds.
    cut = T0 + 300_000_000
    msgs = [
        m for m in sim_messages(n_scans=12) if not (m.topic == "/ground_truth/odom" and m.log_time_ns > cut)
    ]
    path = write_log(tmp_path / "gt_short.mcap", "mcap", msgs)
    with caplog.at_level(logging.INFO), open_log(path) as log:
        out = list(posed_scans(log))
    assert [ps.scan.index for ps in out] == list(range(12))
    assert sum(ps.gt_pose is None for ps in out) >= 8
    for ps in out:
        np.testing.assert_allclose(ps.pose, _expected(ps.scan.stamp_ns, 0.01), atol=2e-4)
    # The first cloud the ground truth misses (at 0.357 s) waited 0.25 s of clouds, not the log.
    first = re.search(r"the poses of cloud (\d+) did not come", caplog.text)
    assert first is not None and int(first.group(1)) == 3


def test_out_of_order_pose_samples_sort_while_the_track_is_asked():
    rng = np.random.default_rng(0)
    n = 20_000
    stamps = np.arange(n, dtype=np.int64) * 10_000_000
    swap = rng.random(n - 1) < 0.3
    for i in np.flatnonzero(swap)[::2]:
        stamps[i], stamps[i + 1] = stamps[i + 1], stamps[i]
    tr = PoseTrack.empty("odom", "base")
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for k, st in enumerate(stamps):
        tr.append(int(st), np.array([k, 0.0, 0.0]), q)
        if k % 10 == 0:
            assert tr.end_ns >= st
            tr.at(int(st), 0)
    assert len(tr) == n and np.all(np.diff(tr.stamps) > 0)
    np.testing.assert_allclose(tr.translations[:, 0], np.argsort(stamps, kind="stable"))


def test_the_first_cloud_decoded_failing_is_an_error_even_after_clouds_without_a_pose(tmp_path):
    from reader_log_fixtures import PC2, cloud_msg

    from sgpr_logs.errors import MessageDecodeError

    def no_x(stamp_ns):  # y and z only: not a cloud of points
        return cloud_msg(stamp_ns, "lidar", {"y": np.zeros(5, np.float32), "z": np.zeros(5, np.float32)})

    msgs = [m for m in sim_messages(n_scans=4) if m.topic != "/lidar/points"]
    early = T0 - 5_000_000_000  # long before any pose: placed nowhere, never decoded
    msgs.append(Msg("/lidar/points", PC2, early, no_x(early)))
    for i in range(4):
        stamp = T0 + 57_000_000 + i * 100_000_000
        msgs.append(Msg("/lidar/points", PC2, stamp + 5000, no_x(stamp)))
    path = write_log(tmp_path / "nox.mcap", "mcap", msgs)
    with open_log(path) as log, pytest.raises(MessageDecodeError):
        list(posed_scans(log))


def test_a_kept_cloud_that_decodes_empty_gives_its_keyframe_back(tmp_path):
    from reader_log_fixtures import PC2, xyz_label_cloud

    from sgpr_logs.keyframes import KeyframeConfig, KeyframeFilter, Keyframer

    msgs = []
    for m in sim_messages(n_scans=6):
        if m.topic == "/lidar/points" and m.msg.header.stamp.nanosec // 100_000_000 % 10 == 2:
            stamp = m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec
            nan = np.full((200, 3), np.nan, np.float32)  # width 200, every row non-finite
            m = Msg(
                m.topic, PC2, m.log_time_ns, xyz_label_cloud(stamp, "lidar", nan, np.zeros(200, np.uint32))
            )
        msgs.append(m)
    path = write_log(tmp_path / "nan.mcap", "mcap", msgs)

    def keyframes(decode_first: bool) -> list[int]:
        kf = Keyframer(KeyframeConfig(distance_m=None, time_s=0.15))  # every other scan
        with open_log(path) as log:
            if decode_first:  # the old way: decode every cloud, then keyframe the non-empty ones
                return [
                    ps.scan.index
                    for ps in posed_scans(log)
                    if kf.accept(ps.scan.stamp_ns, ps.pose, ps.scan.index)
                ]

            out = [ps.scan.index for ps in posed_scans(log, KeyframeFilter(kf))]
            assert kf.count == len(out)
            return out

    assert keyframes(True) == keyframes(False) == [0, 3, 5]  # scan 2 is all NaN
