"""One compiled pass over the points of the common PointCloud2 layout (numba).

Little-endian float32 x, y, z at any offsets and an optional integer label (1, 2 or 4 bytes, or
one uint32 per point from a label topic): each point is read once, its row kept when it lies
within `pointcloud2.MAX_COORD_M` of the origin (x*x + y*y + z*z in float32, the numpy path's test;
NaN and inf never are) and written compacted; finite rows beyond are counted, for the warning. numpy needs a
pass per column plus the mask and the compaction, several times a memcpy of the points; this loop
costs less than one. Imported on first decode, not with the reader, because numba's import is slow;
the numpy path in `pointcloud2` covers every other layout, and a kernel that fails to compile
here (an LLVM or cache failure at the first call: a warning, then numpy).
"""

from __future__ import annotations

import logging

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.errors import NumbaError
from numba.extending import intrinsic

log = logging.getLogger(__name__)

# Label modes: which integer the label field holds (its first element), or a label-topic array.
NO_LABEL, U8, I8, U16, I16, U32, EXTERNAL = 0, 1, 2, 3, 4, 5, 6
LABEL_MODES: dict[int, int] = {1: I8, 2: U8, 3: I16, 4: U16, 5: U32, 6: U32}  # PointField datatype
# Bytes ahead of the point being read that are requested from memory: message bytes come cold from
# the page cache, and the hardware prefetcher alone leaves the loop waiting (measured: ~30 % slower).
PREFETCH = 4096


@intrinsic
def _load(typingctx, data, pos, ty):
    """`data[pos:pos + size]` read as one `ty` whatever its alignment (PointCloud2 offsets are not
    aligned: message bytes start anywhere in a chunk, ros_numpy packs 15-byte points)."""
    result = ty.instance_type

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(array.data, [args[1]]), context.get_value_type(result).as_pointer())
        return builder.load(ptr, align=1)

    return result(data, pos, ty), codegen


@intrinsic
def _prefetch(typingctx, data, pos):
    """A read hint for `data[pos]` (llvm.prefetch: never faults, so no bounds are needed)."""

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), "llvm.prefetch.p0"
        )
        ptr = builder.bitcast(builder.gep(array.data, [args[1]]), i8p)
        builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, keep in all cache levels, data
        return context.get_dummy_value()

    return types.none(data, pos), codegen


def _decode(
    data, n, step, ox, oy, oz, ol, mode, external, limit2, xyz, labels
):  # pragma: no cover - compiled
    kept = 0
    far = 0
    inf = np.float32(np.inf)
    p = 0
    end = n * step
    for i in range(n):
        if (p & 63) < step and p + PREFETCH < end:  # about once per cache line
            _prefetch(data, p + PREFETCH)
        x = _load(data, p + ox, np.float32)
        y = _load(data, p + oy, np.float32)
        z = _load(data, p + oz, np.float32)
        # Written unconditionally (kept <= i < n), kept only when valid: no branch per point.
        xyz[kept, 0] = x
        xyz[kept, 1] = y
        xyz[kept, 2] = z
        if mode == U32:
            labels[kept] = _load(data, p + ol, np.uint32)
        elif mode == U16:
            labels[kept] = np.uint32(_load(data, p + ol, np.uint16))
        elif mode == I16:
            labels[kept] = np.uint32(np.int32(_load(data, p + ol, np.int16)) & 0xFFFFFFFF)
        elif mode == U8:
            labels[kept] = np.uint32(_load(data, p + ol, np.uint8))
        elif mode == I8:
            labels[kept] = np.uint32(np.int32(_load(data, p + ol, np.int8)) & 0xFFFFFFFF)
        elif mode == EXTERNAL:
            labels[kept] = external[i]
        # The numpy path's test in the same float32 arithmetic: NaN, inf and squares that
        # overflow all compare False. Counting the finite rows beyond in this branch costs about
        # a third more than the finite test alone did (measured: a branchless count, or a second
        # pass over clouds with dropped rows, cost more).
        if ((x * x + y * y) + z * z) <= limit2:
            kept += 1
        elif abs(x) < inf and abs(y) < inf and abs(z) < inf:
            far += 1
        p += step
    return kept, far


def _compile(fn):
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError as e:  # no writable cache directory anywhere: compile in each process
        log.debug("numba cache unavailable (%s); compiling without it", e)
        return njit(nogil=True)(fn)


_kernel = _compile(_decode)
_broken = False
_NO_EXTERNAL = np.zeros(0, dtype=np.uint32)


def decode_points(
    data: np.ndarray,
    n: int,
    step: int,
    offsets: tuple[int, int, int],
    label_offset: int,
    mode: int,
    external: np.ndarray | None,
    limit: float,
) -> tuple[np.ndarray, np.ndarray | None, int] | None:
    """Valid xyz float32 (K, 3), uint32 labels (K,) or None, and the count of finite rows dropped
    for lying farther than `limit` from the origin; or None when the kernel cannot run (numba
    failed to compile or cache here; the caller then decodes with numpy).

    The caller guarantees the layout: `data` C-contiguous uint8 of at least n * step bytes, every
    field inside the point, `external` uint32 (n,) for EXTERNAL. The loop does no bounds checks."""
    global _broken
    if _broken:
        return None
    xyz = np.empty((n, 3), dtype=np.float32)
    labels = np.empty(n, dtype=np.uint32) if mode != NO_LABEL else _NO_EXTERNAL
    ext = external if external is not None else _NO_EXTERNAL
    try:
        limit2 = np.float32(limit) * np.float32(limit)
        kept, far = _kernel(
            data,
            n,
            step,
            offsets[0],
            offsets[1],
            offsets[2],
            label_offset,
            mode,
            ext,
            limit2,
            xyz,
            labels,
        )
    except (NumbaError, OSError) as e:
        _broken = True
        log.warning("numba PointCloud2 kernel unavailable (%s); decoding with numpy", e)
        return None
    if n - kept > n // 8:  # many dropped rows (an organised cloud's sky): give their memory back
        xyz.resize((kept, 3), refcheck=False)  # in place, a realloc; nothing else refers to them yet
        if mode != NO_LABEL:
            labels.resize(kept, refcheck=False)
    elif kept < n:
        # A few: keep them behind views. Shrinking a block glibc had to mmap sets its mmap threshold
        # below the next scan's size, so every scan would be a fresh mmap, faulted in page by page
        # (measured: +0.2 ms a 120k-point scan, a third of the decode); freeing the whole block
        # raises the threshold and later scans reuse heap memory.
        xyz, labels = xyz[:kept], labels[:kept]
    return xyz, (labels if mode != NO_LABEL else None), int(far)
