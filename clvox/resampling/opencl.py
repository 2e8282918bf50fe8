"""The OpenCL build of the resampling stage: one work-item per spline segment
(kernels/resampling/spline.cl), one per yarn for the frames (kernels/resampling/frames.cl:
parallel transport is sequential along a yarn). The slices stay on the device."""
from __future__ import annotations

import time

import numpy as np
import pyopencl.array as cla

from ..cl import get_runtime, round_up
from ..types.slices import FIELDS, Slices


def make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings, device) -> Slices:
    rt = get_runtime(device)
    q = rt.queue
    t0 = time.perf_counter()
    dev = {
        "quads": cla.to_device(q, quads.astype(np.float32).reshape(-1)),
        "seg_first": cla.to_device(q, first.astype(np.int32)),
        "seg_count": cla.to_device(q, count.astype(np.int32)),
        "seg_div": cla.to_device(q, div.astype(np.float32)),
        "yarn_first": cla.to_device(q, yarn_first.astype(np.int32)),
        "yarn_count": cla.to_device(q, yarn_count.astype(np.int32)),
        "yarn_closed": cla.to_device(q, scene.closed.astype(np.int32)),
        "yarn_twist": cla.to_device(q, scene.twist.astype(np.float32)),
        "yarn_radius": cla.to_device(q, scene.radius.astype(np.float32)),
    }
    out = {name: cla.empty(q, max(1, n * int(np.prod(shape, dtype=np.int64))), dtype)
           for name, (dtype, shape) in FIELDS.items()}
    q.finish()
    timings["upload"] = time.perf_counter() - t0
    n_seg, n_yarns = len(quads), scene.n_yarns
    local = 64
    t0 = time.perf_counter()
    if n_seg:
        k = rt.kernel("resampling/spline", "resample_segments", {"ARC_LENGTH": None} if arc else None)
        k(q, (round_up(n_seg, local),), (local,), dev["quads"].data, dev["seg_first"].data,
          dev["seg_count"].data, dev["seg_div"].data, out["centers"].data, np.int32(n_seg))
    q.finish()
    timings["resample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if n_yarns:
        k = rt.kernel("resampling/frames", "yarn_frames")
        k(q, (round_up(n_yarns, local),), (local,), out["centers"].data, dev["yarn_first"].data,
          dev["yarn_count"].data, dev["yarn_closed"].data, dev["yarn_twist"].data, dev["yarn_radius"].data,
          out["frames"].data, out["yarn"].data, out["radius"].data, out["alpha"].data, out["spacing"].data,
          np.int32(n_yarns))
    q.finish()
    timings["frames"] = time.perf_counter() - t0
    return Slices(scene.profile, scene.color, n, device=out, runtime=rt, timings=timings)


def device_arrays(slices: Slices, runtime=None) -> dict:
    """The fields of ``slices`` as flat pyopencl arrays on ``runtime``'s device (default: the
    device they live on, else the default device): uploaded once, then cached in the slices."""
    rt = get_runtime(runtime if runtime is not None else slices.runtime)
    dev = slices.device_cache(rt)
    for name in FIELDS:
        if name not in dev:
            flat = np.ascontiguousarray(slices.field(name)).reshape(-1)
            dev[name] = cla.to_device(rt.queue, flat) if flat.size else cla.empty(rt.queue, 1, flat.dtype)
    return dev
