"""Resampled yarns and their slices (paper sections 3.1-3.3): :func:`make_slices`.

Samples: with ``samples_per_segment = m`` each segment gets m samples at t = j/m (j = 0..m-1),
uniform in t, and an open yarn one more at its last knot. With ``spacing = d`` a segment of arc
length L (a 16-chord estimate) gets max(1, ceil(L/d)) samples, evenly spaced in arc length.

At every sample sits a slice: a square of side 2 * radius centred on the sample, normal to the
yarn, with a frame of rows (side, up, forward) -- see ``kernels/resampling/frames.cl`` for its
definition: forward is the spline's own unit tangent at the sample (its analytic derivative), up
is parallel-transported along the yarn and turned about forward by alpha = twist * (distance to the
next sample).

Builds: :mod:`.opencl` (kernels/resampling/spline.cl, kernels/resampling/frames.cl) and
:mod:`.numpy`, the float64 reference the tests compare against; :mod:`.common` holds the segment
tables both use (Catmull-Rom, arc length, sample layout) and the fiber direction of paper eq. 1.

:func:`slice_stats`: the bounds, largest radius and spacings that planning, the voxelizer and the
preview need, reduced where the slices are (kernels/resampling/slice_stats.cl), once per Slices.
"""
from __future__ import annotations

import time

from ..checks import instance, one_of
from ..errors import InputError
from ..types.scene import Scene
from ..types.slices import Slices, SliceStats
from .common import Segments, check_sampling, fiber_direction_local, orientation_texture, sample_layout, segment_quads
from .numpy import make_slices_numpy, slice_stats_numpy
from .opencl import device_arrays, make_slices_opencl, slice_stats_opencl

__all__ = ["Segments", "device_arrays", "fiber_direction_local", "make_slices", "orientation_texture", "slice_stats"]


def make_slices(scene: Scene, samples_per_segment: int | None = None, spacing: float | None = None, *,
                device=None, backend: str = "opencl", segments: Segments | None = None) -> Slices:
    """Resample every yarn of ``scene`` and place a slice at each sample.

    Give ``samples_per_segment`` (samples per pair of control points, uniform in t) or
    ``spacing`` (world units, even in arc length); the default is a spacing of a quarter of the
    smallest yarn radius. ``backend`` is ``"opencl"`` (on ``device``, see
    :func:`clvox.cl.select_device`) or ``"numpy"`` (the float64 reference, rounded to float32).
    ``segments``: the scene's :class:`Segments` where the caller made them already.
    """
    instance("scene", scene, Scene, "a clvox.Scene", where="make_slices")
    one_of("backend", backend, ("opencl", "numpy"))
    m, d = check_sampling(scene, samples_per_segment, spacing)
    t0 = time.perf_counter()
    if segments is None:
        quads, seg_yarn = segment_quads(scene)
        arc = None
    elif len(segments.quads) == int(scene.n_segments().sum()):
        quads, seg_yarn, arc = segments.quads, segments.yarn, segments.arc
    else:
        raise InputError(f"segments of {len(segments.quads)} spline segments for a scene of "
                         f"{int(scene.n_segments().sum())}: make them with Segments.of(scene)")
    count, first, div, yarn_first, yarn_count = sample_layout(scene, quads, seg_yarn, m, d, arc)
    n = int(count.sum())
    if n >= 2**31:
        raise InputError(f"{n} slices exceed the 2^31 - 1 that one run handles; use a larger spacing "
                         f"or fewer samples per segment, or voxelize the scene in parts")
    timings = {"layout": time.perf_counter() - t0}
    if backend == "numpy":
        return make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings)
    return make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings,
                               device)


def slice_stats(slices: Slices, runtime=None) -> SliceStats:
    """The :class:`SliceStats` of ``slices`` (kept in ``slices.stats``: computed once). Reduced on
    the device the slices live on, or on ``runtime``'s (host fields are uploaded there, where the
    caller needs them anyway), so that nothing is copied to the host; host slices without a
    runtime are reduced by the numpy reference."""
    if slices.stats is None:
        if runtime is None and slices.runtime is None:
            slices.stats = slice_stats_numpy(slices)
        else:
            slices.stats = slice_stats_opencl(slices, runtime)
    return slices.stats
