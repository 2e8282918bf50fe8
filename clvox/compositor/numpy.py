"""The float64 numpy reference of the preview compositor (``clvox.preview(..., backend="numpy")``).

The slab rule of docs/compositor.md, written independently of ``kernels/compositor/``: the local
coordinates of every (pixel, slab) pair from the ray's origin and direction (the kernels use
coefficients affine in the pixel position), and blending by cumulative products instead of a
per-pixel loop. There is no tiling or culling, which do not change the image. Slabs are ordered
by the same float32 keys with a stable sort; early termination at ``t_min`` is reproduced.
Costs pixels x slices: for tests and small scenes.
"""
from __future__ import annotations

import time

import numpy as np

from ..types.camera import Camera, Light, pixel_ray_steps, pixel_rays
from ..resampling import slice_stats
from ..types.image import Image
from ..types.slices import Slices
from .common import (MIN_TILE, SHADINGS, ChordTable, blend_outlines, block_edges, chord_table, entry_bound_camera,
                     shadow_map_geometry, slab_box, slab_planes, sort_keys, texel_index, voxel_colors)

CHUNK = 1 << 18  # (pixel, slice) pairs per block of work
FOOTPRINT_SIN2 = 0.25  # the footprint only for rays at 30 degrees or more to the axis (slab_chord)
LIT_DEPTH = 1.0  # the light's first unit of optical depth counts as lit (kernels/compositor/composite.cl)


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


def slab_ok(slices: Slices) -> np.ndarray:
    """Slices whose slab holds a volume (radius and spacing > 0): the others are never drawn."""
    return (slices.radius > 0) & (slices.spacing > 0)


class _Slab:
    """float64 slab data, in a chosen order."""

    def __init__(self, slices: Slices, index: np.ndarray) -> None:
        f = slices.frames[index].astype(np.float64)
        self.c = slices.centers[index].astype(np.float64)
        self.s, self.u, self.n = f[:, 0], f[:, 1], f[:, 2]
        self.r = slices.radius[index].astype(np.float64)
        self.hz = slices.spacing[index].astype(np.float64) / (2 * self.r)
        near, z_far = slab_planes(slices)
        self.plane, self.z_far = near[index], z_far[index]
        a = slices.alpha[index].astype(np.float64)
        self.omega = a / (2 * self.hz)
        self.color = slices.yarn_color[slices.yarn[index]].astype(np.float64)


def mean_density(ct: ChordTable, phi, q, s_a, s_b):
    """Mean density over the chord [s_a, s_b] of the line of direction angle ``phi`` (units of pi,
    in the profile's frame) at offset q (units of r), widened to one table step at least
    (``chord_mean_density`` of kernels/compositor/slab.cl)."""
    na, nq, ns = ct.shape
    turns = np.floor(phi)
    phi = phi - turns
    flip = (turns.astype(np.int64) & 1) == 1
    k = np.floor(phi * na + 0.5).astype(np.int64)
    wrap = k >= na
    k = np.where(wrap, k - na, k)
    flip ^= wrap
    q = np.where(flip, -q, q)
    s_a, s_b = np.where(flip, -s_b, s_a), np.where(flip, -s_a, s_b)
    j = np.clip(np.floor((q + 1) * (nq / 2)), 0, nq - 1).astype(np.int64)
    m, w = (s_a + s_b) / 2, np.maximum((s_b - s_a) / 2, 1.0 / ns)
    t = ct.table.astype(np.float64)

    def cumulative(s):
        f = np.clip((s + 1) * (ns / 2), 0, ns)
        i0 = np.minimum(np.floor(f), ns - 1).astype(np.int64)
        fr = f - i0
        return t[k, j, i0] * (1 - fr) + t[k, j, i0 + 1] * fr

    return (cumulative(m + w) - cumulative(m - w)) / (2 * w)


