"""Resampled yarns and their slices (paper sections 3.1-3.3).

Each yarn's control points are interpolated with a uniform Catmull-Rom spline that passes through
every knot with tangent (P[i+1] - P[i-1]) / 2. An open yarn's end segments use a reflected
phantom point, P[-1] = 2 P[0] - P[1] and P[n] = 2 P[n-1] - P[n-2], so its end tangents point
along the end chords; a closed yarn wraps around.

Samples: with ``samples_per_segment = m`` each segment gets m samples at t = j/m (j = 0..m-1),
uniform in t, and an open yarn one more at its last knot. With ``spacing = d`` a segment of arc
length L (a 16-chord estimate) gets max(1, ceil(L/d)) samples, evenly spaced in arc length.

At every sample sits a slice: a square of side 2 * radius centred on the sample, normal to the
yarn, with a frame of rows (side, up, forward) -- see ``kernels/resampling/frames.cl`` for its definition:
forward is the unit next-minus-current difference, up is parallel-transported along the yarn and
turned about forward by alpha = twist * (distance to the next sample).

Two backends compute the same maths: ``"opencl"`` (kernels/resampling/spline.cl, kernels/resampling/frames.cl) and
``"numpy"``, the float64 reference the tests compare against.
"""
from __future__ import annotations

import time

import numpy as np

from .errors import InputError
from .types.scene import Scene
from .types.slices import FIELDS, Slices

ARC_STEPS = 16


# --------------------------------------------------------------------------------------------
# Segment tables (host side, shared by both backends)


def _check_sampling(scene: Scene, samples_per_segment, spacing) -> tuple[int | None, float | None]:
    if samples_per_segment is not None and spacing is not None:
        raise InputError("give samples_per_segment or spacing, not both")
    if samples_per_segment is None and spacing is None:
        return None, float(scene.radius.min()) / 4.0 if scene.n_yarns else 1.0
    if samples_per_segment is not None:
        m = samples_per_segment
        if int(m) != m or int(m) < 1:
            raise InputError(f"samples_per_segment must be a positive integer, got {m!r}")
        return int(m), None
    d = float(spacing)
    if not (np.isfinite(d) and d > 0):
        raise InputError(f"spacing must be a positive number (world units), got {spacing!r}")
    return None, d


