"""Host pool arrays of a sparse grid: copying blocks so that untouched pages stay uncommitted, the
pool compaction that moves the fewest blocks, and the packing of the float32 layout's non-zero
voxels in compact archives (``SparseGrid.save(compact=True)``)."""
from __future__ import annotations

import numpy as np

PAGE = 4096


def copy_blocks(dst: np.ndarray, index, src: np.ndarray) -> None:
    """``dst[index[j]] = src[j]`` for pool arrays whose destination blocks are all zero, copying
    only the 4 KiB pages of ``src`` that hold a non-zero byte: pages nobody wrote stay untouched
    (uncommitted, on freshly allocated memory), so a copy costs the memory of its data, not of
    its blocks."""
    index = np.asarray(index, dtype=np.int64)
    if len(index) == 0:
        return
    src = np.ascontiguousarray(src)
    nbytes = src[0].nbytes
    if nbytes % PAGE or not dst.flags.c_contiguous or dst.ctypes.data % PAGE or dst.dtype != src.dtype:
        dst[index] = src
        return
    words = PAGE // 8
    s = src.reshape(len(src), -1).view(np.uint64).reshape(len(src), nbytes // PAGE, words)
    d = dst.reshape(len(dst), -1).view(np.uint64).reshape(len(dst), nbytes // PAGE, words)
    for j, i in enumerate(index):
        nz = s[j].any(axis=1)
        if nz.all():
            d[i] = s[j]
        elif nz.any():
            d[i, nz] = s[j, nz]


def zeros_like_pool(n: int, arr: np.ndarray) -> np.ndarray:
    """Zeroed (n,) + arr.shape[1:] on a page boundary (pages stay uncommitted until written)."""
    shape = (n,) + arr.shape[1:]
    nbytes = int(np.prod(shape, dtype=np.int64)) * arr.dtype.itemsize
    raw = np.zeros(max(1, nbytes) + PAGE, np.uint8)
    start = (-raw.ctypes.data) % PAGE
    return raw[start:start + nbytes].view(arr.dtype).reshape(shape)


def compaction_order(kept) -> np.ndarray:
    """Pool compaction that moves the fewest blocks: the old index of each block of the compacted
    pool, given which of the old blocks are ``kept`` (bool, pool order).

    With n kept blocks, kept blocks below n keep their index; the holes below n (dropped blocks)
    are filled by the kept blocks at n and beyond, the last of them into the first hole. So only
    as many blocks move as there are holes, and none overlaps another while moving.
    """
    kept = np.asarray(kept, dtype=bool)
    idx = np.flatnonzero(kept)
    n = len(idx)
    order = np.arange(n)
    order[np.flatnonzero(~kept[:n])] = idx[idx >= n][::-1]
    return order


def _voxel_nonzero(arr: np.ndarray, n: int, b3: int) -> np.ndarray:
    """(n, B^3) bool: where any channel of a field has a non-zero bit (-0.0 counts)."""
    words = arr.reshape(n, b3, int(np.prod(arr.shape[4:], dtype=np.int64))).view(np.dtype(f"u{arr.dtype.itemsize}"))
    return (words[:, :, 0] if words.shape[2] == 1 else np.bitwise_or.reduce(words, axis=2)) != 0


def pack_nonzero(fields: dict, n: int, b: int) -> dict:
    """The archive arrays of pools ``fields``: ``voxel_mask`` (per block, np.packbits of the voxels
    where some field has a non-zero bit) and ``packed_<name>``, those voxels' values."""
    b3 = b**3
    mask = np.zeros((n, b3), bool)
    for arr in fields.values():
        mask |= _voxel_nonzero(arr, n, b3)
    out = {"voxel_mask": np.packbits(mask, axis=1)}
    for k, arr in fields.items():
        out[f"packed_{k}"] = arr.reshape(n, b3, *arr.shape[4:])[mask]
    return out


def unpack_nonzero(data: dict, b: int) -> dict:
    """The pools of :func:`pack_nonzero`'s arrays (zero where the mask is clear)."""
    b3 = b**3
    packed = data["voxel_mask"]
    n = len(packed)
    mask = np.unpackbits(packed, axis=1, count=b3).astype(bool) if n else np.zeros((0, b3), bool)
    out = {}
    for key, vals in data.items():
        if key.startswith("packed_"):
            arr = np.zeros((n, b3) + vals.shape[1:], vals.dtype)
            arr[mask] = vals
            out[key[7:]] = arr.reshape((n, b, b, b) + vals.shape[1:])
    return out
