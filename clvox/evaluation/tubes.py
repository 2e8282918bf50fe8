"""Analytic tubes: a geometric judge of the voxelizer that shares no code with clvox.

A :class:`Tube` is a straight yarn (a segment with flat caps) or a ring (a torus), both of one
radius and without twist, so the true volume and fiber direction are closed forms: a point is
inside where its distance to the centreline is at most the radius (and, for a segment, its
projection lies on it); the fiber direction is the centreline's tangent there. :func:`judge`
supersamples every voxel near the tube (``k``^3 points, 8^3 by default) for the fraction of it
the tube fills and the mean second moment of the tangent over that part, and compares a
voxelized grid with it (docs/accuracy.md). Only numpy is used here: none of clvox's resampling,
rasterization or swept-volume code (:mod:`clvox.evaluation.swept`), so the judge cannot share
their mistakes. :meth:`Tube.centreline` gives the control points of a Scene whose Catmull-Rom
centreline is this tube's (exactly for a segment; for a ring see RING_POINTS_PER_RADIAN).

Lengths are world units; grids are given by origin, voxel size ``h`` and shape (nx, ny, nz), and
dense arrays are indexed [z, y, x] as :meth:`clvox.SparseGrid.dense` returns them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RING_POINTS_PER_RADIAN = 16  # ring control points: the Catmull-Rom curve strays < 1e-5 of the bend radius
END_MARGIN = 3.0  # voxels: a segment's voxels this close to an end (along its axis) are left out of the figures
OUTSIDE_LIMIT = 1.5  # voxels: a written voxel whose centre lies further outside the tube counts as outside


@dataclass(frozen=True)
class Tube:
    """``kind`` "segment" (from ``a`` to ``b``) or "ring" (centre ``a``, unit axis ``b``, bend
    radius ``bend``); ``radius``: the yarn's."""

    kind: str
    a: tuple
    b: tuple
    radius: float
    bend: float = 0.0

    @classmethod
    def segment(cls, p0, p1, radius: float) -> "Tube":
        return cls("segment", tuple(map(float, p0)), tuple(map(float, p1)), float(radius))

    @classmethod
    def ring(cls, centre, axis, bend: float, radius: float) -> "Tube":
        n = np.asarray(axis, np.float64)
        return cls("ring", tuple(map(float, centre)), tuple(n / np.linalg.norm(n)), float(radius), float(bend))

    @property
    def length(self) -> float:
        """The centreline's length: |b - a| or 2 pi bend."""
        if self.kind == "ring":
            return 2.0 * math.pi * self.bend
        return float(np.linalg.norm(np.subtract(self.b, self.a)))

    @property
    def volume(self) -> float:
        """pi r^2 times the centreline's length (Pappus for the ring)."""
        return math.pi * self.radius**2 * self.length

    def centreline(self) -> tuple[np.ndarray, bool]:
        """(control points (n, 3), closed) of a Scene yarn along this tube's centreline."""
        if self.kind == "segment":
            return np.array([self.a, self.b]), False
        n = max(12, int(math.ceil(2.0 * math.pi * RING_POINTS_PER_RADIAN)))
        u, v = self._ring_basis()
        t = 2.0 * math.pi * np.arange(n) / n
        return np.asarray(self.a) + self.bend * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v), True

    def _ring_basis(self):
        n = np.asarray(self.b)
        e = np.eye(3)[int(np.argmin(np.abs(n)))]
        u = e - np.dot(e, n) * n
        u /= np.linalg.norm(u)
        return u, np.cross(n, u)

    def field(self, p: np.ndarray):
        """(signed distance to the tube's surface (> 0 outside; a segment's caps are flat), unit
        tangent, axial coordinate (segment: along it from ``a``; ring: 0)) of points (..., 3)."""
        p = np.asarray(p, np.float64)
        a = np.asarray(self.a)
        if self.kind == "segment":
            d = np.asarray(self.b) - a
            length = np.linalg.norm(d)
            d = d / length
            q = p - a
            ax = q @ d
            rad = np.linalg.norm(q - ax[..., None] * d, axis=-1)
            # exact distance to a capped cylinder: radial and axial excess combined
            ex = np.stack([rad - self.radius, np.abs(ax - length / 2) - length / 2], axis=-1)
            sdf = np.linalg.norm(np.maximum(ex, 0.0), axis=-1) + np.minimum(ex.max(axis=-1), 0.0)
            return sdf, np.broadcast_to(d, p.shape), ax
        n = np.asarray(self.b)
        q = p - a
        z = q @ n
        inplane = q - z[..., None] * n
        rho = np.linalg.norm(inplane, axis=-1)
        sdf = np.hypot(rho - self.bend, z) - self.radius
        t = np.cross(n, inplane)
        t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-300)
        return sdf, t, np.zeros(p.shape[:-1])