def absorption_fraction(tau):
    """Mean depth of absorption along a chord of uniform optical depth ``tau``, as a fraction of it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = -np.expm1(-tau)
        g = 1 / tau - 1 / alpha + 1
    return np.where(tau < 1e-2, 0.5 - tau / 12, g)


def chords(slab: _Slab, o, d, cam: Camera, ct: ChordTable, kappa: float, footprint: bool = False) -> dict:
    """Per (pixel, slab), each (P, N): ``hit``, optical depth ``tau``, the chord's view depths
    ``t_a``, ``t_b``, its shading point's depth ``t_s`` (the mean depth of absorption), local ``x``,
    ``y`` there (units of r), profile coordinates ``px``, ``py`` (turned back by the twist) and
    ``cover``, the part of the pixel's footprint on the cylinder (1 without ``footprint``: the
    light's view; ``slab_chord`` of kernels/compositor/slab.cl)."""
    def local(axis):
        at0 = (o @ axis.T - np.sum(slab.c * axis, axis=1)[None, :]) / slab.r
        return at0, (d @ axis.T) / slab.r

    x0, xd = local(slab.s)
    y0, yd = local(slab.u)
    z0, zd = local(slab.n)
    a = xd * xd + yd * yd
    axial = a <= 1e-12 * (a + zd * zd)  # the ray runs along the axis: its chord's shadow is a point
    root = np.sqrt(a)
    t_lo = np.full(a.shape, float(cam.near))
    t_hi = np.full(a.shape, float(cam.far))
    with np.errstate(divide="ignore", invalid="ignore"):
        ux, uy = np.where(axial, 1.0, xd / root), np.where(axial, 0.0, yd / root)
        q = y0 * ux - x0 * uy
        s0 = x0 * ux + y0 * uy
        hit = np.ones(a.shape, bool)
        cover = np.ones(a.shape)
        if footprint:  # q over one pixel across the silhouette (slab_chord)
            dox, doy, ddx, ddy = pixel_ray_steps(cam)
            k = s0 / root
            half = 0.5 * np.hypot(_q_step(slab, ux, uy, k, dox, ddx), _q_step(slab, ux, uy, k, doy, ddy))
            use = (a >= FOOTPRINT_SIN2 * (a + zd * zd)) & (half > 0)
            lo, hi = np.maximum(q - half, -1.0), np.minimum(q + half, 1.0)
            hit &= ~use | (hi > lo)
            dq = np.where(use, 0.5 * (lo + hi) - q, 0.0)
            cover = np.where(use, np.minimum((hi - lo) / np.where(use, 2 * half, 1.0), 1.0), 1.0)
            x0, y0, q = x0 - dq * uy, y0 + dq * ux, q + dq
        h = np.sqrt(np.maximum(0.0, 1 - q * q))
        hit &= (np.abs(q) < 1) & (~axial | (np.abs(s0) < h))
        t_lo = np.where(axial, t_lo, np.maximum(t_lo, (-h - s0) / root))
        t_hi = np.where(axial, t_hi, np.minimum(t_hi, (h - s0) / root))
        w = slab.plane
        for v0, vd in ((slab.z_far[None, :] - z0, -zd),  # far plane Z <= z_far
                       (w[None, :, 0] * x0 + w[None, :, 1] * y0 + w[None, :, 2] * z0 + w[None, :, 3],
                        w[None, :, 0] * xd + w[None, :, 1] * yd + w[None, :, 2] * zd)):  # near plane W >= 0
            bound = -v0 / vd
            t_lo = np.where(vd > 0, np.maximum(t_lo, bound), t_lo)
            t_hi = np.where(vd < 0, np.minimum(t_hi, bound), t_hi)
            hit &= (vd != 0) | (v0 >= 0)
    hit &= t_hi > t_lo
    t_lo, t_hi = np.where(hit, t_lo, 0.0), np.where(hit, t_hi, 0.0)
    dt = t_hi - t_lo
    step = np.where(axial, 0.0, root)
    omega = slab.omega[None, :]
    turn = omega * (z0 + 0.5 * (t_lo + t_hi) * zd)
    rho = mean_density(ct, np.arctan2(uy, ux) / np.pi - turn / np.pi, q, s0 + t_lo * step, s0 + t_hi * step)
    tau = np.where(hit, kappa * rho * dt * np.sqrt(a + zd * zd), 0.0)
    t_s = t_lo + absorption_fraction(tau) * dt
    x, y = x0 + t_s * xd, y0 + t_s * yd
    phi = omega * (z0 + t_s * zd)
    c, s = np.cos(phi), np.sin(phi)
    return {"hit": hit & (tau > 0), "tau": tau, "t_a": t_lo, "t_b": t_hi, "t_s": t_s, "x": x, "y": y,
            "z": z0 + t_s * zd, "px": c * x + s * y, "py": c * y - s * x, "cover": cover}


def _q_step(slab: _Slab, ux, uy, k, do, dd):
    """dq per pixel step, the ray's origin moving by ``do`` and direction by ``dd`` (3,) (world):
    d(Y0) ux - d(X0) uy + k (uy d(XD) - ux d(YD)), k = s0 / |(XD, YD)|."""
    dx0, dy0 = (slab.s @ do) / slab.r, (slab.u @ do) / slab.r
    dxd, dyd = (slab.s @ dd) / slab.r, (slab.u @ dd) / slab.r
    return dy0[None] * ux - dx0[None] * uy + k * (uy * dxd[None] - ux * dyd[None])


