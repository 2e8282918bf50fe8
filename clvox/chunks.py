"""Chunks of a voxelization: block-aligned sub-boxes of a grid, the slices each one needs, and
running them on several devices (used by :func:`clvox.voxelize` and :func:`clvox.voxelize_chunks`).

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
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, NamedTuple

import numpy as np

from .types.grid import GridSpec, SparseGrid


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
