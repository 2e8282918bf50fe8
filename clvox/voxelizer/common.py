"""What the voxelizer's builds share: the limits of a grid, the device memory a voxelization
needs (by buffer; checked before anything is allocated) and the page table of a compacted pool.

Memory (device bytes per pool voxel): hits 4, albedo 12, moments 24, density 4 (8 for the "last"
key plus 4 for its output). Chunked runs plan with the device's global memory less a sixteenth
(the driver, programs, fragmentation) and its largest allocation.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..checks import fmt_bytes
from ..errors import InputError, MemoryBudgetError
from ..types.grid import GridSpec
from ..types.raster import RasterSettings

SLICE_BYTES = 64  # centers 12, frames 36, yarn, radius, alpha, spacing 4 each
MAX_RASTER = 1 << 22  # raster pixels per axis: snapped coordinates stay far inside int32
MAX_QUAD_PIXELS = 1 << 15  # a slice quad's pixel box side: its pixel count fits a uint32
MAX_COORD_VOXELS = 1 << 22  # |world coordinate| / voxel size: float32 still resolves voxels
SPACING_TOLERANCE = 1.05  # slices this much further apart than ``spacing`` are refused (the arc table's error)
FOOTPRINT_BYTES = 32  # per slice and pass: its block box (chunked runs only)
SPACING_RATIO = 0.45  # slice spacing / voxel size a Scene is resampled at (bench/holes.py; docs/planning.md)
HOLE_FREE_RATIO = 0.5  # the largest slice spacing / voxel size measured hole-free (docs/accuracy.md)
POOL_LAYOUT = {"hits": (np.uint32, ()), "density": (np.float32, ()), "albedo": (np.float32, (3,)),
               "moments": (np.float32, (6,))}


def check_limits(spec: GridSpec, n_slices: int, max_radius: float, settings: RasterSettings) -> None:
    """:class:`InputError` where the grid of ``n_slices`` slices of radius at most ``max_radius``
    (world units) exceeds what the rasterizer resolves (raster size, float32 coordinates, quad
    size, page table, "last" order keys)."""
    s, h = settings.raster_scale, spec.voxel_size
    if max(spec.shape) * s >= MAX_RASTER:
        raise InputError(f"the raster of {max(spec.shape)} voxels x raster_scale {s} exceeds {MAX_RASTER} pixels "
                         f"per axis; use a coarser voxel_size or bounds=")
    coord = float(np.max(np.abs(np.concatenate([spec.lo, spec.hi]))))
    if coord / h >= MAX_COORD_VOXELS:
        raise InputError(f"voxel_size {h:g} is too fine for float32 world coordinates of magnitude {coord:g} "
                         f"(more than {MAX_COORD_VOXELS} voxels from the origin); translate the scene or "
                         f"use a coarser voxel_size")
    if n_slices:
        quad = 2.0 * math.sqrt(2.0) * float(max_radius) * s / h + 2
        if quad >= MAX_QUAD_PIXELS:
            raise InputError(f"slices of radius {float(max_radius):g} span {quad:.0f} raster pixels at "
                             f"voxel_size {h:g}, raster_scale {s}: more than {MAX_QUAD_PIXELS}")
    cx, cy, cz = spec.coarse_shape
    if cx * cy * cz >= 2**31:
        raise InputError(f"{cx}x{cy}x{cz} blocks exceed a page table of 2^31 cells; use a larger block_size")
    if settings.density == "last" and settings.order_limit(n_slices) > 2**32:
        raise InputError(f"{n_slices} slices x {settings.n_draws} draws x 2 triangles x "
                         f"{settings.samples_per_fragment_slot} samples exceed the 2^32 order keys of "
                         f"density='last'; use density='max' or 'mean', or fewer slices")


def slice_curvature(centers: np.ndarray, frames: np.ndarray, yarn: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """(N, 3) float32 curvature vectors dT/ds of the slices' yarns, as rasterize.cl's
    slice_curvature computes them: (T[s+1] - T[s-1]) / (spacing[s-1] + spacing[s]) over the
    neighbours on the same yarn within 1.5 spacings, one-sided where one is missing, 0 without
    either (the bend weight of density="coverage", docs/rasterization.md section 8)."""
    F = np.float32
    n = len(centers)
    d = centers[1:] - centers[:-1]
    lim = F(1.5) * spacing[:-1]
    link = ((yarn[:-1] == yarn[1:]) & (spacing[:-1] > 0)
            & (((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]) <= lim * lim))
    prev, nxt = np.zeros(n, bool), np.zeros(n, bool)
    prev[1:], nxt[:-1] = link, link
    f = frames[:, 2]
    f0 = np.where(prev[:, None], np.roll(f, 1, axis=0), f)
    f1 = np.where(nxt[:, None], np.roll(f, -1, axis=0), f)
    ds = np.where(prev, np.roll(spacing, 1), F(0)).astype(F) + np.where(nxt, spacing, F(0)).astype(F)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = (f1 - f0) / ds[:, None]
    return np.where(ds[:, None] > 0, k, F(0)).astype(F)


@dataclass
class MemoryEstimate:
    """Device bytes of a voxelization, by buffer (``parts``), and the largest single buffer."""

    parts: dict
    largest: tuple[str, int]

    @property
    def total(self) -> int:
        return int(sum(self.parts.values()))

    def describe(self) -> str:
        return ", ".join(f"{k} {fmt_bytes(v)}" for k, v in self.parts.items() if v)


def memory_estimate(spec: GridSpec, n_blocks: int, n_slices: int, settings: RasterSettings,
                    profile_shape=(1, 1), n_yarns: int = 1) -> MemoryEstimate:
    """The device bytes :func:`voxelize` needs for ``n_blocks`` allocated blocks of ``spec``."""
    cells = int(np.prod(spec.coarse_shape, dtype=np.int64))
    vox = n_blocks * spec.block_size**3
    n_passes = len(settings.pass_axes)
    th, tw = profile_shape
    buffers = {
        "pool density": vox * (8 if settings.density == "last" else 4),
        "pool density out": vox * 4 if settings.density == "last" else 0,
        "pool albedo": vox * 12,
        "pool moments": vox * 24,
        "pool hits": vox * 4,
    }
    parts = {
        "block pool": sum(buffers.values()),
        "page table": cells * (4 + 4 + 8),  # flags, table, scanned offsets
        "slices": n_slices * SLICE_BYTES,
        "pixel counts": n_slices * (4 * n_passes + 8) + 8,
        "profile": th * tw * 16 + n_yarns * 12,
        "block stats": n_blocks * 4,
    }
    largest = max(buffers.items(), key=lambda kv: kv[1])
    if cells * 8 > largest[1]:
        largest = ("page table offsets", cells * 8)
    return MemoryEstimate(parts, largest)


def check_memory(est: MemoryEstimate, spec: GridSpec, n_blocks: int, budget: int | None, device_limits) -> None:
    what = (f"{n_blocks} blocks of {spec.block_size}^3 voxels at voxel_size {spec.voxel_size:g} "
            f"(grid {spec.shape[0]}x{spec.shape[1]}x{spec.shape[2]})")
    hint = "use a coarser voxel_size, a smaller block_size, bounds= to voxelize part of the scene"
    if budget is not None and est.total > budget:
        raise MemoryBudgetError(
            f"voxelize needs {est.total} bytes ({fmt_bytes(est.total)}) for {what}: {est.describe()}; "
            f"memory_budget is {budget} bytes ({fmt_bytes(budget)}); {hint}, or voxel_size=None with the "
            f"budget to size the grid automatically")
    if device_limits is not None:
        name, global_mem, max_alloc = device_limits
        if est.total > global_mem:
            raise MemoryBudgetError(
                f"voxelize needs {est.total} bytes ({fmt_bytes(est.total)}) for {what}: {est.describe()}; "
                f"{name} has {global_mem} bytes ({fmt_bytes(global_mem)}) of global memory; {hint}")
        if est.largest[1] > max_alloc:
            raise MemoryBudgetError(
                f"voxelize needs a {est.largest[0]} buffer of {est.largest[1]} bytes ({fmt_bytes(est.largest[1])}) "
                f"for {what}; {name} allocates at most {max_alloc} bytes ({fmt_bytes(max_alloc)}) at once; {hint}")


def usable_memory(global_mem: int) -> int:
    """Device memory a chunked run plans for: all but a sixteenth (the driver, programs,
    fragmentation)."""
    return global_mem - global_mem // 16


def fits_one_run(engine, est: MemoryEstimate, budget: int | None) -> bool:
    _, global_mem, max_alloc = engine.limits
    limit = usable_memory(global_mem) if budget is None else min(budget, usable_memory(global_mem))
    return est.total <= limit and est.largest[1] <= max_alloc


def chunk_capacity(engine, spec: GridSpec, budget: int | None) -> int:
    """The most allocated blocks one chunk may hold on ``engine``'s device within ``budget``, beside
    the slices, pixel counts, page table and slice footprints; raises :class:`MemoryBudgetError`
    when not one block fits."""
    fixed = engine.memory(spec, 0)
    check_memory(fixed, spec, 0, budget, engine.limits)
    name, global_mem, max_alloc = engine.limits
    limit = usable_memory(global_mem) if budget is None else min(budget, usable_memory(global_mem))
    foot = len(engine.slices) * len(engine.settings.pass_axes) * FOOTPRINT_BYTES
    base = fixed.total + foot
    per_block = engine.memory(spec, 1).total - fixed.total
    largest = 24 * spec.block_size**3  # the moments buffer, the pool's largest
    what = f"blocks of {spec.block_size}^3 voxels at voxel_size {spec.voxel_size:g}"
    if largest > max_alloc:
        raise MemoryBudgetError(f"voxelize needs a pool moments buffer of {largest} bytes ({fmt_bytes(largest)}) for "
                                f"one block of {spec.block_size}^3 voxels; {name} allocates at most {max_alloc} bytes "
                                f"({fmt_bytes(max_alloc)}) at once; use a smaller block_size")
    cap = min((limit - base) // per_block, max_alloc // largest)
    if cap < 1:
        raise MemoryBudgetError(
            f"voxelize in chunks needs {base + per_block} bytes ({fmt_bytes(base + per_block)}) for one block of "
            f"{what}: {fixed.describe()}, slice footprints {fmt_bytes(foot)}, "
            f"{fmt_bytes(per_block)} per block; "
            + (f"memory_budget is {budget} bytes ({fmt_bytes(budget)})" if budget is not None and budget < limit
               else f"{name} has {limit} bytes ({fmt_bytes(limit)}) to plan with")
            + "; use a coarser voxel_size, a smaller block_size, or fewer slices")
    return int(cap)


def empty_fields(block_size: int) -> dict:
    """The fields of a grid without blocks: density, albedo, moments (float32) and hits (uint32)."""
    b = block_size
    return {name: np.zeros((0, b, b, b) + tail, dtype) for name, (dtype, tail) in POOL_LAYOUT.items()}


def compact_table(table: np.ndarray, order: np.ndarray, n_blocks: int) -> np.ndarray:
    """A page table of ``n_blocks`` allocated blocks renumbered to the compacted pool whose block j
    was block ``order[j]``; dropped blocks (and anything negative) become -1."""
    remap = np.full(max(1, n_blocks), -1, np.int32)
    remap[order] = np.arange(len(order), dtype=np.int32)
    return np.where(table >= 0, remap[np.maximum(table, 0)], -1).astype(np.int32)


class PassCounter:
    """Rasterization passes done and planned, reported to ``callback(done, total)`` (thread-safe:
    chunks on several devices report from their threads)."""

    def __init__(self, callback: Callable[[int, int], None] | None = None) -> None:
        self.callback, self.done, self.total = callback, 0, 0
        self._lock = threading.Lock()

    @property
    def reporting(self) -> bool:
        return self.callback is not None

    def expect(self, passes: int) -> None:
        with self._lock:
            self.total += passes

    def step(self) -> None:
        if self.callback is None:
            return
        with self._lock:
            self.done += 1
            self.callback(self.done, max(self.done, self.total))
