"""Read-only maps of a log file with their pages faulted in off the GIL.

The reader maps large chunks instead of reading them (no read copy; zstd decompresses straight
from the map). Faulting the pages in with mmap's MAP_POPULATE holds Python's GIL while the kernel
maps every page (about 0.3 ms for 16 MB), which stalls the decoding thread; madvise
(MADV_POPULATE_READ, Linux 5.14+) called through ctypes does the same work with the GIL released.
"""

from __future__ import annotations

import errno
import mmap
import sys
from collections.abc import Callable
from typing import BinaryIO, Literal

import numpy as np

MAP_FLAGS = getattr(mmap, "MAP_SHARED", 0) | getattr(mmap, "MAP_POPULATE", 0)
_MADV_POPULATE_READ = 22  # Linux 5.14+
# libc's madvise once looked up; False where there is none (or the kernel lacks the advice)
_madvise: Callable[..., int] | Literal[False] | None = None


def _libc_madvise() -> Callable[..., int] | Literal[False] | None:
    global _madvise
    if _madvise is None:
        _madvise = False
        if sys.platform.startswith("linux"):
            try:
                import ctypes

                fn = ctypes.CDLL(None, use_errno=True).madvise
            except (OSError, AttributeError):
                return _madvise
            fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
            fn.restype = ctypes.c_int
            _madvise = fn
    return _madvise


def populated_map(fh: BinaryIO, base: int, length: int) -> mmap.mmap:
    """A read-only map of the file with its pages faulted in by the calling (read-ahead) thread.
    mmap's MAP_POPULATE holds the GIL while the kernel maps every page (about 0.3 ms for 16 MB),
    which stalls the decoding thread; madvise(MADV_POPULATE_READ) called through ctypes does the
    same work with the GIL released. MAP_POPULATE where that advice is not available."""
    madvise = _libc_madvise()
    if not madvise:
        return mmap.mmap(fh.fileno(), length, flags=MAP_FLAGS, prot=mmap.PROT_READ, offset=base)
    m = mmap.mmap(fh.fileno(), length, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ, offset=base)
    if madvise(np.frombuffer(m, np.uint8).ctypes.data, length, _MADV_POPULATE_READ) != 0:
        import ctypes

        if ctypes.get_errno() == errno.EINVAL:  # a kernel before 5.14: MAP_POPULATE from now on
            global _madvise
            _madvise = False
        # this map's pages fault in as they are read
    return m
