"""Key-value sorts on OpenCL devices and the slice order of the preview (paper section 4.1).

``radix_sort`` and ``bitonic_sort`` sort 32-bit keys (uint32, int32 or float32) with optional
32-bit values (uint32, int32 or float32) in ascending key order. They take numpy arrays (sorted
on ``device``, returned as numpy arrays) or ``pyopencl.array.Array`` (sorted on the array's queue,
returned as new device arrays; the data never visits the host). Float keys are ordered as numpy
orders them: -inf < ... < -0 == +0 < ... < +inf < NaN, every NaN equal. Both sorts are stable,
so their output equals ``keys[np.argsort(keys, kind="stable")]`` bit for bit (-0 and +0 and
different NaN patterns come back as they went in, in their input order).

``sort_slices`` orders slices back to front for alpha blending: squared distances of the slice
centres to the eye (kernels/sorting/slice_order.cl), a sort of the keys ``~key_map(d2)`` (descending
distance, equal distances in slice order), then one device-to-device gather of every field.

Radix sort (kernels/sorting/radix.cl): LSD, 8-bit digits (11-bit on CPUs from 512K keys: three
passes for 32-bit keys), reduce-then-scan per pass (per-block
digit counts, their scan in digit-major order, a stable scatter); no work-group ever waits for
another (PoCL gives no forward-progress guarantee between work-groups, so no decoupled
look-back and no spin waits). A first kernel reads every key once; the host reads a few numbers
back from it (one small synchronous read per sort) and skips passes whose digit is the same for
every key (e.g. the top byte of distances within a factor of four of each other): on GPUs any
such pass (from the counts of all four digits), on CPUs the leading ones (from the key range).
``key_bits`` (uint32 keys) sorts by the low bits only. On GPUs the first pass's reduce and
scan run while those numbers travel to the host (redone where the first pass turns out to be
another). Float keys holding -0 or NaN patterns
other than 0x7fc00000 are sorted as (key, index) and gathered, so their bits come back as given.

Bitonic sort (kernels/sorting/bitonic.cl): the keys, padded with all-ones words to a power of two,
are sorted as 64-bit (key_map(key) << 32 | index) words, which makes the network stable; values
(and the keys that key_unmap cannot restore) are gathered from the input by index. Stages whose
compare distance fits a tile run in local memory, one launch per stage; longer distances run
``R`` steps per launch on 2**R words held per work-item.

Tunables (chosen per device by :func:`tuning`, see :class:`SortTuning`):
  CPU devices (PoCL; 2 cores here, a work-group runs as loops over its work-items, barriers are
    costly, local memory is ordinary cache): the serial radix build, work-groups of one
    work-item walking a contiguous block of 2^k >= ``cpu_min_block`` keys, about
    ``cpu_blocks_per_unit`` blocks per compute unit (at most 64, fewer with 11-bit digits); one
    kernel per pass that also counts the next pass's digits, software write-combining with 64-byte
    streaming stores; intermediate passes keep (key, value) interleaved (half the write streams);
    the scatter is compiled once per flag set the host's passes use (no flag tests in its
    element loop: about 30 % less CPU time here). This build runs on CPU devices only. Bitonic: one
    work-item per tile of 32768 words (256 KiB, in L2), whose steps are contiguous min/max runs
    the compiler vectorises; up to R = 4 global steps per launch.
  GPUs: radix work-groups of 256 work-items, 16 keys each (blocks of 4096; 8 where local memory
    is under the 43 KiB the scatter needs): loads first, ranking with local-memory bit masks (one
    barrier per round of 256 keys), the block staged in local memory in digit order and written
    out coalesced; keys and values in separate arrays
    (the upsweep reads keys only); the all-digit histogram with 8 work-groups per compute unit.
    Bitonic tile 2048 words, 256 work-items, R = 3 (8 words per work-item in registers).
Kernels launch through :mod:`clvox.cl.launch` (typed scalar arguments; temporaries and results
from the memory pool of the context, so a buffer freed by one sort is reused by the next;
:func:`free_memory` gives the idle ones back).
"""
from __future__ import annotations

from ..cl import free_memory
from ..checks import one_of
from ..errors import InputError
from ..types.slices import Slices
from .common import check_eye
from .numpy import slice_keys_numpy, sort_slices_numpy
from .opencl import SortTuning, bitonic_sort, radix_sort, sort_slices_device, tuning

__all__ = ["SortTuning", "bitonic_sort", "free_memory", "radix_sort", "slice_keys_numpy", "sort_slices", "tuning"]


def sort_slices(slices, eye, method: str = "radix", *, device=None):
    """The slices ordered back to front as seen from ``eye`` (world units), for alpha blending.

    Order: descending squared distance of the slice centres to ``eye``; equal distances keep
    slice order. ``method``: "radix" or "bitonic" (distances, sort and one gather of every field
    on the OpenCL device: ``device``, or the device the slices live on) or "numpy" (the host
    reference, same order). Returns (sorted :class:`clvox.Slices`, permutation) with
    ``sorted.field(f)[i] == slices.field(f)[permutation[i]]``; the permutation is a uint32 pyopencl
    array for the device methods (the sorted slices stay on the device) and a numpy array for
    "numpy".
    """
    if not isinstance(slices, Slices):
        raise InputError(f"sort_slices needs clvox.Slices, got {type(slices).__name__}")
    one_of("method", method, ("radix", "bitonic", "numpy"), where="sort_slices")
    e = check_eye(eye)
    if method == "numpy":
        return sort_slices_numpy(slices, e)
    return sort_slices_device(slices, e, method, device)
