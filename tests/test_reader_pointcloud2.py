"""PointCloud2 layouts: every datatype, padding, unaligned packing, big-endian, organised, NaN rows."""

from __future__ import annotations

import numpy as np
import pytest
from reader_log_fixtures import cloud_msg

from sgpr_logs.errors import LabelError, MessageDecodeError
from sgpr_logs.reader.pointcloud2 import decode_label_cloud, decode_pointcloud2

RNG = np.random.default_rng(3)


def _xyz(n: int, dtype=np.float32) -> dict[str, np.ndarray]:
    a = RNG.normal(0, 5, size=(n, 3)).astype(dtype)
    return {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2]}


def test_padding_in_point_step_and_field_offsets():
    cols = _xyz(50) | {"label": RNG.integers(0, 1 << 20, 50).astype(np.uint32)}
    msg = cloud_msg(1, "lidar", cols, offsets={"x": 0, "y": 4, "z": 8, "label": 20}, point_step=48)
    out = decode_pointcloud2(msg)
    np.testing.assert_array_equal(out.xyz, np.stack([cols["x"], cols["y"], cols["z"]], 1))
    np.testing.assert_array_equal(out.labels, cols["label"])
    assert out.xyz.dtype == np.float32 and out.labels.dtype == np.uint32


def test_unaligned_packing_like_ros_numpy():
    cols = _xyz(100) | {"r": np.arange(100, dtype=np.uint8), "g": np.zeros(100, np.uint8)}
    cols["b"] = np.full(100, 7, np.uint8)
    msg = cloud_msg(1, "f", cols)
    assert msg.point_step == 15
    out = decode_pointcloud2(msg)
    assert out.xyz.shape == (100, 3)
    np.testing.assert_array_equal(out.xyz[:, 1], cols["y"])


@pytest.mark.parametrize("bigendian", [False, True])
def test_big_endian_cloud(bigendian):
    cols = _xyz(20, np.float64) | {"label": np.arange(20, dtype=np.uint16) * 1000}
    msg = cloud_msg(1, "f", cols, bigendian=bigendian)
    out = decode_pointcloud2(msg)
    np.testing.assert_allclose(out.xyz, np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float32))
    np.testing.assert_array_equal(out.labels, np.arange(20) * 1000)
    # Reading big-endian bytes as little-endian would give different numbers.
    if bigendian:
        wrong = np.frombuffer(bytes(msg.data), dtype="<f8", count=1)[0]
        assert not np.isclose(wrong, cols["x"][0])


@pytest.mark.parametrize(
    "dtype", [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64]
)
def test_every_datatype_for_xyz(dtype):
    v = np.arange(12, dtype=dtype).reshape(4, 3)
    msg = cloud_msg(1, "f", {"x": v[:, 0], "y": v[:, 1], "z": v[:, 2]})
    np.testing.assert_array_equal(decode_pointcloud2(msg).xyz, v.astype(np.float32))


@pytest.mark.parametrize("dtype", [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32])
def test_every_integer_type_for_labels(dtype):
    cols = _xyz(5) | {"label": np.arange(5, dtype=dtype)}
    assert decode_pointcloud2(cloud_msg(1, "f", cols)).labels.tolist() == [0, 1, 2, 3, 4]


def test_float_label_field_is_label_error():
    cols = _xyz(5) | {"label": np.arange(5, dtype=np.float32)}
    with pytest.raises(LabelError, match="--label-field"):
        decode_pointcloud2(cloud_msg(1, "f", cols))


def test_nan_and_inf_rows_dropped_from_xyz_and_labels():
    cols = _xyz(10) | {"label": np.arange(10, dtype=np.uint32)}
    cols["x"][2] = np.nan
    cols["z"][5] = np.inf
    cols["y"][7] = -np.inf
    out = decode_pointcloud2(cloud_msg(1, "f", cols))
    assert out.dropped == 3
    assert out.labels.tolist() == [0, 1, 3, 4, 6, 8, 9]
    np.testing.assert_array_equal(out.xyz[:, 0], cols["x"][[0, 1, 3, 4, 6, 8, 9]])
    assert np.isfinite(out.xyz).all()


