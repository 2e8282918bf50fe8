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
"""
from __future__ import annotations

import numpy as np

from ..types.grid import SparseGrid, moments_matrix
from .layout import gather


def box_volumes(grid: SparseGrid, lo, hi, *, apron: int, sggx_sigma: float) -> dict[str, np.ndarray]:
    """Dense (Z, Y, X[, C]) float32 arrays ``density``, and where the grid has them ``albedo``
    and ``sggx``, over voxels [lo - apron, hi + apron) (clamped to the grid at its edges)."""
    out = {"density": gather(grid, "density", lo, hi, apron=apron).astype(np.float32)}
    if "albedo" in grid.field_names:
        dens = gather(grid, "density", lo, hi, apron=apron + 1)
        alb = gather(grid, "albedo", lo, hi, apron=apron + 1).astype(np.float32)
        out["albedo"] = fill_empty(alb, dens > 0)[1:-1, 1:-1, 1:-1]
    if "moments" in grid.field_names:
        m = gather(grid, "moments", lo, hi, apron=apron)
        hit = gather(grid, "occupied", lo, hi, apron=apron)
        out["sggx"] = normalized_sggx(m, hit, sggx_sigma)
    return out


def fill_empty(values: np.ndarray, occupied: np.ndarray) -> np.ndarray:
    """``values`` (Z, Y, X, C) with each unoccupied voxel set to the mean over its occupied 26-neighbours (0 if none)."""
    w = occupied.astype(np.float32)
    num = _box3(values * w[..., None])
    den = _box3(w)[..., None]
    fill = np.where(den > 0, num / np.maximum(den, 1.0), 0.0)
    return np.where(occupied[..., None], values, fill).astype(np.float32)


def _box3(a: np.ndarray) -> np.ndarray:
    """Sum over each voxel's 3x3x3 neighbourhood (zero outside), separably over the first 3 axes."""
    for axis in range(3):
        pad = [(0, 0)] * a.ndim
        pad[axis] = (1, 1)
        p = np.pad(a, pad)
        n = a.shape[axis]

        def cut(start: int) -> tuple:
            return tuple(slice(start, start + n) if ax == axis else slice(None) for ax in range(a.ndim))

        a = p[cut(0)] + p[cut(1)] + p[cut(2)]
    return a


def normalized_sggx(moments: np.ndarray, hit: np.ndarray, sigma: float) -> np.ndarray:
    """SGGX matrices (..., 6) float32 of fiber moments (..., 6): S = (I - M) + sigma^2 M, identity where not ``hit``.

    M is first scaled to unit trace and its eigenvalues clipped to [0, 1] (a mean of unit w w^T
    has both properties; fixed-point accumulation may lose them), so S is positive definite with
    eigenvalues between sigma^2 and 1; S is then divided by its largest eigenvalue where that
    exceeds 1 (sigma > 1). For valid moments this equals :func:`clvox.types.grid.sggx_from_moments`.
    """
    m = np.asarray(moments, dtype=np.float64)
    out = np.empty(m.shape[:-1] + (6,), np.float64)
    out[...] = (1, 1, 1, 0, 0, 0)
    sel = np.asarray(hit, bool) & np.any(m != 0, axis=-1)
    if sel.any():
        mat = moments_matrix(m[sel])
        mat /= np.trace(mat, axis1=-2, axis2=-1)[:, None, None]
        lam, vec = np.linalg.eigh(mat)
        mu = 1.0 - (1.0 - float(sigma) ** 2) * np.clip(lam, 0.0, 1.0)
        mu /= np.maximum(1.0, mu.max(axis=-1, keepdims=True))
        s = np.einsum("nij,nj,nkj->nik", vec, mu, vec)
        out[sel] = np.stack([s[:, 0, 0], s[:, 1, 1], s[:, 2, 2], s[:, 0, 1], s[:, 0, 2], s[:, 1, 2]], axis=-1)
    return out.astype(np.float32)
