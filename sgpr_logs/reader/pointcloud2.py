"""`sensor_msgs/PointCloud2` decoded from its declared field layout with numpy views.

One structured dtype (names, offsets, itemsize = point_step, byte order from is_bigendian)
covers every datatype, padding and unaligned packing; no per-point Python work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgpr_logs.errors import LabelError, MessageDecodeError

# sensor_msgs/PointField datatype constants.
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
DATATYPE_NAMES: dict[int, str] = {
    1: "int8",
    2: "uint8",
    3: "int16",
    4: "uint16",
    5: "int32",
    6: "uint32",
    7: "float32",
    8: "float64",
}
DEFAULT_LABEL_FIELD = "label"
BLOCK = 4096  # points per block: 128 KB of 32-byte points, within L2


@dataclass(frozen=True)
class CloudField:
    name: str
    offset: int
    datatype: int
    count: int

    @property
    def type_name(self) -> str:
        return DATATYPE_NAMES.get(self.datatype, f"unknown({self.datatype})")


@dataclass(frozen=True)
class DecodedCloud:
    """xyz float32 (N, 3) and labels (N,) uint32 or None, finite rows only; `dropped` rows were not."""

    xyz: np.ndarray
    labels: np.ndarray | None
    dropped: int
    frame_id: str
    stamp_ns: int


def cloud_fields(msg) -> list[CloudField]:
    return [CloudField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]


def header_stamp_ns(msg) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _field_dtype(msg, names: list[str]) -> np.dtype:
    by_name: dict[str, CloudField] = {}
    for f in cloud_fields(msg):
        by_name.setdefault(f.name, f)
    order = ">" if msg.is_bigendian else "<"
    point_step = int(msg.point_step)
    formats, offsets = [], []
    for name in names:
        f = by_name[name]
        code = DATATYPES.get(f.datatype)
        if code is None:
            raise MessageDecodeError(f"PointCloud2 field {name!r} has unknown datatype {f.datatype}")
        fmt = np.dtype(order + code)
        size = fmt.itemsize * max(f.count, 1)
        if f.offset < 0 or f.offset + size > point_step:
            raise MessageDecodeError(
                f"PointCloud2 field {name!r} (offset {f.offset}, {size} bytes) "
                f"lies outside point_step {point_step}"
            )
        formats.append(fmt if f.count <= 1 else (fmt, (f.count,)))
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _point_bytes(msg) -> tuple[np.ndarray, int]:
    """The point records as one contiguous uint8 buffer (row padding removed) and the point count."""
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    n = width * height
    data = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    data = data.reshape(-1).view(np.uint8)
    if n == 0:
        return data[:0], 0
    if point_step <= 0:
        raise MessageDecodeError(f"PointCloud2 point_step is {point_step} for {n} points")
    line = width * point_step
    if row_step < line:
        row_step = line  # some writers leave row_step unset; rows are then packed
    need = (height - 1) * row_step + line
    if data.size < need:
        raise MessageDecodeError(
            f"PointCloud2 data holds {data.size} bytes, its layout ({height}x{width}, "
            f"point_step {point_step}, row_step {row_step}) needs {need}"
        )
    if row_step == line or height == 1:
        return data[: n * point_step], n
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, line), strides=(row_step, 1))
    return np.ascontiguousarray(rows).reshape(-1), n


def point_records(msg, names: list[str]) -> np.ndarray:
    """A structured (N,) view of the named fields."""
    buf, n = _point_bytes(msg)
    dtype = _field_dtype(msg, names)
    if n == 0:
        return np.zeros(0, dtype=dtype)
    return np.frombuffer(buf, dtype=dtype, count=n)


def _xyz_view(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) x, y, z: a strided view when they sit side by side with one type (and the same bytes
    as one opaque (N,) field, which numpy gathers fast), else a float32 copy and None."""
    by_name = {}
    for f in cloud_fields(msg):
        by_name.setdefault(f.name, f)
    x, y, z = by_name["x"], by_name["y"], by_name["z"]
    code = DATATYPES.get(x.datatype)
    size = np.dtype(code).itemsize if code else 0
    packed = (
        code is not None
        and x.datatype == y.datatype == z.datatype
        and max(x.count, y.count, z.count) <= 1
        and y.offset == x.offset + size
        and z.offset == x.offset + 2 * size
        and x.offset >= 0
        and x.offset + 3 * size <= int(msg.point_step)
    )
    if not packed:
        records = point_records(msg, ["x", "y", "z"])
        xyz = np.empty((records.shape[0], 3), dtype=np.float32)
        for i, c in enumerate("xyz"):
            col = records[c]
            xyz[:, i] = col[:, 0] if col.ndim > 1 else col
        return xyz, None
    buf, n = _point_bytes(msg)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32), None
    order = ">" if msg.is_bigendian else "<"
    step = int(msg.point_step)
    typed = np.dtype(
        {"names": ["p"], "formats": [(order + code, (3,))], "offsets": [x.offset], "itemsize": step}
    )
    opaque = np.dtype({"names": ["p"], "formats": [f"V{3 * size}"], "offsets": [x.offset], "itemsize": step})
    return np.frombuffer(buf, dtype=typed, count=n)["p"], np.frombuffer(buf, dtype=opaque, count=n)["p"]