def reference(tube: Tube, origin, h: float, shape, k: int = 8, chunk: int = 4096) -> dict:
    """The tube on the grid (origin, h, shape (nx, ny, nz)), from k^3 points per voxel: ``fill``
    (fraction of each voxel inside), ``moments`` (mean t t^T over its inside points, (..., 3, 3)),
    ``sdf`` and ``axial`` (of the voxel centres; see :meth:`Tube.field`); arrays indexed [z, y, x]."""
    origin = np.asarray(origin, np.float64)
    nx, ny, nz = (int(v) for v in shape)
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    centres = origin + (np.stack([xx, yy, zz], axis=-1) + 0.5) * h
    sdf, tan, axial = tube.field(centres)
    fill = np.zeros((nz, ny, nx))
    moments = np.zeros((nz, ny, nx, 3, 3))
    half_diag = math.sqrt(3.0) / 2 * h
    inside = sdf <= -half_diag  # the whole voxel is inside (the distance is 1-Lipschitz)
    fill[inside] = 1.0
    near = (sdf < half_diag) & ~inside
    offs = (np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), axis=-1).reshape(-1, 3) + 0.5) / k - 0.5
    idx = np.argwhere(near)
    for s in range(0, len(idx), chunk):
        part = idx[s:s + chunk]
        pts = centres[part[:, 0], part[:, 1], part[:, 2]][:, None, :] + offs[None] * h
        d, t, _ = tube.field(pts)
        w = (d <= 0.0).astype(np.float64)
        fill[part[:, 0], part[:, 1], part[:, 2]] = w.mean(axis=1)
        m = np.einsum("pk,pki,pkj->pij", w, t, t) / np.maximum(w.sum(axis=1), 1.0)[:, None, None]
        moments[part[:, 0], part[:, 1], part[:, 2]] = m
    full = inside
    moments[full] = np.einsum("...i,...j->...ij", tan[full], tan[full])
    return {"fill": fill, "moments": moments, "sdf": sdf / h, "axial": axial}


def _principal(m: np.ndarray) -> np.ndarray:
    """Unit principal directions of symmetric (..., 3, 3) matrices."""
    return np.linalg.eigh(m)[1][..., -1]


def judge(tube: Tube, origin, h: float, shape, density: np.ndarray, hits: np.ndarray, moments: np.ndarray, *,
          rho: float = 1.0, k: int = 8, ref: dict | None = None) -> dict:
    """A grid (dense ``density``, ``hits`` (nz, ny, nx) and ``moments`` (nz, ny, nx, 6) as
    Mxx, Myy, Mzz, Mxy, Mxz, Myz) against the tube of profile density ``rho``.

    Figures over the voxels of the tube (a segment's within END_MARGIN voxels of its ends left out):
    ``iou`` of {density >= rho / 2} and {fill >= 1/2}; ``mass_ratio`` = sum of density / (rho sum of
    fill); ``density_rmse`` of density - rho fill (voxels where either is > 0); ``holes`` (voxels
    the tube fills entirely that no fragment hit) of ``core``; ``direction_mean_deg`` /
    ``direction_p95_deg``: the angle between the grid's and the tube's principal fiber directions,
    weighted by fill, over voxels both hold. Over the whole grid: ``outside_max`` (voxels), the
    furthest a written voxel's centre lies outside the tube, and ``outside`` (how many lie more
    than OUTSIDE_LIMIT voxels out); ``mass`` = sum of density h^3 against ``volume`` = pi r^2 L
    (both over the whole tube). ``ref``: :func:`reference`'s result, when already computed.
    """
    ref = ref if ref is not None else reference(tube, origin, h, shape, k)
    fill = ref["fill"]
    dens = np.asarray(density, np.float64)
    region = np.ones(fill.shape, bool)
    if tube.kind == "segment":
        margin = END_MARGIN * h
        region = (ref["axial"] >= margin) & (ref["axial"] <= tube.length - margin)
    written = (hits > 0) & (dens > 0)
    a, b = (dens >= 0.5 * rho) & region, (fill >= 0.5) & region
    union = int((a | b).sum())
    either = region & ((dens > 0) | (fill > 0))
    core = region & (fill >= 1.0)
    both = region & written & (fill > 0)
    mg = np.asarray(moments, np.float64)[both]
    m = np.stack([np.stack([mg[:, 0], mg[:, 3], mg[:, 4]], -1), np.stack([mg[:, 3], mg[:, 1], mg[:, 5]], -1),
                  np.stack([mg[:, 4], mg[:, 5], mg[:, 2]], -1)], axis=-2)
    cosang = np.abs(np.sum(_principal(m) * _principal(ref["moments"][both]), axis=-1))
    ang = np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
    wt = fill[both]
    out_by = np.where(written, ref["sdf"], -np.inf)
    order = np.argsort(ang)
    cum = np.cumsum(wt[order])
    p95 = float(ang[order][np.searchsorted(cum, 0.95 * cum[-1])]) if len(ang) else 0.0
    return {
        "iou": int((a & b).sum()) / union if union else 1.0,
        "mass_ratio": float(dens[region].sum() / (rho * fill[region].sum())),
        "density_rmse": float(np.sqrt(np.mean((dens - rho * fill)[either] ** 2))) if either.any() else 0.0,
        "holes": int((core & ~(hits > 0)).sum()), "core": int(core.sum()),
        "direction_mean_deg": float(np.sum(ang * wt) / np.sum(wt)) if len(ang) else 0.0,
        "direction_p95_deg": p95,
        "outside_max": float(max(0.0, out_by.max())) if written.any() else 0.0,
        "outside": int((out_by > OUTSIDE_LIMIT).sum()),
        "mass": float(dens.sum() * h**3), "volume": tube.volume, "written": int(written.sum()),
    }
