"""Volume ray casting of a sparse grid (paper section 3.6): a check of what the voxelizer stored.

``raycast`` renders a scalar field of a :class:`~clvox.types.grid.SparseGrid` (default ``density``)
through a 1D colour map in one pass per pixel (``kernels/evaluation/raycast.cl``), skipping empty blocks
through the page table. Samples sit every ``step`` world units along each ray (default half a
voxel), on a lattice that does not depend on the blocks, and read the nearest voxel.
``mode="absorption"``: emission-absorption with extinction ``density_scale * value`` per world
unit (default ``1 / voxel_size``: a voxel of value 1 has opacity 1 - 1/e) and colour
``colormap((value - vmin) / (vmax - vmin))``. ``mode="mip"``: the colour of the largest value
along the ray. ``backend="numpy"`` is the float64 reference (dense marching, no skipping).
The result is a :class:`~clvox.Image` (premultiplied RGBA, depth, coverage).
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl.cltypes as ct

from ..checks import color, instance, nonnegative, one_of, positive, vector, within
from ..cl import StageTimes, launcher
from ..errors import InputError
from ..types.camera import Camera, camera_vectors, pixel_rays
from ..types.grid import SparseGrid
from ..types.image import Image
from .colormaps import apply_colormap, colormap_table

MODES = {"absorption": 0, "mip": 1}


def raycast(grid, camera: Camera, colormap="viridis", *, field: str = "density", mode: str = "absorption",
            step: float | None = None, density_scale: float | None = None, value_range=(0.0, 1.0),
            background=(0.0, 0.0, 0.0, 0.0), t_min: float = 1e-4, device=None, backend: str = "opencl") -> Image:
    """Ray-cast ``grid`` seen by ``camera``; see the module docstring. Returns an Image."""
    instance("grid", grid, SparseGrid, "a clvox.SparseGrid", where="raycast")
    instance("camera", camera, Camera, "a clvox.Camera", where="raycast")
    instance("field", field, str, f"a field name ({', '.join(sorted(grid.fields))})", where="raycast")
    if field not in grid.fields:
        raise InputError(f"grid has no field {field!r}; fields: {sorted(grid.fields)}")
    values = grid.fields[field]
    if values.ndim != 4:
        raise InputError(f"raycast renders a scalar field; {field!r} has {values.shape[4]} channels")
    one_of("mode", mode, MODES)
    one_of("backend", backend, ("opencl", "numpy"))
    h = grid.voxel_size
    step = 0.5 * h if step is None else positive("step", step, unit="world units")
    lo, hi = grid.origin, grid.origin + np.asarray(grid.shape) * h
    reach = np.linalg.norm((lo + hi) / 2 - np.asarray(camera.eye)) + np.linalg.norm(hi - lo)
    if camera.projection == "orthographic":
        reach += camera.ortho_height * (1 + camera.aspect)
    if reach / step > 2**30:
        raise InputError(f"step {step:g} is too small: rays reach {reach:g} world units, over 2^30 steps")
    sigma = 1.0 / h if density_scale is None else nonnegative("density_scale", density_scale, unit="1/world units")
    vmin, vmax = vector("value_range", value_range, 2)
    if not vmax > vmin:
        raise InputError(f"value_range must be (vmin, vmax) with vmax > vmin, got {value_range!r}")
    table = colormap_table(colormap)
    bg = np.asarray(color("background", background, alpha=True))
    bg = np.array([bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3]])
    t_min = within("t_min", t_min, 0.0, 1.0, open_hi=True)
    args = (grid, camera, table, values.astype(np.float32), MODES[mode], step, sigma, vmin, vmax, bg, float(t_min))
    t0 = time.perf_counter()
    image = _raycast_numpy(*args) if backend == "numpy" else _raycast_opencl(*args, device)
    image.timings["total"] = time.perf_counter() - t0
    return image


def _raycast_opencl(grid, cam, table, values, mode, step, sigma, vmin, vmax, bg, t_min, device) -> Image:
    lz = launcher(device)
    times = StageTimes()
    w, h = cam.width, cam.height
    with lz.stage(times, "upload"):
        pt, vals, cmap = lz.upload(grid.page_table), lz.upload(values), lz.upload(table)
        cam_buf = lz.constant(camera_vectors(cam))
    rgba, depth, cov = lz.empty(4 * w * h, np.float32), lz.empty(w * h, np.float32), lz.empty(w * h, np.float32)
    cx, cy, cz = grid.spec.coarse_shape
    with lz.stage(times, "raycast"):
        lz.launch("evaluation/raycast", "raycast", (w, h), (8, 8), cam_buf, pt.data, ct.make_int4(cx, cy, cz, 0),
                  ct.make_float4(*grid.origin, grid.voxel_size), ct.make_int4(*grid.shape, 0),
                  np.int32(grid.block_size.bit_length() - 1), vals.data, cmap.data, np.int32(len(table)),
                  np.float32(vmin), np.float32(vmax), np.float32(sigma), np.float32(step), np.float32(t_min),
                  ct.make_float4(*bg), rgba.data, depth.data, cov.data, defines={"MODE": mode})
    with lz.stage(times, "download"):
        image = Image(lz.read(rgba.data, np.float32, 4 * w * h).reshape(h, w, 4),
                      lz.read(depth.data, np.float32, w * h).reshape(h, w),
                      lz.read(cov.data, np.float32, w * h).reshape(h, w))
    image.timings.update(times.seconds())
    return image


def _box_range(o, d, lo, hi, near_t, far_t):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (lo - o) * inv, (hi - o) * inv
    tn, tf = np.fmin(ta, tb), np.fmax(ta, tb)
    t0 = np.maximum(np.nanmax(tn, axis=1), near_t)
    t1 = np.minimum(np.nanmin(tf, axis=1), far_t)
    return t0, t1


def _raycast_numpy(grid, cam, table, values, mode, step, sigma, vmin, vmax, bg, t_min) -> Image:
    t0_ = time.perf_counter()
    o, dd = pixel_rays(cam)
    length = np.linalg.norm(dd, axis=1)
    d = dd / length[:, None]
    lo = grid.origin
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    t0, t1 = _box_range(o, d, lo, hi, cam.near * length, cam.far * length)
    kmin = np.where(t0 < t1, np.maximum(0, np.ceil(t0 / step - 0.5)), 0).astype(np.int64)
    kmax = np.where(t0 < t1, np.ceil(t1 / step - 0.5), 0).astype(np.int64)  # first k with t_k >= t1
    n = len(o)
    acc = np.zeros((n, 3))
    trans = np.ones(n)
    depth = np.full(n, np.inf)
    best = np.zeros(n)
    best_t = np.zeros(n)
    pool = {"v": values}
    g = SparseGrid(grid.spec, grid.page_table, pool)
    chunk = 1 << 16
    kk_max = int((kmax - kmin).max()) if n else 0
    for p0 in range(0, n, max(1, chunk // max(1, kk_max))):
        sl = slice(p0, min(n, p0 + max(1, chunk // max(1, kk_max))))
        ks = kmin[sl, None] + np.arange(kk_max)[None, :]
        valid = ks < kmax[sl, None]
        tk = (ks + 0.5) * step
        pts = o[sl, None, :] + tk[..., None] * d[sl, None, :]
        v = np.where(valid, g.sample(pts, "v").astype(np.float64), 0.0)
        v = np.where(v > 0, v, 0.0)
        if mode == 0:
            a = np.where(v > 0, 1 - np.exp(-sigma * v * step), 0.0)
            t_incl = np.cumprod(1 - a, axis=1)
            t_excl = np.concatenate([np.ones((len(a), 1)), t_incl[:, :-1]], axis=1)
            keep = t_excl >= t_min
            col = apply_colormap(table, (v - vmin) / (vmax - vmin))
            acc[sl] = np.sum(np.where(keep, a * t_excl, 0.0)[..., None] * col, axis=1)
            trans[sl] = np.where(keep, t_incl, 1.0).min(axis=1) if a.shape[1] else 1.0
            half = keep & (t_incl <= 0.5) & (a > 0)
            first = np.argmax(half, axis=1)
            depth[sl] = np.where(half.any(axis=1), tk[np.arange(len(a)), first] / length[sl], np.inf)
        else:
            if v.shape[1]:
                j = np.argmax(v, axis=1)
                best[sl] = v[np.arange(len(v)), j]
                best_t[sl] = tk[np.arange(len(v)), j]
    if mode == 1:
        hit = best > 0
        acc[hit] = apply_colormap(table, (best[hit] - vmin) / (vmax - vmin))
        trans[hit] = 0.0
        depth[hit] = best_t[hit] / length[hit]
    w, h = cam.width, cam.height
    rgba = np.concatenate([acc + trans[:, None] * bg[:3], (1 - trans + trans * bg[3])[:, None]], axis=1)
    return Image(rgba.reshape(h, w, 4), depth.reshape(h, w), (1 - trans).reshape(h, w),
                 timings={"raycast": time.perf_counter() - t0_})
