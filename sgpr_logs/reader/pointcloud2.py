"""`sensor_msgs/PointCloud2` decoded from its declared field layout with numpy views.

One structured dtype (names, offsets, itemsize = point_step, byte order from is_bigendian)
covers every datatype, padding and unaligned packing; no per-point Python work. The common layout
(little-endian float32 x, y, z, an integer label) goes through one compiled pass instead
(`pointcloud2_kernel`, numba): the same outputs at a fraction of the cost.
"""

from __future__ import annotations

import itertools
import sys
from dataclasses import dataclass

import numpy as np

from sgpr_logs.config.constants import DEFAULT_LABEL_FIELD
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
BLOCK = 4096  # points per block: 128 KB of 32-byte points, within L2
# A point farther than this (metres) from the cloud's origin is not a LiDAR return: the
# longest-range sensors reach about 1 km, so 10 km leaves an order of magnitude for clouds in a
# local map frame, while squares and sums of such values stay far inside float32. Rows beyond it
# are dropped like NaN rows (and counted: a driver writing 1e38 or garbage should be seen, not
# clustered into the graphs).
MAX_COORD_M = 1e4
_UNSET = object()
_KERNEL: object = _UNSET  # the pointcloud2_kernel module, imported on first use (None: numpy, tests)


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
    """xyz float32 (N, 3) and labels (N,) uint32 or None, valid rows only (within MAX_COORD_M of the
    origin); `dropped` rows were not, `out_of_range` of them finite but beyond the bound.
    `extra_bytes`: bytes of `data` past what the layout describes (ignored)."""

    xyz: np.ndarray
    labels: np.ndarray | None
    dropped: int
    frame_id: str
    stamp_ns: int
    out_of_range: int = 0
    extra_bytes: int = 0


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


def _point_bytes(msg) -> tuple[np.ndarray, int, int]:
    """The point records as one contiguous uint8 buffer (row padding removed), the point count and
    the bytes of `data` past the layout's height * row_step (0 for a consistent message).

    The last row's padding may be absent (the layout then ends at the last point); more bytes than
    height * row_step are ignored and reported: PCL reads only the layout's part too, but they
    usually mean a wrong width or height."""
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    n = width * height
    data = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    data = data.reshape(-1).view(np.uint8)
    if n == 0:
        return data[:0], 0, 0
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
    extra = max(0, data.size - height * row_step)
    if row_step == line or height == 1:
        return data[: n * point_step], n, extra
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, line), strides=(row_step, 1))
    return np.ascontiguousarray(rows).reshape(-1), n, extra


def point_records(msg, names: list[str]) -> np.ndarray:
    """A structured (N,) view of the named fields."""
    buf, n, _ = _point_bytes(msg)
    dtype = _field_dtype(msg, names)
    if n == 0:
        return np.zeros(0, dtype=dtype)
    return np.frombuffer(buf, dtype=dtype, count=n)


def _xyz_source(msg, by_name: dict[str, CloudField], buf: np.ndarray, n: int) -> tuple[np.ndarray, bool]:
    """x, y, z as one strided array over the message buffer and whether it is raw float32 bytes.

    Native float32 side by side (nearly every LiDAR driver) is an opaque (N,) 12-byte view, which
    numpy gathers with one memcpy per point; any other layout is a typed (N, 3) view or copy."""
    x, y, z = by_name["x"], by_name["y"], by_name["z"]
    code = DATATYPES.get(x.datatype)
    size = np.dtype(code).itemsize if code else 0
    step = int(msg.point_step)
    packed = (
        code is not None
        and x.datatype == y.datatype == z.datatype
        and max(x.count, y.count, z.count) <= 1
        and y.offset == x.offset + size
        and z.offset == x.offset + 2 * size
        and x.offset >= 0
        and x.offset + 3 * size <= step
    )
    if not packed or code is None:  # packed implies a known code
        records = point_records(msg, ["x", "y", "z"])
        xyz = np.empty((records.shape[0], 3), dtype=np.float32)
        for i, c in enumerate("xyz"):
            col = records[c]
            xyz[:, i] = col[:, 0] if col.ndim > 1 else col
        return xyz, False
    order = ">" if msg.is_bigendian else "<"
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32), False
    if code == "f4" and np.dtype(order + code).isnative:
        return np.ndarray((n,), dtype="V12", buffer=buf, offset=x.offset, strides=(step,)), True
    return np.ndarray((n, 3), dtype=order + code, buffer=buf, offset=x.offset, strides=(step, size)), False


