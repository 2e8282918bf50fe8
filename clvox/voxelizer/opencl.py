"""The OpenCL build of the voxelizer on one device: stage 1 (:mod:`.occupancy`), then per pass a
scan of the pixel counts and the rasterizer composing fragments into the pool with atomics
(kernels/voxelizer/rasterize.cl), the sums made means in place, and the kept blocks compacted
(stages 2-4 of :mod:`clvox.voxelizer`). On a device sharing host memory (PoCL) the pool buffers
wrap host arrays (:mod:`.pages`), so the result costs no second copy; on a GPU the kept blocks are
copied back by runs. An occupancy of the same grid that :func:`clvox.plan` kept on these slices
(``slices.memo``) is used instead of running stage 1 again (``meta["occupancy_kept"]``).

Timings (``grid.meta["time_*"]``, seconds): occupancy, rasterize, finalize (and a chunk's setup)
are device time from the profiling events (:class:`clvox.cl.StageTimes`); compact is host time.
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl

from ..cl import StageTimes
from ..errors import DeviceError
from ..types.grid import GridSpec, SparseGrid, compaction_order, copy_blocks
from ..types.raster import RasterSettings, fixed_point_bits, fixed_point_headroom, rerun_bits
from ..types.slices import Slices
from ..types.stats import VoxelizeStats
from .chunks import ChunkPlan
from .common import POOL_LAYOUT, PassCounter, check_memory, compact_table, empty_fields, fits_one_run
from .occupancy import OccupancyStage, grid_params
from .pages import aligned_zeros, release_tail


def host_shares_memory(rt) -> bool:
    """Whether pool buffers can wrap host arrays without a copy (CPU devices such as PoCL)."""
    return rt.shares_host_memory


class OpenCLEngine(OccupancyStage):
    """The OpenCL voxelizer on one device (kernels/voxelizer/occupancy.cl, kernels/voxelizer/rasterize.cl)."""

    def __init__(self, slices: Slices, settings: RasterSettings, device, upload: bool = False) -> None:
        super().__init__(slices, settings, device, upload)
        if settings.density == "last" and not self.int64_atomics:
            raise DeviceError(f"density='last' needs 64-bit atomic max (cl_khr_int64_extended_atomics), which "
                              f"{self.rt.name} lacks; use density='max' or 'mean'")
        self.progress = PassCounter()  # voxelize() shares one among its engines

    def mark(self, spec: GridSpec) -> tuple[np.ndarray, np.ndarray]:
        """The exact occupancy: every pass rasterized without composing, after :meth:`occupancy`
        (its pixel counts): (cells a fragment lands in, (cz, cy, cx) bool; each slice's box of
        them per pass, (n_passes, N, 6) int64, bx0 > bx1 where none)."""
        lz = self.lz
        n = len(self.slices)
        cx, cy, cz = spec.coarse_shape
        marks = self.zeros(4 * cx * cy * cz)
        empty = np.array([0xFFFFFFFF] * 3 + [0] * 5, np.uint32)
        feet = []
        for _ in self.settings.pass_axes:
            buf = lz.buffer(32 * max(1, n), pooled=False)
            lz.fill(buf, empty, 32 * max(1, n))
            feet.append(buf)
        dummy = lz.buffer(8)
        pool = {"hits": marks, "density": dummy, "dens64": dummy, "albedo": dummy, "moments": dummy}
        if n:
            self._rasterize(spec, marks, pool, fixed_point_bits(0), feet)
        marked = lz.read(marks, np.uint32, cx * cy * cz)
        foot = np.stack([lz.read(buf, np.uint32, 8 * max(1, n)).reshape(-1, 8) for buf in feet])
        for buf in feet + [marks, dummy]:
            buf.release()
        box = foot[:, :n].astype(np.int64)
        return marked.reshape(cz, cy, cx) != 0, np.concatenate([box[..., 0:3], box[..., 4:7]], axis=-1)

    # -- the whole voxelization -----------------------------------------------------------------
    def run(self, spec: GridSpec, budget: int | None, chunked: bool = False) -> SparseGrid | None:
        """Voxelize the whole grid in one run. When the pool does not fit (``budget``, the device),
        raise :class:`MemoryBudgetError`, or with ``chunked`` return None (voxelize in chunks)."""
        lz = self.lz
        times = StageTimes()
        check_memory(self.memory(spec, 0), spec, 0, budget, self.limits)
        occ = kept = self.kept_occupancy(spec)
        if kept is None:
            with lz.stage(times, "occupancy"):
                occ = self.occupancy(spec)
        n_blocks = occ["n_blocks"]
        est = self.memory(spec, n_blocks)
        if chunked and not fits_one_run(self, est, budget):
            occ["flags"].release()
            occ["offsets"].release()
            return None
        check_memory(est, spec, n_blocks, budget, self.limits)
        table = lz.buffer(4 * occ["cells"], pooled=False)
        with lz.stage(times, "occupancy"):
            lz.launch("voxelizer/occupancy", "page_table", occ["cells"], self.tune.local, occ["flags"],
                      occ["offsets"], np.uint64(occ["cells"]), table, **self.build)
        occ["flags"].release()
        occ["offsets"].release()
        stats = VoxelizeStats.of("opencl", self.rt.name, spec, len(self.slices), self.settings,
                                 slices_rasterized=occ["live"], blocks_allocated=n_blocks,
                                 correctly_rounded_division=self.exact_div, occupancy_kept=kept is not None)
        if n_blocks == 0:
            table.release()
            stats.times.update(times.seconds())
            return SparseGrid(spec, np.full(spec.coarse_shape[::-1], -1, np.int32), empty_fields(spec.block_size), stats)
        self.progress.expect(len(self.settings.pass_axes))
        fields, order, counts, t_compact = self._compose(spec, table, n_blocks, None, times)
        t0 = time.perf_counter()
        old_table = lz.read(table, np.int32, occ["cells"])
        table.release()
        cx, cy, cz = spec.coarse_shape
        page_table = compact_table(old_table, order, n_blocks).reshape(cz, cy, cx)
        stats.add(counts).times.update(times.seconds())
        stats.times["compact"] = t_compact + time.perf_counter() - t0
        return SparseGrid(spec, page_table, fields, stats)

    def run_chunk(self, plan: ChunkPlan, index: int, bits: int | None = None) -> SparseGrid:
        """Voxelize chunk ``index`` of ``plan`` (fixed-point ``bits``, else the most that hold its
        voxels): the grid of its box."""
        lz = self.lz
        times = StageTimes()
        box, spec = plan.boxes[index], plan.spec
        cx, cy, cz = spec.coarse_shape
        sub = np.where(plan.marked[box.cells], 0, -1).astype(np.int32)
        n_blocks = int(np.count_nonzero(sub == 0))
        sub[sub == 0] = np.arange(n_blocks, dtype=np.int32)
        table_host = np.full((cz, cy, cx), -2, np.int32)
        table_host[box.cells] = sub
        n = len(self.slices)
        with lz.stage(times, "setup"):
            table = lz.buffer(table_host.nbytes, pooled=False)
            lz.copy(table, table_host)
            if self.counts is None:
                self.counts = [lz.buffer(4 * max(1, n), pooled=False) for _ in self.settings.pass_axes]
            for buf, counts, members in zip(self.counts, plan.counts, plan.members[index]):
                mine = np.zeros(max(1, n), np.uint32)
                mine[members] = counts[members]
                lz.copy(buf, mine)
        fields, order, counts, t_compact = self._compose(spec, table, n_blocks, bits, times)
        table.release()
        stats = VoxelizeStats.of("opencl", self.rt.name, spec, box.n_slices, self.settings, blocks_allocated=n_blocks,
                                 device_index=self.index, chunk=box.index, chunk_lo=box.lo, chunk_hi=box.hi)
        stats.add(counts).times.update({**times.seconds(), "compact": t_compact})
        return SparseGrid(box.spec, compact_table(sub, order, n_blocks), fields, stats)

    def _compose(self, spec: GridSpec, table, n_blocks: int, bits: int | None, times: StageTimes):
        """Stages 3-4 for the ``n_blocks`` blocks of the device page table ``table``: (compacted
        fields, compaction order, counts for :class:`VoxelizeStats`, host seconds of the
        compaction); the stages rasterize and finalize of ``times`` gain their events."""
        lz = self.lz
        settings = self.settings
        b3 = spec.block_size**3
        n_vox = n_blocks * b3
        block = (n_blocks,) + (spec.block_size,) * 3
        layout = {"hits": ((), np.uint32), "density": ((), np.uint32), "albedo": ((3,), np.uint32),
                  "moments": ((6,), np.uint32)}
        if settings.density == "last":
            layout["dens64"] = ((), np.uint64)
        shared = host_shares_memory(self.rt)
        host = {k: aligned_zeros(block + tail, dt) for k, (tail, dt) in layout.items()} if shared else {}
        pool = {k: lz.buffer(0, host=host[k]) if shared else self.zeros(n_vox * int(np.prod(tail, dtype=np.int64))
                                                                          * np.dtype(dt).itemsize)
                for k, (tail, dt) in layout.items()}
        pool.setdefault("dens64", lz.buffer(8))

        with lz.stage(times, "rasterize"):
            bits = fixed_point_bits(0) if bits is None else bits
            stats = self._rasterize(spec, table, pool, bits)
            block_max = self._block_max(pool["hits"], n_blocks, b3)
            max_hits = int(block_max.max())
            if max_hits > fixed_point_headroom(bits):
                bits = rerun_bits(max_hits)
                self.progress.expect(len(settings.pass_axes))
                for buf in pool.values():
                    lz.fill(buf, np.uint32(0), buf.size)
                stats = self._rasterize(spec, table, pool, bits)
        with lz.stage(times, "finalize"):
            self._finalize(pool, n_vox, bits)
        t0 = time.perf_counter()
        kept = block_max > 0
        order = compaction_order(kept)
        fields = self._fields(pool, host, order) if shared else self._download(pool, order, spec)
        for buf in pool.values():
            buf.release()
        stats.update({"blocks_kept": len(order), "fixed_point_bits": bits, "max_hits": max_hits})
        return fields, order, stats, time.perf_counter() - t0

    def _rasterize(self, spec: GridSpec, table, pool: dict, bits: int, feet: list | None = None) -> dict:
        """Compose every pass into ``pool``; with ``feet`` (one footprint buffer per pass) mark
        instead: the kernel built with CLVOX_MARK_BLOCKS sets pool["hits"] per coarse cell."""
        lz, t = self.lz, self.tune
        settings = self.settings
        n = len(self.slices)
        d = self.slice_buffers()
        grid = grid_params(spec, settings.raster_scale)
        th, tw = self.slices.profile.shape
        counters = self.zeros(4 * 6)
        interp = ("center", "centroid", "sample").index(settings.interpolation)
        dmode = settings.density_code
        spp = settings.samples_per_fragment_slot
        defines = self.defines if feet is None else {**self.defines, "CLVOX_MARK_BLOCKS": None}
        pixels = 0
        for slot, axis in enumerate(settings.pass_axes):
            offsets, total = self.scan(self.counts[slot], n)
            pixels += total
            items = -(-total // t.pixels_per_item)
            order_base = settings.pass_rank(slot) * n * 2 * spp
            last = None
            for base in range(0, items, t.max_items):
                last = lz.launch("voxelizer/rasterize", "rasterize_pass", min(t.max_items, items - base), t.local,
                          d["centers"].data, d["frames"].data, d["yarn"].data, d["radius"].data, d["alpha"].data,
                          d["spacing"].data, d["yarn_color"].data, offsets, np.uint32(n), np.uint64(base),
                          np.uint64(total), np.uint32(t.pixels_per_item), np.int32(axis),
                          np.uint32(order_base & 0xFFFFFFFF), grid, table, d["tex_density"].data,
                          d["tex_albedo"].data, np.int32(tw), np.int32(th), np.float32(2.0 / tw), np.float32(2.0 / th),
                          np.int32(settings.msaa), np.int32(interp), np.int32(dmode), np.int32(settings.pass_mask),
                          settings.coverage_unit, np.float32(2.0**bits),
                          pool["hits"], pool["density"] if feet is None else feet[slot], pool["dens64"],
                          pool["albedo"], pool["moments"], counters, defines=defines, options=self.options)
            offsets.release()
            if feet is None and self.progress.reporting:
                if last is not None:
                    last.wait()
                self.progress.step()
        c = lz.read(counters, np.uint32, 6).astype(np.uint64)
        counters.release()
        wide = c[0::2] | (c[1::2] << np.uint64(32))
        return {"fragments": int(wide[0]), "fragments_composed": int(wide[1]), "fragments_lost": int(wide[2]),
                "pixels": pixels}

    def _block_max(self, hits, n_blocks: int, b3: int) -> np.ndarray:
        lz, t = self.lz, self.tune
        out = lz.buffer(4 * n_blocks)
        lz.launch("voxelizer/rasterize", "block_max_hits", n_blocks * t.reduce_local, t.reduce_local, hits,
                  np.uint32(b3), out, cl.LocalMemory(4 * t.reduce_local), **self.build)
        res = lz.read(out, np.uint32, n_blocks)
        out.release()
        return res

    def _finalize(self, pool: dict, n_vox: int, bits: int) -> None:
        lz, t = self.lz, self.tune
        for base in range(0, n_vox, t.max_items):
            count = min(t.max_items, n_vox - base)
            lz.launch("voxelizer/rasterize", "finalize_sums", count, t.local, pool["hits"], pool["density"],
                      pool["albedo"], pool["moments"], np.uint64(base), np.uint64(n_vox),
                      np.int32(self.settings.density_code),
                      np.float32(2.0**-bits), **self.build)
            if self.settings.density == "last":
                lz.launch("voxelizer/rasterize", "finalize_last", count, t.local, pool["dens64"], pool["density"],
                          np.uint64(base), np.uint64(n_vox), **self.build)

    def _fields(self, pool: dict, host: dict, order: np.ndarray) -> dict:
        """The pool's host arrays (shared memory), synchronised and compacted in place to ``order``."""
        q = self.lz.queue
        for name in ("hits", "density", "albedo", "moments"):
            arr, _ = cl.enqueue_map_buffer(q, pool[name], cl.map_flags.READ, 0, host[name].shape, host[name].dtype)
            del arr  # unmapped when released; with CL_MEM_USE_HOST_PTR the data now lives in host[name]
        q.finish()  # the unmaps are done before the host compacts the arrays in place
        out = {"hits": host["hits"], "density": host["density"].view(np.float32),
               "albedo": host["albedo"].view(np.float32), "moments": host["moments"].view(np.float32)}
        moved = np.flatnonzero(order != np.arange(len(order)))
        for name, v in out.items():
            for new in moved:  # a hole: a dropped block, all zero
                copy_blocks(v, [new], v[order[new]:order[new] + 1])
            release_tail(v, len(order))
            out[name] = v[:len(order)]
        return out

    def _download(self, pool: dict, order: np.ndarray, spec: GridSpec) -> dict:
        """Copy the kept blocks of each field back to new host arrays, in ``order``, run by run."""
        lz = self.lz
        b = spec.block_size
        n_kept = len(order)
        breaks = np.flatnonzero(np.diff(order) != 1) + 1
        starts = np.concatenate([[0], breaks]).astype(np.int64)
        ends = np.concatenate([breaks, [n_kept]]).astype(np.int64)
        out, events = {}, []
        for name, (dtype, tail) in POOL_LAYOUT.items():
            arr = np.empty((n_kept, b, b, b) + tail, dtype)
            block_bytes = arr[0].nbytes if n_kept else 0
            for s, e in zip(starts, ends):
                if e > s:
                    events.append(lz.copy(arr[s:e], pool[name], blocking=False,
                                          src_offset=int(order[s]) * block_bytes))
            out[name] = arr
        if events:
            cl.wait_for_events(events)
        return out
