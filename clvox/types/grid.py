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

Parts. A grid voxelized in chunks (:func:`clvox.voxelize_chunks`) comes as parts: grids of
block-aligned sub-boxes, each with its block offset ``lo`` (bx, by, bz) in the whole grid.
:meth:`SparseGrid.from_parts` joins them; :func:`save_parts` streams them into a directory
(one compact ``.npz`` per part and ``grid.json``), :func:`iter_parts` and :func:`load_parts` read
it back. Compact archives (``save(compact=True)``) store, per block, a bit mask of the voxels
where any field is non-zero and only those voxels' values: lossless, and mostly-empty blocks
(the thin cloth in a large block) cost little on disk.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from ..checks import positive, positive_int, vector
from ..errors import InputError
from ..files import atomic_path
from .stats import VoxelizeStats

FIELD_CHANNELS = {"density": 1, "albedo": 3, "moments": 6, "hits": 1}
FIELD_DTYPES = {"density": np.float32, "albedo": np.float32, "moments": np.float32, "hits": np.uint32}
SGGX_ORDER = ("xx", "yy", "zz", "xy", "xz", "yz")
FORMAT_VERSION = 1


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

    ``page_table`` int32 (cz, cy, cx); ``fields`` maps a field name to its pool array of shape
    (n_blocks, B, B, B[, C]).
    """

    def __init__(self, spec: GridSpec, page_table: np.ndarray, fields: dict[str, np.ndarray],
                 meta: dict | None = None) -> None:
        self.spec = spec
        pt = np.ascontiguousarray(page_table, dtype=np.int32)
        cx, cy, cz = spec.coarse_shape
        if pt.shape != (cz, cy, cx):
            raise InputError(f"page_table must have shape (cz, cy, cx) = {(cz, cy, cx)}, got {pt.shape}")
        used = np.sort(pt[pt >= 0])
        n_blocks = len(used)
        if np.any(pt < -1) or not np.array_equal(used, np.arange(n_blocks)):
            raise InputError("page_table must hold -1 or each block index 0..n_blocks-1 exactly once")
        b = spec.block_size
        self.page_table = pt
        self.fields: dict[str, np.ndarray] = {}
        for name, arr in fields.items():
            arr = np.asarray(arr)
            if arr.shape[:4] != (n_blocks, b, b, b):
                raise InputError(f"field {name!r} must have shape (n_blocks, B, B, B[, C]) = "
                                 f"{(n_blocks, b, b, b)}+..., got {arr.shape}")
            self.fields[name] = arr
        self.meta = meta if isinstance(meta, VoxelizeStats) else dict(meta or {})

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
        """Bytes of the page table and every pool field."""
        return int(self.page_table.nbytes + sum(a.nbytes for a in self.fields.values()))

    def block_coords(self) -> np.ndarray:
        """(n_blocks, 3) int coarse coordinates (bx, by, bz) of each block, in pool order."""
        kz, ky, kx = np.nonzero(self.page_table >= 0)
        order = np.argsort(self.page_table[kz, ky, kx])
        return np.stack([kx[order], ky[order], kz[order]], axis=1)

    def __repr__(self) -> str:
        cx, cy, cz = self.spec.coarse_shape
        return (f"SparseGrid(shape {self.shape}, voxel {self.voxel_size:g}, blocks {self.n_blocks}/{cx * cy * cz} "
                f"of {self.block_size}^3, {self.memory_bytes / 2**20:.1f} MiB, fields {sorted(self.fields)})")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dense(cls, spec: GridSpec, fields: dict[str, np.ndarray], keep=None) -> "SparseGrid":
        """A sparse grid from dense arrays indexed [k, j, i(, c)] of shape (nz, ny, nx(, C)).

        Blocks are allocated where ``keep`` (default: density > 0, else any non-zero value) holds
        anywhere in the block, in coarse z-major order.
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
        return cls(spec, page_table, pool)

    @classmethod
    def from_parts(cls, spec: GridSpec, parts: Sequence[tuple[tuple[int, int, int], "SparseGrid"]],
                   meta: dict | None = None) -> "SparseGrid":
        """The grid of ``spec`` joined from parts ``(lo, part)``: ``part`` covers the coarse cells
        from block ``lo`` = (bx, by, bz) on, with ``spec``'s voxel and block size. Parts must not
        overlap and must have the same fields; the joined pool holds their blocks in coarse
        z-major order."""
        parts = list(parts)
        return _join(spec, [(lo, part) for lo, part in parts], lambda k: parts[k][1].fields, meta)

    # -- queries ------------------------------------------------------------------------------
    def dense(self, field: str = "density", *, sggx_sigma: float = 0.5) -> np.ndarray:
        """The field as a dense array indexed [k, j, i(, c)], shape (nz, ny, nx(, C)).

        ``field`` is a stored field or ``"orientation"`` ((..., 3) unit principal fiber
        direction, 0 where empty; its sign is arbitrary) or ``"sggx"`` ((..., 6) S in the order
        Sxx, Syy, Szz, Sxy, Sxz, Syz with ``sggx_sigma``; S = I where empty).
        """
        if field == "orientation":
            return self._derived_dense(lambda m, hit: principal_direction(m) * hit[..., None], 3)
        if field == "sggx":
            return self._derived_dense(lambda m, hit: sggx_from_moments(m, sggx_sigma, hit), 6)
        if field not in self.fields:
            raise KeyError(f"grid has no field {field!r}; fields: {sorted(self.fields)}, orientation, sggx")
        pool = self.fields[field]
        return self._scatter(pool, pool.shape[4:], pool.dtype)

    def _derived_dense(self, fn, channels: int) -> np.ndarray:
        if "moments" not in self.fields:
            raise KeyError("grid has no 'moments' field to derive orientations from")
        m = self.fields["moments"]
        hit = self._hit_mask()
        return self._scatter(fn(m, hit).astype(np.float32), (channels,), np.float32,
                             fill=_identity_sggx() if channels == 6 else None)

    def _hit_mask(self) -> np.ndarray:
        if "hits" in self.fields:
            return self.fields["hits"] > 0
        return np.any(self.fields["moments"] != 0, axis=-1)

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
        """Nearest-voxel values of a stored field at world points (..., 3); 0 outside or empty."""
        pool = self.fields[field]
        ijk = self.spec.voxel_of(points).reshape(-1, 3)
        b = self.block_size
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self.shape)), axis=1)
        out = np.zeros((len(ijk),) + pool.shape[4:], dtype=pool.dtype)
        ii = ijk[inside]
        blk = self.page_table[ii[:, 2] // b, ii[:, 1] // b, ii[:, 0] // b]
        ok = blk >= 0
        sel = np.flatnonzero(inside)[ok]
        ii = ii[ok]
        out[sel] = pool[blk[ok], ii[:, 2] % b, ii[:, 1] % b, ii[:, 0] % b]
        return out.reshape(np.asarray(points).shape[:-1] + pool.shape[4:])

    # -- files --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, compact: bool = False) -> None:
        """Write the grid to a ``.npz`` archive (atomically); :meth:`load` reads it back exactly.

        ``compact=True`` stores per block a bit mask of the voxels where some field is non-zero
        (bitwise, so -0.0 counts) and the values of those voxels only (see the module docstring).
        """
        path = Path(path)
        if path.suffix.lower() != ".npz":
            raise InputError(f"{path}: grids are saved as .npz")
        arrays = {"clvox_grid": np.int64(FORMAT_VERSION), "origin": np.asarray(self.spec.origin),
                  "voxel_size": np.float64(self.spec.voxel_size), "shape": np.asarray(self.spec.shape),
                  "block_size": np.int64(self.spec.block_size), "page_table": self.page_table}
        if compact:
            arrays.update(_pack_fields(self.fields, self.n_blocks, self.spec.block_size))
        else:
            arrays.update({f"field_{k}": v for k, v in self.fields.items()})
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
        if int(data.get("clvox_grid", -1)) != FORMAT_VERSION:
            raise InputError(f"{path}: not a clvox grid file of format version {FORMAT_VERSION}")
        spec = GridSpec(tuple(data["origin"]), float(data["voxel_size"]), tuple(int(v) for v in data["shape"]),
                        int(data["block_size"]))
        fields = {k[6:]: v for k, v in data.items() if k.startswith("field_")}
        if "voxel_mask" in data:
            fields.update(_unpack_fields(data, spec.block_size))
        meta = {k[5:]: v.item() if v.ndim == 0 else v for k, v in data.items() if k.startswith("meta_")}
        return cls(spec, data["page_table"], fields, meta)


PAGE = 4096


def copy_blocks(dst: np.ndarray, index, src: np.ndarray) -> None:
    """``dst[index[j]] = src[j]`` for pool arrays whose destination blocks are all zero, copying
    only the 4 KiB pages of ``src`` that hold a non-zero byte: pages nobody wrote stay untouched
    (uncommitted, on freshly allocated memory), so a copy costs the memory of its data, not of
    its blocks."""
    index = np.asarray(index, dtype=np.int64)
    if len(index) == 0:
        return
    src = np.ascontiguousarray(src)
    nbytes = src[0].nbytes
    if nbytes % PAGE or not dst.flags.c_contiguous or dst.ctypes.data % PAGE or dst.dtype != src.dtype:
        dst[index] = src
        return
    words = PAGE // 8
    s = src.reshape(len(src), -1).view(np.uint64).reshape(len(src), nbytes // PAGE, words)
    d = dst.reshape(len(dst), -1).view(np.uint64).reshape(len(dst), nbytes // PAGE, words)
    for j, i in enumerate(index):
        nz = s[j].any(axis=1)
        if nz.all():
            d[i] = s[j]
        elif nz.any():
            d[i, nz] = s[j, nz]


def _join(spec: GridSpec, headers: list, fields_of: Callable[[int], dict], meta: dict | None) -> SparseGrid:
    """The grid joined from parts: ``headers[k] = (lo, grid)`` give each part's blocks (only its
    page table is read), ``fields_of(k)`` its fields, read once, one part at a time."""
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
    fields: dict[str, np.ndarray] = {}
    first = 0
    for k in range(len(headers)):
        pool = fields_of(k)
        if not fields:
            fields = {name: _zeros_like_pool(len(cell), arr) for name, arr in pool.items()}
        elif set(pool) != set(fields):
            raise InputError(f"parts have different fields: {sorted(pool)} and {sorted(fields)}")
        n = len(cells[k])
        for name, arr in pool.items():
            copy_blocks(fields[name], rank[first:first + n], arr)
        first += n
    if not headers:
        fields = {name: np.zeros((0, b, b, b) + ((c,) if c > 1 else ()), FIELD_DTYPES[name])
                  for name, c in FIELD_CHANNELS.items()}
    return SparseGrid(spec, table.reshape(cz, cy, cx), fields, meta)


def _zeros_like_pool(n: int, arr: np.ndarray) -> np.ndarray:
    """Zeroed (n,) + arr.shape[1:] on a page boundary (pages stay uncommitted until written)."""
    shape = (n,) + arr.shape[1:]
    nbytes = int(np.prod(shape, dtype=np.int64)) * arr.dtype.itemsize
    raw = np.zeros(max(1, nbytes) + PAGE, np.uint8)
    start = (-raw.ctypes.data) % PAGE
    return raw[start:start + nbytes].view(arr.dtype).reshape(shape)


def _voxel_nonzero(arr: np.ndarray, n: int, b3: int) -> np.ndarray:
    """(n, B^3) bool: where any channel of a field has a non-zero bit (-0.0 counts)."""
    words = arr.reshape(n, b3, int(np.prod(arr.shape[4:], dtype=np.int64))).view(np.dtype(f"u{arr.dtype.itemsize}"))
    return (words[:, :, 0] if words.shape[2] == 1 else np.bitwise_or.reduce(words, axis=2)) != 0


def _pack_fields(fields: dict, n: int, b: int) -> dict:
    b3 = b**3
    mask = np.zeros((n, b3), bool)
    for arr in fields.values():
        mask |= _voxel_nonzero(arr, n, b3)
    out = {"voxel_mask": np.packbits(mask, axis=1)}
    for k, arr in fields.items():
        out[f"packed_{k}"] = arr.reshape(n, b3, *arr.shape[4:])[mask]
    return out


def _unpack_fields(data: dict, b: int) -> dict:
    b3 = b**3
    packed = data["voxel_mask"]
    n = len(packed)
    mask = np.unpackbits(packed, axis=1, count=b3).astype(bool) if n else np.zeros((0, b3), bool)
    out = {}
    for key, vals in data.items():
        if key.startswith("packed_"):
            arr = np.zeros((n, b3) + vals.shape[1:], vals.dtype)
            arr[mask] = vals
            out[key[7:]] = arr.reshape((n, b, b, b) + vals.shape[1:])
    return out


MANIFEST = "grid.json"


def save_parts(directory: str | os.PathLike, spec: GridSpec, parts: Iterable[tuple[tuple[int, int, int], SparseGrid]],
               meta: dict | None = None, progress=None) -> dict:
    """Stream ``parts`` ``(lo, part)`` into ``directory``: ``part-00000.npz``, ... (compact
    archives, each written atomically as it comes) and, once all are written, ``grid.json``
    (the grid's geometry, each part's file, block offset and block count, ``meta``). A directory
    without ``grid.json`` is incomplete. ``progress(k, part, path)`` is called after each part.
    Returns the manifest, with ``bytes`` the files' total size."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / MANIFEST).exists():
        (directory / MANIFEST).unlink()
    entries, total = [], 0
    for k, (lo, part) in enumerate(parts):
        path = directory / f"part-{k:05d}.npz"
        part.save(path, compact=True)
        size = path.stat().st_size
        total += size
        entries.append({"file": path.name, "lo": [int(v) for v in lo], "blocks": part.n_blocks, "bytes": size})
        if progress is not None:
            progress(k, part, path)
    manifest = {"clvox_parts": FORMAT_VERSION, "origin": list(spec.origin), "voxel_size": spec.voxel_size,
                "shape": list(spec.shape), "block_size": spec.block_size, "parts": entries,
                "blocks": sum(e["blocks"] for e in entries), "bytes": total,
                "meta": json.loads(json.dumps(meta or {}, default=_json_value))}
    with atomic_path(directory / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _json_value(v):
    return v.item() if isinstance(v, np.generic) else v.tolist() if isinstance(v, np.ndarray) else str(v)


def _manifest(directory: Path) -> dict:
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except FileNotFoundError:
        raise InputError(f"{directory}: no {MANIFEST}: not a grid parts directory, or an incomplete one") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{directory / MANIFEST}: not readable ({exc})") from None
    if manifest.get("clvox_parts") != FORMAT_VERSION:
        raise InputError(f"{directory / MANIFEST}: not a clvox parts manifest of format version {FORMAT_VERSION}")
    return manifest


def iter_parts(directory: str | os.PathLike) -> tuple[GridSpec, Iterator[tuple[tuple[int, int, int], SparseGrid]]]:
    """The grid's spec and an iterator of its parts ``(lo, part)`` from a :func:`save_parts` directory."""
    directory = Path(directory)
    m = _manifest(directory)
    spec = GridSpec(tuple(m["origin"]), float(m["voxel_size"]), tuple(m["shape"]), int(m["block_size"]))
    return spec, ((tuple(e["lo"]), SparseGrid.load(directory / e["file"])) for e in m["parts"])


def load_parts(directory: str | os.PathLike) -> SparseGrid:
    """The whole grid of a :func:`save_parts` directory, joined in memory as
    :meth:`SparseGrid.from_parts` joins (reading one part's fields at a time)."""
    directory = Path(directory)
    m = _manifest(directory)
    spec = GridSpec(tuple(m["origin"]), float(m["voxel_size"]), tuple(m["shape"]), int(m["block_size"]))
    headers = []
    for e in m["parts"]:
        with np.load(directory / e["file"], allow_pickle=False) as z:
            header_spec = GridSpec(tuple(z["origin"]), float(z["voxel_size"]), tuple(int(v) for v in z["shape"]),
                                   int(z["block_size"]))
            headers.append((tuple(e["lo"]), SparseGrid(header_spec, z["page_table"], {})))
    return _join(spec, headers, lambda k: SparseGrid.load(directory / m["parts"][k]["file"]).fields, m.get("meta"))


def compaction_order(kept) -> np.ndarray:
    """Pool compaction that moves the fewest blocks: the old index of each block of the compacted
    pool, given which of the old blocks are ``kept`` (bool, pool order).

    With n kept blocks, kept blocks below n keep their index; the holes below n (dropped blocks)
    are filled by the kept blocks at n and beyond, the last of them into the first hole. So only
    as many blocks move as there are holes, and none overlaps another while moving.
    """
    kept = np.asarray(kept, dtype=bool)
    idx = np.flatnonzero(kept)
    n = len(idx)
    order = np.arange(n)
    order[np.flatnonzero(~kept[:n])] = idx[idx >= n][::-1]
    return order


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
