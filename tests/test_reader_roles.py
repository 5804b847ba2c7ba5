"""Topic roles: automatic when unambiguous, a one-line TopicError naming candidates and option otherwise."""

from __future__ import annotations

import numpy as np
import pytest
from reader_log_fixtures import (
    ODOM,
    PC2,
    POSE,
    Msg,
    T,
    header,
    odom_msg,
    sim_messages,
    write_log,
    xyz_label_cloud,
)

from sgpr_logs.errors import TopicError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.reader.containers import TopicInfo
from sgpr_logs.reader.topic_roles import looks_like_ground_truth, resolve_roles

T0 = 1_700_000_000_000_000_000


def _topics(*items: tuple[str, str, int]) -> dict[str, TopicInfo]:
    return {n: TopicInfo(n, t, c) for n, t, c in items}


def test_ground_truth_names():
    for name in ("/ground_truth/odom", "/groundtruth", "/gt/odom", "/odom_gt", "/Ground_Truth"):
        assert looks_like_ground_truth(name), name
    for name in ("/odom", "/tgt_pose", "/lidar/points", "/gtx"):
        assert not looks_like_ground_truth(name), name


def test_no_cloud_topic(tmp_path):
    msgs = [m for m in sim_messages(n_scans=2) if m.topic != "/lidar/points"]
    path = write_log(tmp_path / "poses.mcap", "mcap", msgs)
    with pytest.raises(TopicError) as err:
        open_log(path)
    text = str(err.value)
    assert "no PointCloud2 topic" in text and "/odom (nav_msgs/Odometry, " in text and "--cloud-topic" in text
    assert "\n" not in text


def test_two_cloud_topics_list_both_with_counts(tmp_path):
    msgs = sim_messages(n_scans=3)
    msgs += [
        Msg("/front/points", PC2, T0 + i, xyz_label_cloud(T0 + i, "front", np.zeros((5, 3), np.float32)))
        for i in range(2)
    ]
    path = write_log(tmp_path / "two.mcap", "mcap", msgs)
    with pytest.raises(TopicError) as err:
        open_log(path)
    text = str(err.value)
    assert "/front/points (sensor_msgs/PointCloud2, 2)" in text
    assert "/lidar/points (sensor_msgs/PointCloud2, 3)" in text
    assert text.endswith("(use --cloud-topic)")
    with open_log(path, ReadOptions(cloud_topic="/front/points")) as log:
        assert [s.frame_id for s in log.scans()] == ["front", "front"]
    # strict=False keeps the ambiguity for `info`
    with open_log(path, strict=False) as log:
        assert log.role_error is not None and "--cloud-topic" in log.info().to_text()


def test_wrong_topic_names_are_errors_even_when_not_strict(tmp_path):
    path = write_log(tmp_path / "s.mcap", "mcap", sim_messages(n_scans=1))
    with pytest.raises(TopicError, match=r"topic /nope: not in the log; PointCloud2 topics: /lidar/points"):
        open_log(path, ReadOptions(cloud_topic="/nope"), strict=False)
    with pytest.raises(TopicError, match=r"/odom: is nav_msgs/Odometry, not sensor_msgs/PointCloud2"):
        open_log(path, ReadOptions(cloud_topic="/odom"))
    with pytest.raises(TopicError, match="--pose-topic"):
        open_log(path, ReadOptions(pose_topic="/lidar/points"))
    with pytest.raises(TopicError, match="--gt-topic"):
        open_log(path, ReadOptions(gt_topic="/missing"))


