"""The numpy reference of the voxelizer (``backend="numpy"``), for small scenes and for the tests.

:func:`occupancy` and :func:`voxelize_numpy` implement the rules of docs/rasterization.md with
the same float32 operations, in the same order, as ``kernels/voxelizer/slice_raster.cl``,
``kernels/voxelizer/occupancy.cl`` and ``kernels/voxelizer/rasterize.cl``; integer edge functions are exact int64.
They agree with the OpenCL backend bit for bit, except the fiber direction (``cos``, ``sin``
and ``normalize`` are not correctly rounded in OpenCL), so ``moments`` may differ by about one
fixed-point step, 2^-bits. Everything is vectorised over (slice, pixel, sample): memory grows with
the number of pixels the slices cover, so keep scenes small.

The independent reference, :func:`clvox.evaluation.swept.swept_volume` (what the voxels should
hold if the yarns were continuous volumes; no rasterization), is part of :mod:`clvox.evaluation`.
"""
from __future__ import annotations

import time

import numpy as np

from ..types.grid import GridSpec, SparseGrid, compaction_order
from ..types.raster import (SUBPIXEL_BITS, SUBPIXEL_ONE, PassRaster, RasterSettings, fixed_point_bits,
                            pass_plane)
from ..types.slices import Slices
from ..types.stats import VoxelizeStats
from .common import MemoryEstimate, check_memory, memory_estimate, slice_curvature

F = np.float32
HALF = SUBPIXEL_ONE // 2


def _slice_arrays(slices: Slices) -> dict:
    return {"c": slices.centers, "f": slices.frames, "r": slices.radius, "yarn": slices.yarn,
            "alpha": slices.alpha, "spacing": slices.spacing}


