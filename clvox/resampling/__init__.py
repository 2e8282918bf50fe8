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
"""
from __future__ import annotations

import time

from ..checks import one_of
from ..errors import InputError
from ..types.scene import Scene
from ..types.slices import Slices
from .common import check_sampling, fiber_direction_local, orientation_texture, sample_layout, segment_quads
from .numpy import make_slices_numpy
from .opencl import device_arrays, make_slices_opencl

__all__ = ["device_arrays", "fiber_direction_local", "make_slices", "orientation_texture"]


def make_slices(scene: Scene, samples_per_segment: int | None = None, spacing: float | None = None, *,
                device=None, backend: str = "opencl") -> Slices:
    """Resample every yarn of ``scene`` and place a slice at each sample.

    Give ``samples_per_segment`` (samples per pair of control points, uniform in t) or
    ``spacing`` (world units, even in arc length); the default is a spacing of a quarter of the
    smallest yarn radius. ``backend`` is ``"opencl"`` (on ``device``, see
    :func:`clvox.cl.select_device`) or ``"numpy"`` (the float64 reference, rounded to float32).
    """
    if not isinstance(scene, Scene):
        raise InputError(f"make_slices needs a clvox.Scene, got {type(scene).__name__}")
    m, d = check_sampling(scene, samples_per_segment, spacing)
    t0 = time.perf_counter()
    quads, seg_yarn = segment_quads(scene)
    count, first, div, yarn_first, yarn_count = sample_layout(scene, quads, seg_yarn, m, d)
    n = int(count.sum())
    if n >= 2**31:
        raise InputError(f"{n} slices exceed the 2^31 - 1 that one run handles; use a larger spacing "
                         f"or fewer samples per segment, or voxelize the scene in parts")
    timings = {"layout": time.perf_counter() - t0}
    if one_of("backend", backend, ("opencl", "numpy")) == "numpy":
        return make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings)
    return make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings,
                               device)

