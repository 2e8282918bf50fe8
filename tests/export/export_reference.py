"""Test oracle: the export writers as they were before they were vectorized (commit a910f78).

Straightforward per-voxel and per-brick numpy, whole files built as byte strings (the
quantizers and the brick merge were not changed and are not repeated here). The tests
compare the vectorized, streaming, threaded writers of :mod:`clvox.export` against these bytes:
for the same grid and the same boxes every file must be identical. Not used by clvox itself.
"""
from __future__ import annotations

import struct

import numpy as np

from clvox.export.vol import quantize_directions, quantize_unit  # unchanged by the vectorization
from clvox.types.grid import moments_matrix, principal_direction

VOL_HEADER = struct.Struct("<3sBiiiii6f")
CLVC_HEADER = struct.Struct("<4sIiiiii3dd")
DICT_HEAD = struct.Struct("<6f3i")


def occupied_bricks(grid, brick, field="density"):
    shape = np.asarray(grid.shape)
    nb = -(-shape // brick)
    occ = np.zeros(tuple(nb[::-1]), dtype=bool)
    pool = grid.fields[field]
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


def gather(grid, field, lo, hi, apron=1, fill=None):
    pool = grid.fields[field]
    shape = np.asarray(grid.shape)
    b = grid.block_size
    idx = [np.clip(np.arange(int(lo[a]) - apron, int(hi[a]) + apron), 0, shape[a] - 1) for a in range(3)]
    ix, iy, iz = idx
    blk = grid.page_table[(iz // b)[:, None, None], (iy // b)[None, :, None], (ix // b)[None, None, :]]
    out = np.zeros(blk.shape + pool.shape[4:], dtype=pool.dtype)
    if fill is not None:
        out[...] = np.asarray(fill, dtype=pool.dtype)
    ok = blk >= 0
    oz, oy, ox = np.broadcast_arrays((iz % b)[:, None, None], (iy % b)[None, :, None], (ix % b)[None, None, :])
    out[ok] = pool[blk[ok], oz[ok], oy[ok], ox[ok]]
    return out


def _box3(a):
    for axis in range(3):
        pad = [(0, 0)] * a.ndim
        pad[axis] = (1, 1)
        p = np.pad(a, pad)
        n = a.shape[axis]

        def cut(start):
            return tuple(slice(start, start + n) if ax == axis else slice(None) for ax in range(a.ndim))

        a = p[cut(0)] + p[cut(1)] + p[cut(2)]
    return a


def fill_empty(values, occupied):
    w = occupied.astype(np.float32)
    num = _box3(values * w[..., None])
    den = _box3(w)[..., None]
    fill = np.where(den > 0, num / np.maximum(den, 1.0), 0.0)
    return np.where(occupied[..., None], values, fill).astype(np.float32)


def normalized_sggx(moments, hit, sigma):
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


def box_volumes(grid, lo, hi, apron, sggx_sigma):
    out = {"density": gather(grid, "density", lo, hi, apron=apron).astype(np.float32)}
    if "albedo" in grid.fields:
        dens = gather(grid, "density", lo, hi, apron=apron + 1)
        alb = gather(grid, "albedo", lo, hi, apron=apron + 1).astype(np.float32)
        out["albedo"] = fill_empty(alb, dens > 0)[1:-1, 1:-1, 1:-1]
    if "moments" in grid.fields:
        m = gather(grid, "moments", lo, hi, apron=apron)
        hit = gather(grid, "hits", lo, hi, apron=apron) > 0 if "hits" in grid.fields else np.any(m != 0, axis=-1)
        out["sggx"] = normalized_sggx(m, hit, sggx_sigma)
    return out


def vol_bytes(data, bbox, encoding=1):
    data = np.asarray(data)
    if data.ndim == 3:
        data = data[..., None]
    nz, ny, nx, c = data.shape
    if encoding == 1:
        payload, channels = np.ascontiguousarray(data, dtype="<f4"), c
    elif encoding == 3:
        payload, channels = np.ascontiguousarray(data, dtype=np.uint8), c
    else:
        payload, channels = np.ascontiguousarray(data, dtype=np.uint8), 3
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in bbox)
    return VOL_HEADER.pack(b"VOL", 3, encoding, nx, ny, nz, channels, *lo, *hi) + payload.tobytes()


def mitsuba3_volumes(grid, boxes, apron, sggx_sigma=0.5):
    """{``volumes/bNNNNN.FIELD.vol``: bytes} of the boxes [(lo, hi), ...] (voxel ranges)."""
    h = grid.voxel_size
    files = {}
    for n, (lo, hi) in enumerate(boxes):
        vlo = grid.spec.lo + (np.asarray(lo) - apron) * h
        vhi = grid.spec.lo + (np.asarray(hi) + apron) * h
        for name, data in box_volumes(grid, lo, hi, apron, sggx_sigma).items():
            files[f"volumes/b{n:05d}.{name}.vol"] = vol_bytes(data, (vlo, vhi))
    return files


def compact_bytes(grid):
    pool_d = grid.fields["density"]
    n, b = grid.n_blocks, grid.block_size
    rec = np.zeros((n, b, b, b, 3), np.uint8)
    rec[..., 0] = quantize_unit(pool_d)
    if "moments" in grid.fields:
        m = grid.fields["moments"]
        hit = grid.fields["hits"] > 0 if "hits" in grid.fields else np.any(m != 0, axis=-1)
        w = principal_direction(m) * hit[..., None]
        rec[..., 1:] = quantize_directions(w)
    s = grid.spec
    head = CLVC_HEADER.pack(b"CLVC", 1, *s.shape, b, n, *s.origin, s.voxel_size)
    return head + grid.page_table.astype("<i4").tobytes() + rec.tobytes()


def mitsuba06_files(grid, b):
    """{relative path: bytes} of the Mitsuba 0.6 blocks and dictionaries (scene.xml excluded)."""
    h = grid.voxel_size
    shape = np.asarray(grid.shape)
    occ = occupied_bricks(grid, b)
    nb = np.asarray(occ.shape[::-1])
    fields = ["density"] + (["albedo"] if "albedo" in grid.fields else []) + (
        ["orientation"] if "moments" in grid.fields else [])
    files = {}
    cells = np.stack(np.nonzero(occ)[::-1], axis=1)
    for c in cells:
        lo, hi = c * b, np.minimum((c + 1) * b, shape)
        dens2 = gather(grid, "density", lo, hi, apron=2)
        occupied = dens2 > 0
        data = {"density": quantize_unit(dens2[1:-1, 1:-1, 1:-1])}
        if "albedo" in fields:
            alb = fill_empty(gather(grid, "albedo", lo, hi, apron=2).astype(np.float32), occupied)
            data["albedo"] = quantize_unit(alb[1:-1, 1:-1, 1:-1])
        if "orientation" in fields:
            m = gather(grid, "moments", lo, hi, apron=2).astype(np.float32)
            filled = fill_empty(m, occupied)
            data["orientation"] = quantize_directions(principal_direction(filled[1:-1, 1:-1, 1:-1]))
        bbox = (grid.spec.lo + (lo - 0.5) * h, grid.spec.lo + (hi + 0.5) * h)
        for name, arr in data.items():
            rel = f"blocks/{name}_{c[0]:03d}_{c[1]:03d}_{c[2]:03d}.vol"
            files[rel] = vol_bytes(arr, bbox, 4 if name == "orientation" else 3)
    box = np.concatenate([grid.spec.lo, grid.spec.lo + nb * b * h])
    blob = DICT_HEAD.pack(*box, *nb) + cells.astype("<i4").tobytes()
    for name in fields:
        files[f"{name}.hgrid"] = blob
    return files