def test_pose_roles():
    opts = ReadOptions()
    base = [("/c", PC2, 5)]
    r = resolve_roles(_topics(*base, ("/odom", ODOM, 9), ("/gt/odom", ODOM, 9)), opts)
    assert (r.pose_source, r.pose_topic, r.gt_topic) == ("topic", "/odom", "/gt/odom")
    r = resolve_roles(_topics(*base, ("/tf", "tf2_msgs/msg/TFMessage", 9)), opts)
    assert (r.pose_source, r.pose_topic, r.tf_topics) == ("tf", None, ("/tf",))
    r = resolve_roles(_topics(*base, ("/ground_truth", ODOM, 9)), opts)
    assert (r.pose_topic, r.gt_topic) == ("/ground_truth", "/ground_truth")
    r = resolve_roles(_topics(*base), opts)
    assert r.pose_source == "none" and r.gt_source == "none"
    with pytest.raises(TopicError, match=r"2 pose topics.*/amcl_pose.*/odom.*--pose-topic"):
        resolve_roles(_topics(*base, ("/odom", ODOM, 9), ("/amcl_pose", POSE, 3)), opts)
    r = resolve_roles(
        _topics(*base, ("/odom", ODOM, 9), ("/amcl_pose", POSE, 3)), ReadOptions(pose_topic="/odom")
    )
    assert r.pose_topic == "/odom"
    r = resolve_roles(_topics(*base, ("/tf", "tf2_msgs/msg/TFMessage", 9)), ReadOptions(pose_topic="/tf"))
    assert r.pose_source == "tf"
    r = resolve_roles(_topics(*base, ("/odom", ODOM, 9)), ReadOptions(pose_file="p.txt", gt_file="g.txt"))
    assert (r.pose_source, r.gt_source) == ("file", "file")


def test_label_topic_is_not_a_cloud_candidate():
    topics = _topics(("/points", PC2, 5), ("/labels", PC2, 5))
    with pytest.raises(TopicError, match="--cloud-topic"):
        resolve_roles(topics, ReadOptions())
    r = resolve_roles(topics, ReadOptions(label_topic="/labels"))
    assert (r.cloud_topic, r.label_topic) == ("/points", "/labels")
    with pytest.raises(TopicError, match="--label-topic"):
        resolve_roles(topics, ReadOptions(cloud_topic="/points", label_topic="/points"))


def test_pose_stamped_child_is_unnamed(tmp_path):
    msgs = [m for m in sim_messages(n_scans=2) if m.topic == "/lidar/points"]
    for k in range(20):
        stamp = T0 + k * 20_000_000
        pose = odom_msg(stamp, "world", "x", np.eye(4)).pose.pose
        msgs.append(Msg("/pose", POSE, stamp, T[POSE](header=header(stamp, "world"), pose=pose)))
    path = write_log(tmp_path / "ps.mcap", "mcap", msgs)
    with open_log(path) as log:
        samples = list(log.pose_samples(["/pose"]))
    assert len(samples) == 20 and samples[0].parent_frame == "world" and samples[0].child_frame == ""


def test_empty_topics_play_no_role_unless_named():
    tfm = "tf2_msgs/msg/TFMessage"
    topics = _topics(
        ("/c", PC2, 5),
        ("/c_raw", PC2, 0),
        ("/odom", ODOM, 9),
        ("/amcl_pose", POSE, 0),
        ("/gt/odom", ODOM, 0),
        ("/tf", tfm, 0),
    )
    r = resolve_roles(topics, ReadOptions())
    assert (r.cloud_topic, r.pose_topic, r.gt_source, r.tf_topics) == ("/c", "/odom", "none", ())
    only_empty_tf = _topics(("/c", PC2, 5), ("/tf", tfm, 0))
    assert resolve_roles(only_empty_tf, ReadOptions()).pose_source == "none"
    for opts, option in (
        (ReadOptions(cloud_topic="/c_raw"), "--cloud-topic"),
        (ReadOptions(pose_topic="/amcl_pose"), "--pose-topic"),
        (ReadOptions(pose_topic="/tf"), "--pose-topic"),
        (ReadOptions(gt_topic="/gt/odom"), "--gt-topic"),
    ):
        with pytest.raises(TopicError) as err:
            resolve_roles(topics, opts)
        assert "has no messages" in str(err.value) and str(err.value).endswith(f"(use {option})")
    with pytest.raises(TopicError, match="no PointCloud2 topic with messages"):
        resolve_roles(_topics(("/c", PC2, 0), ("/odom", ODOM, 3)), ReadOptions())
    # An index that counts nothing (all zero) says nothing about emptiness: topics still count.
    unknown = _topics(("/c", PC2, 0), ("/odom", ODOM, 0))
    r = resolve_roles(unknown, ReadOptions())
    assert (r.cloud_topic, r.pose_topic) == ("/c", "/odom")
