"""Sparse voxelization of slices (paper sections 3.3-3.5): occupancy, allocation, scan conversion.

Pipeline (``backend="opencl"``; kernels/occupancy.cl, kernels/rasterize.cl):

1. occupancy: per slice and pass, flags on every block its fragments can land in and the pixel
   count of its quad (0 where no fragment can reach the grid: culled slices cost nothing later);
   an exclusive scan of the flags gives the page table (blocks in coarse z-major order) and the
   number of blocks to allocate.
2. memory check: the bytes every buffer needs are computed before the pool is allocated; over
   ``memory_budget`` or the device's limits the grid is voxelized in chunks (below), or with
   ``chunked=False`` it raises :class:`MemoryBudgetError` (with ``voxel_size=None``, the finest
   voxel size that fits one run is searched with occupancy runs alone).
3. rasterization: per pass, a scan of the pixel counts numbers every pixel; work-items take equal
   runs of pixels and compose fragments into the pool with 32-bit (and for "last" 64-bit)
   atomics. If some voxel got more fragments than the fixed-point sums hold, the pass runs again
   with fewer fraction bits (the counts are exact, so this is decided once).
4. compaction: sums become means in place on the device (voxels without a hit are not touched),
   blocks without a hit are dropped, the kept ones beyond the new count fill the holes
   (:func:`clvox.grid.compaction_order`), and the kept blocks are the grid's pool.

Tunables, chosen per device (``_Tuning``): work-group sizes (GPU 128 for the rasterizer, 256 for
scans and reductions; CPU 64), pixels per rasterizer work-item (GPU 8, CPU 64: the CPU amortises
the per-slice setup over longer runs, the GPU wants many short items), scan items per work-item
(16) and the largest launch (2^24 work-items; bigger passes loop).

Memory (device bytes per pool voxel): hits 4, albedo 12, moments 24, density 4 (8 for the "last"
key plus 4 for its output). On a device sharing host memory (PoCL) the pool buffers wrap host
arrays, so the result costs no second copy; on a GPU the kept blocks are copied back by runs.

Chunks (grids larger than a device; :mod:`clvox.chunks`). When the pool does not fit
``memory_budget`` or the device (its global memory less a sixteenth, its largest allocation),
the grid is voxelized in chunks: block-aligned boxes of at most as many blocks as fit beside the
slices. Planning, on the first device: the occupancy gives each slice's block footprint per pass;
where fragments extrapolate (multisampled "center") its bound is loose (a slice edge-on to a pass
reaches far along its plane: 4-9x the blocks fragments land in, measured), so a marking pass
(stage 3 without composition, 1/12 to 1/5 of its time here) finds the blocks fragments land in
and each slice's box of them. The blocks are split into boxes, each slice binned to the boxes its footprint
meets. Each chunk then runs stages 3-4 on the whole grid's raster (so every snapped coordinate,
order key and voxel index is the unchunked run's) with a page table that marks the other chunks'
blocks -2 (skipped) and pixel counts zeroed for the slices it does not need. Every voxel is
composed by one chunk from the same fragments, so chunked results are bit-identical to one run:
:func:`voxelize` places each chunk's blocks in the unchunked run's page table and pool order, and
reruns the chunks whose fixed-point bits exceed another chunk's (a voxel of over 65535 fragments).
:func:`voxelize_chunks` streams the parts instead (host memory: a part per device in flight).
With several devices (``devices=``) each gets its own runtime and a host thread that takes the
next chunk when its device is free; a grid that fits one device is split into one chunk per
device. docs/scaling.md has the measurements.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
import threading
from typing import Callable, Iterator

import numpy as np

from .chunks import Chunk, ChunkBox, bin_slices, run_parallel, split_blocks
from .errors import DeviceError, InputError, MemoryBudgetError
from .grid import GridSpec, SparseGrid, compaction_order, copy_blocks, save_parts
from .raster import PassRaster, RasterSettings, fixed_point_bits, fixed_point_headroom, rerun_bits
from .scene import Scene
from .slices import Slices, make_slices

BACKENDS = ("opencl", "numpy", "gl", "gl-buffer", "gl-bindless")
AUTO_BLOCK_SIZES = (8, 16, 32, 64)
SLICE_BYTES = 64  # centers 12, frames 36, yarn, radius, alpha, spacing 4 each
MAX_RASTER = 1 << 22  # raster pixels per axis: snapped coordinates stay far inside int32
MAX_QUAD_PIXELS = 1 << 15  # a slice quad's pixel box side: its pixel count fits a uint32
SPACING_TOLERANCE = 1.05  # slices this much further apart than ``spacing`` are refused (the arc table's error)
MAX_COORD_VOXELS = 1 << 22  # |world coordinate| / voxel size: float32 still resolves voxels


def voxelize(scene_or_slices, voxel_size: float | None, *, block_size: int | None = 32, msaa: int = 8,
             interpolation: str = "centroid", axes: str = "xyz", raster_scale: int = 1, density: str = "last",
             bounds=None, memory_budget: int | None = None, spacing: float | None = None, backend: str = "opencl",
             device=None, devices=None, chunked: bool = True,
             progress: Callable[[int, int], None] | None = None) -> SparseGrid:
    """Voxelize the slices of a scene into a page-table sparse grid.

    ``scene_or_slices``: a :class:`Scene` (resampled with :func:`make_slices` defaults) or
    :class:`Slices`. ``spacing`` (world units): the largest slice spacing; a Scene is resampled at
    it, Slices further apart are refused (they leave holes; :func:`clvox.plan` chooses it).
    ``voxel_size``: world units, or ``None`` to pick the finest voxel size whose
    voxelization fits ``memory_budget``. ``block_size``: voxels per block side (a power of two),
    or ``None`` to pick the one needing the least memory among 8, 16, 32, 64.

    Rasterization (docs/rasterization.md): each slice quad is rasterized along every pass axis in
    ``axes`` (distinct letters of "xyz", in submission order, or ``"dominant"``: only along the
    axis of its largest projected area) onto a raster of pixel size voxel_size / ``raster_scale``,
    with ``msaa`` (1, 4, 8, 16) samples per pixel; attributes are taken at the pixel centre
    (``interpolation="center"``, GL's default and the paper's), at the centroid of the covered
    samples (``"centroid"``, the default: docs/accuracy.md measured that multisampled
    ``"center"`` writes voxels off the yarn on nearly edge-on slices, the paper's Fig. 7, and
    allocates several times the blocks it keeps, at the same cost) or at every covered sample
    (``"sample"``). ``density``: ``"last"`` (the
    latest fragment in GL submission order wins, the paper's rule), ``"max"`` or ``"mean"``.

    ``bounds=(lo, hi)`` voxelizes only that world box (slices outside it are culled); the default
    is the slices' bounds plus one voxel. ``memory_budget``: bytes of device memory the
    voxelization may use (all buffers, per device). ``backend``: ``"opencl"`` (on ``device``, or
    on every device of ``devices``: ``"all"``, a spec matching several such as ``"nvidia"``, or a
    list of specs, see :func:`clvox.cl.select_devices`), ``"numpy"`` (the reference; small scenes
    only), or ``"gl"`` (the paper's OpenGL pipeline, clvox.gl.voxelize; ``"gl-buffer"`` /
    ``"gl-bindless"`` pick its pool layout).

    A pool larger than the budget or the device is voxelized in chunks of blocks that fit (the
    module docstring; the result is bit-identical to one run), as is any grid on several devices;
    ``chunked=False`` (one device) raises :class:`MemoryBudgetError` saying how much is needed
    instead, as every backend but ``"opencl"`` does. The whole result is held in host memory: for
    grids larger than that, use :func:`voxelize_chunks`.

    Returns a :class:`SparseGrid` with fields density, albedo, moments and hits, holding only the
    blocks some fragment hit; ``grid.meta`` records the settings and counts (fragments, blocks
    allocated and kept, ...) and the seconds each stage took. In a chunked run (``chunks``)
    ``pixels`` and ``fragments`` count the chunks' work (a slice is rasterized for each chunk its
    footprint meets), ``pixels_unchunked`` what one run rasterizes; ``blocks_marked`` and
    ``marking_pass`` tell whether the marking pass ran and what it found.

    ``progress(done, total)``, when given, is called after each rasterization pass of the OpenCL
    backend (``total``: passes of every run and chunk planned so far; a rerun adds its passes).
    """
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density)
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if devices is not None and backend != "opencl":
        raise InputError(f"devices= needs backend='opencl', got backend={backend!r}")
    budget = _check_budget(memory_budget)
    if block_size is not None:
        GridSpec((0, 0, 0), 1.0, (1, 1, 1), block_size)  # validates the block size
    engines = None
    if backend == "opencl":
        engines = _opencl_engines(scene_or_slices, settings, device, devices, spacing)
        counter = PassCounter(progress)
        for e in engines:
            e.progress = counter
        engine = engines[0]
        slices = engine.slices
    else:
        slices = _as_slices(scene_or_slices, backend, device, spacing)
    lo, hi, pad = _box(slices, bounds)
    if backend == "numpy":
        engine = _NumpyEngine(slices, settings)
    elif backend.startswith("gl"):
        from .gl.voxelize import GLEngine

        engine = GLEngine(slices, settings, device, layout=backend[3:] or "auto")
    if voxel_size is None:
        if budget is None:
            raise InputError("voxel_size=None (automatic sizing) needs a memory_budget in bytes")
        spec = _auto_spec(engine, lo, hi, pad, block_size, budget)
    else:
        spec = _grid_spec(engine, lo, hi, pad, _check_voxel_size(voxel_size), block_size)
    _check_limits(spec, slices, settings)
    if engines is None:
        return engine.run(spec, budget)
    if len(engines) == 1:
        grid = engine.run(spec, budget, chunked=chunked)
        if grid is not None:
            return grid
    elif not chunked:
        raise InputError(f"chunked=False needs one device; devices= names {len(engines)}")
    return _assemble(engines, _plan_chunks(engines, spec, budget))


def voxelize_chunks(scene_or_slices, voxel_size: float, *, block_size: int | None = 32, msaa: int = 8,
                    interpolation: str = "centroid", axes: str = "xyz", raster_scale: int = 1, density: str = "last",
                    bounds=None, memory_budget: int | None = None, device=None, devices=None) -> "Chunks":
    """Plan a chunked OpenCL voxelization (arguments as :func:`voxelize`): runs the occupancy
    stage (and the marking pass where fragments extrapolate, see the module docstring) on the
    first device and splits the blocks into chunks that fit ``memory_budget`` and every device,
    at least one chunk per device.

    Iterating the returned :class:`Chunks` voxelizes the chunks, on every device of ``devices``
    at once, and yields each as a :class:`clvox.chunks.Chunk` ``(box, grid)`` when it is done
    (in completion order): ``grid`` is the :class:`SparseGrid` of the sub-box ``box.spec``, equal
    to that box of :func:`voxelize`'s grid, except that its fixed-point bits
    (``grid.meta["fixed_point_bits"]``) are its own: they differ only where some voxel of another
    chunk receives more than 65535 fragments. Only the chunks in flight are held in memory, so the
    grid may exceed host memory: :meth:`Chunks.save` streams them into a directory.
    """
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density)
    budget = _check_budget(memory_budget)
    engines = _opencl_engines(scene_or_slices, settings, device, devices)
    lo, hi, pad = _box(engines[0].slices, bounds)
    spec = _grid_spec(engines[0], lo, hi, pad, _check_voxel_size(voxel_size), block_size)
    _check_limits(spec, engines[0].slices, settings)
    return Chunks(engines, _plan_chunks(engines, spec, budget))


class Chunks:
    """A planned chunked voxelization (:func:`voxelize_chunks`): ``spec`` the whole grid,
    ``boxes`` the chunks, ``meta`` the plan's figures; iterate it to voxelize the chunks."""

    def __init__(self, engines: list, plan: "_ChunkPlan") -> None:
        self._engines, self._plan = engines, plan
        self.spec: GridSpec = plan.spec
        self.boxes: list[ChunkBox] = plan.boxes
        self.meta: dict = plan.meta()

    def __len__(self) -> int:
        return len(self.boxes)

    def __iter__(self) -> Iterator[Chunk]:
        for box, part in _chunk_parts(self._engines, self._plan, range(len(self.boxes))):
            yield Chunk(box, part)

    def save(self, directory, progress=None) -> dict:
        """Voxelize every chunk into ``directory`` (:func:`clvox.grid.save_parts`: one compact
        ``.npz`` per chunk, then ``grid.json``); ``progress(k, chunk, path)`` after each.
        :func:`clvox.grid.load_parts` joins them; returns the manifest."""
        chunks: list = []

        def parts():
            for chunk in self:
                chunks.append(chunk.box)
                yield chunk.box.lo, chunk.grid

        def report(k, part, path):
            if progress is not None:
                progress(k, Chunk(chunks[k], part), path)

        return save_parts(directory, self.spec, parts(), self.meta, report)


