"""The OpenCL build of the sorts (kernels/sorting/radix.cl, kernels/sorting/bitonic.cl,
kernels/sorting/slice_order.cl); the algorithms and tunables are described in :mod:`clvox.sorting`."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from ..cl import Launcher, get_runtime, launcher
from ..checks import one_of
from ..errors import DeviceError, InputError
from ..resampling import device_arrays
from ..types.slices import FIELDS, Slices
from .common import check_key_bits, check_keys

# kernels/sorting/radix.cl flags
F_IN_PAIRS, F_IN_INDEX, F_OUT_PAIRS, F_VALUES, F_OUT_KEYS, F_MAP, F_UNMAP = 1, 2, 4, 8, 16, 32, 64


@dataclass(frozen=True)
class SortTuning:
    """Launch parameters of the sorts on one device (see :mod:`clvox.sorting`); fields of the
    other build are 0."""

    serial: bool                 # radix: the CPU build (one work-item per work-group, in order)
    digit_bits: int              # radix: bits per digit (a pass per digit)
    cpu_narrow_below: int        # CPU build: sorts of fewer keys use 8-bit digits (smaller tables per block)
    radix_wg: int                # GPU build: radix work-group size
    radix_items: int             # GPU build: radix keys per work-item per block
    cpu_blocks_per_unit: int     # CPU build: blocks per compute unit (at most 64 blocks)
    cpu_min_block: int           # CPU build: smallest block (keys, a power of two)
    hist_groups_per_unit: int    # GPU build: work-groups of the all-digit histogram per compute unit
    scan_wg: int                 # GPU build: work-items scanning one digit row
    interleave: bool             # intermediate passes store (key, value) as one uint2
    bitonic_tile: int            # bitonic words per local tile (power of two)
    bitonic_wg: int              # bitonic work-group size
    bitonic_r_max: int           # bitonic steps per global launch (2**R words per work-item)

    def bits_for(self, n: int) -> int:
        """Radix: bits per digit for a sort of ``n`` keys."""
        return 8 if self.serial and n < self.cpu_narrow_below else self.digit_bits

    def radix_defines(self, device, bits: int | None = None) -> dict:
        """The -D options of kernels/sorting/radix.cl for ``device`` with ``bits``-bit digits
        (default :attr:`digit_bits`). CPU build: at most 64 blocks a pass, fewer where each
        work-item's private counts of the next pass's digits per destination block (BLOCKS *
        2^bits words) would exceed 256 KiB."""
        bits = bits or self.digit_bits
        if self.serial:
            return {"SERIAL": 1, "DIGIT_BITS": bits,
                    "BLOCKS": min(64, (1 << 16) >> bits, device.max_compute_units * self.cpu_blocks_per_unit),
                    "LINE_ALIGNED": int(device.mem_base_addr_align >= 512)}
        return {"SERIAL": 0, "DIGIT_BITS": bits, "SCAN_WG": self.scan_wg, "WG": self.radix_wg,
                "ITEMS": self.radix_items}


_TUNINGS: dict = {}


def tuning(runtime, build: str | None = None) -> SortTuning:
    """The tunables for ``runtime``'s device: the CPU build (serial blocks) or the GPU build
    (256-wide work-groups); ``build`` ("cpu" or "gpu") forces one. The GPU build runs on any
    device; the CPU build only on CPU devices (:class:`DeviceError` elsewhere: a work-group of one
    work-item with hundreds of KiB of private arrays is no GPU program, and NVIDIA's compiler
    rejected it)."""
    one_of("build", build, (None, "cpu", "gpu"), where="tuning")
    build = build or ("gpu" if runtime.is_gpu else "cpu")
    if build == "cpu" and not runtime.device.type & cl.device_type.CPU:
        raise DeviceError(f"the CPU build of the sorts runs on CPU devices only, not on {runtime.name} "
                          f"(use the GPU build, the default there)")
    key = (runtime.device.int_ptr, build)
    if key not in _TUNINGS:
        _TUNINGS[key] = _tuning(runtime, build)
    return _TUNINGS[key]


def scatter_local_bytes(wg: int, items: int) -> int:
    """Local memory of the GPU build's radix_scatter (kernels/sorting/radix.cl): the staged block
    (or the rounds' masks), the per-round digit counts, global bases and the scan's words."""
    return 4 * max(2 * wg * items, 3 * (wg // 32) * 256) + 2 * items * 256 + 4 * 256 + 4 * wg + 4 * (wg // 32 + 1)


def _tuning(runtime, build: str) -> SortTuning:
    dev = runtime.device
    if build == "cpu":
        return SortTuning(serial=True, digit_bits=11, cpu_narrow_below=1 << 19, radix_wg=0, radix_items=0,
                          cpu_blocks_per_unit=4, cpu_min_block=8192,
                          hist_groups_per_unit=0, scan_wg=0, interleave=True,
                          bitonic_tile=min(32768, 1 << ((dev.local_mem_size // 8).bit_length() - 1)),
                          bitonic_wg=1, bitonic_r_max=4)
    wg = 256 if dev.max_work_group_size >= 256 else 64 if dev.max_work_group_size >= 64 else 0
    if wg == 0:
        raise DeviceError(f"device {runtime.name} allows work-groups of {dev.max_work_group_size} work-items; "
                          f"the GPU build of the sorts needs at least 64 (on a CPU device, the CPU build: tuning(rt, 'cpu'))")
    items = 16 if dev.local_mem_size >= scatter_local_bytes(wg, 16) else 8
    return SortTuning(serial=False, digit_bits=8, cpu_narrow_below=0, radix_wg=wg, radix_items=items,
                      cpu_blocks_per_unit=0, cpu_min_block=0,
                      hist_groups_per_unit=8, scan_wg=wg, interleave=False,
                      bitonic_tile=2048, bitonic_wg=wg, bitonic_r_max=3)


# --------------------------------------------------------------------------------------------
# Inputs and buffers


def _is_device_array(a) -> bool:
    return isinstance(a, cla.Array)


class _Job:
    """Checked sort inputs on a device: flat uint32-compatible buffers and where to put results."""

    def __init__(self, fname: str, keys, values, device):
        self.on_device = _is_device_array(keys)
        if values is not None and _is_device_array(values) != self.on_device:
            raise InputError(f"{fname}: keys and values must both be numpy arrays or both pyopencl arrays")
        self.n, self.kind = check_keys(fname, keys, values)
        self.key_dtype, self.value_dtype = np.dtype(keys.dtype), None if values is None else np.dtype(values.dtype)
        if self.on_device:
            if device is not None:
                raise InputError(f"{fname}: device must be None for pyopencl arrays (their queue picks it)")
            if values is not None and values.context != keys.context:
                raise InputError(f"{fname}: keys and values live in different OpenCL contexts")
            self.lz = launcher(keys.queue)
            self.keys, self.values = _flat(keys), None if values is None else _flat(values)
        else:
            self.lz = launcher(device)
            self.keys = self.lz.upload(keys) if self.n else None
            self.values = None if values is None or not self.n else self.lz.upload(values)

    def result(self, out_keys, out_values):
        """Sorted arrays in the caller's kind and dtypes."""
        q = self.lz.queue
        if out_keys is None:
            out_keys = cla.empty(q, 0, self.key_dtype)
        if self.value_dtype is not None and out_values is None:
            out_values = cla.empty(q, 0, self.value_dtype)
        out_keys = out_keys.view(self.key_dtype)[: self.n]
        out_values = None if self.value_dtype is None else out_values.view(self.value_dtype)[: self.n]
        if self.on_device:
            return out_keys, out_values
        return out_keys.get(), None if out_values is None else out_values.get()


def _flat(a):
    """A contiguous device array without offset (kernels take the buffer itself)."""
    if not a.flags.c_contiguous:
        raise InputError("sort inputs must be contiguous pyopencl arrays")
    return a.copy() if a.offset else a


def _copy(lz: Launcher, a, dtype):
    out = lz.empty(len(a), dtype)
    if len(a):
        lz.copy(out.data, a.data, byte_count=a.nbytes)
    return out


def _words(lz: Launcher, n: int):
    """A pooled temporary buffer of max(n, 1) 32-bit words (no array around it)."""
    return lz.buffer(4 * max(int(n), 1))


# --------------------------------------------------------------------------------------------
# Radix sort


def _mem(a):
    """The OpenCL buffer of a pyopencl array (a raw buffer and None pass through)."""
    return a.data if _is_device_array(a) else a


def _radix_device(lz: Launcher, keys, n: int, kind: int, values, index_values: bool, key_bits: int,
                  want_keys: bool = True):
    """Sort device buffers; returns (sorted keys or None, sorted values or None) as uint32 arrays.

    ``values``: a device array or None; ``index_values``: carry the element index as the value.
    Keys go out unmapped (the caller's patterns) unless ``kind`` is float and the input holds -0
    or NaN patterns key_unmap does not restore: then the sort runs on (key, index) and the keys
    and values are gathered from the input.
    """
    tn = tuning(lz.rt)
    u32, i32 = np.uint32, np.int32
    bits = tn.bits_for(n)
    radix = 1 << bits
    keymask = (1 << key_bits) - 1
    cu = lz.rt.device.max_compute_units
    defines = tn.radix_defines(lz.rt.device, bits)
    if tn.serial:
        tile_shift = max(tn.cpu_min_block.bit_length() - 1, (-(-n // defines["BLOCKS"]) - 1).bit_length())
        nb = -(-n // (1 << tile_shift))
        counts = [_words(lz, radix * nb) for _ in range(3)]
        ranges = _words(lz, 3 * nb)
        lz.launch("sorting/radix", "radix_histogram_blocks", nb, 1, _mem(keys), u32(n), i32(kind),
                  u32(keymask), u32(tile_shift), ranges, counts[0], counts[1], defines=defines)
        r = np.empty((nb, 3), np.uint32)
        lz.copy(r, ranges)
        kmin, kmax, specials = int(r[:, 0].min()), int(r[:, 1].max()), int(r[:, 2].sum())
        passes = list(range(max(1, -(-(kmin ^ kmax).bit_length() // bits))))
    else:
        wg = tn.radix_wg
        tile = wg * tn.radix_items
        nb = -(-n // tile)
        groups = max(1, min(cu * tn.hist_groups_per_unit, nb))
        chunk = -(-nb // groups) * tile
        groups = -(-n // chunk)
        hist = _words(lz, 4 * 256 + 1)
        lz.fill(hist, u32(0), (4 * 256 + 1) * 4)
        lz.launch("sorting/radix", "radix_histogram", groups * wg, wg,
                  _mem(keys), u32(n), i32(kind), u32(keymask), u32(chunk), hist, defines=defines)
        h = np.empty(4 * 256 + 1, np.uint32)
        read = lz.copy(h, hist, blocking=False)
        # while the totals travel to the host: the reduce and scan of pass 0, needed unless the
        # totals say every key has the same lowest digit (then redone for the first pass run)
        block_hist = _words(lz, 256 * nb)
        _reduce(lz, tn, _mem(keys), n, F_MAP if kind else 0, kind, 0, min(8, key_bits), block_hist, nb, hist,
                defines)
        read.wait()
        specials = int(h[4 * 256])
        passes = [p for p in range(-(-key_bits // bits)) if h[p * 256:(p + 1) * 256].max() < n] or [0]
    if kind == 2 and specials and (want_keys or values is not None):
        idx = _radix_device(lz, keys, n, kind, None, True, key_bits, want_keys=False)[1]
        out_k = _gather(lz, idx, keys, n, defines) if want_keys else None
        out_v = _gather(lz, idx, values, n, defines) if values is not None else (idx if index_values else None)
        return out_k, out_v

    has_values = values is not None or index_values
    interleave = tn.interleave and has_values and len(passes) > 1
    tmp = []
    for _ in range(min(2, len(passes) - 1)):
        if interleave:
            pair = _words(lz, 2 * n)
            tmp.append((pair, pair))
        else:
            tmp.append((_words(lz, n), _words(lz, n) if has_values else None))
    out_k = lz.empty(n, np.uint32) if want_keys else None
    out_v = lz.empty(n, np.uint32) if has_values else None

    def digit(p):
        return u32(p * bits), u32((1 << min(bits, key_bits - p * bits)) - 1)

    for i, p in enumerate(passes):
        first, last = i == 0, i == len(passes) - 1
        src = (_mem(keys), _mem(values)) if first else tmp[(i - 1) % 2]
        dst = (_mem(out_k), _mem(out_v)) if last else tmp[i % 2]
        flags = F_VALUES if has_values else 0
        if first:
            flags |= (F_MAP if kind else 0) | (F_IN_INDEX if index_values else 0)
        elif interleave:
            flags |= F_IN_PAIRS
        if last:
            flags |= (F_OUT_KEYS if want_keys else 0) | (F_UNMAP if kind else 0)
        else:
            flags |= F_OUT_KEYS | (F_OUT_PAIRS if interleave else 0)
        shift, dmask = digit(p)
        if tn.serial:
            nxt = None if last else counts[(i + 1) % 3]
            zero = counts[(i + 2) % 3] if i + 2 < len(passes) else None
            next_shift, next_dmask = digit(passes[i + 1]) if not last else (u32(0), u32(0))
            lz.launch("sorting/radix", "radix_scatter_count", nb, 1, *src, *dst, u32(n), u32(flags), i32(kind),
                      shift, dmask, u32(tile_shift), counts[i % 3], next_shift, next_dmask, nxt, zero,
                      defines=defines)
        else:
            if p > 0:
                _reduce(lz, tn, src[0], n, flags, kind, p, min(8, key_bits - 8 * p), block_hist, nb, hist, defines)
            args = (u32(n), u32(flags), i32(kind), shift, dmask)
            lz.launch("sorting/radix", "radix_scatter", nb * tn.radix_wg, tn.radix_wg, *src, *dst, *args, block_hist,
                      defines=defines)
    return out_k, out_v


def _reduce(lz: Launcher, tn: SortTuning, src, n: int, flags: int, kind: int, p: int, width: int, block_hist,
            nb: int, hist, defines: dict) -> None:
    """GPU build, pass ``p`` over ``src`` (its digit: ``width`` bits from bit 8 p): each block's
    digit counts (radix_upsweep), scanned into the blocks' global offsets per digit (radix_scan)."""
    u32 = np.uint32
    lz.launch("sorting/radix", "radix_upsweep", nb * tn.radix_wg, tn.radix_wg, src, u32(n), u32(flags),
              np.int32(kind), u32(8 * p), u32((1 << width) - 1), block_hist, defines=defines)
    lz.launch("sorting/radix", "radix_scan", 256 * tn.scan_wg, tn.scan_wg, block_hist, u32(nb), hist, u32(p * 256),
              defines=defines)


def _gather(lz: Launcher, index, src, n, defines: dict):
    """dst[i] = src[index[i]] (gather_u32 of the radix program built with ``defines``)."""
    out = lz.empty(n, np.uint32)
    wg = 256 if lz.rt.is_gpu else 64
    lz.launch("sorting/radix", "gather_u32", n, wg,
              _mem(index), _mem(src), out.data, np.uint32(n), defines=defines)
    return out


def radix_sort(keys, values=None, *, key_bits: int | None = None, device=None):
    """Stable LSD radix sort of ``keys`` (ascending), carrying ``values`` along.

    keys: uint32, int32 or float32, 1-D numpy or pyopencl array; values: None or the same kind
    and length, uint32, int32 or float32. ``key_bits`` (uint32 keys only, 0..32): order by
    ``keys & (2**key_bits - 1)`` alone (fewer passes); keys come back whole. ``device``: for
    numpy input, the OpenCL device (see :func:`clvox.cl.select_device`).
    Returns (sorted keys, sorted values or None), of the input's kind and dtypes.
    """
    job = _Job("radix_sort", keys, values, device)
    key_bits = check_key_bits(key_bits, job.kind, job.key_dtype)
    lz = job.lz
    if job.n <= 1 or key_bits == 0:
        return job.result(_copy(lz, job.keys, np.uint32) if job.n else None,
                          None if job.values is None or not job.n else _copy(lz, job.values, np.uint32))
    out_k, out_v = _radix_device(lz, job.keys, job.n, job.kind, job.values, False, key_bits)
    return job.result(out_k, out_v)


# --------------------------------------------------------------------------------------------
# Bitonic sort


def _bitonic_device(lz: Launcher, keys, n: int, kind: int, values, want_keys: bool = True,
                    index_values: bool = False):
    """Sort device buffers with the bitonic network; returns uint32 (keys or None, values or None)."""
    tn = tuning(lz.rt)
    wg = tn.bitonic_wg
    defines = {"TILE": tn.bitonic_tile, "BWG": wg}
    n2 = 1 << max(1, (n - 1).bit_length())
    tile = min(tn.bitonic_tile, n2)
    words = _words(lz, 2 * n2)
    u32 = np.uint32
    iwg = 64
    lz.launch("sorting/bitonic", "bitonic_init", n2, iwg,
              _mem(keys), u32(n), u32(n2), np.int32(kind), words, defines=defines)
    local = (n2 // tile) * wg
    lz.launch("sorting/bitonic", "bitonic_local", local, wg, words, u32(tile), u32(2), u32(tile), defines=defines)
    log_tile = tile.bit_length() - 1
    k = 2 * tile
    while k <= n2:
        j = k // 2
        while j >= tile:
            r = min(tn.bitonic_r_max, (j.bit_length() - 1) - log_tile + 1)
            items = n2 >> r
            lz.launch("sorting/bitonic", f"bitonic_global_{r}", items, min(64, items), words, u32(k), u32(j),
                      defines=defines)
            j >>= r
        lz.launch("sorting/bitonic", "bitonic_local", local, wg, words, u32(tile), u32(k), u32(k), defines=defines)
        k *= 2
    out_k = lz.empty(n, np.uint32) if want_keys else None
    has_values = values is not None or index_values
    out_v = lz.empty(n, np.uint32) if has_values else None
    flags = (1 if want_keys else 0) | (2 if values is not None else 0) | (4 if index_values else 0)
    lz.launch("sorting/bitonic", "bitonic_output", n, iwg, words, u32(n), u32(flags),
              np.int32(kind), _mem(keys), _mem(values), _mem(out_k), _mem(out_v), defines=defines)
    return out_k, out_v


def bitonic_sort(keys, values=None, *, device=None):
    """Stable bitonic sort of ``keys`` (ascending), carrying ``values`` along.

    Any N: the network runs on the next power of two, padded with words above every real key.
    Stable: it sorts (key, input index) pairs, so equal keys keep their input order. Inputs and
    outputs as :func:`radix_sort`.
    """
    job = _Job("bitonic_sort", keys, values, device)
    lz = job.lz
    if job.n <= 1:
        return job.result(_copy(lz, job.keys, np.uint32) if job.n else None,
                          None if job.values is None or not job.n else _copy(lz, job.values, np.uint32))
    out_k, out_v = _bitonic_device(lz, job.keys, job.n, job.kind, job.values)
    return job.result(out_k, out_v)


# --------------------------------------------------------------------------------------------
# Slices, back to front


def sort_slices_device(slices: Slices, e: np.ndarray, method: str, device):
    """sort_slices on the OpenCL device (``method`` "radix" or "bitonic"): distances, sort and one
    gather of every field on the device; returns (sorted slices, uint32 device permutation)."""
    n = len(slices)
    rt = get_runtime(device if device is not None else slices.runtime)
    lz = launcher(rt)
    if n == 0:
        return slices.select(np.zeros(0, np.int64)), cla.empty(rt.queue, 0, np.uint32)
    dev = device_arrays(slices, rt)
    u32 = np.uint32
    wg = 256 if rt.is_gpu else 64
    keys = _words(lz, n)
    lz.launch("sorting/slice_order", "slice_distance_keys", n, wg,
              dev["centers"].data, u32(n), np.float32(e[0]), np.float32(e[1]), np.float32(e[2]), keys)
    if n == 1:
        perm = lz.zeros(n, np.uint32)
    elif method == "radix":
        perm = _radix_device(lz, keys, n, 0, None, True, 32, want_keys=False)[1]
    else:
        perm = _bitonic_device(lz, keys, n, 0, None, want_keys=False, index_values=True)[1]
    out = {name: lz.empty(n * int(np.prod(shape, dtype=np.int64)), dtype)
           for name, (dtype, shape) in FIELDS.items()}
    lz.launch("sorting/slice_order", "gather_slices", n, wg, perm.data, u32(n),
              *(dev[f].data for f in FIELDS), *(out[f].data for f in FIELDS))
    # bounds and maxima do not depend on the order: the sorted slices keep the stats already known
    return Slices(slices.profile, slices.yarn_color, n, device=out, runtime=rt, stats=slices.stats,
                  reducer=slices.reducer), perm
