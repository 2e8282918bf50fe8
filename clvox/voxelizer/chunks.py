"""Chunks of a voxelization: block-aligned sub-boxes of a grid, the slices each one needs, and
running them on several devices (:class:`DeviceRunner`; on a Dask cluster:
:class:`clvox.voxelizer.cluster.ClusterRunner`), planning a chunked voxelization and assembling its chunks
(used by :func:`clvox.voxelize` and :func:`clvox.voxelize_chunks`).

A chunk is a box of coarse cells [lo, hi) (block coordinates (bx, by, bz), hi exclusive) of the
whole grid. Chunks are cut by :func:`split_blocks` so that each holds at most a capacity of
allocated blocks; every allocated block is in exactly one chunk. A slice is rasterized for every
chunk its block footprint (the box of the blocks its occupancy flagged, per pass) meets
(:func:`bin_slices`): a slice across a chunk boundary is rasterized once per chunk it meets, the
overhead of chunking.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, NamedTuple

import numpy as np

from ..cl import StageTimes
from ..errors import DeviceError, MemoryBudgetError
from ..types.grid import GridSpec, SparseGrid, compaction_order, copy_blocks, save_parts
from ..types.raster import RasterSettings, fixed_point_bits
from ..types.stats import VoxelizeStats
from .common import POOL_LAYOUT, chunk_capacity
from .pages import aligned_zeros, release_tail


@dataclass(frozen=True)
class ChunkBox:
    """Chunk ``index`` of a voxelization: the coarse cells [lo, hi) of the grid ``grid``, holding
    ``n_blocks`` allocated blocks, rasterized from ``n_slices`` slices."""

    index: int
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]
    grid: GridSpec
    n_blocks: int
    n_slices: int

    @property
    def spec(self) -> GridSpec:
        """The chunk's own grid: origin at block ``lo``, clipped to the whole grid's voxels."""
        g, b = self.grid, self.grid.block_size
        lo = np.asarray(self.lo, dtype=np.int64)
        shape = np.minimum(np.asarray(self.hi) * b, g.shape) - lo * b
        return GridSpec(tuple(g.lo + lo * b * g.voxel_size), g.voxel_size, tuple(int(v) for v in shape), b)

    @property
    def cells(self) -> tuple[slice, slice, slice]:
        """The box as an index (z, y, x) into a (cz, cy, cx) coarse array such as a page table."""
        return (slice(self.lo[2], self.hi[2]), slice(self.lo[1], self.hi[1]), slice(self.lo[0], self.hi[0]))


class Chunk(NamedTuple):
    """One voxelized chunk: its box and its grid (a :class:`SparseGrid` of ``box.spec``)."""

    box: ChunkBox
    grid: SparseGrid


def split_blocks(flags: np.ndarray, capacity: int, min_chunks: int = 1) -> list[tuple[tuple, tuple]]:
    """Boxes ``(lo, hi)`` (block coordinates (bx, by, bz), hi exclusive) covering every flagged
    cell of ``flags`` (cz, cy, cx), each holding at most ``capacity`` of them, and at least
    ``min_chunks`` boxes where there are that many flagged cells.

    A k-d split into boxes of at most ``size`` flagged cells (the capacity, lowered to spread the
    cells evenly over the fewest boxes or over ``min_chunks``): a box is shrunk to its flagged
    cells' bounds, then cut between two layers of cells where the two sides need the fewest boxes
    of ``size`` between them; ties go to the longest axis (compact boxes: fewer slices straddle
    two chunks), then to the most even cut.
    """
    flags = np.asarray(flags, dtype=bool)
    total = int(flags.sum())
    if total == 0:
        return []
    capacity = max(1, int(capacity))
    size = min(math.ceil(total / math.ceil(total / capacity)), max(1, total // max(1, int(min_chunks))))
    out = []
    stack = [((0, 0, 0), flags.shape[::-1])]
    while stack:
        lo, hi = stack.pop()
        sub = flags[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        n = int(sub.sum())
        if n == 0:
            continue
        # shrink to the flagged cells; nz[a]: the occupied layers along axis a (sub is [z, y, x])
        nz = [np.flatnonzero(sub.any(axis=tuple(ax for ax in range(3) if ax != 2 - a))) for a in range(3)]
        lo, hi = (tuple(lo[a] + int(nz[a][0]) for a in range(3)), tuple(lo[a] + int(nz[a][-1]) + 1 for a in range(3)))
        if n <= size:
            out.append((lo, hi))
            continue
        sub = flags[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        best = None
        for axis in range(3):
            ext = hi[axis] - lo[axis]
            if ext < 2:
                continue
            left = np.cumsum(sub.sum(axis=tuple(2 - a for a in range(3) if a != axis)))[:-1]
            chunks = -(-left // size) + -(-(n - left) // size)
            balance = np.abs(left - (math.ceil(n / size) // 2) * size)
            c = int(np.lexsort((balance, chunks))[0])
            key = (int(chunks[c]), -ext, int(balance[c]))
            if best is None or key < best[0]:
                best = (key, axis, c + 1)
        _, axis, cut = best
        mid_hi = list(hi)
        mid_hi[axis] = lo[axis] + cut
        mid_lo = list(lo)
        mid_lo[axis] = lo[axis] + cut
        stack.append((tuple(mid_lo), hi))
        stack.append((lo, tuple(mid_hi)))
    return sorted(out, key=lambda box: (box[0][2], box[0][1], box[0][0]))


def bin_slices(foot: np.ndarray, boxes: list[tuple[tuple, tuple]]) -> list[np.ndarray]:
    """The slices (sorted uint32 indices) whose footprint meets each box: ``foot`` (N, 6) holds each
    slice's inclusive block box (bx0, by0, bz0, bx1, by1, bz1), empty where bx0 > bx1.

    Boxes must not overlap. Footprints of at most 2 cells a side (nearly all) look their cells up
    in a map of chunk indices; the others are tested against every box."""
    foot = np.asarray(foot, dtype=np.int64).reshape(-1, 6)
    if not boxes:
        return []
    lo, hi = foot[:, :3], foot[:, 3:]
    ext = hi - lo + 1
    nonempty = np.all(ext >= 1, axis=1)
    small = nonempty & np.all(ext <= 2, axis=1)
    top = np.max([b[1] for b in boxes], axis=0)
    if nonempty.any():
        top = np.maximum(top, hi[nonempty].max(axis=0) + 1)
    cmap = np.full(tuple(int(v) for v in top[::-1]), -1, np.int32)
    for k, (blo, bhi) in enumerate(boxes):
        cmap[blo[2]:bhi[2], blo[1]:bhi[1], blo[0]:bhi[0]] = k
    ids = np.flatnonzero(small)
    lo_s, hi_s = lo[ids], hi[ids]
    looks = np.stack([cmap[tuple(np.minimum(lo_s[:, 2 - a] + d[2 - a], hi_s[:, 2 - a]) for a in range(3))]
                      for d in np.ndindex(2, 2, 2)], axis=1)
    uniform = np.all(looks == looks[:, :1], axis=1)
    chunk = [looks[uniform, 0]]
    owner = [ids[uniform]]
    mixed = np.unique(looks[~uniform].astype(np.int64) * len(foot) + ids[~uniform][:, None])
    chunk.append(mixed // len(foot))
    owner.append(mixed % len(foot))
    chunk, owner = np.concatenate(chunk), np.concatenate(owner)
    keep = chunk >= 0
    chunk, owner = chunk[keep], owner[keep]
    order = np.lexsort((owner, chunk))
    chunk, owner = chunk[order], owner[order]
    starts = np.searchsorted(chunk, np.arange(len(boxes) + 1))
    large = np.flatnonzero(nonempty & ~small)
    out = []
    for k, (blo, bhi) in enumerate(boxes):
        meets = np.ones(len(large), dtype=bool)
        for a in range(3):
            meets &= (lo[large, a] < bhi[a]) & (hi[large, a] >= blo[a])
        both = np.concatenate([owner[starts[k]:starts[k + 1]], large[meets]])
        out.append(np.sort(both).astype(np.uint32))
    return out


def run_parallel(workers: list, indices: Iterable[int], job: Callable) -> Iterator[tuple[int, object]]:
    """``(i, job(worker, i))`` for every index, in completion order, with one host thread per worker
    taking the next index when it is free (so faster devices take more chunks). At most one
    finished result per worker waits to be consumed. An exception in a job stops the others after
    their current job and is raised here; so does closing the iterator early."""
    indices = list(indices)
    if len(workers) == 1 or len(indices) <= 1:
        for i in indices:
            yield i, job(workers[0], i)
        return
    todo: queue.SimpleQueue = queue.SimpleQueue()
    for i in indices:
        todo.put(i)
    done: queue.Queue = queue.Queue(maxsize=len(workers))
    stop = threading.Event()
    finished = object()

    def put(item) -> None:
        while not stop.is_set():
            try:
                done.put(item, timeout=0.05)
                return
            except queue.Full:
                continue

    def work(worker) -> None:
        try:
            while not stop.is_set():
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    break
                put((i, job(worker, i)))
        except BaseException as exc:  # noqa: BLE001 (re-raised in the consumer)
            put(exc)
        finally:
            put(finished)

    threads = [threading.Thread(target=work, args=(w,), name=f"clvox-chunks-{k}", daemon=True)
               for k, w in enumerate(workers)]
    for t in threads:
        t.start()
    running = len(threads)
    try:
        while running:
            item = done.get()
            if item is finished:
                running -= 1
            elif isinstance(item, BaseException):
                raise item
            else:
                yield item
    finally:
        stop.set()
        for t in threads:
            while t.is_alive():
                try:
                    done.get(timeout=0.05)
                except queue.Empty:
                    pass
                t.join(timeout=0.05)


# --------------------------------------------------------------------------------------------
# Planning and assembly


@dataclass
class ChunkPlan:
    """The chunks of a grid. ``flags`` (cz, cy, cx): the blocks one run allocates (its pool order);
    ``marked``: the blocks a chunk allocates (those a fragment lands in, where the marking pass
    ran, else ``flags``); ``counts``: each pass's pixel counts of every slice over the whole grid;
    ``members[k][p]``: the slices chunk k rasterizes in pass p."""

    spec: GridSpec
    settings: RasterSettings
    flags: np.ndarray
    marked: np.ndarray
    exact: bool
    counts: list
    boxes: list
    members: list
    capacity: int
    live: int
    timings: dict = field(default_factory=dict)

    def meta(self) -> dict:
        return {"chunks": len(self.boxes), "chunk_capacity_blocks": self.capacity,
                "blocks_allocated": int(self.flags.sum()), "blocks_marked": int(self.marked.sum()),
                "marking_pass": self.exact,
                "slices_rasterized": self.live,
                "pixels_unchunked": int(sum(int(c.sum(dtype=np.uint64)) for c in self.counts)),
                "chunk_slices": int(sum(max(len(p) for p in m) for m in self.members)),
                **{f"time_{k}": v for k, v in self.timings.items()}}


def plan_chunks(engines: list, spec: GridSpec, budget: int | None, min_chunks: int | None = None) -> ChunkPlan:
    """Occupancy on the first device, with slice footprints or, where fragments extrapolate (their
    bound is loose), the marking pass; the chunk boxes (at least ``min_chunks``, default one per
    device) and each chunk's slices."""
    cap = min(chunk_capacity(e, spec, budget) for e in engines)
    eng = engines[0]
    lz = eng.lz
    exact = eng.settings.extrapolates
    times = StageTimes()
    n = len(eng.slices)
    cx, cy, cz = spec.coarse_shape
    with lz.stage(times, "occupancy"):
        occ = eng.occupancy(spec, footprint=not exact)
        flags = lz.read(occ["flags"], np.uint32, occ["cells"])
        counts = list(eng.pixel_counts())
        n_passes = len(counts)
        foot = (lz.read(occ["footprint"], np.int32, n_passes * n * 6).reshape(n_passes, n, 6) if not exact
                else np.empty((n_passes, n, 6), np.int32))
    for key in ("flags", "offsets", "footprint"):
        if key in occ:
            occ[key].release()
    flags = flags.reshape(cz, cy, cx).astype(bool)
    marked = flags
    if exact:
        with lz.stage(times, "mark"):
            marked, foot = eng.mark(spec)
    t0 = time.perf_counter()
    boxes = split_blocks(marked, cap, min_chunks or len(engines))
    per_pass = [bin_slices(f, boxes) for f in foot]
    members = [[p[k] for p in per_pass] for k in range(len(boxes))]
    chunk_boxes = [ChunkBox(k, lo, hi, spec, int(marked[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]].sum()),
                            len(np.unique(np.concatenate(members[k])))) for k, (lo, hi) in enumerate(boxes)]
    timings = {**times.seconds(), "plan": time.perf_counter() - t0}
    return ChunkPlan(spec, eng.settings, flags, marked, exact, counts, chunk_boxes, members, cap, occ["live"],
                      timings)


