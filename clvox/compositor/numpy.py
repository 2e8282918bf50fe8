"""The float64 numpy reference of the preview compositor (``clvox.preview(..., backend="numpy")``).

The same maths as ``kernels/compositor/project.cl`` and ``kernels/compositor/composite.cl`` written independently: an
explicit ray-plane intersection per (pixel, slice) instead of the plane homography, and blending
by cumulative products instead of a per-pixel loop. There is no tiling or culling, which do not
change the image. Slices are ordered by the same float32 keys with a stable sort; early
termination at ``t_min`` is reproduced. Costs pixels x slices: for tests and small scenes.
"""
from __future__ import annotations

import time

import numpy as np

from ..types.camera import Camera, Light, pixel_rays
from ..resampling import slice_stats
from ..types.image import Image
from ..types.slices import Slices
from .common import (MIN_TILE, SHADINGS, blend_outlines, block_edges, entry_bound_camera, shadow_map_geometry,
                     sort_keys, voxel_colors)

CHUNK = 1 << 18  # (pixel, slice) pairs per block of work


def tile_entry_bound_numpy(slices: Slices, camera: Camera) -> int:
    """The (tile, slice) entries a preview of ``slices`` can need, float64 on the host: the
    reference of ``tile_entry_bound`` in kernels/compositor/project.cl (the formula there)."""
    perspective, scale, tiles_x, tiles_y = entry_bound_camera(camera)
    rel = slices.centers.astype(np.float64) - np.asarray(camera.eye)
    reach = np.sqrt(2.0) * slices.radius.astype(np.float64)
    side = 2 * reach * scale
    if perspective:
        depth = rel @ camera.basis()[2]
        with np.errstate(divide="ignore"):
            side = np.where(depth + reach > camera.near, side / np.maximum(depth - reach, camera.near), 0)
    cover = np.minimum(side / MIN_TILE + 2, tiles_x) * np.minimum(side / MIN_TILE + 2, tiles_y)
    return int(np.sum(np.where(side > 0, cover, 0.0)))


def plane_ok(slices: Slices, cam: Camera) -> np.ndarray:
    """Slices seen with non-zero area (``slice_plane_ok`` of kernels/compositor/camera.cl)."""
    c, n, r = slices.centers.astype(np.float64), slices.frames[:, 2].astype(np.float64), slices.radius
    if cam.projection == "orthographic":
        ok = np.abs(n @ cam.basis()[2]) > 1e-6
    else:
        ok = np.abs(np.sum(n * (c - np.asarray(cam.eye)), axis=1)) > 1e-6 * r
    return ok & (r > 0)


class _Slab:
    """float64 slice data, in a chosen order."""

    def __init__(self, slices: Slices, index: np.ndarray) -> None:
        f = slices.frames[index].astype(np.float64)
        self.c = slices.centers[index].astype(np.float64)
        self.s, self.u, self.n = f[:, 0], f[:, 1], f[:, 2]
        self.r = slices.radius[index].astype(np.float64)
        a = slices.alpha[index].astype(np.float64)
        ca, sa = 1 - np.cos(a), np.sin(a)
        self.ta = self.r[:, None] * (ca[:, None] * self.s + sa[:, None] * self.u)
        self.tb = self.r[:, None] * (ca[:, None] * self.u - sa[:, None] * self.s)
        self.tc = slices.spacing[index].astype(np.float64)[:, None] * self.n
        self.color = slices.yarn_color[slices.yarn[index]].astype(np.float64)


def fragments(slab: _Slab, o, d, cam: Camera):
    """Per (pixel, slice): hit mask, local x, y in [-1, 1] and view depth z, each (P, N)."""
    nd = d @ slab.n.T
    k = np.sum(slab.c * slab.n, axis=1)[None, :] - o @ slab.n.T
    with np.errstate(divide="ignore", invalid="ignore"):
        z = k / nd
    hit = np.isfinite(z) & (z >= cam.near) & (z <= cam.far)
    z = np.where(hit, z, 0.0)
    # local X = (O + z D - c) . s
    x = (o @ slab.s.T + z * (d @ slab.s.T) - np.sum(slab.c * slab.s, axis=1)[None, :]) / slab.r
    y = (o @ slab.u.T + z * (d @ slab.u.T) - np.sum(slab.c * slab.u, axis=1)[None, :]) / slab.r
    hit &= (np.abs(x) <= 1) & (np.abs(y) <= 1)
    return hit, x, y, z


