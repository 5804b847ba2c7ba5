"""PointCloud2 messages that used to decode silently into nonsense: bytes past the layout,
overlapping fields, absurd coordinates. The numba kernel and the numpy path must agree on each."""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pytest
from reader_log_fixtures import PC2, Msg, cloud_msg, sim_messages, write_log, xyz_label_cloud

from sgpr_logs.errors import MessageDecodeError
from sgpr_logs.reader import ReadOptions, open_log, pointcloud2
from sgpr_logs.reader.pointcloud2 import MAX_COORD_M, decode_pointcloud2


def _decoders(monkeypatch):
    """decode_pointcloud2 as the kernel runs it (where numba is installed) and with numpy only."""

    def numpy_only(msg, **kw):
        with monkeypatch.context() as m:
            m.setattr(pointcloud2, "_KERNEL", None)
            return decode_pointcloud2(msg, **kw)

    return [decode_pointcloud2, numpy_only]


def _cols(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    return {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "label": np.arange(n, dtype=np.uint32)}


def _with(msg, **changes):
    return type(msg)(**{**msg.__dict__, **changes})


# -- bytes past the layout ------------------------------------------------------------------------


def test_trailing_bytes_are_ignored_and_counted(monkeypatch):
    cols = _cols(300)
    msg = cloud_msg(1, "lidar", cols, point_step=16)
    padded = _with(msg, data=np.concatenate([msg.data, np.full(40, 0x7F, np.uint8)]))
    for decode in _decoders(monkeypatch):
        out = decode(padded)
        assert out.extra_bytes == 40
        np.testing.assert_array_equal(out.labels, cols["label"])  # the layout's part, no more
        np.testing.assert_array_equal(out.xyz, decode(msg).xyz)
        assert decode(msg).extra_bytes == 0


def test_row_padding_is_legal_with_or_without_the_last_rows_padding(monkeypatch):
    h, w = 6, 25
    cols = _cols(h * w, 1)
    msg = cloud_msg(1, "lidar", cols, height=h, row_pad=8)
    assert msg.data.size == h * msg.row_step
    short = _with(msg, data=msg.data[:-8])  # the last row's padding left out
    for decode in _decoders(monkeypatch):
        for m in (msg, short):
            out = decode(m)
            assert out.extra_bytes == 0
            np.testing.assert_array_equal(out.labels, cols["label"])


def test_trailing_bytes_warn_once_per_topic(tmp_path, caplog):
    msgs = []
    for i in range(3):
        m = xyz_label_cloud(1000 + i, "lidar", np.ones((10, 3)), np.arange(10))
        m = _with(m, data=np.concatenate([m.data, np.zeros(32, np.uint8)]))
        msgs.append(Msg("/lidar/points", PC2, 1000 + i, m))
    path = write_log(tmp_path / "pad.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions()) as log:
        scans = list(log.scans())
    assert len(scans) == 3 and all(s.num_points == 10 for s in scans)
    lines = [r.getMessage() for r in caplog.records if "more than its layout" in r.getMessage()]
    assert len(lines) == 1
    assert "/lidar/points" in lines[0] and "32 bytes" in lines[0] and "pad.mcap" in lines[0]


# -- overlapping fields -----------------------------------------------------------------------------


def _moved_field(msg, name: str, offset: int):
    fields = [
        type(f)(
            name=f.name, offset=offset if f.name == name else f.offset, datatype=f.datatype, count=f.count
        )
        for f in msg.fields
    ]
    return _with(msg, fields=fields)


@pytest.mark.parametrize(
    ("name", "offset", "pair"),
    [
        ("y", 2, ("'x'", "'y'")),
        ("z", 4, ("'y'", "'z'")),
        ("label", 9, ("'z'", "'label'")),
        ("x", 8, ("'x'", "'z'")),
    ],
)
def test_overlapping_fields_are_an_error(monkeypatch, name, offset, pair):
    msg = _moved_field(cloud_msg(1, "lidar", _cols(20), point_step=16), name, offset)
    for decode in _decoders(monkeypatch):
        with pytest.raises(MessageDecodeError) as err:
            decode(msg)
        text = err.value.one_line()
        assert "overlap" in text and all(p in text for p in pair) and "\n" not in text


def test_a_field_past_point_step_is_an_error(monkeypatch):
    msg = _moved_field(cloud_msg(1, "lidar", _cols(20), point_step=16), "label", 14)
    for decode in _decoders(monkeypatch):
        with pytest.raises(MessageDecodeError, match=r"'label'.*outside point_step 16"):
            decode(msg)


def test_overlapping_fields_in_a_log_name_the_topic(tmp_path):
    m = _moved_field(xyz_label_cloud(5, "lidar", np.ones((10, 3)), np.arange(10)), "y", 3)
    path = write_log(tmp_path / "overlap.mcap", "mcap", [Msg("/lidar/points", PC2, 5, m)])
    with open_log(path, ReadOptions()) as log, pytest.raises(MessageDecodeError) as err:
        list(log.scans())
    text = err.value.one_line()
    assert "overlap.mcap" in text and "topic /lidar/points" in text and "'x'" in text and "'y'" in text


def test_unused_fields_may_overlap(monkeypatch):
    """Only the fields read are checked: an rgb packed over intensity is the driver's business."""
    cols = _cols(10) | {"intensity": np.ones(10, np.float32)}
    msg = cloud_msg(1, "lidar", cols)
    fields = [*msg.fields, type(msg.fields[0])(name="rgb", offset=msg.fields[-1].offset, datatype=7, count=1)]
    for decode in _decoders(monkeypatch):
        assert decode(_with(msg, fields=fields)).xyz.shape == (10, 3)


# -- absurd coordinates -----------------------------------------------------------------------------


def _absurd(n: int = 5000, seed: int = 4) -> tuple[dict[str, np.ndarray], np.ndarray]:
    cols = _cols(n, seed)
    bad = np.zeros(n, dtype=bool)
    for k, (c, v) in enumerate([("x", 1e38), ("y", -3e38), ("z", 2e4), ("x", np.inf), ("y", np.nan)]):
        rows = np.arange(k, n, 97)
        cols[c][rows] = v
        bad[rows] = True
    return cols, bad


def test_absurd_coordinates_are_dropped_and_counted_without_numpy_warnings(monkeypatch):
    cols, bad = _absurd()
    msg = cloud_msg(1, "lidar", cols, point_step=16)
    clean = np.stack([cols["x"], cols["y"], cols["z"]], 1)[~bad]
    finite_bad = bad & np.isfinite(np.stack([cols["x"], cols["y"], cols["z"]], 1)).all(1)
    for decode in _decoders(monkeypatch):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no RuntimeWarning may leak from the overflow
            out = decode(msg)
        np.testing.assert_array_equal(out.xyz, clean)
        np.testing.assert_array_equal(out.labels, cols["label"][~bad])
        assert out.dropped == int(bad.sum()) and out.out_of_range == int(finite_bad.sum()) > 0
        assert np.abs(out.xyz).max() <= MAX_COORD_M


def test_absurd_coordinates_warn_once_per_topic_with_the_count(tmp_path, caplog):
    cols, bad = _absurd(400)
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], 1)
    far = int((bad & np.isfinite(xyz).all(1)).sum())
    msgs = [
        Msg("/lidar/points", PC2, 10 + i, xyz_label_cloud(10 + i, "lidar", xyz, cols["label"]))
        for i in range(3)
    ]
    path = write_log(tmp_path / "far.mcap", "mcap", msgs)
    with caplog.at_level(logging.WARNING), open_log(path, ReadOptions()) as log:
        scans = list(log.scans())
    assert all(s.num_points == int((~bad).sum()) for s in scans)
    lines = [r.getMessage() for r in caplog.records if "farther than" in r.getMessage()]
    assert len(lines) == 1
    assert f"{far} points farther than 10000 m from the sensor" in lines[0] and "/lidar/points" in lines[0]


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_absurd_points_do_not_change_the_graphs(tmp_path):
    """The same drive with and without 1e38 / inf / 2e4 m points gives the same keyframes and graphs."""
    from sgpr_logs.pipeline import run_detection

    def drive(name: str, spoil: bool):
        msgs = []
        for m in sim_messages(n_scans=8, points=300):
            if m.topic == "/lidar/points" and spoil:
                out = decode_pointcloud2(m.msg)
                xyz, labels = out.xyz, out.labels
                extra = np.array([[1e38, 0, 0], [0, -1e38, 1], [np.inf, 0, 0], [2e4, 1, 1]], np.float32)
                labels = np.r_[labels, np.full(4, 10, np.uint32)]
                m = Msg(
                    m.topic,
                    m.msgtype,
                    m.log_time_ns,
                    xyz_label_cloud(pointcloud2.header_stamp_ns(m.msg), "lidar", np.r_[xyz, extra], labels),
                )
            msgs.append(m)
        return write_log(tmp_path / name, "mcap", msgs)

    a = run_detection(drive("clean.mcap", False), write=False)
    b = run_detection(drive("spoiled.mcap", True), write=False)
    cols = ["stamp_ns", "nodes", "points"]
    assert len(a.keyframes) >= 2
    assert a.keyframes[cols].equals(b.keyframes[cols])
