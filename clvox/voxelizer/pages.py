"""Host pages of the block pool: zeroed arrays aligned for ``CL_MEM_USE_HOST_PTR`` on huge pages
where Linux offers them, and the pages of dropped blocks given back (Linux madvise(2))."""
from __future__ import annotations

import ctypes
import sys

import numpy as np

HUGE_PAGE = 2 << 20
MADV_DONTNEED, MADV_HUGEPAGE = 4, 14


def madvise(addr: int, length: int, advice: int) -> None:
    """Linux madvise(2) on the whole 4 KiB pages inside [addr, addr + length); a no-op elsewhere."""
    first = addr + (-addr) % 4096
    length = (addr + length - first) // 4096 * 4096
    if length <= 0 or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).madvise(ctypes.c_void_p(first), ctypes.c_size_t(length), advice)
    except (OSError, AttributeError):
        pass


def aligned_zeros(shape, dtype, align: int = HUGE_PAGE, huge: bool = True) -> np.ndarray:
    """A zeroed array on an ``align``-byte boundary (for CL_MEM_USE_HOST_PTR), backed by huge pages
    where Linux offers them (THP in "madvise" mode) unless ``huge`` is False: the pool is written
    at scattered voxels, and with 4 KiB pages nearly every write misses the TLB. Pages stay
    uncommitted until written (huge pages commit 2 MiB at a time)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.zeros(max(1, nbytes) + align, dtype=np.uint8)
    start = (-raw.ctypes.data) % align
    arr = raw[start:start + nbytes]
    if huge and nbytes >= HUGE_PAGE:
        madvise(arr.ctypes.data, nbytes - nbytes % HUGE_PAGE, MADV_HUGEPAGE)
    return arr.view(dtype).reshape(shape)


def release_tail(arr: np.ndarray, n_keep: int) -> None:
    """Give the memory of blocks n_keep.. of a pool array back to the OS; the array keeps its size,
    but nothing reads those blocks again."""
    if n_keep < len(arr):
        start = arr[n_keep:].ctypes.data
        madvise(start, arr.ctypes.data + arr.nbytes - start, MADV_DONTNEED)