def segment_quads(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Control quadruples (S, 4, 3) float64 of every spline segment, and each segment's yarn (S,).

    Segments are ordered by yarn, then along it; phantom end points are reflected (module docs).
    """
    counts = np.diff(scene.offsets)
    nseg = scene.n_segments()
    seg_yarn = np.repeat(np.arange(scene.n_yarns), nseg)
    k = np.arange(nseg.sum()) - np.repeat(np.cumsum(nseg) - nseg, nseg)  # segment index in its yarn
    n = counts[seg_yarn]
    base = scene.offsets[:-1][seg_yarn]
    closed = scene.closed[seg_yarn]
    pts = scene.points
    quads = np.empty((len(k), 4, 3))
    for slot, off in enumerate((-1, 0, 1, 2)):
        j = k + off
        wrapped = np.mod(j, n)
        inside = (j >= 0) & (j < n)
        idx = np.where(closed | inside, wrapped, np.clip(j, 0, n - 1))
        quads[:, slot] = pts[base + idx]
        lo, hi = ~closed & (j < 0), ~closed & (j >= n)
        if lo.any():  # P[-1] = 2 P[0] - P[1]
            quads[lo, slot] = 2.0 * pts[base[lo]] - pts[base[lo] + 1]
        if hi.any():  # P[n] = 2 P[n-1] - P[n-2]
            quads[hi, slot] = 2.0 * pts[base[hi] + n[hi] - 1] - pts[base[hi] + n[hi] - 2]
    return quads, seg_yarn


def catmull_rom(quads: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom points of segments ``quads`` (S, 4, 3) at parameters ``t`` (S,) or (S, k)."""
    p0, p1, p2, p3 = (quads[:, i] for i in range(4))
    q0, q2, q3 = p0 - p1, p2 - p1, p3 - p1
    t = np.asarray(t, dtype=np.float64)
    tt = t[..., None]
    a, b, c = q2 - q0, 2 * q0 + 4 * q2 - q3, -q0 - 3 * q2 + q3
    if t.ndim == 2:
        a, b, c, p1 = a[:, None], b[:, None], c[:, None], p1[:, None]
    return p1 + 0.5 * (tt * (a + tt * (b + tt * c)))


def _arc_tables(quads: np.ndarray) -> np.ndarray:
    """Cumulative 16-chord arc length of each segment, (S, 17)."""
    t = np.broadcast_to(np.arange(ARC_STEPS + 1) / ARC_STEPS, (len(quads), ARC_STEPS + 1))
    p = catmull_rom(quads, t)
    return np.concatenate([np.zeros((len(quads), 1)),
                           np.cumsum(np.linalg.norm(np.diff(p, axis=1), axis=2), axis=1)], axis=1)


def sample_layout(scene: Scene, quads: np.ndarray, seg_yarn: np.ndarray, m: int | None, d: float | None):
    """Per segment: samples to write, first sample index, t divisor; per yarn: first sample, count."""
    last_of_open = np.zeros(len(quads), dtype=bool)
    nseg = scene.n_segments()
    ends = np.cumsum(nseg) - 1
    last_of_open[ends[~scene.closed & (nseg > 0)]] = True
    if m is not None:
        div = np.full(len(quads), float(m))
    else:
        arc = _arc_tables(quads)[:, -1]
        div = np.maximum(1.0, np.ceil(arc / d))
    count = div.astype(np.int64) + last_of_open
    first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    yarn_count = np.bincount(seg_yarn, weights=count, minlength=scene.n_yarns).astype(np.int64)
    yarn_first = np.concatenate([[0], np.cumsum(yarn_count)[:-1]]).astype(np.int64)
    return count, first, div, yarn_first, yarn_count


# --------------------------------------------------------------------------------------------
# Backends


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
    m, d = _check_sampling(scene, samples_per_segment, spacing)
    t0 = time.perf_counter()
    quads, seg_yarn = segment_quads(scene)
    count, first, div, yarn_first, yarn_count = sample_layout(scene, quads, seg_yarn, m, d)
    n = int(count.sum())
    if n >= 2**31:
        raise InputError(f"{n} slices exceed the 2^31 - 1 that one run handles; use a larger spacing "
                         f"or fewer samples per segment, or voxelize the scene in parts")
    timings = {"layout": time.perf_counter() - t0}
    if backend == "numpy":
        return _make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings)
    if backend != "opencl":
        raise InputError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
    return _make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings,
                               device)


