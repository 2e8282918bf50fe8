"""The page-table sparse grid (paper section 3.4): a coarse table of block indices over fine blocks.

Frame and indexing. A grid covers the axis-aligned box from ``origin`` (world units) with
``shape = (nx, ny, nz)`` voxels of edge ``voxel_size``; voxel (i, j, k) has its centre at
``origin + (i + 1/2, j + 1/2, k + 1/2) * voxel_size``. Voxels are grouped into cubic blocks of
``block_size`` (B, a power of two) voxels a side; the coarse grid has
``coarse_shape = (cx, cy, cz) = ceil(shape / B)`` cells. The page table is an int32 array of
shape (cz, cy, cx): -1 where the block is empty, else the block's index b into the pool. Voxel
(i, j, k) lives in block ``page_table[k // B, j // B, i // B]`` at in-block offset
(k % B, j % B, i % B). Pool fields are arrays of shape (n_blocks, B, B, B[, C]) indexed
[b, k, j, i, c]: z-major, the layout of Mitsuba's volume files. A dense grid is the case of a
single block covering the box.

Fields the voxelizer writes:
  ``density`` float32, fiber density in [0, 1];
  ``albedo``  float32 x 3, mean albedo of the fragments that hit the voxel;
  ``moments`` float32 x 6, the mean second moment M = mean(w w^T) of the unit fiber directions w
              (Mxx, Myy, Mzz, Mxy, Mxz, Myz), sign-free because fibers are lines;
  ``hits``    uint32, number of fragments composed into the voxel.
Derived: ``orientation`` (principal eigenvector of M) and ``sggx``
(S = (I - M) + sigma^2 M, the SGGX matrix of a fiber distribution; S = I where empty).

Encodings (:mod:`clvox.types.encoding`). A grid stores its fields either as the float32 pools
above (``encoding="float32"``, lossless) or ``"compact"``: a bit mask of the voxels a fragment hit
and, for those alone, 10 bytes of codes (density 16 bits, albedo 8 bits a channel, the principal
fiber direction in 32 bits and its spread in 8; no hit counts), from which :meth:`SparseGrid.pool`
and the other readers decode float32 values. :func:`clvox.voxelize` returns compact grids whose
arrays stay on the OpenCL device until first read (:meth:`SparseGrid.to_host`).

Parts. A grid voxelized in chunks (:func:`clvox.voxelize_chunks`) comes as parts: grids of
block-aligned sub-boxes, each with its block offset ``lo`` (bx, by, bz) in the whole grid.
:meth:`SparseGrid.from_parts` joins them; :mod:`clvox.types.parts` streams them into a directory
and reads it back. Archives of float32 grids are format 1 (``save(compact=True)``: per block, a bit mask of
the voxels where any field is non-zero and only those voxels' values: lossless, and mostly-empty
blocks cost little on disk); compact grids are format 2, their stored arrays.
"""
from __future__ import annotations

import os
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from . import encoding as enc
from ..checks import one_of, positive, positive_int, vector
from ..errors import InputError
from ..files import atomic_path
from .encoding import ENCODINGS
from .pool import compaction_order, copy_blocks, pack_nonzero, unpack_nonzero, zeros_like_pool
from .stats import VoxelizeStats

FIELD_CHANNELS = {"density": 1, "albedo": 3, "moments": 6, "hits": 1}
FIELD_DTYPES = {"density": np.float32, "albedo": np.float32, "moments": np.float32, "hits": np.uint32}
SGGX_ORDER = ("xx", "yy", "zz", "xy", "xz", "yz")
FORMAT_VERSION = 1  # archives of float32 grids (and parts manifests)
STORED_VERSION = 2  # archives of compact grids
__all__ = ["GridSpec", "SparseGrid", "compaction_order", "copy_blocks", "join_parts", "moments_matrix",
           "place_blocks", "principal_direction", "sggx_from_moments"]