class DeviceRunner:
    """Runs chunks on the engines of this process, one host thread per device (:func:`run_parallel`).
    A runner has ``parts(plan, indices, bits)`` (``(box, grid)`` of each chunk, in completion
    order), ``devices`` (the device names) and ``exact_div`` (every device divides correctly
    rounded); :class:`clvox.voxelizer.cluster.ClusterRunner` runs them as Dask tasks."""

    def __init__(self, engines: list) -> None:
        self.engines = engines

    @property
    def devices(self) -> list[str]:
        return [e.rt.name for e in self.engines]

    @property
    def exact_div(self) -> bool:
        return all(e.exact_div for e in self.engines)

    def parts(self, plan: ChunkPlan, indices, bits: int | None = None) -> Iterator[tuple[ChunkBox, SparseGrid]]:
        for i, part in run_parallel(self.engines, indices, lambda eng, i: eng.run_chunk(plan, i, bits)):
            yield plan.boxes[i], part


def assemble(engines: list, plan: ChunkPlan, runner=None) -> SparseGrid:
    """The grid of every chunk, in the page table and pool order one run leaves: blocks allocated
    in coarse z-major order (``plan.flags``), compacted by :func:`compaction_order`. Each chunk's
    blocks are copied into place as it comes (:func:`clvox.types.grid.copy_blocks`: only written
    pages), so host memory holds the result and the chunks in flight. After the marking pass the
    kept blocks are known before any chunk runs, and each block goes straight to its final slot;
    otherwise blocks go to their allocation slot and are compacted at the end. ``runner``: where
    the chunks run (default: a :class:`DeviceRunner` of ``engines``)."""
    runner = runner or DeviceRunner(engines)
    spec, b = plan.spec, plan.spec.block_size
    cx, cy, cz = spec.coarse_shape
    t0 = time.perf_counter()
    flat = plan.flags.reshape(-1)
    alloc = np.flatnonzero(flat)
    n_alloc = len(alloc)
    slot = np.full(flat.size, -1, np.int64)
    if plan.exact:
        final_cells = alloc[compaction_order(plan.marked.reshape(-1)[alloc])]
        slot[final_cells] = np.arange(len(final_cells))
        n_slots = len(final_cells)
    else:
        slot[alloc] = np.arange(n_alloc)
        n_slots = n_alloc
    try:
        out = {k: aligned_zeros((n_slots, b, b, b) + tail, dt, 4096, huge=False)
               for k, (dt, tail) in POOL_LAYOUT.items()}
    except MemoryError:
        raise MemoryBudgetError(f"the {n_slots} blocks of {b}^3 voxels do not fit host memory; use "
                                f"clvox.voxelize_chunks to stream the chunks to files") from None
    kept = np.zeros(n_slots, bool)
    metas: dict = {}

    def place(box: ChunkBox, part: SparseGrid, fresh: bool) -> None:
        g = part.block_coords() + np.asarray(box.lo)
        r = slot[(g[:, 2] * cy + g[:, 1]) * cx + g[:, 0]]
        for name, arr in part.fields.items():
            if fresh:
                copy_blocks(out[name], r, arr)
            else:
                out[name][r] = arr
        kept[r] = True
        metas[box.index] = part.meta

    passes = len(plan.settings.pass_axes)
    engines[0].progress.expect(len(plan.boxes) * passes)
    for box, part in runner.parts(plan, range(len(plan.boxes))):
        place(box, part, True)
    bits = min((m.fixed_point_bits for m in metas.values()), default=fixed_point_bits(0))
    redo = sorted(i for i, m in metas.items() if m.fixed_point_bits != bits)
    engines[0].progress.expect(len(redo) * passes)
    for box, part in runner.parts(plan, redo, bits):
        place(box, part, False)
    t2 = time.perf_counter()
    if plan.exact:
        if not kept.all():
            raise DeviceError(f"{int((~kept).sum())} blocks the marking pass found got no fragment when composed")
    else:
        order = compaction_order(kept)
        moved = np.flatnonzero(order != np.arange(len(order)))
        for v in out.values():
            for new in moved:  # a hole: a dropped block, all zero
                copy_blocks(v, [new], v[order[new]:order[new] + 1])
            release_tail(v, len(order))
        final_cells = alloc[order]
    n_kept = len(final_cells)
    fields = {name: v[:n_kept] for name, v in out.items()}
    table = np.full(flat.size, -1, np.int32)
    table[final_cells] = np.arange(n_kept, dtype=np.int32)
    parts = list(metas.values())
    stats = VoxelizeStats.of("opencl", engines[0].rt.name, spec, len(engines[0].slices), plan.settings,
                             correctly_rounded_division=runner.exact_div,
                             devices=runner.devices, **plan.meta(), blocks_kept=n_kept,
                             fixed_point_bits=bits, max_hits=max((m.max_hits for m in parts), default=0),
                             chunks_rerun=len(redo))
    for key in ("fragments", "fragments_composed", "fragments_lost", "pixels"):
        setattr(stats, key, int(sum(getattr(m, key) for m in parts)))
    stats.times.update({"rasterize": sum(m.times["rasterize"] for m in parts),
                        "finalize": sum(m.times["finalize"] for m in parts), "chunks": t2 - t0,
                        "compact": time.perf_counter() - t2 + sum(m.times["compact"] for m in parts)})
    return SparseGrid(spec, table.reshape(cz, cy, cx), fields, stats)