def _make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings) -> Slices:
    t0 = time.perf_counter()
    seg = np.repeat(np.arange(len(quads)), count)
    j = np.arange(n) - np.repeat(first, count)
    f = j / div[seg]
    if arc:
        cum = _arc_tables(quads)[seg]
        target = f * cum[:, -1]
        k = np.clip((cum[:, 1:ARC_STEPS] <= target[:, None]).sum(axis=1), 0, ARC_STEPS - 1)
        lo, hi = cum[np.arange(n), k], cum[np.arange(n), k + 1]
        span = hi - lo
        frac = np.where(span > 0, np.clip((target - lo) / np.where(span > 0, span, 1), 0, 1), 0)
        t = (k + frac) / ARC_STEPS
    else:
        t = f
    centers = catmull_rom(quads[seg], t)
    timings["resample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames, spacing_ = _frames_numpy(centers, yarn_first, yarn_count, scene.closed, scene.twist)
    yarn = np.repeat(np.arange(scene.n_yarns), yarn_count)
    radius = scene.radius[yarn]
    alpha = scene.twist[yarn] * spacing_
    timings["frames"] = time.perf_counter() - t0
    host = {"centers": centers.astype(np.float32), "frames": frames.astype(np.float32),
            "yarn": yarn.astype(np.int32), "radius": radius.astype(np.float32),
            "alpha": alpha.astype(np.float32), "spacing": spacing_.astype(np.float32)}
    return Slices(scene.profile, scene.color, n, host=host, timings=timings)


def _frames_numpy(centers, yarn_first, yarn_count, closed, twist):
    """float64 reference of kernels/resampling/frames.cl, stepping all yarns in lock-step."""
    n = len(centers)
    nxt = np.arange(1, n + 1)
    last = yarn_first + yarn_count - 1
    nxt[last] = np.where(closed, yarn_first, last)
    d = centers[nxt] - centers
    dist = np.linalg.norm(d, axis=1)
    fwd = np.divide(d, dist[:, None], out=np.zeros_like(d), where=dist[:, None] > 0)
    open_last = last[~closed]
    has_prev = yarn_count[~closed] > 1
    fwd[open_last[has_prev]] = fwd[open_last[has_prev] - 1]
    dist[open_last[has_prev]] = dist[open_last[has_prev] - 1]
    zero = dist == 0  # repeated samples keep the previous forward vector (first: +x)
    frames = np.empty((n, 3, 3))
    y_alive = np.flatnonzero(yarn_count > 0)
    up = np.zeros((len(y_alive), 3))
    f_prev = np.tile([1.0, 0.0, 0.0], (len(y_alive), 1))
    a_prev = np.zeros(len(y_alive))
    for i in range(int(yarn_count.max()) if len(yarn_count) else 0):
        alive = i < yarn_count[y_alive]
        ys = y_alive[alive]
        g = yarn_first[ys] + i
        f = np.where(zero[g][:, None], f_prev[alive], fwd[g])
        fwd[g] = f
        u = up[alive]
        if i == 0:
            u = _initial_up(f)
        else:
            u = _rotate_about(_transport(u, f_prev[alive], f), f, a_prev[alive])
        u = u - np.sum(u * f, axis=1, keepdims=True) * f
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        frames[g, 0] = np.cross(u, f)
        frames[g, 1] = u
        frames[g, 2] = f
        up[alive], f_prev[alive] = u, f
        a_prev[alive] = twist[ys] * dist[g]
    return frames, dist


def _initial_up(f: np.ndarray) -> np.ndarray:
    a = np.abs(f)
    axis = np.where((a[:, 0] <= a[:, 1]) & (a[:, 0] <= a[:, 2]), 0, np.where(a[:, 1] <= a[:, 2], 1, 2))
    e = np.eye(3)[axis]
    u = e - np.sum(e * f, axis=1, keepdims=True) * f
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _transport(v, a, b):
    c = np.sum(a * b, axis=1, keepdims=True)
    k = np.cross(a, b)
    kv = np.cross(k, v)
    rot = v + kv + np.cross(k, kv) / np.where(c > -0.9999, 1.0 + c, 1.0)
    proj = v - np.sum(v * b, axis=1, keepdims=True) * b
    return np.where(c > -0.9999, rot, proj)


def _rotate_about(v, k, a):
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    return v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=1, keepdims=True) * (1 - c)


def _make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings, device) -> Slices:
    import pyopencl.array as cla

    from .cl import get_runtime, round_up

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
    import pyopencl.array as cla

    from .cl import get_runtime

    rt = get_runtime(runtime if runtime is not None else slices.runtime)
    dev = slices.device_cache(rt)
    for name in FIELDS:
        if name not in dev:
            flat = np.ascontiguousarray(slices.field(name)).reshape(-1)
            dev[name] = cla.to_device(rt.queue, flat) if flat.size else cla.empty(rt.queue, 1, flat.dtype)
    return dev


# --------------------------------------------------------------------------------------------
# Fiber orientation (paper eq. 1)


def fiber_direction_local(x, y, alpha, spacing) -> np.ndarray:
    """Unit fiber direction in a slice's local frame (side, up, forward), paper eq. 1.

    ``x``, ``y``: local position (world units); ``alpha``: twist angle to the next slice
    (radians); ``spacing``: distance to the next slice (world units). Broadcasts; (..., 3).
    """
    x, y, alpha, spacing = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, alpha, spacing)))
    c, s = np.cos(alpha), np.sin(alpha)
    d = np.stack([(1 - c) * x - s * y, s * x + (1 - c) * y, spacing], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def orientation_texture(profile_shape: tuple[int, int], radius: float, alpha: float, spacing: float) -> np.ndarray:
    """The orientation texture of paper eq. 1: (H, W, 3) float32 unit fiber directions in the
    slice's local frame, evaluated at each texel centre, for one twist step and spacing."""
    h, w = profile_shape
    x = ((np.arange(w) + 0.5) / w * 2 - 1) * radius
    y = ((np.arange(h) + 0.5) / h * 2 - 1) * radius
    gx, gy = np.meshgrid(x, y)
    return fiber_direction_local(gx, gy, alpha, spacing).astype(np.float32)