def texel_index(x, y, shape):
    th, tw = shape
    col = np.clip(np.floor((x * 0.5 + 0.5) * tw), 0, tw - 1).astype(np.int64)
    row = np.clip(np.floor((y * 0.5 + 0.5) * th), 0, th - 1).astype(np.int64)
    return row, col


def _chunks(n_pixels: int, n_slices: int):
    step = max(1, CHUNK // max(1, n_slices))
    for p0 in range(0, n_pixels, step):
        yield slice(p0, min(n_pixels, p0 + step))


def shadow_map_numpy(slices: Slices, smap) -> tuple[np.ndarray, np.ndarray]:
    """The deep opacity map (z0 (S*S,), layers (S*S, 4)) of ``smap`` (see kernels/compositor/composite.cl)."""
    cam = smap.camera
    index = np.flatnonzero(plane_ok(slices, cam))
    slab = _Slab(slices, index)
    o, d = pixel_rays(cam)
    z0 = np.full(len(o), np.inf)
    layers = np.zeros((len(o), 4))
    density = slices.profile.density.astype(np.float64)
    for sl in _chunks(len(o), len(index)):
        hit, x, y, z = fragments(slab, o[sl], d[sl], cam)
        row, col = texel_index(x, y, density.shape)
        a = np.where(hit, density[row, col], 0.0)
        on = a > 0
        zz = np.where(on, z, np.inf).min(axis=1)
        z0[sl] = zz
        sigma = np.where(on, -np.log(1 - np.minimum(a, 0.999999)), 0.0)
        for k in range(4):
            layers[sl, k] = np.sum(sigma * (z < (zz + smap.delta * (k + 1))[:, None]), axis=1)
    return z0, layers


def layer_tau(z0, layers, z, delta):
    """Optical depth at light depth z of deep-opacity texels (vectorised ``layer_tau``)."""
    with np.errstate(invalid="ignore"):
        dd = np.where(z > z0, (z - z0) / delta, 0.0)
    a = np.concatenate([np.zeros(z.shape + (1,)), layers], axis=-1)
    k = np.clip(np.floor(dd), 0, 3).astype(np.int64)
    lo = np.take_along_axis(a, k[..., None], -1)[..., 0]
    hi = np.take_along_axis(a, k[..., None] + 1, -1)[..., 0]
    tau = np.where(dd >= 4, layers[..., 3], lo + (hi - lo) * (dd - k))
    return np.where(z > z0, tau, 0.0)


def shadow_lookup(p, smap, z0, layers) -> np.ndarray:
    """Light transmittance at world points p (..., 3): bilinear over 4 light pixels."""
    m = smap.world_to_light()
    lx = p @ m[0, :3] + m[0, 3] - 0.5
    ly = p @ m[1, :3] + m[1, 3] - 0.5
    lz = p @ m[2, :3] + m[2, 3]
    fx, fy = np.floor(lx), np.floor(ly)
    wx, wy = lx - fx, ly - fy
    s = smap.size
    ix, iy = np.clip(fx, -1, s).astype(np.int64), np.clip(fy, -1, s).astype(np.int64)
    out = 0.0
    for dx, dy, wgt in ((0, 0, (1 - wx) * (1 - wy)), (1, 0, wx * (1 - wy)), (0, 1, (1 - wx) * wy), (1, 1, wx * wy)):
        t = np.clip(iy + dy, 0, s - 1) * s + np.clip(ix + dx, 0, s - 1)
        out = out + wgt * np.exp(-layer_tau(z0[t], layers[t], lz, smap.delta))
    return out


def kajiya_kay(t, l, e, albedo, shadow, sh, light: Light):
    """Kajiya-Kay colour (see kernels/compositor/composite.cl); t, e (..., 3), l (3,), albedo (..., 3)."""
    tl, te = t @ l, np.sum(t * e, axis=-1)
    sin_tl = np.sqrt(np.maximum(0, 1 - tl * tl))
    sin_te = np.sqrt(np.maximum(0, 1 - te * te))
    cone = np.maximum(0, sin_tl * sin_te - tl * te)
    spec = np.where(cone > 0, np.power(cone, sh.exponent), 0.0)
    lit = (np.asarray(light.color) * light.intensity)[None, None, :] * shadow[..., None]
    return albedo * (light.ambient + sh.diffuse * sin_tl[..., None] * lit) + sh.specular * spec[..., None] * lit


def voxel_lookup(grid, p, albedo):
    """Overlay colour at world points p (..., 3): the grid's orientation colour, else albedo / 4."""
    rgb = voxel_colors(grid)
    v = np.floor((p - grid.origin) / grid.voxel_size).astype(np.int64)
    inside = np.all((v >= 0) & (v < np.asarray(grid.shape)), axis=-1)
    b = grid.block_size
    vc = np.where(inside[..., None], v, 0)
    page = grid.page_table[vc[..., 2] // b, vc[..., 1] // b, vc[..., 0] // b]
    ok = inside & (page >= 0)
    o = vc % b
    idx = ((np.maximum(page, 0) * b + o[..., 2]) * b + o[..., 1]) * b + o[..., 0]
    q = rgb[idx]
    ok &= q[..., 3] > 0
    return np.where(ok[..., None], q[..., :3] / 255.0, albedo * 0.25)


def render_numpy(slices: Slices, cam: Camera, light: Light, sh, *, shadows, shadow_size, shadow_delta, grid,
                 overlay, aovs, sort) -> Image:
    timings = {}
    w, h = cam.width, cam.height
    n = len(slices)
    smap = z0 = layers = None
    if shadows and n:
        t0 = time.perf_counter()
        stats = slice_stats(slices)
        smap = shadow_map_geometry(stats.lo, stats.hi, stats.max_radius, light, shadow_size, shadow_delta)
        z0, layers = shadow_map_numpy(slices, smap)
        timings["shadows"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ok = plane_ok(slices, cam) if n else np.zeros(0, bool)
    keys = sort_keys(slices, cam) if n else np.zeros(0, np.float32)
    index = np.flatnonzero(ok)
    index = index[np.argsort(keys[index], kind="stable")]
    slab = _Slab(slices, index)
    o, d = pixel_rays(cam)
    e = -d / np.linalg.norm(d, axis=1, keepdims=True)
    l = np.asarray(light.to_light, np.float64)
    tex = slices.profile.rgba().astype(np.float64)
    mode = SHADINGS[sh.mode]
    rgb = np.zeros((len(o), 3))
    trans = np.ones(len(o))
    depth = np.full(len(o), np.inf)
    alb = np.zeros((len(o), 3))
    shd = np.zeros(len(o))
    for sl in _chunks(len(o), len(index)) if len(index) else ():
        hit, x, y, z = fragments(slab, o[sl], d[sl], cam)
        row, col = texel_index(x, y, tex.shape[:2])
        texel = tex[row, col]
        a = np.where(hit, texel[..., 3], 0.0)
        albedo = texel[..., :3] * slab.color[None, :, :]
        p = o[sl, None, :] + z[..., None] * d[sl, None, :]
        if "orientation" in overlay:
            albedo = voxel_lookup(grid, p, albedo)
        shadow = shadow_lookup(p, smap, z0, layers) if smap is not None else np.ones_like(a)
        t = x[..., None] * slab.ta[None] + y[..., None] * slab.tb[None] + slab.tc[None]
        tn = np.linalg.norm(t, axis=-1, keepdims=True)
        t = np.where(tn > 1e-15, t / np.where(tn > 0, tn, 1), slab.n[None])
        if mode == 0:
            color = kajiya_kay(t, l, np.broadcast_to(e[sl, None, :], t.shape), albedo, shadow, sh, light)
        elif mode == 1:
            color = albedo
        else:
            color = np.abs(t)
        t_incl = np.cumprod(1 - a, axis=1)
        t_excl = np.concatenate([np.ones((len(a), 1)), t_incl[:, :-1]], axis=1)
        keep = t_excl >= sh.t_min
        wgt = np.where(keep, a * t_excl, 0.0)
        rgb[sl] = np.sum(wgt[..., None] * color, axis=1)
        alb[sl] = np.sum(wgt[..., None] * albedo, axis=1)
        shd[sl] = np.sum(wgt * shadow, axis=1)
        trans[sl] = np.where(keep, t_incl, 1.0).min(axis=1) if a.shape[1] else 1.0
        half = keep & (t_incl <= 0.5) & (a > 0)
        first = np.argmax(half, axis=1)
        depth[sl] = np.where(half.any(axis=1), z[np.arange(len(a)), first], np.inf)
    bg = np.asarray(sh.background)
    out = np.concatenate([rgb + trans[:, None] * bg[:3], (1 - trans + trans * bg[3])[:, None]], axis=1)
    timings["compositing"] = time.perf_counter() - t0
    extra = {}
    if aovs:
        extra["albedo"] = np.concatenate([alb, (1 - trans)[:, None]], axis=1).reshape(h, w, 4)
        extra["shadow"] = shd.reshape(h, w)
    rgba = out.reshape(h, w, 4)
    if "blocks" in overlay:
        rgba = blend_outlines(rgba.astype(np.float32), edge_mask_numpy(grid, cam, depth.reshape(h, w)))
    return Image(rgba, depth.reshape(h, w), (1 - trans).reshape(h, w), timings=timings, aovs=extra)


def edge_mask_numpy(grid, cam: Camera, depth: np.ndarray) -> np.ndarray:
    """Block-outline mask as ``draw_edges`` makes it (2 in front of ``depth``, 1 behind)."""
    r, u, f = cam.basis()
    eye = np.asarray(cam.eye)
    basis = np.stack([r, u, f], axis=1)
    w, h = cam.width, cam.height
    mask = np.zeros((h, w), np.int32)
    tol = 2 * grid.voxel_size
    if cam.projection == "perspective":
        t = np.tan(np.radians(cam.fov_deg) / 2)
        sx, sy = t * cam.aspect, t
    else:
        sy = cam.ortho_height / 2
        sx = sy * cam.aspect
    for a, b in block_edges(grid).astype(np.float64):
        a, b = (a - eye) @ basis, (b - eye) @ basis
        if cam.projection == "perspective":
            if a[2] < cam.near and b[2] < cam.near:
                continue
            if a[2] < cam.near:
                a = b + (a - b) * ((b[2] - cam.near) / (b[2] - a[2]))
            elif b[2] < cam.near:
                b = a + (b - a) * ((a[2] - cam.near) / (a[2] - b[2]))
            a[2], b[2] = max(a[2], cam.near), max(b[2], cam.near)

        def pix(v):
            inv = 1.0 / v[2] if cam.projection == "perspective" else 1.0
            return np.array([(v[0] * inv / sx + 1) * 0.5 * w, (1 - v[1] * inv / sy) * 0.5 * h])

        pa, pb = pix(a), pix(b)
        dd = pb - pa
        t0, t1, skip = 0.0, 1.0, False
        for ax, hi in ((0, w), (1, h)):
            if abs(dd[ax]) < 1e-12:
                skip |= pa[ax] < 0 or pa[ax] > hi
                continue
            ta, tb = (0 - pa[ax]) / dd[ax], (hi - pa[ax]) / dd[ax]
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if skip or t0 > t1:
            continue
        steps = int(np.ceil(2 * np.linalg.norm(dd) * (t1 - t0))) + 1
        ts = t0 + (t1 - t0) * np.arange(steps + 1) / steps
        p = pa[None] + ts[:, None] * dd[None]
        x, y = np.floor(p[:, 0]).astype(int), np.floor(p[:, 1]).astype(int)
        inside = (x >= 0) & (y >= 0) & (x < w) & (y < h)
        x, y, ts = x[inside], y[inside], ts[inside]
        if cam.projection == "perspective":
            z = 1 / (1 / a[2] + (1 / b[2] - 1 / a[2]) * ts)
        else:
            z = a[2] + (b[2] - a[2]) * ts
        code = np.where(z <= depth[y, x] + tol, 2, 1)
        np.maximum.at(mask, (y, x), code)
    return mask
