"""The compiled PointCloud2 kernel gives bit for bit what the numpy path gives, on every layout it takes."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from reader_log_fixtures import cloud_msg

from sgpr_logs.reader import pointcloud2
from sgpr_logs.reader import pointcloud2_kernel as kernel  # numba is required: no skip
from sgpr_logs.reader.pointcloud2 import decode_pointcloud2


@pytest.fixture
def calls(monkeypatch) -> list[int]:
    """Counts the kernel's runs (so a test knows the compiled path decoded, not the fallback)."""
    seen: list[int] = []
    real = kernel.decode_points

    def spy(*args):
        out = real(*args)
        seen.append(out is not None)
        return out

    monkeypatch.setattr(kernel, "decode_points", spy)
    return seen


def _numpy_decode(monkeypatch, msg, **kw):
    with monkeypatch.context() as m:
        m.setattr(pointcloud2, "_KERNEL", None)
        return decode_pointcloud2(msg, **kw)


def _assert_same(a, b) -> None:
    assert a.xyz.shape == b.xyz.shape and a.xyz.dtype == b.xyz.dtype == np.float32
    np.testing.assert_array_equal(a.xyz.view(np.uint32), b.xyz.view(np.uint32))  # bit for bit (-0.0 too)
    assert a.xyz.flags.c_contiguous and a.xyz.flags.writeable
    if b.labels is None:
        assert a.labels is None
    else:
        assert a.labels.dtype == b.labels.dtype == np.uint32
        np.testing.assert_array_equal(a.labels, b.labels)
    assert (a.dropped, a.out_of_range, a.extra_bytes) == (b.dropped, b.out_of_range, b.extra_bytes)
    assert (a.frame_id, a.stamp_ns) == (b.frame_id, b.stamp_ns)


def _columns(n: int, rng: np.random.Generator, label_dtype=None) -> dict[str, np.ndarray]:
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    bad = rng.random(n)
    xyz[bad < 0.05, 0] = np.nan
    xyz[(bad >= 0.05) & (bad < 0.07), 1] = np.inf
    xyz[(bad >= 0.07) & (bad < 0.08), 2] = -np.inf
    xyz[(bad >= 0.08) & (bad < 0.09)] = 3e38  # finite coordinates whose sum overflows: dropped by both
    xyz[(bad >= 0.09) & (bad < 0.10), 1] = -0.0
    xyz[(bad >= 0.10) & (bad < 0.11), 0] = 1e38  # finite, absurd: dropped and counted by both
    xyz[(bad >= 0.11) & (bad < 0.12), 2] = -2e4  # beyond MAX_COORD_M
    xyz[(bad >= 0.12) & (bad < 0.13)] = [0, -1e4, 0]  # on the bound: kept
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    if label_dtype is not None:
        info = np.iinfo(label_dtype)
        cols["label"] = rng.integers(info.min, info.max, n, endpoint=True).astype(label_dtype)
    return cols


LAYOUTS = [
    # (point_step or None for packed, offsets or None for in order)
    (None, None),  # 12/13/14/16 bytes, packed
    (32, {"x": 0, "y": 4, "z": 8, "label": 20}),  # a driver's padded point
    (48, {"x": 16, "y": 20, "z": 24, "label": 40}),
    (24, {"z": 0, "x": 8, "y": 4, "label": 13}),  # fields out of order, label unaligned
    (19, {"x": 1, "y": 5, "z": 9, "label": 14}),  # every field unaligned, odd point_step
]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("label_dtype", [None, np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32])
def test_same_rows_as_numpy_on_every_layout(monkeypatch, calls, layout, label_dtype):
    step, offsets = layout
    rng = np.random.default_rng([step or 0, 0 if label_dtype is None else np.dtype(label_dtype).num])
    cols = _columns(5000, rng, label_dtype)
    offs = None if offsets is None else {k: v for k, v in offsets.items() if k in cols}
    msg = cloud_msg(7, "lidar", cols, point_step=step, offsets=offs)
    got = decode_pointcloud2(msg)
    assert calls == [True]
    want = _numpy_decode(monkeypatch, msg)
    _assert_same(got, want)
    assert 0 < got.dropped < 5000
    xyz = np.c_[cols["x"], cols["y"], cols["z"]].astype(np.float64)
    absurd = np.isfinite(xyz).all(1) & (np.linalg.norm(np.where(np.isfinite(xyz), xyz, 0), axis=1) > 1e4)
    assert got.out_of_range == int(absurd.sum()) > 0
    assert (np.abs(got.xyz) <= 1e4).all() and (got.xyz == -1e4).any()


def test_ros_numpy_15_byte_packing(monkeypatch, calls):
    rng = np.random.default_rng(1)
    cols = _columns(100, rng) | {c: rng.integers(0, 255, 100).astype(np.uint8) for c in "rgb"}
    msg = cloud_msg(1, "f", cols)
    assert msg.point_step == 15
    _assert_same(decode_pointcloud2(msg), _numpy_decode(monkeypatch, msg))
    assert calls == [True]


