"""Which boxes of a grid go into the exported scene, and their voxels with a ghost apron.

Voxel boxes are half-open index ranges ``lo <= (i, j, k) < hi`` (arrays (3,) in x, y, z order)
of the grid of :mod:`clvox.types.grid`.

Bricks. The grid's box is cut into cubic bricks of ``b`` voxels a side (any size, independent
of the grid's block size). A brick is *occupied* when the trilinearly interpolated density is
non-zero anywhere inside it, i.e. when any voxel with non-zero density lies in the brick or one
voxel outside it: so the bricks cover every point where the single dense volume has density.
Precisely, a voxel v with non-zero density marks the bricks holding the 8 voxels v + (+-1, +-1,
+-1), clamped to the grid's bricks. :func:`occupied_bricks` computes this for all pool blocks at
once, separably along x, y and z (a 0/1 matrix per axis, products of the block masks).

Merging. :func:`merge_boxes` covers the occupied bricks exactly by fewer, larger boxes (greedy
3-D run merging along x, then y, then z): no empty brick is added. :func:`split_boxes` is the
default layout's rule for the media: it also takes empty bricks into a box where one box costs
less than several (docs/formats.md, "Media"): a k-d split of the occupied bricks' bounding box,
best split first, with the cost of a box = its voxels (apron included) + ``medium_voxels`` per
medium. :func:`cubes_in` gives the exact merged cover of the occupied bricks inside one such
box: the cubes that medium fills (shapes cost Mitsuba little; media cost compile time).

Apron. :func:`pool_index` and :func:`take` gather the voxels of boxes grown by ``apron`` voxels
on every side -- any number of boxes of one size with one fancy index into the pool; outside the
grid they repeat the edge voxel, as Mitsuba's ``clamp`` wrap mode does for the dense volume, so
trilinear lookups inside any box equal those of the dense volume.
"""
from __future__ import annotations

import heapq

import numpy as np

from ..types.grid import SparseGrid

OCCUPANCY_BATCH_VOXELS = 1 << 24


def voxel_mask(pool: np.ndarray) -> np.ndarray:
    """(n, B, B, B) bool: where a pool field is non-zero (any channel)."""
    return pool != 0 if pool.ndim == 4 else np.any(pool != 0, axis=-1)