def _label_source(msg, by_name: dict[str, CloudField], buf: np.ndarray, n: int, name: str) -> np.ndarray:
    """The label field (its first element) as a strided (N,) view; integer types only."""
    f = by_name[name]
    code = DATATYPES.get(f.datatype)
    if code is None or code[0] not in "iu":
        kind = DATATYPE_NAMES.get(f.datatype, f"unknown({f.datatype})")
        raise LabelError(f"label field {name!r} is {kind}, not an integer type", option="--label-field")
    dtype = np.dtype((">" if msg.is_bigendian else "<") + code)
    if f.offset < 0 or f.offset + dtype.itemsize > int(msg.point_step):
        raise MessageDecodeError(
            f"PointCloud2 field {name!r} (offset {f.offset}, {dtype.itemsize} bytes) "
            f"lies outside point_step {int(msg.point_step)}"
        )
    if n == 0:
        return np.zeros(0, dtype=dtype)
    return np.ndarray((n,), dtype=dtype, buffer=buf, offset=f.offset, strides=(int(msg.point_step),))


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


def _valid_rows(
    src: np.ndarray, raw_f4: bool, lab_src: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """float32 (K, 3) rows of `src` within MAX_COORD_M of the origin, the uint32 labels of the
    same rows, and how many finite rows were dropped for lying beyond it."""
    n = src.shape[0]
    # Block by block (BLOCK points stay in L2 while each is gathered, checked and compacted) into
    # preallocated outputs: every point is read from the message once and written once, and a
    # block without bad rows (nearly all of them) is not compacted at all. NaN and inf propagate
    # through x*x + y*y + z*z (so do squares that overflow, |coordinate| > 1.8e19) and compare
    # False, so one test finds every bad row; the kernel runs the same float32 arithmetic.
    limit2 = np.float32(MAX_COORD_M) * np.float32(MAX_COORD_M)
    far = 0
    rows = np.empty((n, 3), dtype=np.float32)
    flat = rows.view("V12").reshape(n)  # one 12-byte item per row: boolean indexing is fast on it
    dst = flat if raw_f4 else rows
    out_labels = np.empty(n, dtype=np.uint32) if lab_src is not None else None
    total = np.empty(min(n, BLOCK), dtype=np.float32)
    finite = np.empty(min(n, BLOCK), dtype=bool)
    square = np.empty((min(n, BLOCK), 3), dtype=np.float32)
    beyond = np.empty(min(n, BLOCK), dtype=bool)
    kept = 0
    block: np.ndarray | None
    with np.errstate(invalid="ignore", over="ignore"):
        for start in range(0, n, BLOCK):
            stop = min(start + BLOCK, n)
            m = stop - start
            dst[kept : kept + m] = src[start:stop]  # gathers (and converts) into place
            block = rows[kept : kept + m]
            s, ok, sq = total[:m], finite[:m], square[:m]
            np.multiply(block, block, out=sq)
            np.add(sq[:, 0], sq[:, 1], out=s)
            np.add(s, sq[:, 2], out=s)
            np.less_equal(s, limit2, out=ok)
            if ok.all():
                if out_labels is not None and lab_src is not None:  # both or neither
                    out_labels[kept : kept + m] = lab_src[start:stop]
                kept += m
                continue
            good = int(np.count_nonzero(ok))
            np.greater(s, limit2, out=beyond[:m])  # far or inf rows (NaN ones are neither)
            if beyond[:m].any():
                far += int(np.count_nonzero(np.isfinite(block[beyond[:m]]).all(axis=1)))
            flat[kept : kept + good] = flat[kept : kept + m][ok]  # the right side is a copy first
            if out_labels is not None and lab_src is not None:
                out_labels[kept : kept + good] = lab_src[start:stop][ok]
            kept += good
    # Shrink in place (a realloc, no copy) so the scan neither copies nor keeps the dropped rows.
    # No view of `rows` or `out_labels` outlives this point (the loop's are dropped here), which is
    # what numpy's reference check would verify; that check miscounts under profilers, so skip it.
    del flat, dst
    block = None
    if kept < n:
        rows.resize((kept, 3), refcheck=False)
        if out_labels is not None:
            out_labels.resize(kept, refcheck=False)
    return rows, out_labels, far


def _kernel_module():
    """`pointcloud2_kernel` (numba is a required dependency); imported here, not with the reader,
    so that commands which never decode a cloud (`sgpr-logs --help`) do not pay numba's import.
    None only where a test forces the numpy path."""
    global _KERNEL
    if _KERNEL is _UNSET:
        from sgpr_logs.reader import pointcloud2_kernel

        _KERNEL = pointcloud2_kernel
    return _KERNEL


def _compiled_rows(
    msg, by_name: dict[str, CloudField], buf: np.ndarray, n: int, label_name: str | None, labels
) -> tuple[np.ndarray, np.ndarray | None, int] | None:
    """The valid rows and the out-of-range count from the compiled kernel, or None for any layout
    it does not take (the numpy path then decodes, and raises for a bad layout): it needs
    little-endian float32 x, y, z and a 1, 2 or 4-byte integer label field or integer label-topic
    labels, all inside point_step."""
    if n == 0 or msg.is_bigendian or sys.byteorder != "little":
        return None
    step = int(msg.point_step)
    offsets = []
    for c in "xyz":
        f = by_name[c]
        if f.datatype != 7 or f.count > 1 or f.offset < 0 or f.offset + 4 > step:
            return None
        offsets.append(f.offset)
    if buf.dtype != np.uint8 or buf.ndim != 1 or not buf.flags.c_contiguous or buf.size < n * step:
        return None
    kernel = _kernel_module()
    if kernel is None:
        return None
    label_offset, external = 0, None
    if label_name is not None:
        f = by_name[label_name]
        mode = kernel.LABEL_MODES.get(f.datatype)
        code = DATATYPES.get(f.datatype)
        if mode is None or code is None or f.offset < 0 or f.offset + np.dtype(code).itemsize > step:
            return None
        label_offset = f.offset
    elif labels is not None:
        if not isinstance(labels, np.ndarray) or labels.ndim != 1 or labels.dtype.kind not in "iu":
            return None
        mode = kernel.EXTERNAL
        external = np.ascontiguousarray(labels.astype(np.uint32, copy=False))
    else:
        mode = kernel.NO_LABEL
    return kernel.decode_points(buf, n, step, tuple(offsets), label_offset, mode, external, MAX_COORD_M)


def decode_pointcloud2(
    msg,
    label_field: str | None = DEFAULT_LABEL_FIELD,
    require_label: bool = False,
    labels: np.ndarray | None = None,
) -> DecodedCloud:
    """Valid xyz rows and their labels: from `label_field` when the cloud has it, or `labels`
    given per raw point (a label topic); rows with a NaN, inf or farther than MAX_COORD_M
    are dropped from both."""
    by_name: dict[str, CloudField] = {}
    for f in cloud_fields(msg):
        by_name.setdefault(f.name, f)
    missing = [c for c in ("x", "y", "z") if c not in by_name]
    if missing:
        raise MessageDecodeError(f"PointCloud2 has no field {', '.join(missing)} (fields: {sorted(by_name)})")
    use_label = labels is None and label_field is not None and label_field in by_name
    if require_label and not use_label:
        raise LabelError(
            f"the cloud has no field {label_field!r} (fields: {', '.join(sorted(by_name))})",
            option="--label-field",
        )
    label_names = [label_field] if use_label and label_field is not None else []
    _check_overlaps(msg, by_name, ["x", "y", "z", *label_names])
    buf, n, extra = _point_bytes(msg)
    lab_src = (
        _label_source(msg, by_name, buf, n, label_field) if use_label and label_field is not None else labels
    )
    if lab_src is not None and lab_src.shape[0] != n:
        raise LabelError(f"{lab_src.shape[0]} labels for a cloud of {n} points")
    compiled = _compiled_rows(msg, by_name, buf, n, label_field if use_label else None, labels)
    if compiled is not None:
        xyz, out_labels, far = compiled
    else:
        src, raw_f4 = _xyz_source(msg, by_name, buf, n)
        xyz, out_labels, far = _valid_rows(src, raw_f4, lab_src)
    kept = xyz.shape[0]
    origin = getattr(msg, "origin", None)  # foxglove.PointCloud: points relative to a pose in the frame
    if origin is not None and kept:
        xyz = (xyz.astype(np.float64) @ origin[:3, :3].T + origin[:3, 3]).astype(np.float32)
    frame = str(msg.header.frame_id).lstrip("/")
    return DecodedCloud(xyz, out_labels, n - kept, frame, header_stamp_ns(msg), far, extra)


def _check_overlaps(msg, by_name: dict[str, CloudField], names: list[str]) -> None:
    """The fields read (x, y, z, the label) each inside point_step and none overlapping another:
    overlapping offsets would read one value as two coordinates, a silent nonsense cloud."""
    step = int(msg.point_step)
    spans = []
    for name in dict.fromkeys(names):
        f = by_name[name]
        code = DATATYPES.get(f.datatype)
        if code is None:
            continue  # the decoders name the unknown datatype
        end = f.offset + np.dtype(code).itemsize * max(f.count, 1)
        if f.offset < 0 or end > step:
            raise MessageDecodeError(
                f"PointCloud2 field {name!r} (offset {f.offset}, {end - f.offset} bytes) "
                f"lies outside point_step {step}"
            )
        spans.append((f.offset, end, name))
    spans.sort()
    for (a0, a1, a), (b0, b1, b) in itertools.pairwise(spans):
        if b0 < a1:
            raise MessageDecodeError(
                f"PointCloud2 fields {a!r} (bytes {a0}-{a1 - 1}) and {b!r} (bytes {b0}-{b1 - 1}) "
                "overlap: the cloud's field layout is wrong"
            )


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
