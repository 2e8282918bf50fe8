"""The numpy reference of the sorts: the order-preserving key map of kernels/sorting/radix.cl
and a stable argsort, and the slice order of ``sort_slices(..., method="numpy")``."""
from __future__ import annotations

import numpy as np

SIGN = np.uint32(0x80000000)


def key_map(keys: np.ndarray) -> np.ndarray:
    """uint32 words whose unsigned order is numpy's order of ``keys`` (uint32, int32 or float32;
    floats: -inf < ... < -0 == +0 < ... < +inf < NaN, every NaN equal), as ``key_map`` of
    kernels/common.cl computes them."""
    keys = np.asarray(keys)
    b = keys.view(np.uint32)
    if keys.dtype == np.uint32:
        return b.copy()
    if keys.dtype == np.int32:
        return b ^ SIGN
    m = np.where(b & SIGN, ~b, b | SIGN)
    m = np.where((b & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000), np.uint32(0xFFFFFFFF), m)
    return np.where(b == SIGN, SIGN, m).astype(np.uint32)


def stable_order(keys: np.ndarray, key_bits: int | None = None) -> np.ndarray:
    """The permutation that sorts ``keys`` stably (``np.argsort(kind="stable")``); ``key_bits``
    (uint32 keys): by the low bits only, as :func:`clvox.sorting.radix_sort` does."""
    if key_bits is not None and keys.dtype == np.uint32:
        keys = keys & np.uint32((1 << key_bits) - 1)
    return np.argsort(keys, kind="stable")


def slice_keys_numpy(centers: np.ndarray, eye) -> np.ndarray:
    """The uint32 sort keys of ``sort_slices`` in numpy (float32 maths as kernels/sorting/slice_order.cl):
    ``~key_map(d2)`` with d2 the squared distance of each centre to ``eye``, so that ascending
    keys are descending distances (NaN distances first)."""
    c = np.asarray(centers, dtype=np.float32).reshape(-1, 3)
    e = np.asarray(eye, dtype=np.float32).reshape(3)
    d = c - e
    d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
    return ~key_map(d2)


def sort_slices_numpy(slices, eye: np.ndarray):
    """(host slices back to front from ``eye``, uint32 permutation): the reference of sort_slices."""
    perm = stable_order(slice_keys_numpy(slices.centers, eye)).astype(np.uint32)
    return slices.select(perm), perm
