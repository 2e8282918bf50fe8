"""The OpenCL build of the resampling stage: one work-item per spline segment
(kernels/resampling/spline.cl), one per yarn for the frames (kernels/resampling/frames.cl:
parallel transport is sequential along a yarn). The slices stay on the device."""
from __future__ import annotations

import numpy as np

from ..cl import StageTimes, launcher
from ..types.slices import FIELDS, Slices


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
    return Slices(scene.profile, scene.color, n, device=out, runtime=lz.rt, timings=timings)


def device_arrays(slices: Slices, runtime=None) -> dict:
    """The fields of ``slices`` as flat pyopencl arrays on ``runtime``'s device (default: the
    device they live on, else the default device): uploaded once, then cached in the slices."""
    lz = launcher(runtime if runtime is not None else slices.runtime)
    dev = slices.device_cache(lz.rt)
    for name in FIELDS:
        if name not in dev:
            dev[name] = lz.upload(slices.field(name), pooled=False)
    return dev
