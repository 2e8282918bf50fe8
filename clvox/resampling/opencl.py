"""The OpenCL build of the resampling stage: one work-item per spline segment
(kernels/resampling/spline.cl), one per yarn for the frames (kernels/resampling/frames.cl:
parallel transport is sequential along a yarn). The slices stay on the device, and so do the
reductions over them (kernels/resampling/slice_stats.cl)."""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from ..cl import StageTimes, launcher
from ..types.slices import FIELDS, Slices, SliceStats

STATS = 8  # partials per work-group of kernels/resampling/slice_stats.cl
STATS_ITEMS = 64  # slices per work-item and pass at least, before more work-groups are taken
STATS_GROUPS = 1024  # work-groups at most


def make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings, device) -> Slices:
    """The slices of the sample layout (:func:`clvox.resampling.common.sample_layout`) made on
    ``device``; ``timings`` gains the device seconds of upload, resample and frames."""
    lz = launcher(device)
    times = StageTimes()
    with lz.stage(times, "upload"):
        dev = {name: lz.upload(a) for name, a in (
            ("quads", quads.astype(np.float32)), ("seg_first", first.astype(np.int32)),
            ("seg_count", count.astype(np.int32)), ("seg_div", div.astype(np.float32)),
            ("yarn_first", yarn_first.astype(np.int32)), ("yarn_count", yarn_count.astype(np.int32)),
            ("yarn_closed", scene.closed.astype(np.int32)), ("yarn_twist", scene.twist.astype(np.float32)),
            ("yarn_radius", scene.radius.astype(np.float32)))}
    out = {name: lz.empty(n * int(np.prod(shape, dtype=np.int64)), dtype, pooled=False)
           for name, (dtype, shape) in FIELDS.items()}
    n_seg, n_yarns = len(quads), scene.n_yarns
    local = 64
    with lz.stage(times, "resample"):
        if n_seg:
            lz.launch("resampling/spline", "resample_segments", n_seg, local, dev["quads"].data,
                      dev["seg_first"].data, dev["seg_count"].data, dev["seg_div"].data, out["centers"].data,
                      out["frames"].data, np.int32(n_seg), defines={"ARC_LENGTH": None} if arc else None)
    with lz.stage(times, "frames"):
        if n_yarns:
            lz.launch("resampling/frames", "yarn_frames", n_yarns, local, out["centers"].data,
                      dev["yarn_first"].data, dev["yarn_count"].data, dev["yarn_closed"].data, dev["yarn_twist"].data,
                      dev["yarn_radius"].data, out["frames"].data, out["yarn"].data, out["radius"].data,
                      out["alpha"].data, out["spacing"].data, np.int32(n_yarns))
    timings.update(times.seconds())
    return Slices(scene.profile, scene.color, n, device=out, runtime=lz.rt, timings=timings,
                  reducer=slice_stats_opencl)


def device_arrays(slices: Slices, runtime=None) -> dict:
    """The fields of ``slices`` as flat pyopencl arrays on ``runtime``'s device (default: the
    device they live on, else the default device): uploaded once, then cached in the slices."""
    lz = launcher(runtime if runtime is not None else slices.runtime)
    dev = slices.device_cache(lz.rt, reducer=slice_stats_opencl)
    for name in FIELDS:
        if name not in dev:
            dev[name] = lz.upload(slices.field(name), pooled=False)
    return dev


def slice_stats_opencl(slices: Slices, runtime=None) -> SliceStats:
    """:class:`SliceStats` of ``slices`` reduced on ``runtime``'s device (default: the one they
    live on; host fields are uploaded once, :func:`device_arrays`): one launch, one read of the
    work-groups' partials and the per-yarn maxima; ``slices.timings["stats"]``: its device seconds."""
    lz = launcher(runtime if runtime is not None else slices.runtime)
    n, n_yarns = len(slices), len(slices.yarn_color)
    if n == 0:
        return SliceStats(np.zeros(3), np.zeros(3), 0.0, 0.0, np.zeros(n_yarns))
    dev = device_arrays(slices, lz.rt)
    local = 256 if lz.rt.is_gpu else 64
    groups = int(min(STATS_GROUPS, -(-n // (local * STATS_ITEMS))))
    per_group = -(-n // groups)
    times = StageTimes()
    out = lz.buffer(4 * (STATS * groups + n_yarns))
    with lz.stage(times, "stats"):
        if n_yarns:
            lz.fill(out, np.uint32(0), 4 * n_yarns, offset=4 * STATS * groups)
        lz.launch("resampling/slice_stats", "slice_stats", groups * local, local, dev["centers"].data,
                  dev["frames"].data, dev["radius"].data, dev["spacing"].data, dev["yarn"].data, np.uint32(n),
                  np.uint32(per_group), np.uint32(groups), np.int32(n_yarns), out, cl.LocalMemory(4 * local))
        res = lz.read(out, np.float32, STATS * groups + n_yarns)
    out.release()
    slices.timings.update(times.seconds())
    p = res[:STATS * groups].reshape(groups, STATS)
    return SliceStats(p[:, 0:3].min(axis=0).astype(np.float64), p[:, 3:6].max(axis=0).astype(np.float64),
                      float(p[:, 6].max()), float(p[:, 7].max()), res[STATS * groups:].astype(np.float64))
