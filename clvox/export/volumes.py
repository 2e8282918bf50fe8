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

from dataclasses import dataclass

import numpy as np

from ..types import encoding as enc
from ..types.grid import SparseGrid
from .layout import pool_index

IDENTITY = (1, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class VoxelTables:
    """What the volumes read, made once per export (:func:`voxel_tables`): ``rows`` (B^3 +
    n_blocks * B^3,) int32, the table row of each pool voxel (flat position p at ``rows[B^3 + p]``;
    the B^3 zeros before them serve the negative positions of empty blocks), and ``values``:
    float32 tables ``density`` (R,), ``albedo`` (R, 3), ``sggx`` (R, 6) (those the grid has), row
    0 the value of a voxel no fragment hit (density 0, albedo 0, S = I), row k the k-th
    occupied voxel's."""

    rows: np.ndarray
    values: dict


def voxel_tables(grid: SparseGrid, *, sggx_sigma: float) -> VoxelTables:
    """The tables of ``grid``'s occupied voxels (:class:`VoxelTables`).

    A compact grid's voxels are decoded from their codes, the SGGX matrix in closed form from the
    direction d and spread q (:func:`sggx_of_direction`); a float32 grid's are its stored values
    at every voxel with a non-zero bit in some field or a hit, the SGGX matrix from the moments
    (:func:`normalized_sggx`, where a fragment hit and the moments are not 0)."""
    b3, n = grid.block_size ** 3, grid.n_blocks
    names = grid.field_names
    if grid.encoding == "compact":
        codes = grid.stored
        occ = enc.mask_bools(codes["voxel_mask"], grid.block_size).reshape(-1)
        values = {}
        if "density" in names:
            values["density"] = enc.dequantize_density(codes["density"])
        if "albedo" in names:
            values["albedo"] = enc.dequantize(codes["albedo"], 8).reshape(-1, 3)
        if "moments" in names:
            values["sggx"] = sggx_of_direction(enc.decode_direction(codes["direction"]),
                                               enc.decode_spread(codes["spread"]), sggx_sigma)
    else:
        pools = {k: np.asarray(v).reshape((n * b3,) + np.asarray(v).shape[4:]) for k, v in grid.stored.items()}
        occ = np.zeros(n * b3, bool)
        for name, a in pools.items():
            words = a.view(np.dtype(f"u{a.dtype.itemsize}"))
            occ |= words != 0 if a.ndim == 1 else np.any(words != 0, axis=-1)
        values = {k: pools[k][occ] for k in ("density", "albedo") if k in pools}
        if "moments" in pools:
            m = pools["moments"][occ]
            hit = pools["hits"][occ] > 0 if "hits" in pools else np.any(m != 0, axis=-1)
            values["sggx"] = normalized_sggx(m, hit, sggx_sigma)
    rows = np.zeros(b3 + n * b3, np.int32)
    rows[b3:][occ] = np.arange(1, int(np.count_nonzero(occ)) + 1, dtype=np.int32)
    empty = {"density": 0.0, "albedo": (0.0, 0.0, 0.0), "sggx": IDENTITY}
    tables = {}
    for name, v in values.items():
        v = np.asarray(v, np.float32)
        t = np.empty((len(v) + 1,) + v.shape[1:], np.float32)
        t[0] = empty[name]
        t[1:] = v
        tables[name] = t
    return VoxelTables(rows, tables)


def boxes_volumes(grid: SparseGrid, start, size, *, sggx_sigma: float,
                  tables: VoxelTables | None = None) -> dict[str, np.ndarray]:
    """float32 ``density``, and where the grid has them ``albedo`` and ``sggx``, over voxels
    [start, start + size) of each box ``start`` (n, 3) of one ``size`` (3,) (x, y, z; clamped
    to the grid at its edges), as (n, Z, Y, X[, C]) arrays; ``tables``: the grid's
    :func:`voxel_tables` (made here if not given)."""
    if tables is None:
        tables = voxel_tables(grid, sggx_sigma=sggx_sigma)
    b3 = grid.block_size ** 3
    ring = pool_index(grid, np.asarray(start) - 1, np.asarray(size) + 2)  # one voxel more, for albedo
    ring += b3
    rows = tables.rows.take(ring)
    del ring
    inner = (slice(None), slice(1, -1), slice(1, -1), slice(1, -1))
    density = tables.values["density"].take(rows)
    out = {"density": np.ascontiguousarray(density[inner])}
    if "albedo" in tables.values:
        alb = _take_rows(tables.values["albedo"], rows)
        out["albedo"] = fill_empty(alb, density > 0, batch=1)[inner]
    if "sggx" in tables.values:
        out["sggx"] = _take_rows(tables.values["sggx"], rows[inner])
    return out


def _take_rows(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``table[rows]`` (rows.shape[+ (C,)]), each row copied as one item of C floats."""
    tail = table.shape[1:]
    if not tail:
        return table.take(rows)
    items = table.view(np.dtype((np.void, table.shape[1] * table.itemsize))).reshape(-1)
    return items.take(rows).view(table.dtype).reshape(rows.shape + tail)


def sggx_of_direction(d: np.ndarray, q: np.ndarray, sigma: float) -> np.ndarray:
    """SGGX matrices (V, 6) float32 of the moments M = q d d^T + (1 - q) / 2 (I - d d^T) of unit
    directions d (V, 3) and shares q (V,) (a compact grid's decoded codes; q = 0: no moments,
    S = I), in closed form: what :func:`normalized_sggx` computes by eigendecomposition of such an
    M, to float32 rounding. M's eigenvalues are q along d and (1 - q) / 2 across it, so
    S = mu_across I + (mu_along - mu_across) d d^T with mu = 1 - (1 - sigma^2) lambda, both divided
    by the larger where it exceeds 1 (sigma > 1). Computed in float64, rounded to float32."""
    d = np.asarray(d, np.float64)
    q = np.asarray(q, np.float64)
    k = 1.0 - float(sigma) ** 2
    along = 1.0 - k * np.clip(q, 0.0, 1.0)
    across = 1.0 - k * np.clip((1.0 - q) * 0.5, 0.0, 1.0)
    top = np.maximum(1.0, np.maximum(along, across))
    along, across = along / top, across / top
    diff = along - across
    out = np.empty((len(d), 6), np.float32)
    for c, (i, j) in enumerate(_PAIRS):
        out[:, c] = diff * d[:, i] * d[:, j] + (across if i == j else 0.0)
    out[q <= 0] = IDENTITY
    return out


def fill_empty(values: np.ndarray, occupied: np.ndarray, batch: int = 0) -> np.ndarray:
    """``values`` (..., Z, Y, X, C) with each unoccupied voxel set to the mean over its occupied
    26-neighbours (0 if none); ``batch`` leading axes are independent volumes. float32 sums
    (:func:`_box3`), then sum / max(count, 1). The per-voxel masks and counts are repeated over
    the channels (numpy's loops over a broadcast channel axis of 3 are several times slower)."""
    c = values.shape[-1]

    def per_channel(a: np.ndarray) -> np.ndarray:
        return np.repeat(a.reshape(-1), c).reshape(values.shape)

    w = occupied.astype(np.float32)
    num = _box3(values * per_channel(w), batch)
    den = _box3(w, batch)
    none = per_channel(den == 0)
    np.maximum(den, 1.0, out=den)
    np.divide(num, per_channel(den), out=num)
    return np.where(per_channel(occupied), values, np.where(none, np.float32(0.0), num))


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
