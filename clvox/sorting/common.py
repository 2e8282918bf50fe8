"""What the sort builds share: key kinds, limits and the checks of the sort inputs."""
from __future__ import annotations

import numpy as np

from ..errors import InputError

KEY_KINDS = {np.dtype(np.uint32): 0, np.dtype(np.int32): 1, np.dtype(np.float32): 2}
VALUE_DTYPES = (np.dtype(np.uint32), np.dtype(np.int32), np.dtype(np.float32))
MAX_N = 2**31 - 1


def check_keys(fname: str, keys, values) -> tuple[int, int]:
    """(length, key kind: 0 uint32, 1 int32, 2 float32) of checked sort inputs (numpy or pyopencl
    arrays); :class:`InputError` naming ``fname`` and the bad input otherwise."""
    kdt, vdt = np.dtype(keys.dtype), None if values is None else np.dtype(values.dtype)
    if kdt not in KEY_KINDS:
        raise InputError(f"{fname}: keys must be uint32, int32 or float32, got {kdt}")
    if len(keys.shape) != 1:
        raise InputError(f"{fname}: keys must be one-dimensional, got shape {tuple(keys.shape)}")
    if values is not None:
        if vdt not in VALUE_DTYPES:
            raise InputError(f"{fname}: values must be uint32, int32 or float32, got {vdt}")
        if tuple(values.shape) != tuple(keys.shape):
            raise InputError(f"{fname}: values have shape {tuple(values.shape)}, keys {tuple(keys.shape)}")
    n = int(keys.shape[0])
    if n > MAX_N:
        raise InputError(f"{fname}: {n} keys exceed the {MAX_N} one sort handles")
    return n, KEY_KINDS[kdt]


def check_key_bits(key_bits, kind: int, key_dtype) -> int:
    """``key_bits`` of :func:`clvox.sorting.radix_sort` checked (None: 32)."""
    if key_bits is None:
        return 32
    if kind != 0:
        raise InputError(f"radix_sort: key_bits applies to uint32 keys only, got {key_dtype} keys")
    if isinstance(key_bits, bool) or not isinstance(key_bits, (int, np.integer)) or not 0 <= key_bits <= 32:
        raise InputError(f"radix_sort: key_bits must be an integer in 0..32, got {key_bits!r}")
    return int(key_bits)


def check_eye(eye) -> np.ndarray:
    """The eye of :func:`clvox.sorting.sort_slices` as float32 (world units)."""
    e = np.asarray(eye, dtype=np.float64)
    if e.shape != (3,) or not np.isfinite(e).all():
        raise InputError(f"sort_slices: eye must be 3 finite numbers (world units), got {eye!r}")
    return e.astype(np.float32)