class Chunks:
    """A planned chunked voxelization (:func:`voxelize_chunks`): ``spec`` the whole grid,
    ``boxes`` the chunks, ``meta`` the plan's figures; iterate it to voxelize the chunks."""

    def __init__(self, engines: list, plan: "ChunkPlan", runner=None) -> None:
        self._runner, self._plan = runner or DeviceRunner(engines), plan
        self.spec: GridSpec = plan.spec
        self.boxes: list[ChunkBox] = plan.boxes
        self.meta: dict = plan.meta()

    def __len__(self) -> int:
        return len(self.boxes)

    def close(self) -> None:
        """Free what the chunks hold on a cluster's workers (``client=``: the scattered slices and plan)."""
        close = getattr(self._runner, "close", None)
        if close is not None:
            close()

    def __iter__(self) -> Iterator[Chunk]:
        for box, part in self._runner.parts(self._plan, range(len(self.boxes))):
            yield Chunk(box, part)

    def save(self, directory, progress=None) -> dict:
        """Voxelize every chunk into ``directory`` (:func:`clvox.types.grid.save_parts`: one compact
        ``.npz`` per chunk, then ``grid.json``); ``progress(k, chunk, path)`` after each.
        :func:`clvox.types.grid.load_parts` joins them; returns the manifest."""
        chunks: list = []

        def parts():
            for chunk in self:
                chunks.append(chunk.box)
                yield chunk.box.lo, chunk.grid

        def report(k, part, path):
            if progress is not None:
                progress(k, Chunk(chunks[k], part), path)

        return save_parts(directory, self.spec, parts(), self.meta, report)
