"""The paper's compact offline format (section 5.2): 1 byte of density and 2 bytes of orientation per voxel.

One little-endian file, ``.clvc`` (``docs/formats.md`` has the table):

    offset  bytes  content
    0       4      magic ``b"CLVC"``
    4       4      uint32 format version (1)
    8       12     int32 nx, ny, nz: grid voxels along x, y, z
    20      4      int32 B: block size (voxels a side)
    24      4      int32 n_blocks
    28      24     float64 origin x, y, z (world units): the grid's min corner
    52      8      float64 voxel size (world units)
    60      4*P    int32 page table, P = cz*cy*cx cells in C order of (cz, cy, cx): -1 or a block index
    60+4P   3*B^3 per block, blocks in index order; voxels in C order of (z, y, x); per voxel
                   3 uint8: density d (value d / 255), theta, phi (Mitsuba 0.6's quantized
                   directions, see :mod:`clvox.export.vol`)

The orientation is the principal direction of the voxel's fiber moments, stored with z >= 0
(fibers are lines); voxels without fiber hits store theta = phi = 0. Albedo is not part of the
format (the paper's files carried none). :func:`read_compact` gives back a :class:`SparseGrid`
with ``density``, ``moments`` (w w^T of the decoded direction) and ``hits`` (1 where density > 0).
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types.grid import GridSpec, SparseGrid, principal_direction
from .stream import TASK_VOXELS, naming, open_for_writing, run_tasks, write_at
from .vol import dequantize_directions, quantize_directions, quantize_unit, read_header

MAGIC = b"CLVC"
VERSION = 1
HEADER = struct.Struct("<4sIiiiii3dd")


def write_compact(grid: SparseGrid, path: str | os.PathLike, *, threads: int = 1) -> int:
    """Write ``grid`` as a ``.clvc`` file (needs ``density``; ``moments`` for orientations); returns its size in bytes.

    Streamed: the header and page table, then the blocks in chunks of about
    ``TASK_VOXELS`` voxels, computed and written by ``threads`` threads."""
    n, b = grid.n_blocks, grid.block_size
    s = grid.spec
    head = HEADER.pack(MAGIC, VERSION, *s.shape, b, n, *s.origin, s.voxel_size)
    table = grid.page_table.astype("<i4")
    records = HEADER.size + table.nbytes
    per = max(1, TASK_VOXELS // b ** 3)
    fd = open_for_writing(path)
    try:
        with naming(path):
            write_at(fd, 0, head)
            write_at(fd, HEADER.size, table)

            def chunk(k0: int) -> None:
                write_at(fd, records + 3 * b ** 3 * k0, block_records(grid, k0, min(n, k0 + per)))

            run_tasks(chunk, range(0, n, per), threads)
    finally:
        os.close(fd)
    return records + 3 * n * b ** 3


def block_records(grid: SparseGrid, k0: int, k1: int) -> np.ndarray:
    """(k1 - k0, B, B, B, 3) uint8 records of pool blocks [k0, k1): density, theta, phi."""
    b = grid.block_size
    rec = np.zeros((k1 - k0, b, b, b, 3), np.uint8)
    rec[..., 0] = quantize_unit(grid.fields["density"][k0:k1])
    if "moments" in grid.fields:
        m = grid.fields["moments"][k0:k1]
        hit = grid.fields["hits"][k0:k1] > 0 if "hits" in grid.fields else np.any(m != 0, axis=-1)
        rec[..., 1:] = quantize_directions(principal_direction(m) * hit[..., None])
    return rec


def read_compact(path: str | os.PathLike) -> SparseGrid:
    """Read a ``.clvc`` file back into a :class:`SparseGrid` (see the module docstring)."""
    path = Path(path)
    blob = read_header(path, HEADER, "compact grid")
    magic, version, nx, ny, nz, b, n, ox, oy, oz, h = HEADER.unpack_from(blob)
    if magic != MAGIC or version != VERSION:
        raise InputError(f"{path}: not a clvox compact grid of version {VERSION} (magic {magic!r}, version {version})")
    spec = GridSpec((ox, oy, oz), h, (nx, ny, nz), b)
    cx, cy, cz = spec.coarse_shape
    n_cells = cx * cy * cz
    expect = HEADER.size + 4 * n_cells + 3 * n * b ** 3
    if len(blob) != expect:
        raise InputError(f"{path}: {len(blob)} bytes, but the header describes {expect}")
    pt = np.frombuffer(blob, "<i4", n_cells, HEADER.size).reshape(cz, cy, cx)
    rec = np.frombuffer(blob, np.uint8, offset=HEADER.size + 4 * n_cells).reshape(n, b, b, b, 3)
    density = rec[..., 0].astype(np.float32) / 255.0
    w = dequantize_directions(rec[..., 1:])
    hit = density > 0
    m = np.stack([w[..., 0] ** 2, w[..., 1] ** 2, w[..., 2] ** 2, w[..., 0] * w[..., 1], w[..., 0] * w[..., 2],
                  w[..., 1] * w[..., 2]], axis=-1) * hit[..., None]
    return SparseGrid(spec, pt, {"density": density, "moments": m.astype(np.float32),
                                 "hits": hit.astype(np.uint32)})
