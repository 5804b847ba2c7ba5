"""Labels from a second topic, matched by header stamp and point count, streamed."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from reader_log_fixtures import PC2, Msg, cloud_msg, write_log, xyz_label_cloud

from sgpr_logs.errors import LabelError
from sgpr_logs.reader import ReadOptions, open_log

T0 = 1_700_000_000_000_000_000
DT = 100_000_000


def _pair(i: int, n: int = 50, label_n: int | None = None, label_delay: int = 3_000_000):
    rng = np.random.default_rng(i)
    xyz = rng.normal(0, 5, (n, 3)).astype(np.float32)
    xyz[i % n, 1] = np.nan  # one NaN row per cloud: its label must go too
    labels = (np.arange(label_n or n) + 1000 * i).astype(np.uint32)
    stamp = T0 + i * DT
    cloud = Msg("/points", PC2, stamp + 1_000_000, xyz_label_cloud(stamp, "lidar", xyz))
    lab = Msg("/labels", PC2, stamp + label_delay, cloud_msg(stamp, "lidar", {"label": labels}))
    return cloud, lab, xyz, labels


def test_label_topic_matched_by_stamp_with_nan_rows_dropped(tmp_path):
    msgs, expect = [], []
    for i in range(6):
        # Label clouds come late (after the next cloud) for odd i: the window absorbs that.
        cloud, lab, xyz, labels = _pair(i, label_delay=150_000_000 if i % 2 else 2_000_000)
        msgs += [cloud, lab]
        expect.append((xyz, labels))
    path = write_log(tmp_path / "l.mcap", "mcap", msgs)
    with open_log(path, ReadOptions(label_topic="/labels")) as log:
        assert log.roles.cloud_topic == "/points"
        scans = list(log.scans())
    assert [s.index for s in scans] == list(range(6))
    for s, (xyz, labels) in zip(scans, expect, strict=True):
        keep = np.isfinite(xyz).all(1)
        np.testing.assert_array_equal(s.xyz, xyz[keep])
        np.testing.assert_array_equal(s.labels, labels[keep])


def test_label_count_mismatch_names_both_topics_and_stamp(tmp_path):
    msgs = []
    for i in range(3):
        cloud, lab, _, _ = _pair(i, label_n=49 if i == 1 else None)
        msgs += [cloud, lab]
    path = write_log(tmp_path / "m.mcap", "mcap", msgs)
    with open_log(path, ReadOptions(label_topic="/labels")) as log, pytest.raises(LabelError) as err:
        list(log.scans())
    text = str(err.value)
    assert (
        "/labels" in text and "/points" in text and str(T0 + DT) in text and "49 labels for 50 points" in text
    )


def test_missing_label_cloud_is_dropped_with_one_warning(tmp_path, caplog):
    msgs = []
    for i in range(12):
        cloud, lab, _, _ = _pair(i)
        msgs += [cloud] if i in (2, 5, 11) else [cloud, lab]  # 11: the last cloud, at the end of the log
    path = write_log(tmp_path / "x.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions(label_topic="/labels")) as log:
        scans = list(log.scans())
    assert [s.stamp_ns for s in scans] == [T0 + i * DT for i in range(12) if i not in (2, 5, 11)]
    drops = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(drops) == 1
    assert "3 of 12 clouds on /points" in drops[0] and "/labels" in drops[0]
    assert f"first at stamp {T0 + 2 * DT} ns" in drops[0]


def test_no_cloud_matching_any_label_cloud_is_an_error(tmp_path):
    msgs = []
    for i in range(3):
        cloud, lab, _, _ = _pair(i)
        lab.msg = cloud_msg(T0 + 7 + i, "lidar", {"label": np.arange(50, dtype=np.uint32)})
        msgs += [cloud, lab]
    path = write_log(tmp_path / "n.mcap", "mcap", msgs)
    with open_log(path, ReadOptions(label_topic="/labels")) as log, pytest.raises(LabelError) as err:
        list(log.scans())
    assert f"at stamp {T0} ns: no label cloud" in str(err.value) and "--label-topic" in str(err.value)


def test_repeated_cloud_stamp_keeps_the_first_with_a_warning(tmp_path, caplog):
    msgs = []
    for i in range(3):
        cloud, lab, _, _ = _pair(i)
        msgs += [cloud, lab]
    # A second cloud with the stamp of cloud 1 (before its label cloud arrives), other points.
    late = xyz_label_cloud(T0 + DT, "lidar", np.full((50, 3), 9.0, np.float32))
    msgs.append(Msg("/points", PC2, T0 + DT + 2_000_000, late))
    path = write_log(tmp_path / "r.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions(label_topic="/labels")) as log:
        scans = list(log.scans())
    assert [s.stamp_ns for s in scans] == [T0, T0 + DT, T0 + 2 * DT]
    assert not (scans[1].xyz == 9.0).all()
    assert any("more than one message with stamp" in r.getMessage() for r in caplog.records)


def test_label_field_option_and_missing_named_field(tmp_path):
    xyz = np.zeros((4, 3), np.float32)
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "semantic": np.array([1, 2, 3, 4], np.uint16)}
    path = write_log(tmp_path / "f.mcap", "mcap", [Msg("/p", PC2, T0, cloud_msg(T0, "l", cols))])
    with open_log(path, ReadOptions(label_field="semantic")) as log:
        assert next(log.scans()).labels.tolist() == [1, 2, 3, 4]
    with open_log(path) as log:
        assert next(log.scans()).labels is None
    with (
        open_log(path, ReadOptions(label_field="sem")) as log,
        pytest.raises(LabelError, match="--label-field"),
    ):
        next(log.scans())
