"""The OpenCL build of the export's box volumes (kernels/export/volumes.cl): the voxels of boxes of
a grid -- density, albedo with its empty voxels filled, SGGX -- bit for bit
:func:`clvox.export.volumes.boxes_volumes`, the numpy reference. The grid's
:func:`~clvox.export.volumes.voxel_tables` are uploaded once; per task of boxes one launch makes
the rows of the boxes' voxels and their one-voxel ring, one the values, read back for the
writers."""
from __future__ import annotations

import threading

import numpy as np
import pyopencl as cl

from ..cl import launcher
from ..types.grid import SparseGrid
from .volumes import VoxelTables, voxel_tables

LOCAL = (32, 2, 1)  # work-items of a work-group along x, y, z


def exact_division(rt) -> bool:
    """Whether ``rt``'s device divides float32 correctly rounded (the albedo's means need it to
    equal numpy's)."""
    return bool(rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT)


def has_fp64(rt) -> bool:
    """Whether ``rt``'s device computes in double precision (the closed-form SGGX of the tables)."""
    return "cl_khr_fp64" in rt.device.extensions


class DeviceVolumes:
    """:func:`~clvox.export.volumes.boxes_volumes` of one grid on ``device`` (a runtime or device
    spec whose device divides correctly rounded, :func:`exact_division`); callable from several
    threads (one task on the device at a time). The grid's tables: ``tables`` uploaded, else a
    compact grid's made on the device from its codes (kernels/export/tables.cl, bit for bit
    :func:`~clvox.export.volumes.voxel_tables`; where the device has double precision), else
    made on the host and uploaded."""

    def __init__(self, grid: SparseGrid, device, *, sggx_sigma: float, tables: VoxelTables | None = None) -> None:
        self.lz = lz = launcher(device)
        self.grid = grid
        self._lock = threading.Lock()
        self.options = ("-cl-fp32-correctly-rounded-divide-sqrt",)
        if tables is None and grid.encoding == "compact" and has_fp64(lz.rt):
            self.rows, self.tables = self._decode(grid, sggx_sigma)
        else:
            tables = voxel_tables(grid, sggx_sigma=sggx_sigma) if tables is None else tables
            self.tables = {name: lz.upload(tables.values[name], pooled=False) for name in tables.values}
            self.rows = lz.upload(tables.rows, pooled=False)
        self.names = tuple(self.tables)
        self.page_table = lz.upload(grid.page_table, pooled=False)
        self.defines = {k: None for k, f in (("HAS_ALBEDO", "albedo"), ("HAS_SGGX", "sggx")) if f in self.tables}

    def _decode(self, grid: SparseGrid, sggx_sigma: float) -> tuple:
        """(rows, tables) of a compact grid made on the device."""
        lz, codes = self.lz, grid.stored
        names = grid.field_names
        mask = codes["voxel_mask"]
        counts = np.bitwise_count(mask.reshape(-1)).astype(np.uint32)
        prefix = np.cumsum(counts, dtype=np.uint32) - counts
        n = int(grid.n_occupied)
        b3 = grid.block_size ** 3
        has = {"albedo": "albedo" in names, "sggx": "moments" in names}
        defines = {k: None for k, f in (("HAS_ALBEDO", "albedo"), ("HAS_SGGX", "sggx")) if has[f]}
        rows = lz.empty(b3 + grid.n_blocks * b3, np.int32, pooled=False)
        lz.launch("export/tables", "pool_rows", rows.size, 64, lz.upload(mask).data, lz.upload(prefix).data,
                  np.uint32(3 * (grid.block_size.bit_length() - 1)), np.uint32(mask.shape[1]), np.uint64(rows.size),
                  rows.data, defines=defines, options=self.options)
        tables = {"density": lz.empty(n + 1, np.float32, pooled=False)}
        for name, c in (("albedo", 3), ("sggx", 6)):
            if has[name]:
                tables[name] = lz.empty(c * (n + 1), np.float32, pooled=False)
        src = {name: lz.upload(codes[name]) if name in codes else tables["density"]
               for name in ("density", "albedo", "direction", "spread")}
        lz.launch("export/tables", "decode_tables", n + 1, 64, src["density"].data, src["albedo"].data,
                  src["direction"].data, src["spread"].data, np.float64(1.0 - float(sggx_sigma) ** 2), np.uint64(n),
                  tables["density"].data, tables.get("albedo", tables["density"]).data,
                  tables.get("sggx", tables["density"]).data, defines=defines, options=self.options)
        return rows, tables

    def host_tables(self) -> VoxelTables:
        """The tables on the device, copied to the host (tests)."""
        shapes = {"density": (), "albedo": (3,), "sggx": (6,)}
        return VoxelTables(self.rows.get(), {k: v.get().reshape((-1,) + shapes[k]) for k, v in self.tables.items()})

    def __call__(self, start, size) -> dict[str, np.ndarray]:
        """float32 ``density``, ``albedo``, ``sggx`` (those of the tables) over voxels [start, start
        + size) of each box ``start`` (n, 3) of one ``size`` (3,) (x, y, z), as (n, Z, Y, X[, C])."""
        lz, g = self.lz, self.grid
        starts = np.ascontiguousarray(np.asarray(start, np.int32).reshape(-1, 3))
        nx_, ny_, nz_ = (int(v) for v in np.asarray(size).reshape(3))
        n = len(starts)
        ring_total = n * (nx_ + 2) * (ny_ + 2) * (nz_ + 2)
        total = n * nx_ * ny_ * nz_
        cx, cy, _ = g.spec.coarse_shape
        channels = {"density": 1, "albedo": 3, "sggx": 6}
        out = {name: np.empty((n, nz_, ny_, nx_) + ((channels[name],) if channels[name] > 1 else ()), np.float32)
               for name in self.names}
        with self._lock:
            dev_starts = lz.upload(starts)
            ring = lz.empty(ring_total, np.int32)
            weighted = lz.empty(4 * ring_total if "albedo" in self.tables else 1, np.float32)
            if lz.rt.shares_host_memory:  # the kernel writes the host arrays themselves
                dev_out = {name: lz.buffer(0, host=out[name]) for name in self.names}
            else:
                dev_out = {name: lz.empty(out[name].size, np.float32).data for name in self.names}
            dummy = dev_out["density"]
            albedo = self.tables["albedo"].data if "albedo" in self.tables else dummy
            lz.launch("export/volumes", "ring_rows", (nx_ + 2, ny_ + 2, (nz_ + 2) * n), LOCAL, self.page_table.data,
                      self.rows.data, dev_starts.data, self.tables["density"].data, albedo,
                      *(np.int32(v) for v in g.shape), np.int32(cx), np.int32(cy),
                      np.int32(g.block_size.bit_length() - 1), np.int32(nx_ + 2), np.int32(ny_ + 2),
                      np.int32(nz_ + 2), np.int32(n), ring.data, weighted.data, defines=self.defines,
                      options=self.options)
            lz.launch("export/volumes", "box_volumes", (nx_, ny_, nz_ * n), LOCAL, ring.data, weighted.data,
                      self.tables["density"].data, self.tables["sggx"].data if "sggx" in self.tables else dummy,
                      np.int32(nx_), np.int32(ny_), np.int32(nz_), np.int32(n), dev_out["density"],
                      dev_out.get("albedo", dummy), dev_out.get("sggx", dummy), defines=self.defines,
                      options=self.options)
            if lz.rt.shares_host_memory:
                lz.queue.finish()
            else:
                for name in self.names:
                    lz.copy(out[name], dev_out[name])
        return out