# --------------------------------------------------------------------------------------------
# Arguments


def _check_budget(budget) -> int | None:
    if budget is None:
        return None
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer, float)) or not budget > 0 \
            or not math.isfinite(budget):
        raise InputError(f"memory_budget must be a positive number of bytes, got {budget!r}")
    return int(budget)


def _check_voxel_size(h) -> float:
    try:
        h = float(h)
    except (TypeError, ValueError):
        raise InputError(f"voxel_size must be a positive number (world units) or None, got {h!r}") from None
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"voxel_size must be a positive number (world units) or None, got {h!r}")
    return h


def _as_slices(obj, backend: str, device, spacing) -> Slices:
    if isinstance(obj, Slices):
        # make_slices' 16-chord arc table places samples up to ~2 % further apart than asked on
        # gentle curves, more on sharp ones (Plan.make_slices resamples until they fit)
        if spacing is not None and len(obj) and float(obj.spacing.max()) > SPACING_TOLERANCE * float(spacing):
            raise InputError(f"these slices are up to {float(obj.spacing.max()):g} apart, more than spacing "
                             f"{float(spacing):g}: resample with make_slices(scene, spacing={float(spacing):g})")
        return obj
    if isinstance(obj, Scene):
        return make_slices(obj, spacing=spacing, backend="numpy" if backend == "numpy" else "opencl", device=device)
    raise InputError(f"voxelize needs a clvox.Scene or clvox.Slices, got {type(obj).__name__}")