@dataclass(frozen=True)
class GridSpec:
    """The geometry of a grid: ``origin`` (3,) world units, ``voxel_size``, ``shape`` (nx, ny, nz),
    ``block_size`` B (a power of two)."""

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]
    block_size: int = 32

    def __post_init__(self) -> None:
        origin = vector("origin", self.origin, unit="world units", where="grid")
        try:
            shape = tuple(positive_int("shape", v, unit="voxels", where="grid") for v in self.shape)
        except TypeError:
            shape = ()
        if len(shape) != 3:
            raise InputError(f"grid: shape must be three positive integers (voxels), got {self.shape!r}")
        h = positive("voxel_size", self.voxel_size, unit="world units")
        b = positive_int("block_size", self.block_size, unit="voxels")
        if b & (b - 1):
            raise InputError(f"block_size must be a power of two, got {self.block_size!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel_size", h)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "block_size", b)

    @classmethod
    def from_bounds(cls, lo, hi, voxel_size: float, block_size: int = 32, pad_voxels: int = 1) -> "GridSpec":
        """The grid of ``voxel_size`` covering the box [lo, hi] plus ``pad_voxels`` on every side.

        The origin snaps down to a multiple of ``voxel_size``, so grids of the same voxel size
        built from different bounds share voxel boundaries.
        """
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        h = positive("voxel_size", voxel_size, unit="world units")
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) \
                or np.any(hi < lo):
            raise InputError(f"bounds must be finite (lo, hi) 3-vectors with lo <= hi, got {lo}, {hi}")
        origin = (np.floor(lo / h) - pad_voxels) * h
        shape = np.maximum(1, np.ceil((hi - origin) / h).astype(np.int64) + pad_voxels)
        return cls(tuple(origin), h, tuple(int(s) for s in shape), block_size)

    @property
    def coarse_shape(self) -> tuple[int, int, int]:
        """(cx, cy, cz): blocks along each axis."""
        b = self.block_size
        return tuple(-(-s // b) for s in self.shape)

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.origin)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.origin) + np.asarray(self.shape) * self.voxel_size

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def voxel_of(self, points) -> np.ndarray:
        """Integer voxel indices (..., 3) of world points (not clipped to the grid)."""
        p = (np.asarray(points, dtype=np.float64) - self.lo) / self.voxel_size
        return np.floor(p).astype(np.int64)

    def voxel_centers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y, z of voxel centres along each axis."""
        h = self.voxel_size
        return tuple(self.origin[a] + (np.arange(self.shape[a]) + 0.5) * h for a in range(3))


class SparseGrid:
    """A page-table sparse grid of voxel fields (see the module docstring for the layout).

    ``page_table`` int32 (cz, cy, cx); ``encoding`` ``"float32"`` or ``"compact"``
    (:mod:`clvox.types.encoding`). ``SparseGrid(spec, page_table, fields)`` takes float32 pools
    of shape (n_blocks, B, B, B[, C]) and stores them as they are, or with ``encoding="compact"``
    encoded; :meth:`from_stored` takes the stored arrays themselves (on a device too).

    Reading fields: :meth:`pool` (blocks of a field, decoded), :meth:`voxels` (single voxels),
    :meth:`dense`, :meth:`sample`; ``fields`` maps each field to its whole pool (a compact grid
    decodes it on first access and keeps it: 40 bytes a pool voxel for density, albedo and
    moments, so prefer the methods).
    """

    def __init__(self, spec: GridSpec, page_table: np.ndarray, fields: dict[str, np.ndarray] | None = None,
                 meta: dict | None = None, *, encoding: str = "float32") -> None:
        self._set_table(spec, page_table)
        b, n = spec.block_size, self.n_blocks
        pools: dict[str, np.ndarray] = {}
        for name, arr in (fields or {}).items():
            arr = np.asarray(arr)
            if arr.shape[:4] != (n, b, b, b):
                raise InputError(f"field {name!r} must have shape (n_blocks, B, B, B[, C]) = "
                                 f"{(n, b, b, b)}+..., got {arr.shape}")
            pools[name] = arr
        one_of("encoding", encoding, ENCODINGS)
        self._set_stored(encoding, pools if encoding == "float32" else enc.encode_pools(pools, b), meta)

    @classmethod
    def from_stored(cls, spec: GridSpec, page_table: np.ndarray, encoding: str, arrays: dict,
                    meta: dict | None = None) -> "SparseGrid":
        """A grid from its stored arrays (:mod:`clvox.types.encoding`: the float32 pools, or the
        compact mask and codes). An array may be a device array (anything with ``get()``,
        ``shape`` and ``nbytes``, as the OpenCL build passes): it is copied to the host on the
        first access to the grid's values (or by :meth:`to_host`)."""
        one_of("encoding", encoding, ENCODINGS)
        grid = cls.__new__(cls)
        grid._set_table(spec, page_table)
        if encoding == "float32":
            return cls(spec, grid.page_table, {k: _host(v) for k, v in arrays.items()}, meta)
        b, n = spec.block_size, grid.n_blocks
        mask = arrays.get("voxel_mask")
        if mask is None or tuple(mask.shape) != (n, enc.mask_bytes(b)):
            raise InputError(f"a compact grid needs voxel_mask of shape {(n, enc.mask_bytes(b))}, got "
                             f"{None if mask is None else tuple(mask.shape)}")
        counts = {tuple(a.shape)[0] for k, a in arrays.items() if k != "voxel_mask"}
        for name, a in arrays.items():
            want = enc.COMPACT_DTYPES.get(name, (None, None))
            if name != "voxel_mask" and (np.dtype(a.dtype) != want[0] or tuple(a.shape)[1:] != want[1]):
                raise InputError(f"compact field {name!r} is {np.dtype(a.dtype).name} of shape {tuple(a.shape)}; "
                                 f"compact fields are {enc.compact_layout()}")
        if len(counts) > 1:
            raise InputError(f"compact fields hold different numbers of voxels: {sorted(counts)}")
        if isinstance(mask, np.ndarray) and counts and counts != {int(np.bitwise_count(mask).sum())}:
            raise InputError(f"compact fields hold {counts.pop()} voxels, the voxel mask "
                             f"{int(np.bitwise_count(mask).sum())}")
        grid._set_stored(encoding, dict(arrays), meta)
        return grid

    def _set_table(self, spec: GridSpec, page_table) -> None:
        self.spec = spec
        pt = np.ascontiguousarray(page_table, dtype=np.int32)
        cx, cy, cz = spec.coarse_shape
        if pt.shape != (cz, cy, cx):
            raise InputError(f"page_table must have shape (cz, cy, cx) = {(cz, cy, cx)}, got {pt.shape}")
        used = np.sort(pt[pt >= 0])
        if np.any(pt < -1) or not np.array_equal(used, np.arange(len(used))):
            raise InputError("page_table must hold -1 or each block index 0..n_blocks-1 exactly once")
        self.page_table = pt

    def _set_stored(self, encoding: str, stored: dict, meta) -> None:
        self.encoding = encoding
        self._stored = stored
        self._decoded: dict[str, np.ndarray] = {}
        self._starts = self._prefix = None  # compact: where each block's and mask byte's voxels start
        self.meta = meta if isinstance(meta, VoxelizeStats) else dict(meta or {})

    # -- storage ------------------------------------------------------------------------------
    @property
    def on_device(self) -> bool:
        """Whether some stored array is still only on a device."""
        return any(not isinstance(a, np.ndarray) for a in self._stored.values())

    def to_host(self) -> "SparseGrid":
        """Copy the stored arrays held on a device to the host (and let the device copies go);
        the seconds it took are the ``download`` stage of ``meta``."""
        if self.on_device:
            t0 = time.perf_counter()
            self._stored = {k: _host(v) for k, v in self._stored.items()}
            seconds = time.perf_counter() - t0
            if isinstance(self.meta, VoxelizeStats):
                self.meta.times["download"] = self.meta.times.get("download", 0.0) + seconds
            else:
                self.meta["time_download"] = self.meta.get("time_download", 0.0) + seconds
        return self

    @property
    def stored(self) -> dict[str, np.ndarray]:
        """The stored arrays on the host: the float32 pools, or the compact mask and codes."""
        return self.to_host()._stored

    @property
    def field_names(self) -> tuple[str, ...]:
        """The fields :meth:`pool` and :meth:`dense` read (density, albedo, moments, hits: those present)."""
        if self.encoding == "float32":
            return tuple(self._stored)
        return enc.logical_fields(self._stored)

    @property
    def fields(self) -> Mapping[str, np.ndarray]:
        """Each field's whole pool (n_blocks, B, B, B[, C]); see the class docstring."""
        return self.stored if self.encoding == "float32" else _Decoded(self)

    def pool(self, field: str, blocks=None) -> np.ndarray:
        """``field``'s values in the blocks ``blocks`` (pool indices, default all) as an array
        (k, B, B, B[, C]): float32 (hits uint32), 0 in voxels no fragment hit. Besides the
        stored fields: ``"occupied"`` (bool, the voxels a fragment hit; in a float32 grid
        without hits, where some field is non-zero) and ``"orientation"`` (unit principal fiber
        direction, 0 where unoccupied)."""
        b = self.block_size
        idx = np.arange(self.n_blocks) if blocks is None else np.asarray(blocks, np.int64).reshape(-1)
        shape = (len(idx), b, b, b)
        if self.encoding == "float32":
            return self._float32_values(field, lambda a: a if blocks is None else a[idx], shape)
        self._check_field(field)
        if blocks is None and field in self._decoded:
            return self._decoded[field]
        codes = self.stored
        occ = enc.mask_bools(codes["voxel_mask"][idx], b)
        if field == "occupied":
            return occ.reshape(shape)
        seg = enc.segment_index(self._block_starts(), idx)
        vals = enc.decode_values({k: codes[k][seg] for k in enc.CODES_OF[field]}, field)
        out = np.zeros(occ.shape + vals.shape[1:], np.float32)
        out[occ] = vals
        return out.reshape(shape + vals.shape[1:])

    def voxels(self, field: str, blocks, offsets) -> np.ndarray:
        """``field`` (as :meth:`pool` reads it) at single voxels: pool block ``blocks[p]``, in-block
        offset ``offsets[p]`` = (k * B + j) * B + i; (P[, C]). A compact grid decodes only these."""
        blocks = np.asarray(blocks, np.int64).reshape(-1)
        offsets = np.asarray(offsets, np.int64).reshape(-1)
        if self.encoding == "float32":
            b3 = self.block_size**3
            return self._float32_values(field, lambda a: a.reshape((len(a), b3) + a.shape[4:])[blocks, offsets],
                                        blocks.shape)
        self._check_field(field)
        mask = self.stored["voxel_mask"]
        at = blocks * mask.shape[1] + (offsets >> 3)
        byte = mask.reshape(-1)[at] if len(at) else np.zeros(0, np.uint8)
        bit = (offsets & 7).astype(np.uint8)
        occ = ((byte >> bit) & 1).astype(bool)
        if field == "occupied":
            return occ
        if self._prefix is None:
            counts = np.bitwise_count(mask.reshape(-1)).astype(np.int64)
            self._prefix = np.cumsum(counts) - counts
        rank = self._prefix[at] + np.bitwise_count(byte & ((np.uint8(1) << bit) - np.uint8(1)))
        vals = enc.decode_values({k: self.stored[k][rank[occ]] for k in enc.CODES_OF[field]}, field)
        out = np.zeros(blocks.shape + vals.shape[1:], np.float32)
        out[occ] = vals
        return out

    def _check_field(self, field: str) -> None:
        have = self.field_names + ("occupied",) + (("orientation",) if "moments" in self.field_names else ())
        if field not in have:
            raise KeyError(f"grid has no field {field!r}; fields: {', '.join(sorted(have))}")

    def _float32_values(self, field: str, take: Callable, shape: tuple) -> np.ndarray:
        """A float32 grid's ``field`` at the voxels ``take`` selects from each pool array."""
        self._check_field(field)
        pools = self.stored
        if field in pools:
            return take(pools[field])
        if field == "occupied":
            if "hits" in pools:
                return take(pools["hits"]) > 0
            if not pools:
                return np.zeros(shape, bool)
            return enc.occupied_of({k: take(v) for k, v in pools.items()}, len(shape))
        occ = self._float32_values("occupied", take, shape)
        return (principal_direction(take(pools["moments"])) * occ[..., None]).astype(np.float32)

    @property
    def n_occupied(self) -> int:
        """Voxels a fragment hit."""
        if self.encoding == "compact":
            values = [a for k, a in self._stored.items() if k != "voxel_mask"]
            return int(values[0].shape[0]) if values else int(self._block_starts()[-1])
        return int(np.count_nonzero(self.pool("occupied")))

    def _block_starts(self) -> np.ndarray:
        if self._starts is None:
            self._starts = enc.block_starts(self.stored["voxel_mask"])
        return self._starts

    def encode(self, encoding: str) -> "SparseGrid":
        """This grid in ``encoding`` (itself if it has it; a compact grid decoded to float32 has no hits)."""
        one_of("encoding", encoding, ENCODINGS)
        if encoding == self.encoding:
            return self
        if encoding == "compact":
            return SparseGrid(self.spec, self.page_table, self.stored, self.meta, encoding="compact")
        return SparseGrid(self.spec, self.page_table, {f: self.pool(f) for f in self.field_names}, self.meta)

    # -- geometry -----------------------------------------------------------------------------
    origin = property(lambda self: np.asarray(self.spec.origin))
    voxel_size = property(lambda self: self.spec.voxel_size)
    shape = property(lambda self: self.spec.shape)
    block_size = property(lambda self: self.spec.block_size)

    @property
    def n_blocks(self) -> int:
        return int(np.count_nonzero(self.page_table >= 0))

    @property
    def occupancy(self) -> float:
        """Fraction of coarse cells that hold a block."""
        return self.n_blocks / max(1, self.page_table.size)

    @property
    def memory_bytes(self) -> int:
        """Bytes of the page table and the stored arrays (on the host or a device)."""
        return int(self.page_table.nbytes + sum(int(a.nbytes) for a in self._stored.values()))

    def block_coords(self) -> np.ndarray:
        """(n_blocks, 3) int coarse coordinates (bx, by, bz) of each block, in pool order."""
        kz, ky, kx = np.nonzero(self.page_table >= 0)
        order = np.argsort(self.page_table[kz, ky, kx])
        return np.stack([kx[order], ky[order], kz[order]], axis=1)

    def __repr__(self) -> str:
        cx, cy, cz = self.spec.coarse_shape
        where = ", on the device" if self.on_device else ""
        return (f"SparseGrid(shape {self.shape}, voxel {self.voxel_size:g}, blocks {self.n_blocks}/{cx * cy * cz} "
                f"of {self.block_size}^3, {self.encoding} {self.memory_bytes / 2**20:.1f} MiB{where}, "
                f"fields {sorted(self.field_names)})")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dense(cls, spec: GridSpec, fields: dict[str, np.ndarray], keep=None, *,
                   encoding: str = "float32") -> "SparseGrid":
        """A sparse grid from dense arrays indexed [k, j, i(, c)] of shape (nz, ny, nx(, C)).

        Blocks are allocated where ``keep`` (default: density > 0, else any non-zero value) holds
        anywhere in the block, in coarse z-major order; stored in ``encoding``.
        """
        nx, ny, nz = spec.shape
        b = spec.block_size
        cx, cy, cz = spec.coarse_shape
        arrays = {}
        for name, a in fields.items():
            a = np.asarray(a)
            if a.shape[:3] != (nz, ny, nx):
                raise InputError(f"dense field {name!r} must have shape (nz, ny, nx) = {(nz, ny, nx)}+..., "
                                 f"got {a.shape}")
            pad = [(0, cz * b - nz), (0, cy * b - ny), (0, cx * b - nx)] + [(0, 0)] * (a.ndim - 3)
            arrays[name] = np.pad(a, pad)
        if keep is None:
            src = arrays.get("density")
            if src is None:
                src = next(iter(arrays.values()))
            keep = src != 0 if src.ndim == 3 else np.any(src != 0, axis=-1)
        else:
            keep = np.pad(np.asarray(keep, bool), [(0, cz * b - nz), (0, cy * b - ny), (0, cx * b - nx)])
        occupied = keep.reshape(cz, b, cy, b, cx, b).any(axis=(1, 3, 5))
        page_table = np.full((cz, cy, cx), -1, np.int32)
        page_table[occupied] = np.arange(int(occupied.sum()), dtype=np.int32)
        kz, ky, kx = np.nonzero(occupied)
        pool = {}
        for name, a in arrays.items():
            blocks = a.reshape((cz, b, cy, b, cx, b) + a.shape[3:])
            blocks = np.moveaxis(blocks, (0, 2, 4), (0, 1, 2))  # (cz, cy, cx, b, b, b, ...)
            pool[name] = np.ascontiguousarray(blocks[kz, ky, kx])
        return cls(spec, page_table, pool, encoding=encoding)

    @classmethod
    def from_parts(cls, spec: GridSpec, parts: Sequence[tuple[tuple[int, int, int], "SparseGrid"]],
                   meta: dict | None = None) -> "SparseGrid":
        """The grid of ``spec`` joined from parts ``(lo, part)``: ``part`` covers the coarse cells
        from block ``lo`` = (bx, by, bz) on, with ``spec``'s voxel and block size. Parts must not
        overlap and must have the same fields and encoding; the joined pool holds their blocks in
        coarse z-major order."""
        parts = list(parts)
        return join_parts(spec, parts, lambda k: parts[k][1], meta)

    # -- queries ------------------------------------------------------------------------------
    def dense(self, field: str = "density", *, sggx_sigma: float = 0.5) -> np.ndarray:
        """The field as a dense array indexed [k, j, i(, c)], shape (nz, ny, nx(, C)).

        ``field`` is one :meth:`pool` reads (a stored field, ``"occupied"``, ``"orientation"``:
        (..., 3) unit principal fiber direction, 0 where empty, its sign arbitrary) or ``"sggx"``
        ((..., 6) S in the order Sxx, Syy, Szz, Sxy, Sxz, Syz with ``sggx_sigma``; S = I where
        empty).
        """
        if field == "sggx":
            self._check_field("orientation")
            s = sggx_from_moments(self.pool("moments"), sggx_sigma, self.pool("occupied"))
            return self._scatter(s.astype(np.float32), (6,), np.float32, fill=_identity_sggx())
        self._check_field(field)
        pool = self.pool(field)
        return self._scatter(pool, pool.shape[4:], pool.dtype)

    def _scatter(self, pool: np.ndarray, tail: tuple, dtype, fill=None) -> np.ndarray:
        nx, ny, nz = self.shape
        b = self.block_size
        cx, cy, cz = self.spec.coarse_shape
        full = np.zeros((cz * b, cy * b, cx * b) + tuple(tail), dtype=dtype)
        if fill is not None:
            full[...] = fill
        coords = self.block_coords()
        for idx, (bx, by, bz) in enumerate(coords):
            full[bz * b:(bz + 1) * b, by * b:(by + 1) * b, bx * b:(bx + 1) * b] = pool[idx]
        return full[:nz, :ny, :nx]

    def sample(self, points, field: str = "density") -> np.ndarray:
        """Nearest-voxel values of a field (as :meth:`pool` reads it) at world points (..., 3); 0
        outside or empty."""
        self._check_field(field)
        ijk = self.spec.voxel_of(points).reshape(-1, 3)
        b = self.block_size
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self.shape)), axis=1)
        ii = ijk[inside]
        blk = self.page_table[ii[:, 2] // b, ii[:, 1] // b, ii[:, 0] // b]
        ok = blk >= 0
        ii = ii[ok]
        vals = self.voxels(field, blk[ok], ((ii[:, 2] % b) * b + ii[:, 1] % b) * b + ii[:, 0] % b)
        out = np.zeros((len(ijk),) + vals.shape[1:], dtype=vals.dtype)
        out[np.flatnonzero(inside)[ok]] = vals
        return out.reshape(np.asarray(points).shape[:-1] + vals.shape[1:])

    # -- files --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, compact: bool = False) -> None:
        """Write the grid to a ``.npz`` archive (atomically); :meth:`load` reads it back exactly.

        A float32 grid is written in format 1: with ``compact=True`` per block a bit mask of the
        voxels where some field is non-zero (bitwise, so -0.0 counts) and the values of those
        voxels only; a compact grid in format 2, its stored arrays (see the module docstring).
        """
        path = Path(path)
        if path.suffix.lower() != ".npz":
            raise InputError(f"{path}: grids are saved as .npz")
        version = FORMAT_VERSION if self.encoding == "float32" else STORED_VERSION
        arrays = {"clvox_grid": np.int64(version), "origin": np.asarray(self.spec.origin),
                  "voxel_size": np.float64(self.spec.voxel_size), "shape": np.asarray(self.spec.shape),
                  "block_size": np.int64(self.spec.block_size), "page_table": self.page_table}
        if self.encoding != "float32":
            arrays["encoding"] = np.asarray(self.encoding)
            arrays.update({f"stored_{k}": v for k, v in self.stored.items()})
        elif compact:
            arrays.update(pack_nonzero(self.stored, self.n_blocks, self.spec.block_size))
        else:
            arrays.update({f"field_{k}": v for k, v in self.stored.items()})
        arrays.update({f"meta_{k}": np.asarray(v) for k, v in self.meta.items()})
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SparseGrid":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise InputError(f"{path}: no such grid file") from None
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise InputError(f"{path}: not a readable grid archive ({exc})") from None
        version = int(data.get("clvox_grid", -1))
        if version not in (FORMAT_VERSION, STORED_VERSION):
            raise InputError(f"{path}: not a clvox grid file of format version {FORMAT_VERSION} or {STORED_VERSION}")
        spec = GridSpec(tuple(data["origin"]), float(data["voxel_size"]), tuple(int(v) for v in data["shape"]),
                        int(data["block_size"]))
        meta = {k[5:]: v.item() if v.ndim == 0 else v for k, v in data.items() if k.startswith("meta_")}
        if version == STORED_VERSION:
            stored = {k[7:]: v for k, v in data.items() if k.startswith("stored_")}
            try:
                return cls.from_stored(spec, data["page_table"], str(data["encoding"]), stored, meta)
            except (InputError, KeyError) as exc:
                raise InputError(f"{path}: {exc}") from None
        fields = {k[6:]: v for k, v in data.items() if k.startswith("field_")}
        if "voxel_mask" in data:
            fields.update(unpack_nonzero(data, spec.block_size))
        return cls(spec, data["page_table"], fields, meta)


class _Decoded(Mapping):
    """A compact grid's fields as whole decoded pools, each made on first access and kept."""

    def __init__(self, grid: SparseGrid) -> None:
        self._grid = grid

    def __getitem__(self, name: str) -> np.ndarray:
        g = self._grid
        if name not in g.field_names:
            raise KeyError(name)
        if name not in g._decoded:
            g._decoded[name] = g.pool(name)
        return g._decoded[name]

    def __iter__(self):
        return iter(self._grid.field_names)

    def __len__(self) -> int:
        return len(self._grid.field_names)


def _host(a) -> np.ndarray:
    return a if isinstance(a, np.ndarray) else a.get()


def place_blocks(spec: GridSpec, table: np.ndarray, n_blocks: int, sources: Iterable, meta=None) -> SparseGrid:
    """The grid of page table ``table`` (n_blocks blocks) whose pool block ``dst[j]`` is block j of
    ``part``, for each ``(part, dst)`` of ``sources`` (consumed once; together they fill every
    block once, all in one encoding). Float32 pools are copied as the parts come (only written
    pages, :func:`copy_blocks`); compact parts are held until the last has come."""
    b = spec.block_size
    fields: dict[str, np.ndarray] = {}
    held, encoding = [], None
    for part, dst in sources:
        if encoding is None:
            encoding = part.encoding
        elif part.encoding != encoding:
            raise InputError(f"parts have different encodings: {encoding} and {part.encoding}")
        if encoding == "compact":
            held.append((part, np.asarray(dst, np.int64)))
            continue
        pool = part.stored
        if not fields:
            fields = {name: zeros_like_pool(n_blocks, arr) for name, arr in pool.items()}
        elif set(pool) != set(fields):
            raise InputError(f"parts have different fields: {sorted(pool)} and {sorted(fields)}")
        for name, arr in pool.items():
            copy_blocks(fields[name], dst, arr)
    if encoding is None:
        fields = {name: np.zeros((0, b, b, b) + ((c,) if c > 1 else ()), FIELD_DTYPES[name])
                  for name, c in FIELD_CHANNELS.items()}
    if encoding != "compact":
        return SparseGrid(spec, table, fields, meta)
    names = set(held[0][0].stored)
    if any(set(p.stored) != names for p, _ in held):
        raise InputError(f"parts have different fields: {sorted(names)} and others")
    mask = np.zeros((n_blocks, enc.mask_bytes(b)), np.uint8)
    for part, dst in held:
        mask[dst] = part.stored["voxel_mask"]
    starts = enc.block_starts(mask)
    out = {"voxel_mask": mask}
    for name in names - {"voxel_mask"}:
        src = held[0][0].stored[name]
        arr = np.empty((int(starts[-1]),) + src.shape[1:], src.dtype)
        for part, dst in held:
            arr[enc.segment_index(starts, dst)] = part.stored[name]
        out[name] = arr
    return SparseGrid.from_stored(spec, table, "compact", out, meta)


def join_parts(spec: GridSpec, headers: list, part_of: Callable[[int], SparseGrid], meta: dict | None) -> SparseGrid:
    """The grid joined from parts: ``headers[k] = (lo, grid)`` give each part's blocks (only its
    page table is read), ``part_of(k)`` the part with its fields, read once, one part at a time."""
    cx, cy, cz = spec.coarse_shape
    b = spec.block_size
    cells = []
    for lo, part in headers:
        if part.block_size != b or part.voxel_size != spec.voxel_size:
            raise InputError(f"part at block {tuple(lo)} has block size {part.block_size} and voxel size "
                             f"{part.voxel_size:g}; the grid has {b} and {spec.voxel_size:g}")
        g = part.block_coords() + np.asarray(lo, dtype=np.int64)
        if len(g) and (np.any(g < 0) or np.any(g >= (cx, cy, cz))):
            raise InputError(f"part at block {tuple(lo)} reaches outside the {cx}x{cy}x{cz} blocks of the grid")
        cells.append((g[:, 2] * cy + g[:, 1]) * cx + g[:, 0])
    cell = np.concatenate(cells) if cells else np.zeros(0, np.int64)
    if len(np.unique(cell)) != len(cell):
        raise InputError("parts overlap: some block is in more than one part")
    rank = np.empty(len(cell), np.int64)
    rank[np.argsort(cell, kind="stable")] = np.arange(len(cell))
    table = np.full(cx * cy * cz, -1, np.int32)
    table[cell] = rank
    first = np.concatenate([[0], np.cumsum([len(c) for c in cells])]).astype(np.int64)
    sources = ((part_of(k), rank[first[k]:first[k + 1]]) for k in range(len(headers)))
    return place_blocks(spec, table.reshape(cz, cy, cx), len(cell), sources, meta)


def _identity_sggx() -> np.ndarray:
    return np.array([1, 1, 1, 0, 0, 0], dtype=np.float32)


def moments_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 6) moments (xx, yy, zz, xy, xz, yz) -> (..., 3, 3) symmetric matrices."""
    m = np.asarray(m, dtype=np.float64)
    xx, yy, zz, xy, xz, yz = (m[..., i] for i in range(6))
    return np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)


def principal_direction(m: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the largest eigenvalue of each (..., 6) moment matrix (0 for M = 0)."""
    mat = moments_matrix(m)
    flat = mat.reshape(-1, 3, 3)
    out = np.zeros((len(flat), 3))
    nz = np.any(flat != 0, axis=(1, 2))
    if nz.any():
        _, vecs = np.linalg.eigh(flat[nz])
        out[nz] = vecs[:, :, -1]
    return out.reshape(mat.shape[:-1])


def sggx_from_moments(m: np.ndarray, sigma: float, hit: np.ndarray | None = None) -> np.ndarray:
    """SGGX matrix S = (I - M) + sigma^2 M as (..., 6) (Sxx, Syy, Szz, Sxy, Sxz, Syz).

    For M = w w^T (one fiber direction w) S has eigenvalue sigma^2 along w and 1 across it: the
    micro-flake distribution of a fiber. Voxels where ``hit`` is False get S = I.
    """
    m = np.asarray(m, dtype=np.float64)
    eye = np.array([1, 1, 1, 0, 0, 0], dtype=np.float64)
    s = eye - m + float(sigma) ** 2 * m
    if hit is not None:
        s = np.where(np.asarray(hit)[..., None], s, eye)
    return s