def test_organised_cloud_with_row_padding():
    h, w = 4, 6
    cols = _xyz(h * w) | {"label": np.arange(h * w, dtype=np.uint32)}
    cols["x"][w + 1] = np.nan  # a hole in row 1, as organised clouds have
    msg = cloud_msg(1, "f", cols, height=h, row_pad=9)
    assert msg.height == 4 and msg.row_step == w * msg.point_step + 9
    out = decode_pointcloud2(msg)
    assert out.xyz.shape == (h * w - 1, 3)
    expected = np.delete(np.arange(h * w), w + 1)
    np.testing.assert_array_equal(out.labels, expected)
    np.testing.assert_array_equal(out.xyz[:, 2], cols["z"][expected])


def test_empty_cloud():
    msg = cloud_msg(
        1, "f", {"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32), "z": np.zeros(0, np.float32)}
    )
    out = decode_pointcloud2(msg)
    assert out.xyz.shape == (0, 3) and out.xyz.dtype == np.float32
    # With a label field after x, y, z (its offset lies past the empty buffer).
    cols = {c: np.zeros(0, np.float32) for c in "xyz"} | {"label": np.zeros(0, np.uint32)}
    out = decode_pointcloud2(cloud_msg(1, "f", cols, point_step=32))
    assert out.xyz.shape == (0, 3) and out.labels.shape == (0,) and out.labels.dtype == np.uint32


def test_layout_errors():
    msg = cloud_msg(1, "f", _xyz(10))
    short = type(msg)(**{**msg.__dict__, "data": msg.data[:-5]})
    with pytest.raises(MessageDecodeError, match="needs"):
        decode_pointcloud2(short)
    no_z = cloud_msg(1, "f", {"x": np.zeros(3, np.float32), "y": np.zeros(3, np.float32)})
    with pytest.raises(MessageDecodeError, match="no field z"):
        decode_pointcloud2(no_z)


def test_named_label_field_and_missing_one():
    cols = _xyz(4) | {"sem": np.array([1, 2, 3, 4], np.uint16)}
    msg = cloud_msg(1, "f", cols)
    assert decode_pointcloud2(msg).labels is None  # default name absent: no labels
    assert decode_pointcloud2(msg, "sem").labels.tolist() == [1, 2, 3, 4]
    with pytest.raises(LabelError, match="no field 'class'"):
        decode_pointcloud2(msg, "class", require_label=True)


def test_label_cloud_with_single_field():
    msg = cloud_msg(1, "f", {"l": np.array([5, 6], np.uint32)})
    assert decode_label_cloud(msg, "label").tolist() == [5, 6]


def test_decoded_arrays_are_writable_copies():
    cols = _xyz(8) | {"label": np.arange(8, dtype=np.uint32)}
    msg = cloud_msg(1, "f", cols)  # point_step 16: x, y, z contiguous
    out = decode_pointcloud2(msg)
    assert out.xyz.flags.writeable and out.xyz.flags.c_contiguous
    out.xyz[0, 0] = 123.0
    out.labels[0] = 9
    again = decode_pointcloud2(msg)
    assert again.xyz[0, 0] == cols["x"][0] and again.labels[0] == 0


@pytest.mark.parametrize("bigendian", [False, True])
def test_nan_rows_across_block_boundaries(bigendian):
    from sgpr_logs.reader.pointcloud2 import BLOCK

    n = 3 * BLOCK + 17
    cols = _xyz(n) | {"label": np.arange(n, dtype=np.uint32)}
    bad = [0, BLOCK - 1, BLOCK, 2 * BLOCK + 5, n - 1]
    for k, i in enumerate(bad):
        cols["xyz"[k % 3]][i] = np.nan if k % 2 else np.inf
    # The last block has one bad row; the third has a run of bad rows at its start.
    cols["y"][BLOCK * 2 : BLOCK * 2 + 3] = np.nan
    msg = cloud_msg(
        1, "f", cols, offsets={"x": 0, "y": 4, "z": 8, "label": 24}, point_step=32, bigendian=bigendian
    )
    out = decode_pointcloud2(msg)
    keep = np.ones(n, bool)
    keep[bad] = False
    keep[BLOCK * 2 : BLOCK * 2 + 3] = False
    np.testing.assert_array_equal(out.labels, np.flatnonzero(keep))
    np.testing.assert_array_equal(out.xyz, np.stack([cols["x"], cols["y"], cols["z"]], 1)[keep])
    assert out.dropped == n - keep.sum() and out.xyz.dtype == np.float32 and out.xyz.dtype.isnative