def occupied_bricks(grid: SparseGrid, brick: int, field: str = "density") -> np.ndarray:
    """Boolean (nbz, nby, nbx) array of bricks of ``brick`` voxels a side that hold interpolated density."""
    shape = np.asarray(grid.shape)
    nb = -(-shape // brick)
    occ = np.zeros(tuple(nb[::-1]), dtype=bool)
    b = grid.block_size
    coords = grid.block_coords()
    if not len(coords):
        return occ
    base = coords * b
    # blocks with the same offset to the brick grid and the same length inside the grid share
    # the per-axis matrices: key (residue x, length x, residue y, ...)
    keys = np.concatenate([base % brick, np.minimum(b, shape - base)], axis=1)
    uniq, group = np.unique(keys, axis=0, return_inverse=True)
    pool = grid.fields[field]
    per_batch = max(1, OCCUPANCY_BATCH_VOXELS // b ** 3)
    for g, key in enumerate(uniq):
        mats = [_brick_matrix(int(key[a]), int(key[3 + a]), b, brick) for a in range(3)]
        first = (base - 1) // brick  # the window's first brick per block, along x, y, z
        members = np.flatnonzero(group.reshape(-1) == g)
        for start in range(0, len(members), per_batch):
            idx = members[start:start + per_batch]
            t = voxel_mask(pool[idx]).astype(np.float32)  # (n, z, y, x)
            t = (t @ mats[0] > 0).astype(np.float32)  # (n, z, y, wx)
            t = (t.swapaxes(2, 3) @ mats[1] > 0).astype(np.float32)  # (n, z, wx, wy)
            t = t.transpose(0, 2, 3, 1) @ mats[2] > 0  # (n, wx, wy, wz)
            j, wx, wy, wz = np.nonzero(t)
            c = first[idx[j]] + np.stack([wx, wy, wz], axis=1)
            c = np.clip(c, 0, nb - 1)
            occ[c[:, 2], c[:, 1], c[:, 0]] = True
    return occ


def _brick_matrix(residue: int, length: int, b: int, brick: int) -> np.ndarray:
    """(b, W) 0/1 float32: voxel l of a block (offset ``residue`` into its brick) marks the bricks
    of l - 1 and l + 1, counted from the brick of the block's voxel -1; rows l >= ``length``
    (outside the grid) mark nothing."""
    first = (residue - 1) // brick
    width = (residue + b) // brick - first + 1
    m = np.zeros((b, width), np.float32)
    rows = np.arange(length)
    for d in (-1, 1):
        m[rows, (residue + rows + d) // brick - first] = 1.0
    return m


def brick_boxes(occ: np.ndarray, brick: int, shape) -> list[tuple[np.ndarray, np.ndarray]]:
    """One voxel box per occupied brick (z-major order), cropped to the grid ``shape``."""
    c = np.stack(np.nonzero(occ)[::-1], axis=1)
    lo = c * brick
    hi = np.minimum((c + 1) * brick, np.asarray(shape))
    return list(zip(lo, hi))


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


def split_boxes(occ: np.ndarray, brick: int, shape, *, medium_voxels: float, max_media: int,
                apron: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Disjoint voxel boxes covering every occupied brick, chosen by cost (see the module docs).

    Starting from the bounding box of the occupied bricks, the box whose best split saves the
    most is split, each half shrunk to the bounding box of its occupied bricks, while a split
    saves cost and there are fewer than ``max_media`` boxes. Cost of a box: its voxels grown by
    ``apron`` on every side, plus ``medium_voxels``. Boxes are returned in z-major order of
    their low corners.
    """
    shape = np.asarray(shape)
    counter = 0
    heap: list = []

    def push(cells: np.ndarray) -> None:
        nonlocal counter
        lo, hi = cells.min(axis=0), cells.max(axis=0) + 1
        gain, axis, at = _best_split(cells, lo, hi, brick, shape, medium_voxels, apron)
        heapq.heappush(heap, (-gain, counter, cells, lo, hi, axis, at))
        counter += 1

    cells = np.stack(np.nonzero(occ)[::-1], axis=1)  # (x, y, z) brick coordinates
    if not len(cells):
        return []
    push(cells)
    done = []
    while heap:
        neg_gain, _, cells, lo, hi, axis, at = heapq.heappop(heap)
        if neg_gain >= 0 or len(heap) + len(done) + 2 > max_media:
            done.append((lo, hi))
            continue
        left = cells[:, axis] < at
        push(cells[left])
        push(cells[~left])
    boxes = [(lo * brick, np.minimum(hi * brick, shape)) for lo, hi in done]
    return sorted(boxes, key=lambda box: (box[0][2], box[0][1], box[0][0]))


def cubes_in(occ: np.ndarray, brick: int, shape, lo, hi) -> list[tuple[np.ndarray, np.ndarray]]:
    """The occupied bricks inside the voxel box [lo, hi) (whole bricks), merged exactly into
    boxes (:func:`merge_boxes`): the cubes of one medium."""
    c0, c1 = np.asarray(lo) // brick, -(-np.asarray(hi) // brick)
    sub = np.zeros_like(occ)
    sub[c0[2]:c1[2], c0[1]:c1[1], c0[0]:c1[0]] = occ[c0[2]:c1[2], c0[1]:c1[1], c0[0]:c1[0]]
    return merge_boxes(sub, brick, shape)


def _box_cost(lo_v: np.ndarray, hi_v: np.ndarray, medium_voxels: float, apron: int) -> np.ndarray:
    return np.prod(hi_v - lo_v + 2 * apron, axis=-1).astype(np.float64) + medium_voxels


def _best_split(cells, lo, hi, brick, shape, medium_voxels, apron):
    """(gain, axis, brick plane) of the cheapest split of ``cells`` (a box's occupied bricks) into
    two shrunken boxes; gain <= 0 where no split pays."""
    whole = _box_cost(lo * brick, np.minimum(hi * brick, shape), medium_voxels, apron)
    best = (0.0, 0, 0)
    for axis in range(3):
        planes = np.arange(lo[axis] + 1, hi[axis])
        if not len(planes):
            continue
        order = np.argsort(cells[:, axis], kind="stable")
        c = cells[order]
        key = c[:, axis]
        # bounding boxes of the cells below each plane (prefix) and from it on (suffix)
        cut = np.searchsorted(key, planes)
        ok = (cut > 0) & (cut < len(c))
        if not ok.any():
            continue
        planes, cut = planes[ok], cut[ok]
        pre_lo, pre_hi = np.minimum.accumulate(c, axis=0), np.maximum.accumulate(c, axis=0)
        suf_lo = np.minimum.accumulate(c[::-1], axis=0)[::-1]
        suf_hi = np.maximum.accumulate(c[::-1], axis=0)[::-1]
        cost = (_box_cost(pre_lo[cut - 1] * brick, np.minimum((pre_hi[cut - 1] + 1) * brick, shape), medium_voxels, apron)
                + _box_cost(suf_lo[cut] * brick, np.minimum((suf_hi[cut] + 1) * brick, shape), medium_voxels, apron))
        k = int(np.argmin(cost))
        gain = float(whole - cost[k])
        if gain > best[0]:
            best = (gain, axis, int(planes[k]))
    return best


def pool_index(grid: SparseGrid, lo, size, *, apron: int = 0) -> np.ndarray:
    """Pool positions of the voxels [lo - apron, lo + size + apron) of each box ``lo`` (n, 3) of one
    ``size`` (3,) (x, y, z voxels): an (n, Z, Y, X) int64 array of flat voxel indices into the
    pool's (n_blocks * B^3) voxels, negative in empty blocks. Indices outside the grid clamp to
    its edge, as Mitsuba's ``clamp`` wrap mode does."""
    b = grid.block_size
    lo = np.asarray(lo, np.int64).reshape(-1, 3)
    size = np.asarray(size, np.int64).reshape(3)
    out = np.empty((len(lo), size[2] + 2 * apron, size[1] + 2 * apron, size[0] + 2 * apron), np.int64)
    for k, corner in enumerate(lo):
        ix, iy, iz = (np.clip(corner[a] + np.arange(-apron, size[a] + apron), 0, grid.shape[a] - 1) for a in range(3))
        blk = grid.page_table.take(iz // b, axis=0).take(iy // b, axis=1).take(ix // b, axis=2)
        flat = out[k]
        np.multiply(blk, b ** 3, out=flat)
        flat += ((iz % b) * (b * b))[:, None, None]
        flat += ((iy % b) * b)[None, :, None]
        flat += (ix % b)[None, None, :]
    return out


def take(grid: SparseGrid, field: str, index: np.ndarray, fill=None) -> np.ndarray:
    """Values of a stored ``field`` at pool positions ``index`` (from :func:`pool_index`), shape
    index.shape + (C,) for multi-channel fields; ``fill`` (default 0) where the index is negative."""
    pool = grid.fields[field]
    tail = pool.shape[4:]
    if not len(pool):
        out = np.zeros(index.shape + tail, pool.dtype)
    else:
        # one item of (C * itemsize) bytes per voxel: a single copy loop, no per-channel indexing
        c = int(np.prod(tail, dtype=np.int64))
        items = np.ascontiguousarray(pool).reshape(-1, c).view(np.dtype((np.void, c * pool.itemsize))).reshape(-1)
        out = np.take(items, index, mode="clip").view(pool.dtype).reshape(index.shape + tail)
    empty = index < 0
    if empty.any():
        out[empty] = 0 if fill is None else np.asarray(fill, dtype=pool.dtype)
    return out