def _opencl_engines(scene_or_slices, settings: RasterSettings, device, devices, spacing=None) -> list:
    """One OpenCL engine per device: ``device`` alone, or each of ``devices`` (a device named twice
    gets a runtime of its own)."""
    if devices is None:
        return [_OpenCLEngine(_as_slices(scene_or_slices, "opencl", device, spacing), settings, device)]
    if device is not None:
        raise InputError("give device= or devices=, not both")
    from .cl import Runtime, get_runtime, select_devices

    runtimes, seen = [], set()
    for d in select_devices(devices):
        rt = get_runtime(d)
        if id(rt) in seen:
            rt = Runtime.create(rt.device)
        seen.add(id(rt))
        runtimes.append(rt)
    slices = _as_slices(scene_or_slices, "opencl", runtimes[0], spacing)
    if len(runtimes) > 1:
        slices.to_host()  # every other device uploads from the host copy, from its own thread
    engines = [_OpenCLEngine(slices, settings, rt, upload=k > 0) for k, rt in enumerate(runtimes)]
    for k, eng in enumerate(engines):
        eng.index = k
    return engines


def _grid_spec(engine, lo, hi, pad: int, h: float, block_size: int | None) -> GridSpec:
    """The grid of voxel size h over [lo, hi]; ``block_size=None``: the block size of least memory."""
    if block_size is None:
        specs = [GridSpec.from_bounds(lo, hi, h, b, pad) for b in AUTO_BLOCK_SIZES]
        return min(specs, key=lambda s: (engine.memory(s, engine.count_blocks(s)).total, -s.block_size))
    return GridSpec.from_bounds(lo, hi, h, block_size, pad)


def _box(slices: Slices, bounds):
    """(lo, hi, pad_voxels) of the grid: the slices' bounds padded by a voxel, or ``bounds`` as given."""
    if bounds is None:
        lo, hi = slices.bounds()
        return lo, hi, 1
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    except (TypeError, ValueError):
        raise InputError(f"bounds must be (lo, hi), two 3-vectors of world coordinates, got {bounds!r}") from None
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InputError(f"bounds must be (lo, hi), two finite 3-vectors, got {bounds!r}")
    if np.any(hi <= lo):
        raise InputError(f"bounds must have lo < hi on every axis, got lo {lo.tolist()}, hi {hi.tolist()}")
    return lo, hi, 0


def _check_limits(spec: GridSpec, slices: Slices, settings: RasterSettings) -> None:
    s, h = settings.raster_scale, spec.voxel_size
    if max(spec.shape) * s >= MAX_RASTER:
        raise InputError(f"the raster of {max(spec.shape)} voxels x raster_scale {s} exceeds {MAX_RASTER} pixels "
                         f"per axis; use a coarser voxel_size or bounds=")
    coord = float(np.max(np.abs(np.concatenate([spec.lo, spec.hi]))))
    if coord / h >= MAX_COORD_VOXELS:
        raise InputError(f"voxel_size {h:g} is too fine for float32 world coordinates of magnitude {coord:g} "
                         f"(more than {MAX_COORD_VOXELS} voxels from the origin); translate the scene or "
                         f"use a coarser voxel_size")
    if len(slices):
        quad = 2.0 * math.sqrt(2.0) * float(slices.radius.max()) * s / h + 2
        if quad >= MAX_QUAD_PIXELS:
            raise InputError(f"slices of radius {float(slices.radius.max()):g} span {quad:.0f} raster pixels at "
                             f"voxel_size {h:g}, raster_scale {s}: more than {MAX_QUAD_PIXELS}")
    cx, cy, cz = spec.coarse_shape
    if cx * cy * cz >= 2**31:
        raise InputError(f"{cx}x{cy}x{cz} blocks exceed a page table of 2^31 cells; use a larger block_size")
    if settings.density == "last" and settings.order_limit(len(slices)) > 2**32:
        raise InputError(f"{len(slices)} slices x {settings.n_draws} draws x 2 triangles x "
                         f"{settings.samples_per_fragment_slot} samples exceed the 2^32 order keys of "
                         f"density='last'; use density='max' or 'mean', or fewer slices")


# --------------------------------------------------------------------------------------------
# Memory


@dataclass
class MemoryEstimate:
    """Device bytes of a voxelization, by buffer (``parts``), and the largest single buffer."""

    parts: dict
    largest: tuple[str, int]

    @property
    def total(self) -> int:
        return int(sum(self.parts.values()))

    def describe(self) -> str:
        return ", ".join(f"{k} {_fmt_bytes(v)}" for k, v in self.parts.items() if v)


def _fmt_bytes(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{int(n)} B"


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


def allocated_blocks(slices: Slices, specs, *, msaa: int = 8, interpolation: str = "centroid", axes: str = "xyz",
                     raster_scale: int = 1, density: str = "last", backend: str = "opencl", device=None) -> list[int]:
    """Blocks :func:`voxelize` allocates for ``slices`` on each grid of ``specs`` (one occupancy run
    each; empty blocks are dropped only later): with :func:`memory_estimate`, the bytes it needs."""
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density)
    engine = _NumpyEngine(slices, settings) if backend == "numpy" else _OpenCLEngine(slices, settings, device)
    counts = []
    for spec in specs:
        _check_limits(spec, slices, settings)
        counts.append(engine.count_blocks(spec))
    return counts


def _check_memory(est: MemoryEstimate, spec: GridSpec, n_blocks: int, budget: int | None, device_limits) -> None:
    what = (f"{n_blocks} blocks of {spec.block_size}^3 voxels at voxel_size {spec.voxel_size:g} "
            f"(grid {spec.shape[0]}x{spec.shape[1]}x{spec.shape[2]})")
    hint = "use a coarser voxel_size, a smaller block_size, bounds= to voxelize part of the scene"
    if budget is not None and est.total > budget:
        raise MemoryBudgetError(
            f"voxelize needs {est.total} bytes ({_fmt_bytes(est.total)}) for {what}: {est.describe()}; "
            f"memory_budget is {budget} bytes ({_fmt_bytes(budget)}); {hint}, or voxel_size=None with the "
            f"budget to size the grid automatically")
    if device_limits is not None:
        name, global_mem, max_alloc = device_limits
        if est.total > global_mem:
            raise MemoryBudgetError(
                f"voxelize needs {est.total} bytes ({_fmt_bytes(est.total)}) for {what}: {est.describe()}; "
                f"{name} has {global_mem} bytes ({_fmt_bytes(global_mem)}) of global memory; {hint}")
        if est.largest[1] > max_alloc:
            raise MemoryBudgetError(
                f"voxelize needs a {est.largest[0]} buffer of {est.largest[1]} bytes ({_fmt_bytes(est.largest[1])}) "
                f"for {what}; {name} allocates at most {max_alloc} bytes ({_fmt_bytes(max_alloc)}) at once; {hint}")


FOOTPRINT_BYTES = 32  # per slice and pass: its block box (chunked runs only)


def _usable_memory(global_mem: int) -> int:
    """Device memory a chunked run plans for: all but a sixteenth (the driver, programs,
    fragmentation)."""
    return global_mem - global_mem // 16


def _fits_one_run(engine, est: MemoryEstimate, budget: int | None) -> bool:
    _, global_mem, max_alloc = engine.limits
    limit = _usable_memory(global_mem) if budget is None else min(budget, _usable_memory(global_mem))
    return est.total <= limit and est.largest[1] <= max_alloc