def _labels_of(records: np.ndarray, name: str) -> np.ndarray:
    values = records[name]
    if values.ndim > 1:
        values = values[:, 0]
    if values.dtype.kind not in "iu":
        raise LabelError(
            f"label field {name!r} is {values.dtype.name}, not an integer type",
            option="--label-field",
        )
    return values


def decode_pointcloud2(
    msg,
    label_field: str | None = DEFAULT_LABEL_FIELD,
    require_label: bool = False,
    labels: np.ndarray | None = None,
) -> DecodedCloud:
    """Finite xyz rows and their labels: from `label_field` when the cloud has it, or `labels`
    given per raw point (a label topic); non-finite rows are dropped from both."""
    names = {f.name for f in cloud_fields(msg)}
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise MessageDecodeError(f"PointCloud2 has no field {', '.join(missing)} (fields: {sorted(names)})")
    use_label = labels is None and label_field is not None and label_field in names
    if require_label and not use_label:
        raise LabelError(
            f"the cloud has no field {label_field!r} (fields: {', '.join(sorted(names))})",
            option="--label-field",
        )
    view, opaque = _xyz_view(msg)
    n = view.shape[0]
    if use_label:
        labels = _labels_of(point_records(msg, [label_field]), label_field)
    elif labels is not None and labels.shape[0] != n:
        raise LabelError(f"{labels.shape[0]} labels for a cloud of {n} points")
    # Blocks of BLOCK points stay in cache while each is checked and gathered (about 1.7x faster
    # than whole-cloud passes). NaN and inf propagate through the sum (inf - inf is NaN), so one
    # sum finds every bad row (rows whose sum overflows, |coordinate| > 1e38, go too).
    src = opaque if opaque is not None else view
    xs: list[np.ndarray] = []
    ls: list[np.ndarray] = []
    dropped = 0
    with np.errstate(invalid="ignore", over="ignore"):
        for start in range(0, n, BLOCK):
            part = view[start : start + BLOCK]
            finite = np.isfinite(part[:, 0] + part[:, 1] + part[:, 2])
            if finite.all():
                xs.append(src[start : start + BLOCK])
                if labels is not None:
                    ls.append(labels[start : start + BLOCK])
                continue
            keep = np.flatnonzero(finite)  # take() by index gathers fastest
            dropped += part.shape[0] - keep.shape[0]
            xs.append(src[start : start + BLOCK].take(keep, axis=0))
            if labels is not None:
                ls.append(labels[start : start + BLOCK].take(keep))
    # concatenate always copies: the scan never holds a view of the message buffer.
    rows = np.concatenate(xs) if xs else src[:0].copy()
    xyz = rows.view(view.dtype).reshape(-1, 3) if opaque is not None else rows
    xyz = xyz.astype(np.float32, copy=False) if xyz.dtype.isnative else xyz.astype(np.float32)
    if labels is not None:
        labels = np.concatenate(ls) if ls else labels[:0].copy()
        labels = labels.astype(np.uint32, copy=False) if labels.dtype.isnative else labels.astype(np.uint32)
    return DecodedCloud(xyz, labels, dropped, str(msg.header.frame_id).lstrip("/"), header_stamp_ns(msg))


def decode_label_cloud(msg, label_field: str) -> np.ndarray:
    """The raw labels (one per point, NaN rows included) of a label-topic cloud."""
    names = [f.name for f in cloud_fields(msg)]
    field = label_field if label_field in names else (names[0] if len(names) == 1 else None)
    if field is None:
        raise LabelError(
            f"the label cloud has no field {label_field!r} (fields: {', '.join(names)})",
            option="--label-field",
        )
    return _labels_of(point_records(msg, [field]), field).astype(np.uint32)


def point_count(msg) -> int:
    return int(msg.width) * int(msg.height)
