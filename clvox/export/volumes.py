"""Per-box voxel data for the renderers: density, albedo and SGGX matrices of a voxel box.

Units and frames: density is the grid's fiber density (Mitsuba's ``scale`` turns it into an
extinction coefficient per world unit); albedo is the single-scattering albedo, RGB in [0, 1];
the SGGX matrix S is in world axes, channels (Sxx, Syy, Szz, Sxy, Sxz, Syz).

Values in empty voxels (density 0) matter, because Mitsuba interpolates each volume trilinearly
on its own and multiplies afterwards (sigma_s = sigma_t * albedo):
  albedo  -- the mean albedo of the voxel's occupied 26-neighbours (0 if it has none), so that
             fiber edges are not darkened by blending with a zero albedo;
  S       -- the identity where no fragment hit the voxel (as :meth:`SparseGrid.dense` does);
             elsewhere positive definite with largest eigenvalue <= 1 (:func:`normalized_sggx`),
             because Mitsuba bounds the extinction by ``scale * max(density)`` and the SGGX
             projected area is at most the square root of S's largest eigenvalue.

Every value depends only on the voxel's own data (SGGX) or its 3x3x3 neighbourhood (albedo), so
a box can be computed in parts, and many boxes at once: :func:`boxes_volumes` gives any
voxel ranges, equal bit for bit to the same voxels of whole boxes.
"""
from __future__ import annotations

import numpy as np

from ..types.grid import SparseGrid
from .layout import pool_index, take


def boxes_volumes(grid: SparseGrid, start, size, *, sggx_sigma: float) -> dict[str, np.ndarray]:
    """float32 ``density``, and where the grid has them ``albedo`` and ``sggx``, over voxels
    [start, start + size) of each box ``start`` (n, 3) of one ``size`` (3,) (x, y, z; clamped
    to the grid at its edges), as (n, Z, Y, X[, C]) arrays."""
    ring = pool_index(grid, np.asarray(start) - 1, np.asarray(size) + 2)  # one voxel more, for albedo
    index = ring[:, 1:-1, 1:-1, 1:-1]
    out = {"density": take(grid, "density", index).astype(np.float32, copy=False)}
    if "albedo" in grid.fields:
        occupied = take(grid, "density", ring) > 0
        alb = take(grid, "albedo", ring).astype(np.float32, copy=False)
        out["albedo"] = fill_empty(alb, occupied, batch=1)[:, 1:-1, 1:-1, 1:-1]
    if "moments" in grid.fields:
        m = take(grid, "moments", index)
        hit = take(grid, "hits", index) > 0 if "hits" in grid.fields else np.any(m != 0, axis=-1)
        out["sggx"] = normalized_sggx(m, hit, sggx_sigma)
    return out


def fill_empty(values: np.ndarray, occupied: np.ndarray, batch: int = 0) -> np.ndarray:
    """``values`` (..., Z, Y, X, C) with each unoccupied voxel set to the mean over its occupied
    26-neighbours (0 if none); ``batch`` leading axes are independent volumes. float32 sums
    (:func:`_box3`), then sum / max(count, 1)."""
    w = occupied.astype(np.float32)
    num = _box3(values * w[..., None], batch)
    den = _box3(w, batch)[..., None]
    np.divide(num, np.maximum(den, 1.0), out=num)
    np.copyto(num, 0.0, where=den == 0)
    np.copyto(num, values, where=occupied[..., None])
    return num


def _box3(a: np.ndarray, batch: int = 0) -> np.ndarray:
    """Sum over each voxel's 3x3x3 neighbourhood (zero outside), separably over the 3 axes after
    ``batch``, in place in ``a`` and one more buffer: each sum is (left + centre) + right along
    z, then y, then x, a neighbour outside counting as +0.0 (so -0.0 + 0.0 gives 0.0)."""
    spare = np.empty_like(a)
    for axis in range(batch, batch + 3):
        v, s = np.moveaxis(a, axis, 0), np.moveaxis(spare, axis, 0)
        s[:1] = 0.0
        s[1:] = v[:-1]
        s += v
        s[:-1] += v[1:]
        s[-1:] += 0.0
        a, spare = spare, a
    return a


def normalized_sggx(moments: np.ndarray, hit: np.ndarray, sigma: float) -> np.ndarray:
    """SGGX matrices (..., 6) float32 of fiber moments (..., 6): S = (I - M) + sigma^2 M, identity where not ``hit``.

    M is first scaled to unit trace and its eigenvalues clipped to [0, 1] (a mean of unit w w^T
    has both properties; fixed-point accumulation may lose them), so S is positive definite with
    eigenvalues between sigma^2 and 1; S is then divided by its largest eigenvalue where that
    exceeds 1 (sigma > 1). For valid moments this equals :func:`clvox.types.grid.sggx_from_moments`.
    S = V diag(mu) V^T is summed over the eigenvectors in order (float64), then rounded to float32.
    """
    m = np.asarray(moments)
    out = np.empty(m.shape[:-1] + (6,), np.float32)
    out[...] = (1, 1, 1, 0, 0, 0)
    sel = np.asarray(hit, bool) & np.any(m != 0, axis=-1)
    if sel.any():
        picked = m[sel]
        mat = np.empty((len(picked), 3, 3), np.float64)
        for c, (i, k) in enumerate(_PAIRS):
            mat[:, i, k] = mat[:, k, i] = picked[:, c]
        mat /= np.trace(mat, axis1=-2, axis2=-1)[:, None, None]
        lam, vec = np.linalg.eigh(mat)
        mu = 1.0 - (1.0 - float(sigma) ** 2) * np.clip(lam, 0.0, 1.0)
        top = np.maximum(np.maximum(mu[:, 0], mu[:, 1]), mu[:, 2])
        mu /= np.maximum(1.0, top)[:, None]
        vec = np.ascontiguousarray(vec.transpose(1, 2, 0))  # (i, j, n): component i of eigenvector j
        vm = vec * np.ascontiguousarray(mu.T)[None]
        s = np.empty((6, len(mat)), np.float64)
        for c, (i, k) in enumerate(_PAIRS):
            p = vm[i] * vec[k]
            s[c] = ((0.0 + p[0]) + p[1]) + p[2]
        out[sel] = s.T
    return out


_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # the channels (xx, yy, zz, xy, xz, yz)