def corners(centers: np.ndarray, frames: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N, 4, 3) float32 corners c0..c3, computed as the kernels do."""
    su = radius[:, None] * frames[:, 0]
    uu = radius[:, None] * frames[:, 1]
    return np.stack([(centers - su) - uu, (centers + su) - uu, (centers + su) + uu, (centers - su) + uu], axis=1)


def dominant_axis(fwd: np.ndarray) -> np.ndarray:
    a = np.abs(fwd)
    return np.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0, np.where(a[:, 1] >= a[:, 2], 1, 2))


def snapped_window(c: np.ndarray, axis: int, pr: PassRaster) -> tuple[np.ndarray, np.ndarray]:
    """Snapped window coordinates (X, Y) int64, 1/256 pixel, of points c (..., 3) in pass ``axis``."""
    ua, va = pass_plane(axis)
    one = F(SUBPIXEL_ONE)
    x = ((c[..., ua] - pr.origin[ua]) * pr.inv_pix) * one
    y = ((c[..., va] - pr.origin[va]) * pr.inv_pix) * one
    lim = (-2.0**31, 2.0**31 - 1)
    return np.clip(np.rint(x), *lim).astype(np.int64), np.clip(np.rint(y), *lim).astype(np.int64)


def pixel_box(X: np.ndarray, Y: np.ndarray, w: int, h: int):
    """Clipped inclusive pixel boxes (ok, px0, py0, px1, py1) of point sets (M, n)."""
    x0, x1, y0, y1 = X.min(1), X.max(1), Y.min(1), Y.max(1)
    ok = ~((x1 < 0) | (y1 < 0) | (x0 >= w << SUBPIXEL_BITS) | (y0 >= h << SUBPIXEL_BITS))
    return (ok, np.maximum(x0, 0) >> SUBPIXEL_BITS, np.maximum(y0, 0) >> SUBPIXEL_BITS,
            np.minimum(x1, (w << SUBPIXEL_BITS) - 1) >> SUBPIXEL_BITS,
            np.minimum(y1, (h << SUBPIXEL_BITS) - 1) >> SUBPIXEL_BITS)


def _edge_bias(a, b, fill_top: bool):
    owns = (a > 0) | ((a == 0) & ((b < 0) if fill_top else (b > 0)))
    return np.where(owns, 0, 1)


def tri_setup(X: np.ndarray, Y: np.ndarray, fill_top: bool) -> dict:
    """Edge functions of triangles with snapped vertices X, Y (M, 3) under a rule set's fill rule
    (``fill_top``: :attr:`clvox.types.raster.RuleSet.fill_top`): see kernels/voxelizer/slice_raster.cl."""
    x0, y0 = X[:, 0], Y[:, 0]
    ex1, ey1, ex2, ey2 = X[:, 1] - x0, Y[:, 1] - y0, X[:, 2] - x0, Y[:, 2] - y0
    d = ex1 * ey2 - ey1 * ex2
    sg = np.where(d > 0, 1, -1)
    t = {"ok": d != 0, "a1": sg * ey2, "b1": -sg * ex2, "a2": -sg * ey1, "b2": sg * ex1, "d": sg * d,
         "x0": x0, "y0": y0}
    t["bias0"] = _edge_bias(-(t["a1"] + t["a2"]), -(t["b1"] + t["b2"]), fill_top)
    t["bias1"] = _edge_bias(t["a1"], t["b1"], fill_top)
    t["bias2"] = _edge_bias(t["a2"], t["b2"], fill_top)
    return t


def _frame_coords(d, side, up, fwd):
    return np.stack([(e[:, 0] * d[:, 0] + e[:, 1] * d[:, 1]) + e[:, 2] * d[:, 2] for e in (side, up, fwd)], axis=1)


def fragment_bound(t: dict | None, a0, a1, a2, extrapolate: bool, ctr, side, up, fwd):
    """Where triangles' fragments can land (slice_raster.cl): (lo, hi, pad, flo, fhi)."""
    d1, d2 = a1 - a0, a2 - a0
    f0, f1, f2 = (_frame_coords(a - ctr, side, up, fwd) for a in (a0, a1, a2))
    spread = fspread = np.zeros_like(a0)
    L1 = L2 = np.ones((len(a0), 1), F)
    if extrapolate:
        rcp = F(1) / t["d"].astype(F)
        l1x, l1y = ((t[k] * HALF).astype(F) * rcp for k in ("a1", "b1"))
        l2x, l2y = ((t[k] * HALF).astype(F) * rcp for k in ("a2", "b2"))
        l1x, l1y, l2x, l2y = (v[:, None] for v in (l1x, l1y, l2x, l2y))
        gx, gy = l1x * d1 + l2x * d2, l1y * d1 + l2y * d2
        spread = np.abs(gx) + np.abs(gy)
        fspread = np.abs(_frame_coords(gx, side, up, fwd)) + np.abs(_frame_coords(gy, side, up, fwd))
        L1 = (F(1) + np.abs(l1x)) + np.abs(l1y)
        L2 = (F(1) + np.abs(l2x)) + np.abs(l2y)
    pad = (np.abs(a0) + (L1 * np.abs(d1) + L2 * np.abs(d2))) * F(2.0**-16)
    lo = (np.minimum(np.minimum(a0, a1), a2) - spread) - pad
    hi = (np.maximum(np.maximum(a0, a1), a2) + spread) + pad
    flo = np.minimum(np.minimum(f0, f1), f2) - fspread
    fhi = np.maximum(np.maximum(f0, f1), f2) + fspread
    return lo, hi, pad, flo, fhi