def _chunk_capacity(engine, spec: GridSpec, budget: int | None) -> int:
    """The most allocated blocks one chunk may hold on ``engine``'s device within ``budget``, beside
    the slices, pixel counts, page table and slice footprints; raises :class:`MemoryBudgetError`
    when not one block fits."""
    fixed = engine.memory(spec, 0)
    _check_memory(fixed, spec, 0, budget, engine.limits)
    name, global_mem, max_alloc = engine.limits
    limit = _usable_memory(global_mem) if budget is None else min(budget, _usable_memory(global_mem))
    foot = len(engine.slices) * len(engine.settings.pass_axes) * FOOTPRINT_BYTES
    base = fixed.total + foot
    per_block = engine.memory(spec, 1).total - fixed.total
    largest = 24 * spec.block_size**3  # the moments buffer, the pool's largest
    what = f"blocks of {spec.block_size}^3 voxels at voxel_size {spec.voxel_size:g}"
    if largest > max_alloc:
        raise MemoryBudgetError(f"voxelize needs a pool moments buffer of {largest} bytes ({_fmt_bytes(largest)}) for "
                                f"one block of {spec.block_size}^3 voxels; {name} allocates at most {max_alloc} bytes "
                                f"({_fmt_bytes(max_alloc)}) at once; use a smaller block_size")
    cap = min((limit - base) // per_block, max_alloc // largest)
    if cap < 1:
        raise MemoryBudgetError(
            f"voxelize in chunks needs {base + per_block} bytes ({_fmt_bytes(base + per_block)}) for one block of "
            f"{what}: {fixed.describe()}, slice footprints {_fmt_bytes(foot)}, "
            f"{_fmt_bytes(per_block)} per block; "
            + (f"memory_budget is {budget} bytes ({_fmt_bytes(budget)})" if budget is not None and budget < limit
               else f"{name} has {limit} bytes ({_fmt_bytes(limit)}) to plan with")
            + "; use a coarser voxel_size, a smaller block_size, or fewer slices")
    return int(cap)


def _auto_spec(engine, lo, hi, pad: int, block_size: int | None, budget: int) -> GridSpec:
    """The finest voxel size (and block size, if ``block_size`` is None) that fits ``budget``.

    Each trial is one occupancy run (blocks allocated -> bytes). Per block size: a bracket
    [fits, does not fit] of voxel sizes is found from a dense-grid guess by factors of 4, then
    narrowed to 1 % by a secant step on log(bytes) against log(voxel size), kept at least a tenth
    of the bracket away from its ends (bytes are a step function of the voxel size, not strictly
    monotonic, so the result is the finest fitting size found, typically in 6-10 trials).
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    extent = np.maximum(hi - lo, 1e-12 * max(1.0, float(np.max(np.abs(hi)))))
    best = None
    for b in sorted(AUTO_BLOCK_SIZES if block_size is None else (block_size,), reverse=True):
        tried = {}

        def need(h: float) -> float:
            """Bytes needed at voxel size h (inf where the grid is invalid or over a device limit)."""
            if h not in tried:
                try:
                    spec = GridSpec.from_bounds(lo, hi, h, b, pad)
                    _check_limits(spec, engine.slices, engine.settings)
                except InputError:
                    tried[h] = (math.inf, None)
                    return math.inf
                est = engine.memory(spec, 0)
                if engine.within(est, budget):
                    est = engine.memory(spec, engine.count_blocks(spec))
                tried[h] = (est.total if engine.within(est, budget) or est.total > budget else math.inf, spec)
            return tried[h][0]

        per_voxel = memory_estimate(GridSpec((0, 0, 0), 1.0, (1, 1, 1), b), 1, 0, engine.settings).parts["block pool"]
        h = float(np.cbrt(np.prod(extent) * per_voxel / b**3 / budget))
        h = max(h, float(np.max(extent)) / MAX_RASTER)
        h_fit = h_fail = None
        for _ in range(40):
            if need(h) <= budget:
                h_fit = h
                if h_fail is not None:
                    break
                h /= 4.0
            else:
                h_fail = h
                if h_fit is not None:
                    break
                h *= 4.0
        if h_fit is None:
            continue
        if h_fail is None:
            h_fail = h_fit / 4.0
        while h_fit / h_fail > 1.01:
            n_fit, n_fail = need(h_fit), need(h_fail)
            lf, lg = math.log(h_fail), math.log(h_fit)
            t = 0.5
            if math.isfinite(n_fail) and n_fail > n_fit > 0:
                # log(bytes) linear in log(h) through both ends: where does it meet the budget?
                t = (math.log(n_fail) - math.log(budget)) / (math.log(n_fail) - math.log(n_fit))
            t = min(0.9, max(0.1, t))
            mid = math.exp(lf + t * (lg - lf))
            if need(mid) <= budget:
                h_fit = mid
            else:
                h_fail = mid
        spec_fit = tried[h_fit][1]
        if best is None or spec_fit.voxel_size < best.voxel_size:
            best = spec_fit
    if best is None:
        raise MemoryBudgetError(f"no voxel size fits memory_budget {budget} bytes ({_fmt_bytes(budget)}) even for a "
                                f"grid of one block; the slices alone need {len(engine.slices) * SLICE_BYTES} bytes")
    return best


# --------------------------------------------------------------------------------------------
# Chunks


@dataclass
class _ChunkPlan:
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


def _plan_chunks(engines: list, spec: GridSpec, budget: int | None) -> _ChunkPlan:
    """Occupancy on the first device, with slice footprints or, where fragments extrapolate (their
    bound is loose), the marking pass; the chunk boxes (at least one per device) and each chunk's
    slices."""
    cap = min(_chunk_capacity(e, spec, budget) for e in engines)
    eng = engines[0]
    cl, q = eng.cl, eng.rt.queue
    exact = eng.settings.extrapolates
    t0 = time.perf_counter()
    occ = eng.occupancy(spec, footprint=not exact)
    cx, cy, cz = spec.coarse_shape
    flags = np.empty(occ["cells"], np.uint32)
    cl.enqueue_copy(q, flags, occ["flags"])
    n = len(eng.slices)
    counts = [np.zeros(n, np.uint32) for _ in eng.settings.pass_axes]
    foot = np.empty((len(counts), n, 6), np.int32)
    if n:
        for c, buf in zip(counts, eng._counts):
            cl.enqueue_copy(q, c, buf)
        if not exact:
            cl.enqueue_copy(q, foot, occ["footprint"])
    q.finish()
    for key in ("flags", "offsets", "footprint"):
        if key in occ:
            occ[key].release()
    flags = flags.reshape(cz, cy, cx).astype(bool)
    t1 = time.perf_counter()
    marked = flags
    if exact:
        marked, foot = eng.mark(spec)
    t2 = time.perf_counter()
    boxes = split_blocks(marked, cap, len(engines))
    per_pass = [bin_slices(f, boxes) for f in foot]
    members = [[p[k] for p in per_pass] for k in range(len(boxes))]
    chunk_boxes = [ChunkBox(k, lo, hi, spec, int(marked[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]].sum()),
                            len(np.unique(np.concatenate(members[k])))) for k, (lo, hi) in enumerate(boxes)]
    timings = {"occupancy": t1 - t0, "plan": time.perf_counter() - t2}
    if exact:
        timings["mark"] = t2 - t1
    return _ChunkPlan(spec, eng.settings, flags, marked, exact, counts, chunk_boxes, members, cap, occ["live"],
                      timings)


def _chunk_parts(engines: list, plan: _ChunkPlan, indices, bits: int | None = None):
    """(box, grid) of the chunks ``indices``, spread over the engines, in completion order."""
    for i, part in run_parallel(engines, indices, lambda eng, i: eng.run_chunk(plan, i, bits)):
        yield plan.boxes[i], part


POOL_LAYOUT = {"hits": (np.uint32, ()), "density": (np.float32, ()), "albedo": (np.float32, (3,)),
               "moments": (np.float32, (6,))}


def _assemble(engines: list, plan: _ChunkPlan) -> SparseGrid:
    """The grid of every chunk, in the page table and pool order one run leaves: blocks allocated
    in coarse z-major order (``plan.flags``), compacted by :func:`compaction_order`. Each chunk's
    blocks are copied into place as it comes (:func:`clvox.grid.copy_blocks`: only written
    pages), so host memory holds the result and the chunks in flight. After the marking pass the
    kept blocks are known before any chunk runs, and each block goes straight to its final slot;
    otherwise blocks go to their allocation slot and are compacted at the end."""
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
        out = {k: _aligned_zeros((n_slots, b, b, b) + tail, dt, 4096, huge=False)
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
    for box, part in _chunk_parts(engines, plan, range(len(plan.boxes))):
        place(box, part, True)
    bits = min((m["fixed_point_bits"] for m in metas.values()), default=fixed_point_bits(0))
    redo = sorted(i for i, m in metas.items() if m["fixed_point_bits"] != bits)
    engines[0].progress.expect(len(redo) * passes)
    for box, part in _chunk_parts(engines, plan, redo, bits):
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
            _release_tail(v, len(order))
        final_cells = alloc[order]
    n_kept = len(final_cells)
    fields = {name: v[:n_kept] for name, v in out.items()}
    table = np.full(flat.size, -1, np.int32)
    table[final_cells] = np.arange(n_kept, dtype=np.int32)
    parts = list(metas.values())
    total = lambda key: int(sum(m[key] for m in parts))  # noqa: E731
    meta = {"backend": "opencl", "device": engines[0].rt.name, "devices": [e.rt.name for e in engines],
            "voxel_size": spec.voxel_size, "block_size": b, "slices": len(engines[0].slices),
            "correctly_rounded_division": all(e.exact_div for e in engines), **plan.settings.as_meta(),
            **plan.meta(), "fragments": total("fragments"), "fragments_composed": total("fragments_composed"),
            "fragments_lost": total("fragments_lost"), "pixels": total("pixels"), "blocks_kept": n_kept,
            "fixed_point_bits": bits, "fixed_point_headroom": fixed_point_headroom(bits),
            "max_hits": max((m["max_hits"] for m in parts), default=0), "chunks_rerun": len(redo),
            "time_rasterize": sum(m["time_rasterize"] for m in parts),
            "time_finalize": sum(m["time_finalize"] for m in parts), "time_chunks": t2 - t0,
            "time_compact": time.perf_counter() - t2 + sum(m["time_compact"] for m in parts)}
    return SparseGrid(spec, table.reshape(cz, cy, cx), fields, meta)


# --------------------------------------------------------------------------------------------
# Backends


class _NumpyEngine:
    """The numpy reference behind ``backend="numpy"`` (memory checked as for a device)."""

    def __init__(self, slices: Slices, settings: RasterSettings) -> None:
        self.slices, self.settings = slices.to_host(), settings

    def count_blocks(self, spec: GridSpec) -> int:
        from .reference import occupancy

        return int(occupancy(self.slices, spec, self.settings)[0].sum())

    def memory(self, spec: GridSpec, n_blocks: int) -> MemoryEstimate:
        return memory_estimate(spec, n_blocks, len(self.slices), self.settings, self.slices.profile.shape,
                               len(self.slices.yarn_color))

    def within(self, est: MemoryEstimate, budget: int) -> bool:
        return est.total <= budget

    def run(self, spec: GridSpec, budget: int | None) -> SparseGrid:
        from .reference import occupancy, voxelize_numpy

        if budget is not None:
            n_blocks = int(occupancy(self.slices, spec, self.settings)[0].sum())
            _check_memory(self.memory(spec, n_blocks), spec, n_blocks, budget, None)
        return voxelize_numpy(self.slices, spec, self.settings)


@dataclass(frozen=True)
class _Tuning:
    """Launch parameters of one device (see the module docstring)."""

    local: int
    scan_local: int
    scan_per_item: int
    pixels_per_item: int
    reduce_local: int
    max_items: int = 1 << 24

    @classmethod
    def of(cls, rt) -> "_Tuning":
        cap = int(rt.device.max_work_group_size)
        if rt.is_gpu:
            return cls(min(128, cap), min(256, cap), 16, 8, min(256, cap))
        return cls(min(64, cap), min(64, cap), 16, 64, min(64, cap))


class PassCounter:
    """Rasterization passes done and planned, reported to ``callback(done, total)`` (thread-safe:
    chunks on several devices report from their threads)."""

    def __init__(self, callback: Callable[[int, int], None] | None = None) -> None:
        self.callback, self.done, self.total = callback, 0, 0
        self._lock = threading.Lock()

    def expect(self, passes: int) -> None:
        with self._lock:
            self.total += passes

    def step(self) -> None:
        if self.callback is None:
            return
        with self._lock:
            self.done += 1
            self.callback(self.done, max(self.done, self.total))


def _host_shares_memory(rt) -> bool:
    """Whether pool buffers can wrap host arrays without a copy (CPU devices such as PoCL)."""
    return rt.shares_host_memory


HUGE_PAGE = 2 << 20
MADV_DONTNEED, MADV_HUGEPAGE = 4, 14


def _madvise(addr: int, length: int, advice: int) -> None:
    """Linux madvise(2) on the whole 4 KiB pages inside [addr, addr + length); a no-op elsewhere."""
    import ctypes
    import sys

    first = addr + (-addr) % 4096
    length = (addr + length - first) // 4096 * 4096
    if length <= 0 or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).madvise(ctypes.c_void_p(first), ctypes.c_size_t(length), advice)
    except (OSError, AttributeError):
        pass


def _aligned_zeros(shape, dtype, align: int = HUGE_PAGE, huge: bool = True) -> np.ndarray:
    """A zeroed array on an ``align``-byte boundary (for CL_MEM_USE_HOST_PTR), backed by huge pages
    where Linux offers them (THP in "madvise" mode) unless ``huge`` is False: the pool is written
    at scattered voxels, and with 4 KiB pages nearly every write misses the TLB. Pages stay
    uncommitted until written (huge pages commit 2 MiB at a time)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.zeros(max(1, nbytes) + align, dtype=np.uint8)
    start = (-raw.ctypes.data) % align
    arr = raw[start:start + nbytes]
    if huge and nbytes >= HUGE_PAGE:
        _madvise(arr.ctypes.data, nbytes - nbytes % HUGE_PAGE, MADV_HUGEPAGE)
    return arr.view(dtype).reshape(shape)


def _release_tail(arr: np.ndarray, n_keep: int) -> None:
    """Give the memory of blocks n_keep.. of a pool array back to the OS; the array keeps its size,
    but nothing reads those blocks again."""
    if n_keep < len(arr):
        start = arr[n_keep:].ctypes.data
        _madvise(start, arr.ctypes.data + arr.nbytes - start, MADV_DONTNEED)


def _remap(table: np.ndarray, order: np.ndarray, n_blocks: int) -> np.ndarray:
    """A page table of ``n_blocks`` allocated blocks renumbered to the compacted pool whose block j
    was block ``order[j]``; dropped blocks (and anything negative) become -1."""
    remap = np.full(max(1, n_blocks), -1, np.int32)
    remap[order] = np.arange(len(order), dtype=np.int32)
    return np.where(table >= 0, remap[np.maximum(table, 0)], -1).astype(np.int32)


class _OpenCLEngine:
    """The OpenCL voxelizer on one device (kernels/occupancy.cl, kernels/rasterize.cl)."""

    def __init__(self, slices: Slices, settings: RasterSettings, device, upload: bool = False) -> None:
        import pyopencl as cl

        from .cl import get_runtime, round_up

        self.cl, self.round_up = cl, round_up
        self.rt = rt = get_runtime(device)
        self.slices, self.settings = slices, settings
        self.tune = _Tuning.of(rt)
        ext = rt.device.extensions.split()
        self.int64_atomics = "cl_khr_int64_base_atomics" in ext and "cl_khr_int64_extended_atomics" in ext
        if settings.density == "last" and not self.int64_atomics:
            raise DeviceError(f"density='last' needs 64-bit atomic max (cl_khr_int64_extended_atomics), which "
                              f"{rt.name} lacks; use density='max' or 'mean'")
        self.exact_div = bool(rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT)
        self.options = ("-cl-fp32-correctly-rounded-divide-sqrt",) if self.exact_div else ()
        self.defines = {"CLVOX_INT64_ATOMICS": None} if self.int64_atomics else None
        self.limits = (rt.name, int(rt.device.global_mem_size), int(rt.device.max_mem_alloc_size))
        self._dev = None
        self._counts = None
        self.upload = upload  # upload the slices from their host copy (another device has the Slices' cache)
        self.index = 0  # the device's position in devices=
        self.progress = PassCounter()  # voxelize() shares one among its engines

    # -- helpers --------------------------------------------------------------------------------
    def _k(self, program: str, name: str):
        return self.rt.kernel(program, name, self.defines, self.options)

    def _buf(self, nbytes: int, host: np.ndarray | None = None):
        cl = self.cl
        mf = cl.mem_flags
        if host is not None:
            return cl.Buffer(self.rt.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host)
        return cl.Buffer(self.rt.context, mf.READ_WRITE, max(4, int(nbytes)))

    def _zeros(self, nbytes: int):
        buf = self._buf(nbytes)
        self.cl.enqueue_fill_buffer(self.rt.queue, buf, np.uint32(0), 0, max(4, int(nbytes)))
        return buf

    def _slice_buffers(self) -> dict:
        if self._dev is None:
            import pyopencl.array as cla

            if self.upload:
                from .slices import FIELDS

                dev = {}
                for name in FIELDS:
                    flat = np.ascontiguousarray(self.slices.field(name)).reshape(-1)
                    dev[name] = (cla.to_device(self.rt.queue, flat) if flat.size
                                 else cla.empty(self.rt.queue, 1, flat.dtype))
            else:
                dev = self.slices.device_arrays(self.rt)
            color = np.ascontiguousarray(self.slices.yarn_color, dtype=np.float32).reshape(-1)
            prof = self.slices.profile
            self._dev = dict(dev)
            q = self.rt.queue
            self._dev["yarn_color"] = cla.to_device(q, color if color.size else np.zeros(3, np.float32))
            self._dev["tex_density"] = cla.to_device(q, prof.density.reshape(-1))
            self._dev["tex_albedo"] = cla.to_device(q, prof.albedo.reshape(-1))
        return self._dev

    def memory(self, spec: GridSpec, n_blocks: int) -> MemoryEstimate:
        return memory_estimate(spec, n_blocks, len(self.slices), self.settings, self.slices.profile.shape,
                               len(self.slices.yarn_color))

    def within(self, est: MemoryEstimate, budget: int) -> bool:
        _, global_mem, max_alloc = self.limits
        return est.total <= budget and est.total <= global_mem and est.largest[1] <= max_alloc

    # -- scan -----------------------------------------------------------------------------------
    def scan(self, values, n: int):
        """Exclusive prefix sums (ulong buffer of n + 1) of n uint values in ``values``, and the total."""
        cl, q, t = self.cl, self.rt.queue, self.tune
        out = self._buf(8 * (n + 1))
        if n == 0:
            cl.enqueue_fill_buffer(q, out, np.uint64(0), 0, 8)
            return out, 0
        tile = t.scan_local * t.scan_per_item
        n_tiles = -(-n // tile)
        sums = self._buf(8 * n_tiles)
        local = cl.LocalMemory(8 * t.scan_local)
        self._k("occupancy", "scan_tile_sums")(q, (n_tiles * t.scan_local,), (t.scan_local,), values,
                                               np.uint64(n), np.uint32(t.scan_per_item), sums, local)
        self._k("occupancy", "scan_tile_offsets")(q, (t.scan_local,), (t.scan_local,), sums, np.uint32(n_tiles),
                                                  local)
        self._k("occupancy", "scan_tiles")(q, (n_tiles * t.scan_local,), (t.scan_local,), values, np.uint64(n),
                                           np.uint32(t.scan_per_item), sums, out, local)
        total = np.zeros(1, np.uint64)
        cl.enqueue_copy(q, total, out, src_offset=8 * n)
        return out, int(total[0])

    # -- occupancy ------------------------------------------------------------------------------
    def occupancy(self, spec: GridSpec, footprint: bool = False) -> dict:
        """Run the occupancy kernel: flags, per-pass pixel counts (in ``self._counts``), live slices,
        scanned offsets of the flags (the page table); with ``footprint``, each slice's block box
        (n_passes x n x 6 int32) in the buffer ``"footprint"``."""
        cl, q = self.cl, self.rt.queue
        n = len(self.slices)
        n_passes = len(self.settings.pass_axes)
        cx, cy, cz = spec.coarse_shape
        cells = cx * cy * cz
        flags = self._zeros(4 * cells)
        if self._counts is None:
            self._counts = [self._buf(4 * max(1, n)) for _ in range(n_passes)]
        live = self._zeros(4)
        foot = self._buf(6 * 4 * n_passes * max(1, n)) if footprint else None
        if n:
            d = self._slice_buffers()
            pr = PassRaster.of(spec, self.settings.raster_scale)
            axes = list(self.settings.pass_axes) + [0] * (3 - n_passes)
            local = self.tune.local
            self._k("occupancy", "occupancy")(
                q, (self.round_up(n, local),), (local,), d["centers"].data, d["frames"].data, d["radius"].data,
                np.uint32(n), *pr.origin, pr.inv_h, *(np.int32(v) for v in spec.shape), *pr.hi, pr.cull_margin,
                np.int32(spec.block_size.bit_length() - 1), np.int32(cx), np.int32(cy), np.int32(cz), pr.block_w,
                pr.inv_pix, np.int32(self.settings.raster_scale), np.int32(n_passes), *(np.int32(a) for a in axes),
                np.int32(self.settings.dominant), np.int32(self.settings.extrapolates),
                *(self._counts + self._counts[:1] * (3 - n_passes)), flags, live, foot)
        offsets, n_blocks = self.scan(flags, cells)
        n_live = np.zeros(1, np.uint32)
        cl.enqueue_copy(q, n_live, live)
        occ = {"flags": flags, "offsets": offsets, "n_blocks": n_blocks, "cells": cells, "live": int(n_live[0])}
        if footprint:
            occ["footprint"] = foot
        return occ

    def count_blocks(self, spec: GridSpec) -> int:
        return self.occupancy(spec)["n_blocks"]

    def mark(self, spec: GridSpec) -> tuple[np.ndarray, np.ndarray]:
        """The exact occupancy: every pass rasterized without composing, after :meth:`occupancy`
        (its pixel counts): (cells a fragment lands in, (cz, cy, cx) bool; each slice's box of
        them per pass, (n_passes, N, 6) int64, bx0 > bx1 where none)."""
        cl, q = self.cl, self.rt.queue
        n = len(self.slices)
        cx, cy, cz = spec.coarse_shape
        marks = self._zeros(4 * cx * cy * cz)
        empty = np.array([0xFFFFFFFF] * 3 + [0] * 5, np.uint32)
        feet = []
        for _ in self.settings.pass_axes:
            buf = self._buf(32 * max(1, n))
            cl.enqueue_fill_buffer(q, buf, empty, 0, 32 * max(1, n))
            feet.append(buf)
        dummy = self._buf(8)
        pool = {"hits": marks, "density": dummy, "dens64": dummy, "albedo": dummy, "moments": dummy}
        if n:
            self._rasterize(spec, marks, pool, fixed_point_bits(0), feet)
        marked = np.empty(cx * cy * cz, np.uint32)
        cl.enqueue_copy(q, marked, marks)
        foot = np.empty((len(feet), max(1, n), 8), np.uint32)
        for p, buf in enumerate(feet):
            cl.enqueue_copy(q, foot[p], buf)
        q.finish()
        for buf in feet + [marks, dummy]:
            buf.release()
        box = foot[:, :n].astype(np.int64)
        return marked.reshape(cz, cy, cx) != 0, np.concatenate([box[..., 0:3], box[..., 4:7]], axis=-1)

    # -- the whole voxelization -----------------------------------------------------------------
    def run(self, spec: GridSpec, budget: int | None, chunked: bool = False) -> SparseGrid | None:
        """Voxelize the whole grid in one run. When the pool does not fit (``budget``, the device),
        raise :class:`MemoryBudgetError`, or with ``chunked`` return None (voxelize in chunks)."""
        cl, q, rt = self.cl, self.rt.queue, self.rt
        timings = {}
        _check_memory(self.memory(spec, 0), spec, 0, budget, self.limits)
        t0 = time.perf_counter()
        occ = self.occupancy(spec)
        n_blocks = occ["n_blocks"]
        est = self.memory(spec, n_blocks)
        if chunked and not _fits_one_run(self, est, budget):
            occ["flags"].release()
            occ["offsets"].release()
            return None
        _check_memory(est, spec, n_blocks, budget, self.limits)
        table = self._buf(4 * occ["cells"])
        self._k("occupancy", "page_table")(q, (self.round_up(occ["cells"], self.tune.local),), (self.tune.local,),
                                            occ["flags"], occ["offsets"], np.uint64(occ["cells"]), table)
        q.finish()
        timings["occupancy"] = time.perf_counter() - t0
        occ["flags"].release()
        occ["offsets"].release()
        meta = {"backend": "opencl", "device": rt.name, "voxel_size": spec.voxel_size, "block_size": spec.block_size,
                "slices": len(self.slices), "slices_rasterized": occ["live"], "blocks_allocated": n_blocks,
                "correctly_rounded_division": self.exact_div, **self.settings.as_meta()}
        if n_blocks == 0:
            return self._empty(spec, meta, timings)
        self.progress.expect(len(self.settings.pass_axes))
        fields, order, stats = self._compose(spec, table, n_blocks, None, timings)
        t0 = time.perf_counter()
        old_table = np.empty(occ["cells"], np.int32)
        cl.enqueue_copy(q, old_table, table)
        table.release()
        cx, cy, cz = spec.coarse_shape
        page_table = _remap(old_table, order, n_blocks).reshape(cz, cy, cx)
        timings["compact"] += time.perf_counter() - t0
        meta.update(stats)
        meta.update({f"time_{k}": v for k, v in timings.items()})
        return SparseGrid(spec, page_table, fields, meta)

    def run_chunk(self, plan: _ChunkPlan, index: int, bits: int | None = None) -> SparseGrid:
        """Voxelize chunk ``index`` of ``plan`` (fixed-point ``bits``, else the most that hold its
        voxels): the grid of its box."""
        cl, q = self.cl, self.rt.queue
        box, spec = plan.boxes[index], plan.spec
        timings = {}
        t0 = time.perf_counter()
        cx, cy, cz = spec.coarse_shape
        sub = np.where(plan.marked[box.cells], 0, -1).astype(np.int32)
        n_blocks = int(np.count_nonzero(sub == 0))
        sub[sub == 0] = np.arange(n_blocks, dtype=np.int32)
        table_host = np.full((cz, cy, cx), -2, np.int32)
        table_host[box.cells] = sub
        table = self._buf(table_host.nbytes)
        cl.enqueue_copy(q, table, table_host)
        n = len(self.slices)
        if self._counts is None:
            self._counts = [self._buf(4 * max(1, n)) for _ in self.settings.pass_axes]
        for buf, counts, members in zip(self._counts, plan.counts, plan.members[index]):
            mine = np.zeros(max(1, n), np.uint32)
            mine[members] = counts[members]
            cl.enqueue_copy(q, buf, mine)
        q.finish()
        timings["setup"] = time.perf_counter() - t0
        fields, order, stats = self._compose(spec, table, n_blocks, bits, timings)
        table.release()
        meta = {"backend": "opencl", "device": self.rt.name, "device_index": self.index, "chunk": box.index,
                "chunk_lo": box.lo,
                "chunk_hi": box.hi, "voxel_size": spec.voxel_size, "block_size": spec.block_size,
                "slices": box.n_slices, "blocks_allocated": n_blocks, **self.settings.as_meta(), **stats,
                **{f"time_{k}": v for k, v in timings.items()}}
        return SparseGrid(box.spec, _remap(sub, order, n_blocks), fields, meta)

    def _compose(self, spec: GridSpec, table, n_blocks: int, bits: int | None, timings: dict):
        """Stages 3-4 for the ``n_blocks`` blocks of the device page table ``table``: (compacted
        fields, compaction order, stats); adds rasterize, finalize and compact to ``timings``."""
        cl, q, rt = self.cl, self.rt.queue, self.rt
        settings = self.settings
        b3 = spec.block_size**3
        n_vox = n_blocks * b3
        block = (n_blocks,) + (spec.block_size,) * 3
        layout = {"hits": ((), np.uint32), "density": ((), np.uint32), "albedo": ((3,), np.uint32),
                  "moments": ((6,), np.uint32)}
        if settings.density == "last":
            layout["dens64"] = ((), np.uint64)
        shared = _host_shares_memory(rt)
        host = {k: _aligned_zeros(block + tail, dt) for k, (tail, dt) in layout.items()} if shared else {}
        pool = {k: self._buf(0, host[k]) if shared else self._zeros(n_vox * int(np.prod(tail, dtype=np.int64))
                                                                      * np.dtype(dt).itemsize)
                for k, (tail, dt) in layout.items()}
        pool.setdefault("dens64", self._buf(8))

        t0 = time.perf_counter()
        bits = fixed_point_bits(0) if bits is None else bits
        stats = self._rasterize(spec, table, pool, bits)
        block_max = self._block_max(pool["hits"], n_blocks, b3)
        max_hits = int(block_max.max())
        if max_hits > fixed_point_headroom(bits):
            bits = rerun_bits(max_hits)
            self.progress.expect(len(settings.pass_axes))
            for buf in pool.values():
                cl.enqueue_fill_buffer(q, buf, np.uint32(0), 0, buf.size)
            stats = self._rasterize(spec, table, pool, bits)
        timings["rasterize"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        self._finalize(pool, n_vox, bits)
        timings["finalize"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        kept = block_max > 0
        order = compaction_order(kept)
        fields = self._fields(pool, host, order) if shared else self._download(pool, order, spec)
        for buf in pool.values():
            buf.release()
        timings["compact"] = time.perf_counter() - t0
        stats.update({"blocks_kept": len(order), "fixed_point_bits": bits,
                      "fixed_point_headroom": fixed_point_headroom(bits), "max_hits": max_hits})
        return fields, order, stats

    def _empty(self, spec: GridSpec, meta: dict, timings: dict) -> SparseGrid:
        b = spec.block_size
        cx, cy, cz = spec.coarse_shape
        fields = {"density": np.zeros((0, b, b, b), np.float32), "albedo": np.zeros((0, b, b, b, 3), np.float32),
                  "moments": np.zeros((0, b, b, b, 6), np.float32), "hits": np.zeros((0, b, b, b), np.uint32)}
        bits = fixed_point_bits(0)
        meta.update({"blocks_kept": 0, "fragments": 0, "fragments_composed": 0, "fragments_lost": 0, "pixels": 0,
                     "fixed_point_bits": bits, "fixed_point_headroom": fixed_point_headroom(bits), "max_hits": 0})
        meta.update({f"time_{k}": v for k, v in timings.items()})
        return SparseGrid(spec, np.full((cz, cy, cx), -1, np.int32), fields, meta)

    def _rasterize(self, spec: GridSpec, table, pool: dict, bits: int, feet: list | None = None) -> dict:
        """Compose every pass into ``pool``; with ``feet`` (one footprint buffer per pass) mark
        instead: the kernel built with CLVOX_MARK_BLOCKS sets pool["hits"] per coarse cell."""
        cl, q, t = self.cl, self.rt.queue, self.tune
        round_up = self.round_up
        settings = self.settings
        n = len(self.slices)
        d = self._slice_buffers()
        pr = PassRaster.of(spec, settings.raster_scale)
        prof = self.slices.profile
        th, tw = prof.shape
        counters = self._zeros(4 * 6)
        interp = ("center", "centroid", "sample").index(settings.interpolation)
        dmode = ("last", "max", "mean").index(settings.density)
        spp = settings.samples_per_fragment_slot
        cx, cy, _ = spec.coarse_shape
        if feet is None:
            kern = self._k("rasterize", "rasterize_pass")
        else:
            kern = self.rt.kernel("rasterize", "rasterize_pass", {**(self.defines or {}), "CLVOX_MARK_BLOCKS": None},
                                  self.options)
        pixels = 0
        for slot, axis in enumerate(settings.pass_axes):
            offsets, total = self.scan(self._counts[slot], n)
            pixels += total
            items = -(-total // t.pixels_per_item)
            order_base = settings.pass_rank(slot) * n * 2 * spp
            for base in range(0, items, t.max_items):
                count = min(t.max_items, items - base)
                kern(q, (round_up(count, t.local),), (t.local,), d["centers"].data, d["frames"].data, d["yarn"].data,
                     d["radius"].data, d["alpha"].data, d["spacing"].data, d["yarn_color"].data, offsets,
                     np.uint32(n), np.uint64(base), np.uint64(total), np.uint32(t.pixels_per_item), np.int32(axis),
                     np.uint32(order_base & 0xFFFFFFFF), *pr.origin, pr.inv_h, *(np.int32(v) for v in spec.shape),
                     np.int32(spec.block_size.bit_length() - 1), np.int32(cx), np.int32(cy), pr.inv_pix,
                     np.int32(settings.raster_scale), table, d["tex_density"].data, d["tex_albedo"].data,
                     np.int32(tw), np.int32(th), np.float32(2.0 / tw), np.float32(2.0 / th), np.int32(settings.msaa),
                     np.int32(interp), np.int32(dmode), np.float32(2.0**bits), pool["hits"],
                     pool["density"] if feet is None else feet[slot], pool["dens64"], pool["albedo"], pool["moments"],
                     counters)
            q.finish()
            offsets.release()
            if feet is None:
                self.progress.step()
        c = np.zeros(6, np.uint32)
        cl.enqueue_copy(q, c, counters)
        c = c.astype(np.uint64)
        wide = c[0::2] | (c[1::2] << np.uint64(32))
        return {"fragments": int(wide[0]), "fragments_composed": int(wide[1]), "fragments_lost": int(wide[2]),
                "pixels": pixels}

    def _block_max(self, hits, n_blocks: int, b3: int) -> np.ndarray:
        cl, q, t = self.cl, self.rt.queue, self.tune
        out = self._buf(4 * n_blocks)
        self._k("rasterize", "block_max_hits")(q, (n_blocks * t.reduce_local,), (t.reduce_local,), hits,
                                               np.uint32(b3), out, cl.LocalMemory(4 * t.reduce_local))
        res = np.empty(n_blocks, np.uint32)
        cl.enqueue_copy(q, res, out)
        out.release()
        return res

    def _finalize(self, pool: dict, n_vox: int, bits: int) -> None:
        q, t, round_up = self.rt.queue, self.tune, self.round_up
        mean = self.settings.density == "mean"
        for base in range(0, n_vox, t.max_items):
            count = min(t.max_items, n_vox - base)
            self._k("rasterize", "finalize_sums")(q, (round_up(count, t.local),), (t.local,), pool["hits"],
                                                  pool["density"], pool["albedo"], pool["moments"], np.uint64(base),
                                                  np.uint64(n_vox), np.int32(mean), np.float32(2.0**-bits))
            if self.settings.density == "last":
                self._k("rasterize", "finalize_last")(q, (round_up(count, t.local),), (t.local,), pool["dens64"],
                                                      pool["density"], np.uint64(base), np.uint64(n_vox))
        q.finish()

    def _fields(self, pool: dict, host: dict, order: np.ndarray) -> dict:
        """The pool's host arrays (shared memory), synchronised and compacted in place to ``order``."""
        cl, q = self.cl, self.rt.queue
        for name in ("hits", "density", "albedo", "moments"):
            arr, _ = cl.enqueue_map_buffer(q, pool[name], cl.map_flags.READ, 0, host[name].shape, host[name].dtype)
            del arr  # unmapped when released; with CL_MEM_USE_HOST_PTR the data now lives in host[name]
        q.finish()
        out = {"hits": host["hits"], "density": host["density"].view(np.float32),
               "albedo": host["albedo"].view(np.float32), "moments": host["moments"].view(np.float32)}
        moved = np.flatnonzero(order != np.arange(len(order)))
        for name, v in out.items():
            for new in moved:  # a hole: a dropped block, all zero
                copy_blocks(v, [new], v[order[new]:order[new] + 1])
            _release_tail(v, len(order))
            out[name] = v[:len(order)]
        return out

    def _download(self, pool: dict, order: np.ndarray, spec: GridSpec) -> dict:
        """Copy the kept blocks of each field back to new host arrays, in ``order``, run by run."""
        cl, q = self.cl, self.rt.queue
        b = spec.block_size
        n_kept = len(order)
        layout = {"hits": (np.uint32, ()), "density": (np.float32, ()), "albedo": (np.float32, (3,)),
                  "moments": (np.float32, (6,))}
        breaks = np.flatnonzero(np.diff(order) != 1) + 1
        starts = np.concatenate([[0], breaks]).astype(np.int64)
        ends = np.concatenate([breaks, [n_kept]]).astype(np.int64)
        out = {}
        for name, (dtype, tail) in layout.items():
            arr = np.empty((n_kept, b, b, b) + tail, dtype)
            block_bytes = arr[0].nbytes if n_kept else 0
            for s, e in zip(starts, ends):
                if e > s:
                    cl.enqueue_copy(q, arr[s:e], pool[name], src_offset=int(order[s]) * block_bytes)
            out[name] = arr
        q.finish()
        return out