def fiber_tangent(slab: _Slab, x, y, z):
    """Unit fiber tangents (P, N, 3) at local (x, y, z) (``slab_fiber_tangent`` of
    kernels/compositor/slab.cl: axis + omega (-y, x, 0), the axis turning from the near plane's
    normal to n across the slab)."""
    w = slab.plane[None]
    to_far = np.maximum(slab.z_far[None] - z, 0.0)
    to_near = np.maximum(w[..., 0] * x + w[..., 1] * y + w[..., 2] * z + w[..., 3], 0.0)
    total = to_far + to_near
    lam = np.where(total > 0, to_far / np.where(total > 0, total, 1.0), 0.0)
    omega = slab.omega[None]
    tx, ty, tz = lam * w[..., 0] - omega * y, lam * w[..., 1] + omega * x, 1 - lam + lam * w[..., 2]
    t = tx[..., None] * slab.s[None] + ty[..., None] * slab.u[None] + tz[..., None] * slab.n[None]
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def _chunks(n_pixels: int, n_slices: int):
    step = max(1, CHUNK // max(1, n_slices))
    for p0 in range(0, n_pixels, step):
        yield slice(p0, min(n_pixels, p0 + step))


def shadow_map_numpy(slices: Slices, smap, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """The deep opacity map (z0 (S*S,), layers (S*S, 4)) of ``smap`` (see kernels/compositor/composite.cl)."""
    cam = smap.camera
    index = np.flatnonzero(slab_ok(slices))
    slab = _Slab(slices, index)
    o, d = pixel_rays(cam)
    z0 = np.full(len(o), np.inf)
    layers = np.zeros((len(o), 4))
    ct = chord_table(slices.profile)
    for sl in _chunks(len(o), len(index)):
        ch = chords(slab, o[sl], d[sl], cam, ct, kappa)
        on = ch["hit"]
        zz = np.where(on, ch["t_a"], np.inf).min(axis=1)
        z0[sl] = zz
        dt = np.where(on, ch["t_b"] - ch["t_a"], 1.0)
        for k in range(4):
            front = np.clip(((zz + smap.delta * (k + 1))[:, None] - ch["t_a"]) / dt, 0.0, 1.0)
            layers[sl, k] = np.sum(np.where(on, ch["tau"] * front, 0.0), axis=1)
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


def shadow_depth(p, smap, z0, layers) -> np.ndarray:
    """The light's optical depth at world points p (..., 3): bilinear over 4 light pixels."""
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
        out = out + wgt * layer_tau(z0[t], layers[t], lz, smap.delta)
    return out


def _one_minus_exp_ratio(x):
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(np.abs(x) < 1e-3, 1 - 0.5 * x, -np.expm1(-x) / x)


def _shaded_part(tau, u0, u1, a0, g):
    with np.errstate(over="ignore", invalid="ignore"):
        return tau * np.exp(-tau * u0 - a0) * (u1 - u0) * _one_minus_exp_ratio((tau + g) * (u1 - u0))


def chord_light(ta, tb, tau, a):
    """Absorption-weighted mean of the light's transmittance exp(-max(0, tau_l - LIT_DEPTH)) over
    chords whose light optical depth goes linearly from ``ta`` to ``tb`` (``chord_light`` of
    kernels/compositor/composite.cl)."""
    lo, hi = ta - LIT_DEPTH, tb - LIT_DEPTH
    g = hi - lo
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = np.where(g != 0, -lo / np.where(g != 0, g, 1.0), 0.0)
        both = _shaded_part(tau, 0.0, 1.0, lo, g)
        entering = -np.expm1(-tau * u) + _shaded_part(tau, u, 1.0, 0.0, g)
        leaving = _shaded_part(tau, 0.0, u, lo, g) + np.exp(-tau * u) - np.exp(-tau)
        f = np.where((lo >= 0) & (hi >= 0), both, np.where(lo < 0, entering, leaving))
        f = np.clip(f / np.where(a > 0, a, 1.0), 0.0, 1.0)
    return np.where((lo <= 0) & (hi <= 0), 1.0, np.where(a > 0, f, 0.0))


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
    ct = chord_table(slices.profile)
    kappa = ct.kappa(sh.opacity)
    smap = z0 = layers = None
    if shadows and n:
        t0 = time.perf_counter()
        stats = slice_stats(slices)
        smap = shadow_map_geometry(*slab_box(stats), stats.max_radius, light, shadow_size, shadow_delta)
        z0, layers = shadow_map_numpy(slices, smap, kappa)
        timings["shadows"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ok = slab_ok(slices) if n else np.zeros(0, bool)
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
        ch = chords(slab, o[sl], d[sl], cam, ct, kappa, footprint=True)
        row, col = texel_index(ch["px"], ch["py"], tex.shape[:2])
        a_chord = np.where(ch["hit"], -np.expm1(-ch["tau"]), 0.0)
        a = a_chord * ch["cover"]
        albedo = tex[row, col, :3] * slab.color[None, :, :]
        p = o[sl, None, :] + ch["t_s"][..., None] * d[sl, None, :]
        if "orientation" in overlay:
            albedo = voxel_lookup(grid, p, albedo)
        if smap is not None:
            at = lambda t: o[sl, None, :] + ch[t][..., None] * d[sl, None, :]  # noqa: E731
            shadow = chord_light(shadow_depth(at("t_a"), smap, z0, layers), shadow_depth(at("t_b"), smap, z0, layers),
                                 ch["tau"], a_chord)
        else:
            shadow = np.ones_like(a)
        with np.errstate(invalid="ignore"):
            t = fiber_tangent(slab, ch["x"], ch["y"], ch["z"])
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
        rows = np.arange(len(a))
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = -np.log1p((0.5 / t_excl[rows, first] - 1) / ch["cover"][rows, first]) / ch["tau"][rows, first]
            t_half = ch["t_a"][rows, first] + frac * (ch["t_b"] - ch["t_a"])[rows, first]
        depth[sl] = np.where(half.any(axis=1), t_half, np.inf)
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