def _flag_blocks(flags, bound, ctr, frame, spec: GridSpec, pr: PassRaster, foot=None, sel=None) -> np.ndarray:
    """Flag the blocks that the fragments of each triangle can reach; returns which reach the grid.
    With ``foot`` ((N, 6) block boxes) and ``sel`` (the slice of each triangle), grows the boxes
    of the slices to the blocks they flag."""
    lo, hi, pad, flo, fhi = bound
    shape = np.asarray(spec.shape)
    top = (shape - 1).astype(F)
    bshift = spec.block_size.bit_length() - 1
    vlo = np.floor((lo - pr.origin) * pr.inv_h)
    vhi = np.floor((hi - pr.origin) * pr.inv_h)
    reach_grid = ~(np.any(vhi < 0, axis=1) | np.any(vlo > top, axis=1))
    ok = reach_grid
    if not ok.any():
        return reach_grid
    vlo, vhi, pad, flo, fhi, ctr, frame = (a[ok] for a in (vlo, vhi, pad, flo, fhi, ctr, frame))
    b0 = np.maximum(vlo, F(0)).astype(np.int64) >> bshift
    b1 = np.minimum(vhi, top).astype(np.int64) >> bshift
    half_w = F(0.5) * pr.block_w
    slack = F(2) * ((pad[:, 0] + pad[:, 1]) + pad[:, 2]) + half_w * F(2.0**-10)
    af = np.abs(frame)
    span = np.stack([(af[:, r, 0] + af[:, r, 1]) + af[:, r, 2] for r in range(3)], axis=1)
    mid = F(0.5) * (flo + fhi)
    reach = (F(0.5) * (fhi - flo) + half_w * span) + slack[:, None]
    ext = b1 - b0 + 1
    n = ext.prod(axis=1)
    row = np.repeat(np.arange(len(n)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    ex, ey = ext[row, 0], ext[row, 1]
    b = b0[row] + np.stack([k % ex, (k // ex) % ey, k // (ex * ey)], axis=1)
    bc = pr.origin + (b.astype(F) + F(0.5)) * pr.block_w
    fr = frame[row]
    f = np.abs(_frame_coords(bc - ctr[row], fr[:, 0], fr[:, 1], fr[:, 2]) - mid[row])
    hit = np.all(f <= reach[row], axis=1)
    b = b[hit]
    flags[b[:, 2], b[:, 1], b[:, 0]] = True
    if foot is not None:
        owner = np.asarray(sel)[np.flatnonzero(ok)][row[hit]]
        for a in range(3):
            np.minimum.at(foot[:, a], owner, b[:, a])
            np.maximum.at(foot[:, 3 + a], owner, b[:, a])
    return reach_grid


def _cull(s: dict, pr: PassRaster) -> np.ndarray:
    f = s["f"]
    ext = np.abs(f[:, 0]) * s["r"][:, None] + np.abs(f[:, 1]) * s["r"][:, None]
    slo, shi = s["c"] - ext, s["c"] + ext
    return np.any(shi < pr.origin - pr.cull_margin, axis=1) | np.any(slo > pr.hi + pr.cull_margin, axis=1)


def _pass_setup(s: dict, cs: np.ndarray, axis: int, spec: GridSpec, settings: RasterSettings, pr: PassRaster,
                active: np.ndarray) -> dict:
    """Per-slice quad pixel box and triangles of one pass; a triangle is live where it has area and
    pixels in the raster (and the slice is ``active``)."""
    u, v = pass_plane(axis)
    w, h = spec.shape[u] * settings.raster_scale, spec.shape[v] * settings.raster_scale
    X, Y = snapped_window(cs, axis, pr)
    box = pixel_box(X, Y, w, h)
    tris = []
    for t in (0, 1):
        idx = [0, t + 1, t + 2]
        te = tri_setup(X[:, idx], Y[:, idx], settings.rule_set.fill_top)
        te["live"] = active & box[0] & te["ok"] & pixel_box(X[:, idx], Y[:, idx], w, h)[0]
        tris.append(te)
    return {"box": box, "tris": tris, "area": (box[3] - box[1] + 1) * (box[4] - box[2] + 1)}


def occupancy(slices: Slices, spec: GridSpec, settings: RasterSettings, footprint: bool = False):
    """The occupancy stage: (flags (cz, cy, cx) bool, counts (n_passes, N) int64, live (N) bool).

    flags marks every block a fragment can land in; counts are the pixels each slice's quad box
    covers in each pass where some triangle's fragments can reach the grid, else 0; live marks the
    slices with pixels in some pass (kernels/voxelizer/occupancy.cl). With ``footprint``, a fourth array
    (n_passes, N, 6) int64 holds each slice's inclusive box (bx0, by0, bz0, bx1, by1, bz1) of the
    blocks it flagged for each pass (bx0 > bx1 where none).
    """
    s = _slice_arrays(slices)
    pr = PassRaster.of(spec, settings.raster_scale)
    cx, cy, cz = spec.coarse_shape
    flags = np.zeros((cz, cy, cx), dtype=bool)
    n = len(slices)
    axes = settings.pass_axes
    counts = np.zeros((len(axes), n), dtype=np.int64)
    empty = np.array([2**31 - 1] * 3 + [-1] * 3, np.int64)
    foot = np.tile(empty, (len(axes), n, 1)) if footprint else None
    if n == 0:
        return (flags, counts, np.zeros(0, dtype=bool)) + ((foot,) if footprint else ())
    kept = np.ones(n, dtype=bool) if settings.extrapolates else ~_cull(s, pr)
    cs = corners(s["c"], s["f"], s["r"])
    dom = dominant_axis(s["f"][:, 2])
    fr = s["f"]
    area = np.zeros((len(axes), n), dtype=np.int64)
    live = np.zeros((len(axes), 2, n), dtype=bool)
    for p, axis in enumerate(axes):
        active = kept & ((dom == axis) if settings.dominant else True)
        ps = _pass_setup(s, cs, axis, spec, settings, pr, active)
        area[p] = np.where(ps["box"][0], ps["area"], 0)
        for t, te in enumerate(ps["tris"]):
            live[p, t] = te["live"]
            if not settings.extrapolates:
                continue
            sel = np.flatnonzero(te["live"])
            if sel.size:
                sub = {k: v[sel] for k, v in te.items() if k != "live"}
                bound = fragment_bound(sub, cs[sel, 0], cs[sel, t + 1], cs[sel, t + 2], True, s["c"][sel],
                                       fr[sel, 0], fr[sel, 1], fr[sel, 2])
                live[p, t, sel] = _flag_blocks(flags, bound, s["c"][sel], fr[sel], spec, pr,
                                               None if foot is None else foot[p], sel)
    if not settings.extrapolates:  # the bound is the triangle whatever the pass: flag it once
        for t in (0, 1):
            sel = np.flatnonzero(live[:, t].any(axis=0))
            if sel.size:
                bound = fragment_bound(None, cs[sel, 0], cs[sel, t + 1], cs[sel, t + 2], False, s["c"][sel],
                                       fr[sel, 0], fr[sel, 1], fr[sel, 2])
                live[:, t, sel] &= _flag_blocks(flags, bound, s["c"][sel], fr[sel], spec, pr,
                                                None if foot is None else foot[0], sel)[None, :]
        if foot is not None:
            foot[1:] = foot[0]
    counts[:] = np.where(live.any(axis=1), area, 0)
    return (flags, counts, np.any(counts > 0, axis=0)) + ((foot,) if footprint else ())


def _fiber_direction(x, y, c, s, dz):
    dx = (F(1) - c) * x - s * y
    dy = s * x + (F(1) - c) * y
    v = np.stack([dx, dy, dz], axis=-1)
    return v / np.sqrt(np.sum(v * v, axis=-1, keepdims=True))


def coverage_weight(fwd: np.ndarray, axis: int, pass_mask: int, dz: np.ndarray, inv_h: np.float32,
                    unit: np.float32) -> np.ndarray:
    """The coverage weight of slices (normals ``fwd`` (N, 3), spacings ``dz``) in pass ``axis``
    (rasterize.cl's coverage_weight, docs/rasterization.md section 8), float32."""
    mask = pass_mask or 1 << axis
    total = np.zeros(len(fwd), F)
    for a in range(3):
        if mask & (1 << a):
            total = total + fwd[:, a] * fwd[:, a]
    na = np.abs(fwd[:, axis])
    with np.errstate(invalid="ignore", divide="ignore"):
        w = (((dz * inv_h) * na) / total) * unit
    return np.where(total > 0, w, F(0)).astype(F)


def fragments(slices: Slices, spec: GridSpec, settings: RasterSettings, flags: np.ndarray, counts: np.ndarray):
    """Every fragment that lands in a voxel with positive density, in arrays (rasterize.cl's rules).

    Returns (frags, stats): frags holds ``voxel`` (linear [k, j, i] index), ``density``,
    ``share`` (the coverage-weighted density, at most 1), ``albedo`` (M, 3), ``w`` (M, 3) and
    ``order`` (the "last" key, uint64); stats the counts of fragments generated, composed and lost
    (in a block the occupancy did not flag).
    """
    s = _slice_arrays(slices)
    pr = PassRaster.of(spec, settings.raster_scale)
    prof = slices.profile
    tex_d, tex_a = prof.density, prof.albedo
    th, tw = prof.shape
    tex_sx, tex_sy = F(2.0 / tw), F(2.0 / th)
    twf, thf = F(tw), F(th)
    color = slices.yarn_color
    pattern = settings.rule_set.pattern(settings.msaa)
    nx, ny, nz = spec.shape
    shape_f = np.asarray(spec.shape, dtype=F)
    bshift = spec.block_size.bit_length() - 1
    spp = settings.samples_per_fragment_slot
    n = len(slices)
    out = {k: [] for k in ("voxel", "density", "share", "albedo", "w", "order")}
    stats = {"fragments": 0, "fragments_composed": 0, "fragments_lost": 0}
    cs = corners(s["c"], s["f"], s["r"]) if n else None
    bend = slice_curvature(s["c"], s["f"], s["yarn"], s["spacing"]) if n else None
    for p, axis in enumerate(settings.pass_axes):
        cnt = counts[p]
        idx = np.flatnonzero(cnt)
        if not idx.size:
            continue
        ps = _pass_setup(s, cs, axis, spec, settings, pr, cnt > 0)
        _, bx0, by0, bx1, _ = ps["box"]
        total = int(cnt.sum())
        sl = np.repeat(idx, cnt[idx])
        first = np.cumsum(cnt[idx]) - cnt[idx]
        li = np.arange(total) - np.repeat(first, cnt[idx])
        bw = (bx1 - bx0 + 1)[sl]
        px, py = bx0[sl] + li % bw, by0[sl] + li // bw
        order_base = settings.pass_rank(p) * n * 2 * spp
        weight = coverage_weight(s["f"][:, 2], axis, settings.pass_mask, s["spacing"], pr.inv_h,
                                 settings.coverage_unit)
        for t, te in enumerate(ps["tris"]):
            m = te["ok"][sl]
            fs, fpx, fpy = sl[m], px[m], py[m]
            g = {k: te[k][fs] for k in ("a1", "b1", "a2", "b2", "d", "x0", "y0", "bias0", "bias1", "bias2")}
            dxp = (fpx << SUBPIXEL_BITS) - g["x0"]
            dyp = (fpy << SUBPIXEL_BITS) - g["y0"]
            e1p = g["a1"] * dxp + g["b1"] * dyp
            e2p = g["a2"] * dxp + g["b2"] * dyp
            sx, sy = pattern[:, 0][None, :], pattern[:, 1][None, :]
            e1 = e1p[:, None] + g["a1"][:, None] * sx + g["b1"][:, None] * sy
            e2 = e2p[:, None] + g["a2"][:, None] * sx + g["b2"][:, None] * sy
            e0 = g["d"][:, None] - e1 - e2
            cov = (e0 >= g["bias0"][:, None]) & (e1 >= g["bias1"][:, None]) & (e2 >= g["bias2"][:, None])
            anyc = cov.any(axis=1)
            rcp1 = F(1) / g["d"].astype(F)
            if settings.interpolation == "sample":
                fi, k = np.nonzero(cov)
                n1, n2, rcp = e1[fi, k], e2[fi, k], rcp1[fi]
                covered = np.ones(len(fi), F)
            else:
                fi = np.flatnonzero(anyc)
                k = np.zeros(len(fi), dtype=np.int64)
                covered = cov[fi].sum(axis=1).astype(F)
                n1 = e1p[fi] + (g["a1"][fi] + g["b1"][fi]) * HALF
                n2 = e2p[fi] + (g["a2"][fi] + g["b2"][fi]) * HALF
                rcp = rcp1[fi]
                if settings.interpolation == "centroid":
                    c = cov[fi]
                    part = ~c.all(axis=1)
                    if settings.rule_set.centroid_first:
                        k1 = np.argmax(c, axis=1)
                        n1 = np.where(part, e1[fi, k1], n1)
                        n2 = np.where(part, e2[fi, k1], n2)
                    else:
                        kc = c.sum(axis=1)
                        n1 = np.where(part, np.where(c, e1[fi], 0).sum(axis=1), n1)
                        n2 = np.where(part, np.where(c, e2[fi], 0).sum(axis=1), n2)
                        rcp = np.where(part, F(1) / (g["d"][fi] * kc).astype(F), rcp)
            stats["fragments"] += len(fi)
            sf = fs[fi]
            l1, l2 = n1.astype(F) * rcp, n2.astype(F) * rcp
            pos = (cs[sf, 0] + l1[:, None] * (cs[sf, t + 1] - cs[sf, 0])) + l2[:, None] * (cs[sf, t + 2] - cs[sf, 0])
            u, v = (l1 + l2, l2) if t == 0 else (l1, l1 + l2)
            f = np.floor((pos - pr.origin) * pr.inv_h)
            keep = np.all(f >= 0, axis=1) & np.all(f < shape_f, axis=1)
            col = np.minimum(np.maximum(np.floor(u * twf), F(0)), twf - F(1)).astype(np.int64)
            row = np.minimum(np.maximum(np.floor(v * thf), F(0)), thf - F(1)).astype(np.int64)
            dens = tex_d[row, col]
            keep &= dens > 0
            vi = f[keep].astype(np.int64)
            allocated = flags[vi[:, 2] >> bshift, vi[:, 1] >> bshift, vi[:, 0] >> bshift]
            stats["fragments_lost"] += int((~allocated).sum())
            sel = np.flatnonzero(keep)[allocated]
            vi = vi[allocated]
            sf, row, col = sf[sel], row[sel], col[sel]
            stats["fragments_composed"] += len(sel)
            out["voxel"].append((vi[:, 2] * ny + vi[:, 1]) * nx + vi[:, 0])
            out["density"].append(dens[sel])
            u = pos[sel] - s["c"][sf]
            kb = bend[sf]
            thin = np.maximum(F(1) - ((kb[:, 0] * u[:, 0] + kb[:, 1] * u[:, 1]) + kb[:, 2] * u[:, 2]), F(0))
            out["share"].append(np.minimum(dens[sel] * ((weight[sf] * covered[sel]) * thin), F(1)))
            out["albedo"].append(tex_a[row, col] * color[s["yarn"][sf]])
            r = s["r"][sf]
            x = ((col.astype(F) + F(0.5)) * tex_sx - F(1)) * r
            y = ((row.astype(F) + F(0.5)) * tex_sy - F(1)) * r
            a = s["alpha"][sf]
            wl = _fiber_direction(x, y, np.cos(a), np.sin(a), s["spacing"][sf])
            fr = s["f"][sf]
            out["w"].append((fr[:, 0] * wl[:, 0:1] + fr[:, 1] * wl[:, 1:2]) + fr[:, 2] * wl[:, 2:3])
            out["order"].append((order_base + (sf * 2 + t) * spp + k[sel]).astype(np.uint64))
    empty = {"voxel": np.int64, "density": F, "order": np.uint64}
    frags = {k: (np.concatenate(v) if v else np.zeros((0, 3) if k in ("albedo", "w") else 0, empty.get(k, F)))
             for k, v in out.items()}
    return frags, stats


def _fixed(x: np.ndarray, scale: np.float32, signed: bool = False) -> np.ndarray:
    r = np.rint(x * scale)
    if signed:
        return np.clip(r, -2.0**31, 2.0**31 - 1).astype(np.int64)
    return np.clip(r, 0, 2.0**32 - 1).astype(np.int64)


def _sum_u32(voxel: np.ndarray, values: np.ndarray, n_vox: int) -> np.ndarray:
    """Per-voxel sums modulo 2^32 (what 32-bit atomic adds give), as uint32."""
    total = np.bincount(voxel, weights=values.astype(np.float64), minlength=n_vox)
    return (total.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)


def _mean(sums: np.ndarray, hits: np.ndarray, inv_scale: np.float32) -> np.ndarray:
    fn = hits.astype(F)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(hits > 0, (sums.astype(F) * inv_scale) / fn, F(0)).astype(F)


def compose(frags: dict, spec: GridSpec, density_mode: str) -> tuple[dict, int]:
    """Dense fields (indexed [k, j, i]) from fragments, and the fixed-point bits used."""
    nx, ny, nz = spec.shape
    n_vox = nx * ny * nz
    vox = frags["voxel"]
    hits = np.bincount(vox, minlength=n_vox).astype(np.uint32)
    max_hits = int(hits.max()) if n_vox else 0
    bits = fixed_point_bits(max_hits)
    scale, inv_scale = F(2.0**bits), F(2.0**-bits)
    dens = frags["density"]
    if density_mode == "last":
        key = np.zeros(n_vox, dtype=np.uint64)
        np.maximum.at(key, vox, (frags["order"] << np.uint64(32)) | dens.view(np.uint32).astype(np.uint64))
        density = (key & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(F)
    elif density_mode == "max":
        bits_ = np.zeros(n_vox, dtype=np.uint32)
        np.maximum.at(bits_, vox, dens.view(np.uint32))
        density = bits_.view(F)
    elif density_mode == "mean":
        density = _mean(_sum_u32(vox, _fixed(dens, scale), n_vox), hits, inv_scale)
    else:
        density = _sum_u32(vox, _fixed(frags["share"], scale), n_vox).astype(F) * inv_scale
    albedo = np.stack([_mean(_sum_u32(vox, _fixed(frags["albedo"][:, c], scale), n_vox), hits, inv_scale)
                       for c in range(3)], axis=-1)
    w = frags["w"]
    prods = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    moments = []
    for c, (i, j) in enumerate(prods):
        raw = _sum_u32(vox, _fixed(w[:, i] * w[:, j], scale, signed=c >= 3), n_vox)
        moments.append(_mean(raw.view(np.int32) if c >= 3 else raw, hits, inv_scale))
    fields = {"density": density, "albedo": albedo, "moments": np.stack(moments, axis=-1), "hits": hits}
    shape3 = (nz, ny, nx)
    return {k: v.reshape(shape3 + v.shape[1:]) for k, v in fields.items()}, bits


def _compacted(spec: GridSpec, fields: dict, flags: np.ndarray) -> SparseGrid:
    """The grid of the blocks with a hit, in the pool order the OpenCL backend leaves: blocks
    allocated in coarse z-major order (flags), then compacted by :func:`compaction_order`."""
    by_rank = SparseGrid.from_dense(spec, fields, keep=fields["hits"] > 0)  # kept blocks, z-major
    allocated = np.flatnonzero(flags.reshape(-1))
    kept = by_rank.page_table.reshape(-1)[allocated] >= 0
    order = compaction_order(kept)
    rank = np.cumsum(kept) - 1  # z-major rank of each allocated, kept block
    perm = rank[order]
    table = np.full(flags.size, -1, np.int32)
    table[allocated[order]] = np.arange(len(order), dtype=np.int32)
    return SparseGrid(spec, table.reshape(flags.shape), {k: v[perm] for k, v in by_rank.fields.items()})


def voxelize_numpy(slices: Slices, spec: GridSpec, settings: RasterSettings) -> SparseGrid:
    """The numpy backend of :func:`clvox.voxelize`: the same grid, computed on the host."""
    t0 = time.perf_counter()
    flags, counts, live = occupancy(slices, spec, settings)
    t1 = time.perf_counter()
    frags, stats = fragments(slices, spec, settings, flags, counts)
    t2 = time.perf_counter()
    fields, bits = compose(frags, spec, settings.density)
    grid = _compacted(spec, fields, flags)
    t3 = time.perf_counter()
    grid.meta = VoxelizeStats.of(
        "numpy", "host", spec, len(slices), settings, **stats, slices_rasterized=int(live.sum()),
        pixels=int(counts.sum()), blocks_allocated=int(flags.sum()), blocks_kept=grid.n_blocks, fixed_point_bits=bits,
        max_hits=int(fields["hits"].max()) if fields["hits"].size else 0,
        time_occupancy=t1 - t0, time_rasterize=t2 - t1, time_compose=t3 - t2)
    return grid


class NumpyEngine:
    """The numpy reference behind ``backend="numpy"`` (memory checked as for a device)."""

    def __init__(self, slices: Slices, settings: RasterSettings) -> None:
        self.slices, self.settings = slices.to_host(), settings

    def count_blocks(self, spec: GridSpec) -> int:
        return int(occupancy(self.slices, spec, self.settings)[0].sum())

    def memory(self, spec: GridSpec, n_blocks: int) -> MemoryEstimate:
        return memory_estimate(spec, n_blocks, len(self.slices), self.settings, self.slices.profile.shape,
                               len(self.slices.yarn_color))

    def within(self, est: MemoryEstimate, budget: int) -> bool:
        return est.total <= budget

    def run(self, spec: GridSpec, budget: int | None) -> SparseGrid:
        if budget is not None:
            n_blocks = int(occupancy(self.slices, spec, self.settings)[0].sum())
            check_memory(self.memory(spec, n_blocks), spec, n_blocks, budget, None)
        return voxelize_numpy(self.slices, spec, self.settings)