@pytest.mark.parametrize("shift", [1, 2, 3])
def test_message_bytes_at_an_unaligned_address(monkeypatch, calls, shift):
    """Message data starts anywhere inside a chunk, so the buffer itself is not aligned."""
    cols = _columns(1000, np.random.default_rng(shift), np.uint32)
    msg = cloud_msg(1, "f", cols, offsets={"x": 0, "y": 4, "z": 8, "label": 12}, point_step=16)
    raw = np.frombuffer(b"\0" * shift + msg.data.tobytes(), dtype=np.uint8)[shift:]
    assert raw.ctypes.data % 4 != 0 or shift % 4 == 0
    moved = type(msg)(**{**msg.__dict__, "data": raw})
    _assert_same(decode_pointcloud2(moved), _numpy_decode(monkeypatch, msg))
    assert calls == [True]


def test_organised_cloud_with_row_padding(monkeypatch, calls):
    h, w = 8, 50
    cols = _columns(h * w, np.random.default_rng(2), np.uint16)
    msg = cloud_msg(1, "f", cols, height=h, row_pad=6, point_step=20)
    assert msg.row_step == w * 20 + 6
    _assert_same(decode_pointcloud2(msg), _numpy_decode(monkeypatch, msg))
    assert calls == [True]


def test_labels_from_a_label_topic(monkeypatch, calls):
    cols = _columns(300, np.random.default_rng(3), np.uint32)  # the topic's labels win over the field
    msg = cloud_msg(1, "f", cols)
    for labels in (np.arange(300, dtype=np.uint32) * 7, np.arange(300, dtype=np.int64) - 150):
        _assert_same(decode_pointcloud2(msg, labels=labels), _numpy_decode(monkeypatch, msg, labels=labels))
    assert calls == [True, True]


def test_all_rows_bad_and_empty_cloud(monkeypatch, calls):
    cols = _columns(64, np.random.default_rng(4), np.uint32)
    cols["y"][:] = np.nan
    msg = cloud_msg(1, "f", cols)
    got = decode_pointcloud2(msg)
    _assert_same(got, _numpy_decode(monkeypatch, msg))
    assert got.xyz.shape == (0, 3) and got.dropped == 64
    empty = cloud_msg(1, "f", {c: np.zeros(0, np.float32) for c in "xyz"} | {"label": np.zeros(0, np.uint32)})
    _assert_same(decode_pointcloud2(empty), _numpy_decode(monkeypatch, empty))


def test_layouts_the_kernel_leaves_to_numpy(monkeypatch, calls):
    rng = np.random.default_rng(5)
    f64 = {c: rng.normal(size=20) for c in "xyz"}
    big = _columns(20, rng, np.uint32)
    for msg in (cloud_msg(1, "f", f64), cloud_msg(1, "f", big, bigendian=True)):
        _assert_same(decode_pointcloud2(msg), _numpy_decode(monkeypatch, msg))
    assert calls == []


def test_numba_is_required_and_its_kernel_is_used():
    """numba is a dependency, not an option: the reader loads the kernel and never hides its absence."""
    assert pointcloud2._kernel_module() is kernel


def test_kernel_runs_without_a_writable_cache_directory(tmp_path):
    """No cache locator (read-only install, no writable home): numba compiles in the process."""
    code = (
        "import numpy as np\n"
        "from numba.core import caching\n"
        "caching.CacheImpl._locator_classes = []\n"
        "from sgpr_logs.reader import pointcloud2_kernel as k\n"
        "assert k._kernel._cache.__class__.__name__ == 'NullCache'\n"
        "pts = np.array([[1, 2, 3, 9], [np.nan, 0, 0, 8]], '<f4')\n"
        "pts[:, 3] = pts[:, 3].astype('<u4').view('<f4')\n"
        "buf = pts.view(np.uint8).reshape(-1)\n"
        "xyz, lab, far = k.decode_points(buf, 2, 16, (0, 4, 8), 12, k.U32, None, 1e4)\n"
        "assert xyz.tolist() == [[1, 2, 3]] and lab.tolist() == [9] and far == 0, (xyz, lab)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert done.returncode == 0, done.stderr


def test_a_kernel_that_fails_to_compile_falls_back_to_numpy(monkeypatch, caplog):
    from numba.core.errors import TypingError

    def broken(*args):
        raise TypingError("no compiler here")

    monkeypatch.setattr(kernel, "_kernel", broken)
    monkeypatch.setattr(kernel, "_broken", False)
    cols = _columns(80, np.random.default_rng(7), np.uint16)
    msg = cloud_msg(1, "f", cols)
    got = decode_pointcloud2(msg)
    again = decode_pointcloud2(msg)  # not retried: one warning
    want = _numpy_decode(monkeypatch, msg)
    _assert_same(got, want)
    _assert_same(again, want)
    assert kernel._broken and caplog.text.count("decoding with numpy") == 1
