"""The swept-volume reference: what a voxel should hold if a yarn were the continuous volume its
slices sample (issue 3, item 5). Independent of the rasterizer: no slice is scan-converted.

The true volume. A yarn is its centerline, the Catmull-Rom curve of clvox/resampling/, swept by
its cross-section: a point p belongs to yarn y where the closest point q of y's centerline lies
at a parameter inside the yarn (an open yarn ends in flat caps at its end knots) and p's
coordinates in the slice frame at q, (X, Y) = ((p - q) . side, (p - q) . up), lie in the slice
square |X|, |Y| <= radius. Since p - q is normal to the curve at q, p lies in the slice plane at
q: this is the volume the slices sample, in the limit of zero spacing. Its density is the
profile's at (X, Y), nearest texel with clamp to edge (clvox/types/profile.py: u = X / 2r + 1/2,
column floor(u W)); its fiber direction is the helix tangent of a fiber at (X, Y) with twist tau
(radians per world unit): w = normalize(-tau Y, tau X, 1) in the frame (side, up, forward). That
is paper eq. 1 divided by the slice spacing, in the limit of zero spacing; eq. 1 at a spacing dz
is the chord between two slices and differs from it by about
atan(dz tau^2 rho / (2 sqrt(1 + tau^2 rho^2))) for a fiber at radius rho (0 without twist).
Where yarns overlap a point takes the largest of their densities, and every yarn's fibers count
in the voxel's orientation.

How it is computed. The curve is the polyline of the numpy slices at a fine arc-length step
(default a quarter of the smallest curvature radius, at most a voxel: the chords then stray from
the curve by under 1/128 of that radius); their frames are the slices' (parallel-transported,
twisted), turned by the twist within each chord and carried onto the curve's tangent, which is
interpolated between the chords' end tangents (so frames follow the curve, not the chords). Each
voxel is sampled at k^3 points (a regular lattice of pitch h/k, at cell centres). Only points
near the yarns are visited: per chord, the lattice points of its slab (the box from its start to
its end, widened at bends to cover the wedge between neighbouring slabs, times a square of
half-width radius * sqrt(2), which holds every point as near the chord as a corner of the slice
square) are enumerated line by line along the chord's dominant axis, so the work is proportional
to the points in the yarns, not to the grid. A point's closest chord (per yarn) wins;
tests/evaluation/test_swept.py checks the result against a brute-force search over all chords.

What it is not. It averages over the voxel: ``density`` is the mean profile density over the
voxel's volume (0 where the voxel lies outside the yarns), the quantity a volume renderer wants.
The voxelizer's ``"last"`` and ``"max"`` keep the density of one hit, and ``"mean"`` averages the
fragments that hit (all inside the yarn), so compare each with the matching statistic:
``density_min`` .. ``density_max`` (the range of densities the yarn takes inside the voxel) or
``density / support`` (the mean over the voxel's part with fibers); see clvox/evaluation/accuracy.py and
docs/accuracy.md. Sampling error: a voxel touched by a yarn in less than about 1/k^3 of its
volume can read as empty (``support`` 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..checks import positive, positive_int
from ..errors import InputError
from ..types.grid import GridSpec, SparseGrid, principal_direction
from ..types.scene import Scene
from ..resampling import make_slices
from ..types.slices import Slices

LINES_PER_BATCH = 1 << 21  # lattice lines enumerated at once (memory: some 100 bytes per line)
CLEARANCE_REACH = 2.0      # voxels beyond the support radius within which ``clearance`` is exact


@dataclass
class SweptVolume:
    """The reference of one grid box (see the module docstring). Dense float32 arrays indexed
    [k, j, i] (shape (nz, ny, nx)), like ``SparseGrid.dense``:

    ``density``      mean profile density over the voxel (0 outside the yarns);
    ``support``      fraction of the voxel's k^3 points with density > 0 (the voxel's share of fibers);
    ``coverage``     fraction of its points inside some yarn's slice square, density or not;
    ``density_min``  smallest positive density among its points (0 where none);
    ``density_max``  largest density among its points;
    ``moments``      (..., 6) density-weighted mean of w w^T over its points (Mxx, Myy, Mzz, Mxy, Mxz,
                     Myz), w the unit fiber direction; 0 where ``support`` is 0;
    ``clearance``    distance (world units) from the voxel centre to the nearest yarn's support, 0 inside
                     it: the tube of radius ``support_radius`` around the centerline (flat caps at open
                     ends); exact up to CLEARANCE_REACH voxels beyond it, +inf farther.
    ``support_radius`` (n_yarns,) world units: radius times the largest distance of a positive texel's
    corner from the slice centre (in units of the radius), so the tube holds every positive density.
    """

    spec: GridSpec
    supersample: int
    density: np.ndarray
    support: np.ndarray
    coverage: np.ndarray
    density_min: np.ndarray
    density_max: np.ndarray
    moments: np.ndarray
    clearance: np.ndarray
    support_radius: np.ndarray
    meta: dict = field(default_factory=dict)

    def orientation(self) -> np.ndarray:
        """(nz, ny, nx, 3) unit principal fiber direction (sign arbitrary), 0 where there are no fibers."""
        return principal_direction(self.moments).astype(np.float32)

    def to_grid(self, block_size: int | None = None) -> SparseGrid:
        """The reference as a :class:`SparseGrid` (density, moments, hits = fibered points per voxel),
        blocks where ``support`` > 0, e.g. to preview or export it like a voxelization."""
        spec = self.spec if block_size is None else GridSpec(self.spec.origin, self.spec.voxel_size,
                                                              self.spec.shape, block_size)
        hits = np.rint(self.support * self.supersample**3).astype(np.uint32)
        grid = SparseGrid.from_dense(spec, {"density": self.density, "moments": self.moments, "hits": hits},
                                     keep=self.support > 0)
        grid.meta.update({"backend": "swept-volume reference", "supersample": self.supersample})
        return grid


def swept_volume(scene: Scene, grid_spec: GridSpec, supersample: int = 4, *, step: float | None = None) -> SweptVolume:
    """The swept-volume reference of ``scene`` on the voxels of ``grid_spec`` (module docstring).

    ``supersample`` k: points per voxel and axis (k^3 per voxel). ``step``: the arc-length step of
    the centerline polyline, world units (default: a quarter of the smallest curvature radius,
    between an eighth of a voxel and a voxel). Cost: about 2 k^3 point evaluations per voxel the
    yarns occupy, plus (2 sqrt(2) radius k / voxel)^2 lattice lines per chord, in numpy.
    """
    if not isinstance(scene, Scene):
        raise InputError(f"swept_volume needs a clvox.Scene, got {type(scene).__name__}")
    if not isinstance(grid_spec, GridSpec):
        raise InputError(f"swept_volume needs a clvox.GridSpec for grid_spec, got {type(grid_spec).__name__}")
    k = positive_int("supersample", supersample, unit="points per voxel and axis")
    h = grid_spec.voxel_size
    if step is not None:
        positive("step", step, unit="world units")
    nx, ny, nz = grid_spec.shape
    prof = scene.profile
    rho = _support_extent(prof)
    near = _yarns_near(scene, grid_spec, CLEARANCE_REACH * h)
    scene = _subscene(scene, near)
    r_support = scene.radius * rho
    fine = None
    if scene.n_yarns:
        fine = make_slices(scene, spacing=float(step or h), backend="numpy")
        if step is None:
            step = _curvature_step(fine, h)
            if step < h:
                fine = make_slices(scene, spacing=step, backend="numpy")
    seg = _chords(fine, scene)
    n_vox = nx * ny * nz
    origin = np.asarray(grid_spec.origin, dtype=np.float64)
    shape = np.array([nx, ny, nz], dtype=np.int64)

    # --- density and orientation: k^3 points per voxel --------------------------------------------
    dens_sum = np.zeros(n_vox)
    covered = np.zeros(n_vox)
    fibered = np.zeros(n_vox)
    dmin = np.full(n_vox, np.inf)
    dmax = np.zeros(n_vox)
    wsum = np.zeros(n_vox)
    msum = np.zeros((6, n_vox))
    g = h / k
    per_point = []  # (point key, density, inside) of each yarn's winners
    for y in range(scene.n_yarns):
        sel = np.flatnonzero(seg["yarn"] == y)
        if not sel.size:
            continue
        s = {key: v[sel] for key, v in seg.items()}
        # every point within r sqrt(2) of the chord (the slice square's corner, however it turns
        # along the chord): so the closest chord of a point inside any square is among the candidates
        half = np.full(len(sel), float(scene.radius[y]) * np.sqrt(2.0))
        row, ijk = _lattice_candidates(s, half, *_slab(s, half), origin, g, shape * k)
        if not len(row):
            continue
        p = origin + (ijk + 0.5) * g
        e, a, t = _offset(s, row, p)
        key = _linear(ijk, shape * k)
        win = _closest(key, _score(e, a, s["length"][row]))
        row, ijk, e, a, t, key = row[win], ijk[win], e[win], a[win], t[win], key[win]
        dens, inside, w = _evaluate(s, row, e, a, t, scene.radius[y], scene.twist[y], prof)
        vox = _linear(ijk // k, shape)
        pos = dens > 0
        wsum += np.bincount(vox[pos], dens[pos], n_vox)
        for c, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            msum[c] += np.bincount(vox[pos], dens[pos] * w[pos, i] * w[pos, j], n_vox)
        per_point.append((key, dens, inside))
    if per_point:
        key = np.concatenate([pp[0] for pp in per_point])
        dens = np.concatenate([pp[1] for pp in per_point])
        inside = np.concatenate([pp[2] for pp in per_point])
        if len(per_point) > 1:  # a point inside several yarns: the largest density
            order = np.argsort(key, kind="stable")
            key, dens, inside = key[order], dens[order], inside[order]
            first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
            dens = np.maximum.reduceat(dens, first)
            inside = np.logical_or.reduceat(inside, first)
            key = key[first]
        ijk = _unlinear(key, shape * k)
        vox = _linear(ijk // k, shape)
        dens_sum += np.bincount(vox, dens, n_vox)
        covered += np.bincount(vox, inside.astype(np.float64), n_vox)
        pos = dens > 0
        fibered += np.bincount(vox[pos], minlength=n_vox)
        np.maximum.at(dmax, vox, dens)
        np.minimum.at(dmin, vox[pos], dens[pos])

    # --- clearance of voxel centres ------------------------------------------------------------
    clearance = np.full(n_vox, np.inf)
    for y in range(scene.n_yarns):
        sel = np.flatnonzero(seg["yarn"] == y)
        if not sel.size:
            continue
        s = {key: v[sel] for key, v in seg.items()}
        reach = float(r_support[y]) + CLEARANCE_REACH * h
        half = np.full(len(sel), reach)
        row, ijk = _lattice_candidates(s, half, *_slab(s, half, reach), origin, h, shape)
        if not len(row):
            continue
        e, a, t = _offset(s, row, origin + (ijk + 0.5) * h)
        beyond = np.where(s["first"][row], np.maximum(-a, 0), 0) + \
            np.where(s["last"][row], np.maximum(a - s["length"][row], 0), 0)
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", e, e) - beyond**2, 0))
        dist = np.hypot(np.maximum(radial - r_support[y], 0), beyond)
        np.minimum.at(clearance, _linear(ijk, shape), dist)

    n3 = float(k**3)
    with np.errstate(invalid="ignore", divide="ignore"):
        moments = np.where(wsum > 0, msum / wsum, 0).T
    shape3 = (nz, ny, nx)
    out = SweptVolume(
        spec=grid_spec, supersample=k,
        density=(dens_sum / n3).astype(np.float32).reshape(shape3),
        support=(fibered / n3).astype(np.float32).reshape(shape3),
        coverage=(covered / n3).astype(np.float32).reshape(shape3),
        density_min=np.where(np.isfinite(dmin), dmin, 0).astype(np.float32).reshape(shape3),
        density_max=dmax.astype(np.float32).reshape(shape3),
        moments=moments.astype(np.float32).reshape(shape3 + (6,)),
        clearance=clearance.astype(np.float32).reshape(shape3),
        support_radius=r_support.astype(np.float64),
        meta={"supersample": k, "step": float(step or h), "chords": len(seg["yarn"]), "support_extent": rho,
              "yarns": near.tolist()})
    return out


# --------------------------------------------------------------------------------------------
# The centerline as chords


def _yarns_near(scene: Scene, spec: GridSpec, margin: float) -> np.ndarray:
    """Indices of the yarns whose slices can reach the grid box (grown by ``margin``): the box of a
    yarn's control points, grown by its slice square's half-diagonal and half its longest control
    polygon edge (a Catmull-Rom segment stays that close to its chord's neighbourhood)."""
    lo, hi = spec.lo - margin, spec.hi + margin
    out = []
    for y in range(scene.n_yarns):
        p = scene.yarn(y)
        edge = float(np.linalg.norm(np.diff(p, axis=0), axis=1).max()) if len(p) > 1 else 0.0
        grow = float(scene.radius[y]) * np.sqrt(2.0) + 0.5 * edge
        if np.all(p.min(axis=0) - grow <= hi) and np.all(p.max(axis=0) + grow >= lo):
            out.append(y)
    return np.asarray(out, dtype=np.int64)


def _subscene(scene: Scene, yarns: np.ndarray) -> Scene:
    """The scene of whole yarns ``yarns`` (their curves and slice frames are those of the full scene)."""
    if len(yarns) == scene.n_yarns:
        return scene
    return Scene([scene.yarn(int(y)) for y in yarns], radius=scene.radius[yarns], twist=scene.twist[yarns],
                 profile=scene.profile, closed=scene.closed[yarns], color=scene.color[yarns])


def _curvature_step(fine: Slices, h: float) -> float:
    """The chord length that keeps the interpolated tangent within about half a degree of the
    curve's: 1/4 of the smallest curvature radius (chord turn / chord length of ``fine``), between
    h/8 and h."""
    c = fine.centers.astype(np.float64)
    y = fine.yarn
    if len(c) < 3:
        return h
    v = np.diff(c, axis=0)
    ln = np.linalg.norm(v, axis=1)
    same = (y[1:] == y[:-1]) & (ln > 0)
    u = v / np.where(ln > 0, ln, 1.0)[:, None]
    both = same[1:] & same[:-1]
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", u[1:], u[:-1]), -1, 1))[both]
    mid = 0.5 * (ln[1:] + ln[:-1])[both]
    kappa = float((turn / mid).max()) if turn.size else 0.0
    return float(np.clip(0.25 / kappa, h / 8, h)) if kappa > 0 else h


def _support_extent(prof) -> float:
    """Largest distance from the slice centre of a corner of a texel with positive density, in
    units of the radius (1 for a disc, up to sqrt(2) for a full square)."""
    th, tw = prof.shape
    rows, cols = np.nonzero(prof.density > 0)
    if not rows.size:
        return 0.0
    x = np.maximum(np.abs(cols / tw * 2 - 1), np.abs((cols + 1) / tw * 2 - 1))
    y = np.maximum(np.abs(rows / th * 2 - 1), np.abs((rows + 1) / th * 2 - 1))
    return float(np.sqrt(x * x + y * y).max())


def _chords(fine: Slices | None, scene: Scene) -> dict:
    """The fine polyline's chords: start ``c``, unit direction ``d``, ``length``, the start slice's
    ``side`` / ``up`` and twist step ``alpha``, ``yarn``, whether the chord starts / ends an open
    yarn (``first`` / ``last``), its turn (radians) from the previous / to the next chord, and the
    curve's tangent at its ends (``tan0`` / ``tan1``: the bisectors of the neighbouring chords)."""
    n = 0 if fine is None else len(fine)
    if n == 0:
        return {k: np.zeros((0, 3) if k in ("c", "d", "side", "up", "tan0", "tan1") else 0) for k in
                ("c", "d", "side", "up", "length", "alpha", "yarn", "first", "last", "turn_prev", "turn_next",
                 "tan0", "tan1")}
    c = fine.centers.astype(np.float64)
    f = fine.frames.astype(np.float64)
    yarn = fine.yarn.astype(np.int64)
    starts = np.flatnonzero(np.r_[True, yarn[1:] != yarn[:-1]])
    ends = np.r_[starts[1:], n] - 1
    nxt = np.arange(1, n + 1)
    closed = scene.closed[yarn[starts]]
    nxt[ends] = np.where(closed, starts, -1)
    has = nxt >= 0
    i = np.flatnonzero(has)
    j = nxt[i]
    v = c[j] - c[i]
    length = np.linalg.norm(v, axis=1)
    keep = length > 0
    i, j, v, length = i[keep], j[keep], v[keep], length[keep]
    d = v / length[:, None]
    first = np.isin(i, starts[~closed])
    last = np.isin(j, ends[~closed])
    # turn to the previous and next chord of the same yarn (0 at open ends)
    same_prev = np.r_[False, yarn[i[1:]] == yarn[i[:-1]]]
    same_next = np.r_[yarn[i[:-1]] == yarn[i[1:]], False]
    turn_prev = np.zeros(len(i))
    turn_next = np.zeros(len(i))
    cosang = np.clip(np.einsum("ij,ij->i", d[1:], d[:-1]), -1, 1)
    ang = np.arccos(cosang)
    turn_prev[1:] = np.where(same_prev[1:], ang, 0)
    turn_next[:-1] = np.where(same_next[:-1], ang, 0)
    prev_d = np.where(same_prev[:, None], np.roll(d, 1, axis=0), d)
    next_d = np.where(same_next[:, None], np.roll(d, -1, axis=0), d)
    for yc in np.flatnonzero(scene.closed):  # closed yarns wrap: first and last chords meet
        m = np.flatnonzero(yarn[i] == yc)
        if len(m) > 1:
            a = float(np.arccos(np.clip(np.dot(d[m[0]], d[m[-1]]), -1, 1)))
            turn_prev[m[0]] = turn_next[m[-1]] = a
            prev_d[m[0]], next_d[m[-1]] = d[m[-1]], d[m[0]]
    return {"c": c[i], "d": d, "side": f[i, 0], "up": f[i, 1], "length": length,
            "alpha": fine.alpha.astype(np.float64)[i], "yarn": yarn[i], "first": first, "last": last,
            "turn_prev": turn_prev, "turn_next": turn_next,
            "tan0": _unit(prev_d + d), "tan1": _unit(d + next_d)}


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _slab(s: dict, half: np.ndarray, cap_reach: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The range [lo, hi] along each chord to enumerate for the points within ``half`` of its axis:
    the chord, widened at a bend by the wedge its neighbour's slab leaves uncovered on the outer
    side (a point at distance rho from the axis lies within rho sin(turn) of the chord's end plane),
    and at the end of an open yarn by ``cap_reach`` (points beyond a flat cap)."""
    rho = half

    def widen(turn):
        return rho * np.sin(np.minimum(turn, np.pi / 2)) + 1e-9 * s["length"]

    lo = -np.where(s["first"], np.maximum(widen(s["turn_next"]), cap_reach), widen(s["turn_prev"]))
    hi = s["length"] + np.where(s["last"], np.maximum(widen(s["turn_prev"]), cap_reach), widen(s["turn_next"]))
    return lo, hi


# --------------------------------------------------------------------------------------------
# Lattice enumeration and evaluation


def _lattice_candidates(s: dict, half: np.ndarray, lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, g: float,
                        n: np.ndarray):
    """Lattice points (origin + (i + 1/2) g, 0 <= i < n per axis) inside each chord's box
    {c + a d + X side + Y up : lo <= a <= hi, |X|, |Y| <= half}: (chord row (M,), ijk (M, 3) int64).

    Per chord, the lattice lines along its dominant axis that cross the box's bounding box are
    clipped to the box (three slabs), and the points on the clipped pieces are listed."""
    c, d, side, up = s["c"], s["d"], s["side"], s["up"]
    m = len(c)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int64)
    D = np.argmax(np.abs(d), axis=1)
    U, V = (D + 1) % 3, (D + 2) % 3
    mid = c + d * (0.5 * (lo + hi))[:, None]
    ext = np.abs(d) * (0.5 * (hi - lo))[:, None] + half[:, None] * (np.abs(side) + np.abs(up))
    ar = np.arange(m)

    def index_range(ax):
        a0 = np.ceil((mid[ar, ax] - ext[ar, ax] - origin[ax]) / g - 0.5)
        a1 = np.floor((mid[ar, ax] + ext[ar, ax] - origin[ax]) / g - 0.5)
        return np.maximum(a0, 0).astype(np.int64), np.minimum(a1, n[ax] - 1).astype(np.int64)

    u0, u1 = index_range(U)
    v0, v1 = index_range(V)
    nu, nv = np.maximum(u1 - u0 + 1, 0), np.maximum(v1 - v0 + 1, 0)
    lines = nu * nv
    rows, points = [], []
    cum = np.cumsum(lines)
    start = 0
    while start < m:
        base = cum[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(cum, base + LINES_PER_BATCH, side="right")))
        stop = min(stop, m)
        sl = np.arange(start, stop)
        cnt = lines[sl]
        if cnt.sum():
            r = np.repeat(sl, cnt)
            li = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            iu = u0[r] + li % nu[r]
            iv = v0[r] + li // nu[r]
            Dr, Ur, Vr = D[r], U[r], V[r]
            rU = origin[Ur] + (iu + 0.5) * g - c[r, Ur]
            rV = origin[Vr] + (iv + 0.5) * g - c[r, Vr]
            t0 = np.full(len(r), -np.inf)
            t1 = np.full(len(r), np.inf)
            for vec, a_lo, a_hi in ((d, lo, hi), (side, -half, half), (up, -half, half)):
                kD = vec[r, Dr]
                b = rU * vec[r, Ur] + rV * vec[r, Vr]
                flat = np.abs(kD) < 1e-12
                safe = np.where(flat, 1.0, kD)
                e0, e1 = (a_lo[r] - b) / safe, (a_hi[r] - b) / safe
                lo_t = np.where(flat, np.where((b >= a_lo[r]) & (b <= a_hi[r]), -np.inf, np.inf), np.minimum(e0, e1))
                hi_t = np.where(flat, np.where((b >= a_lo[r]) & (b <= a_hi[r]), np.inf, -np.inf), np.maximum(e0, e1))
                t0 = np.maximum(t0, lo_t)
                t1 = np.minimum(t1, hi_t)
            oD = origin[Dr] - c[r, Dr]
            with np.errstate(invalid="ignore"):
                i0 = np.maximum(np.ceil((t0 - oD) / g - 0.5), 0)
                i1 = np.minimum(np.floor((t1 - oD) / g - 0.5), n[Dr] - 1)
            ok = np.isfinite(i0) & np.isfinite(i1) & (i1 >= i0)
            cnt_p = np.where(ok, i1 - i0 + 1, 0).astype(np.int64)
            tot = int(cnt_p.sum())
            if tot:
                pl = np.repeat(np.arange(len(r)), cnt_p)
                off = np.arange(tot) - np.repeat(np.cumsum(cnt_p) - cnt_p, cnt_p)
                ijk = np.empty((tot, 3), np.int64)
                ar_p = np.arange(tot)
                ijk[ar_p, Dr[pl]] = i0[pl].astype(np.int64) + off
                ijk[ar_p, Ur[pl]] = iu[pl]
                ijk[ar_p, Vr[pl]] = iv[pl]
                rows.append(r[pl])
                points.append(ijk)
        start = stop
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int64)
    return np.concatenate(rows), np.concatenate(points)


def _offset(s: dict, row: np.ndarray, p: np.ndarray):
    """Offset e = p - q from the closest point q of chord ``row``, p's coordinate a along the chord,
    and q's parameter t in [0, 1]."""
    c, d, length = s["c"][row], s["d"][row], s["length"][row]
    a = np.einsum("ij,ij->i", p - c, d)
    t = np.clip(a / length, 0.0, 1.0)
    return p - (c + (t * length)[:, None] * d), a, t


def _score(e: np.ndarray, a: np.ndarray, length: np.ndarray) -> np.ndarray:
    """How close a chord is to a point: |e|^2, ties broken towards the chord whose slice plane the
    point lies nearer. A point outside a bend whose closest point is the vertex two chords share is
    as far from both; the one it lies less far beyond (along the chord) gives the better frame."""
    beyond = a - np.clip(a, 0.0, length)
    return np.einsum("ij,ij->i", e, e) + 1e-3 * beyond * beyond


def _closest(key: np.ndarray, dist2: np.ndarray) -> np.ndarray:
    """Indices of the smallest ``dist2`` per ``key`` (one per distinct key)."""
    span = float(dist2.max()) * (1 + 1e-9) + 1e-300
    order = np.argsort(key.astype(np.float64) + 0.5 * dist2 / span)
    ks = key[order]
    return order[np.r_[True, ks[1:] != ks[:-1]]]


def _evaluate(s: dict, row, e, a, t, radius: float, twist: float, prof):
    """Density, inside flag and world fiber direction (M, 3) of points at offset e from chord ``row``.

    The slice frame at parameter t: the chord's start frame turned by alpha t about the chord (the
    twist), then carried by the smallest rotation from the chord's direction onto the curve's
    tangent there, interpolated between the end tangents (so frames and fiber directions follow
    the curve smoothly, not chord by chord)."""
    d = s["d"][row]
    phi = s["alpha"][row] * t
    cp, sp = np.cos(phi)[:, None], np.sin(phi)[:, None]
    side = s["side"][row] * cp + s["up"][row] * sp
    up = s["up"][row] * cp - s["side"][row] * sp
    tan = _unit(s["tan0"][row] * (1 - t)[:, None] + s["tan1"][row] * t[:, None])
    side, up = _carry(side, d, tan), _carry(up, d, tan)
    x = np.einsum("ij,ij->i", e, side)
    y = np.einsum("ij,ij->i", e, up)
    cap = (s["first"][row] & (a < 0)) | (s["last"][row] & (a > s["length"][row]))
    inside = (np.abs(x) <= radius) & (np.abs(y) <= radius) & ~cap
    th, tw = prof.shape
    col = np.clip(np.floor((x / (2 * radius) + 0.5) * tw), 0, tw - 1).astype(np.int64)
    rw = np.clip(np.floor((y / (2 * radius) + 0.5) * th), 0, th - 1).astype(np.int64)
    dens = np.where(inside, prof.density[rw, col].astype(np.float64), 0.0)
    wl = _unit(np.stack([-twist * y, twist * x, np.ones_like(x)], axis=1))
    w = side * wl[:, 0:1] + up * wl[:, 1:2] + tan * wl[:, 2:3]
    return dens, inside, w


def _carry(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """v turned by the smallest rotation taking unit a onto unit b (a . b > 0)."""
    c = np.einsum("ij,ij->i", a, b)[:, None]
    k = np.cross(a, b)
    kv = np.cross(k, v)
    return v + kv + np.cross(k, kv) / (1.0 + c)


def _linear(ijk: np.ndarray, n: np.ndarray) -> np.ndarray:
    return (ijk[:, 2] * n[1] + ijk[:, 1]) * n[0] + ijk[:, 0]


def _unlinear(key: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.stack([key % n[0], (key // n[0]) % n[1], key // (n[0] * n[1])], axis=1)
