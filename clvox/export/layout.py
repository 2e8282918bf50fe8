"""Which boxes of a grid go into the exported scene, and their voxels with a ghost apron.

Voxel boxes are half-open index ranges ``lo <= (i, j, k) < hi`` (arrays (3,) in x, y, z order)
of the grid of :mod:`clvox.types.grid`.

Bricks. The grid's box is cut into cubic bricks of ``b`` voxels a side (any size, independent
of the grid's block size). A brick is *occupied* when the trilinearly interpolated density is
non-zero anywhere inside it, i.e. when any voxel with non-zero density lies in the brick or one
voxel outside it: so the bricks cover every point where the single dense volume has density.

Merging. :func:`merge_boxes` covers the occupied bricks exactly by fewer, larger boxes (greedy
3-D run merging along x, then y, then z): no empty brick is added, so empty space is skipped as
well as by the bricks themselves, with fewer media for Mitsuba to compile.

Apron. :func:`gather` returns the voxels of a box grown by one voxel on every side; outside the
grid it repeats the edge voxel, as Mitsuba's ``clamp`` wrap mode does for the dense volume, so
trilinear lookups inside any box equal those of the dense volume.
"""
from __future__ import annotations

import numpy as np

from ..types.grid import SparseGrid


def occupied_bricks(grid: SparseGrid, brick: int, field: str = "density") -> np.ndarray:
    """Boolean (nbz, nby, nbx) array of bricks of ``brick`` voxels a side that hold interpolated density."""
    shape = np.asarray(grid.shape)
    nb = -(-shape // brick)
    occ = np.zeros(tuple(nb[::-1]), dtype=bool)
    pool = grid.pool(field)
    if pool.ndim > 4:
        pool = np.any(pool != 0, axis=-1)
    b = grid.block_size
    coords = grid.block_coords()
    for idx in range(len(coords)):
        kk, jj, ii = np.nonzero(pool[idx])
        if not len(kk):
            continue
        v = np.stack([ii, jj, kk], axis=1) + coords[idx] * b
        v = v[np.all(v < shape, axis=1)]
        for corner in range(8):
            off = np.array([(corner >> a & 1) * 2 - 1 for a in range(3)])
            c = np.clip((v + off) // brick, 0, nb - 1)
            occ[c[:, 2], c[:, 1], c[:, 0]] = True
    return occ


def brick_boxes(occ: np.ndarray, brick: int, shape) -> list[tuple[np.ndarray, np.ndarray]]:
    """One voxel box per occupied brick (z-major order), cropped to the grid ``shape``."""
    kz, ky, kx = np.nonzero(occ)
    shape = np.asarray(shape)
    out = []
    for c in np.stack([kx, ky, kz], axis=1):
        out.append((c * brick, np.minimum((c + 1) * brick, shape)))
    return out


def merge_boxes(occ: np.ndarray, brick: int, shape) -> list[tuple[np.ndarray, np.ndarray]]:
    """Voxel boxes covering exactly the occupied bricks, greedily merged (see the module docs)."""
    free = occ.copy()
    nz, ny, nx = occ.shape
    shape = np.asarray(shape)
    out = []
    for z, y, x in zip(*np.nonzero(occ)):
        if not free[z, y, x]:
            continue
        x1 = x + 1
        while x1 < nx and free[z, y, x1]:
            x1 += 1
        y1 = y + 1
        while y1 < ny and free[z, y1, x:x1].all():
            y1 += 1
        z1 = z + 1
        while z1 < nz and free[z1, y:y1, x:x1].all():
            z1 += 1
        free[z:z1, y:y1, x:x1] = False
        lo = np.array([x, y, z]) * brick
        hi = np.minimum(np.array([x1, y1, z1]) * brick, shape)
        out.append((lo, hi))
    return out


def gather(grid: SparseGrid, field: str, lo, hi, *, apron: int = 1, fill=None) -> np.ndarray:
    """Voxels [lo - apron, hi + apron) of ``field`` (as :meth:`SparseGrid.pool` reads it) as a
    dense (Z, Y, X[, C]) array; a compact grid decodes only these voxels.

    Indices outside the grid clamp to its edge; voxels of empty blocks hold ``fill`` (default 0;
    a (C,) vector for multi-channel fields).
    """
    shape = np.asarray(grid.shape)
    b = grid.block_size
    idx = [np.clip(np.arange(int(lo[a]) - apron, int(hi[a]) + apron), 0, shape[a] - 1) for a in range(3)]
    ix, iy, iz = idx
    blk = grid.page_table[(iz // b)[:, None, None], (iy // b)[None, :, None], (ix // b)[None, None, :]]
    ok = blk >= 0
    oz, oy, ox = np.broadcast_arrays((iz % b)[:, None, None], (iy % b)[None, :, None], (ix % b)[None, None, :])
    vals = grid.voxels(field, blk[ok], (oz[ok] * b + oy[ok]) * b + ox[ok])
    out = np.zeros(blk.shape + vals.shape[1:], dtype=vals.dtype)
    if fill is not None:
        out[...] = np.asarray(fill, dtype=vals.dtype)
    out[ok] = vals
    return out
