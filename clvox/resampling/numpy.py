"""The float64 numpy reference of the resampling stage (``make_slices(..., backend="numpy")``):
the maths of kernels/resampling/spline.cl and kernels/resampling/frames.cl, rounded to float32 at
the end; and :func:`slice_stats_numpy`, the reference of kernels/resampling/slice_stats.cl."""
from __future__ import annotations

import time

import numpy as np

from ..types.slices import FIELDS, Slices, SliceStats, square_bounds
from .common import ARC_STEPS, arc_tables, catmull_rom, catmull_rom_tangent


def make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings) -> Slices:
    if n == 0:  # a scene without yarns: no slices, as the OpenCL build gives
        host = {name: np.zeros((0, *shape), dtype) for name, (dtype, shape) in FIELDS.items()}
        return Slices(scene.profile, scene.color, 0, host=host, timings=timings)
    t0 = time.perf_counter()
    seg = np.repeat(np.arange(len(quads)), count)
    j = np.arange(n) - np.repeat(first, count)
    f = j / div[seg]
    if arc:
        cum = arc_tables(quads)[seg]
        target = f * cum[:, -1]
        k = np.clip((cum[:, 1:ARC_STEPS] <= target[:, None]).sum(axis=1), 0, ARC_STEPS - 1)
        lo, hi = cum[np.arange(n), k], cum[np.arange(n), k + 1]
        span = hi - lo
        frac = np.where(span > 0, np.clip((target - lo) / np.where(span > 0, span, 1), 0, 1), 0)
        t = (k + frac) / ARC_STEPS
    else:
        t = f
    centers = catmull_rom(quads[seg], t)
    tangents = catmull_rom_tangent(quads[seg], t)
    timings["resample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames, spacing_ = _frames_numpy(centers, tangents, yarn_first, yarn_count, scene.closed, scene.twist)
    yarn = np.repeat(np.arange(scene.n_yarns), yarn_count)
    radius = scene.radius[yarn]
    alpha = scene.twist[yarn] * spacing_
    timings["frames"] = time.perf_counter() - t0
    host = {"centers": centers.astype(np.float32), "frames": frames.astype(np.float32),
            "yarn": yarn.astype(np.int32), "radius": radius.astype(np.float32),
            "alpha": alpha.astype(np.float32), "spacing": spacing_.astype(np.float32)}
    return Slices(scene.profile, scene.color, n, host=host, timings=timings)


def slice_stats_numpy(slices: Slices) -> SliceStats:
    """:class:`SliceStats` of ``slices`` on the host (the float32 values of the device's reduction):
    the per-yarn maxima reduce each run of equal yarn first, then merge the runs."""
    n_yarns = len(slices.yarn_color)
    if len(slices) == 0:
        return SliceStats(np.zeros(3), np.zeros(3), 0.0, 0.0, np.zeros(n_yarns))
    lo, hi = square_bounds(slices.centers, slices.frames, slices.radius)
    spacing, yarn = slices.spacing, slices.yarn
    starts = np.flatnonzero(np.concatenate([[True], yarn[1:] != yarn[:-1]]))
    run_max, run_yarn = np.fmax.reduceat(spacing, starts), yarn[starts]
    valid = (run_yarn >= 0) & (run_yarn < n_yarns)
    per_yarn = np.zeros(n_yarns, np.float32)
    np.fmax.at(per_yarn, run_yarn[valid], run_max[valid])
    return SliceStats(lo, hi, float(np.fmax.reduce(slices.radius, initial=0.0)),
                      float(np.fmax.reduce(spacing, initial=0.0)), per_yarn.astype(np.float64))


def _frames_numpy(centers, tangents, yarn_first, yarn_count, closed, twist):
    """float64 reference of kernels/resampling/frames.cl, stepping all yarns in lock-step."""
    n = len(centers)
    nxt = np.arange(1, n + 1)
    last = yarn_first + yarn_count - 1
    nxt[last] = np.where(closed, yarn_first, last)
    d = centers[nxt] - centers
    dist = np.linalg.norm(d, axis=1)
    chord = np.divide(d, dist[:, None], out=np.zeros_like(d), where=dist[:, None] > 0)
    open_last = last[~closed]
    has_prev = yarn_count[~closed] > 1
    dist[open_last[has_prev]] = dist[open_last[has_prev] - 1]
    no_chord = dist == 0
    no_chord[open_last] = True  # the last sample of an open yarn has no next sample
    flat = ~np.any(tangents != 0, axis=1)
    fwd = np.where(flat[:, None], chord, tangents)
    zero = flat & no_chord  # no tangent and no chord: keep the previous forward vector (first: +x)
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
