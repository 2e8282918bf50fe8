"""Sparse voxelization of slices (paper sections 3.3-3.5): occupancy, allocation, scan conversion.

Pipeline (``backend="opencl"``; kernels/voxelizer/occupancy.cl, kernels/voxelizer/rasterize.cl):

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
   (:func:`clvox.types.grid.compaction_order`), and the kept blocks are the grid's pool.

Builds, side by side: :mod:`.opencl` (stages 2-4 on top of :mod:`.occupancy`, stage 1, which the
GL build :mod:`.gl` runs too; tunables per device in :class:`.occupancy.Tuning`), :mod:`.numpy`
(the reference, bit for bit the OpenCL result but for ~1 fixed-point step of the moments); what
they share: :mod:`.common` (limits, memory per buffer, compact page tables), :mod:`.auto`
(automatic block and voxel size), :mod:`.chunks` (below), :mod:`.pages` (host pages of the pool).

Chunks (grids larger than a device; :mod:`clvox.voxelizer.chunks`). When the pool does not fit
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
device. With ``client=`` (a ``distributed.Client``) the chunks are Dask tasks on the workers of a
cluster instead (:mod:`.cluster`). docs/scaling.md has the measurements.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from ..checks import callback, fail, flag, one_of, positive
from ..errors import InputError
from ..resampling import make_slices, slice_stats
from ..types.grid import GridSpec, SparseGrid
from ..types.raster import RasterSettings
from ..types.scene import Scene
from ..types.slices import Slices, SliceStats
from .auto import auto_spec, grid_spec
from .chunks import Chunks, assemble, plan_chunks
from .common import (HOLE_FREE_RATIO, SPACING_RATIO, SPACING_TOLERANCE, MemoryEstimate, PassCounter, check_limits,
                     memory_estimate)
from .numpy import NumpyEngine
from .occupancy import release_kept
from .opencl import OpenCLEngine

__all__ = ["Chunks", "HOLE_FREE_RATIO", "MemoryEstimate", "SPACING_RATIO", "allocated_blocks", "check_spacing",
           "memory_estimate", "release_kept", "voxelize", "voxelize_chunks"]

BACKENDS = ("opencl", "numpy", "gl", "gl-buffer", "gl-bindless")
AUTO_ROUNDS = 5  # automatic sizing of a Scene: resample-and-size rounds at most (see _prepare)


def voxelize(scene_or_slices, voxel_size: float | None, *, block_size: int | None = 32, msaa: int = 8,
             interpolation: str = "centroid", axes: str = "xyz", raster_scale: int = 1, density: str = "coverage",
             bounds=None, memory_budget: int | None = None, spacing: float | None = None, backend: str = "opencl",
             device=None, devices=None, chunked: bool = True, rules: str | None = None,
             progress: Callable[[int, int], None] | None = None, client=None) -> SparseGrid:
    """Voxelize the slices of a scene into a page-table sparse grid.

    ``scene_or_slices``: a :class:`Scene` or :class:`Slices`. ``spacing`` (world units): the
    largest slice spacing. A Scene is resampled at ``spacing``, by default at
    ``SPACING_RATIO`` (0.45) of the voxel size, once that is chosen; Slices further apart than
    ``spacing``, by default than ``HOLE_FREE_RATIO`` (0.5) of the voxel size, are refused (they
    leave holes, docs/accuracy.md; :func:`clvox.plan` chooses the same spacing). Giving
    ``spacing`` accepts slices that far apart.
    ``voxel_size``: world units, or ``None`` to pick the finest voxel size whose
    voxelization fits ``memory_budget`` (for Slices without ``spacing``: the finest at which
    they are hole-free). ``block_size``: voxels per block side (a power of two),
    or ``None`` to pick the one needing the least memory among 8, 16, 32, 64.

    Rasterization (docs/rasterization.md): each slice quad is rasterized along every pass axis in
    ``axes`` (distinct letters of "xyz", in submission order, or ``"dominant"``: only along the
    axis of its largest projected area) onto a raster of pixel size voxel_size / ``raster_scale``,
    with ``msaa`` (1, 2, 4, 8, 16) samples per pixel; attributes are taken at the pixel centre
    (``interpolation="center"``, GL's default and the paper's), at the centroid of the covered
    samples (``"centroid"``, the default: docs/accuracy.md measured that multisampled
    ``"center"`` writes voxels off the yarn on nearly edge-on slices, the paper's Fig. 7, and
    allocates several times the blocks it keeps, at the same cost) or at every covered sample
    (``"sample"``). ``density``: ``"coverage"`` (the default: each fragment adds its texel's
    density times the share of the voxel the piece of yarn it stands for fills, so that a voxel's
    density is the profile density times the fraction of it the yarn fills and the grid carries
    the yarn's mass, docs/rasterization.md section 8.1), or the paper's rules ``"last"`` (the latest
    fragment in GL submission order wins), ``"max"`` and ``"mean"`` (of the fragments' densities).
    ``rules``: the GL implementation whose rules the rasterizer follows where GL leaves a choice
    (fill rule on ties, centroid, sample patterns; :data:`clvox.types.raster.RULE_SETS`: ``"mesa"``
    (llvmpipe, 1x and 4x), ``"nvidia"``); the default ``None`` is ``"nvidia"``, the rules of the
    GPUs whose GL pipeline this replaces, which offers every sample count and equals ``"mesa"`` at
    1x and 4x. The GL backends follow their own renderer's rules (recorded in ``meta["rules"]``),
    and :func:`clvox.evaluation.gl_agreement.gl_vs_opencl` gives the OpenCL side the same ones.

    ``bounds=(lo, hi)`` voxelizes only that world box (slices outside it are culled); the default
    is the slices' bounds plus one voxel. ``memory_budget``: bytes of device memory the
    voxelization may use (all buffers, per device). ``backend``: ``"opencl"`` (on ``device``, or
    on every device of ``devices``: ``"all"``, a spec matching several such as ``"nvidia"``, or a
    list of specs, see :func:`clvox.cl.select_devices`), ``"numpy"`` (the reference; small scenes
    only), or ``"gl"`` (the paper's OpenGL pipeline, clvox.voxelizer.gl; ``"gl-buffer"`` /
    ``"gl-bindless"`` pick its pool layout).

    A pool larger than the budget or the device is voxelized in chunks of blocks that fit (the
    module docstring; the result is bit-identical to one run), as is any grid on several devices;
    ``chunked=False`` (one device) raises :class:`MemoryBudgetError` saying how much is needed
    instead, as every backend but ``"opencl"`` does. The whole result is held in host memory: for
    grids larger than that, use :func:`voxelize_chunks`.

    Returns a :class:`SparseGrid` with fields density, albedo, moments and hits, holding only the
    blocks some fragment hit; ``grid.meta`` (a :class:`clvox.types.stats.VoxelizeStats`, read as a
    mapping) records the settings and counts (fragments, blocks allocated and kept, ...), the
    seconds each stage took (``time_input``: host seconds before stage 1, the slices of a Scene,
    their reductions and the grid's choice) and, under ``"notes"``, warnings about the result
    (raster pixels larger than the yarns' diameter, which the samples mostly miss; an empty
    grid). In a chunked run (``chunks``)
    ``pixels`` and ``fragments`` count the chunks' work (a slice is rasterized for each chunk its
    footprint meets), ``pixels_unchunked`` what one run rasterizes; ``blocks_marked`` and
    ``marking_pass`` tell whether the marking pass ran and what it found.

    ``progress(done, total)``, when given, is called after each rasterization pass of the OpenCL
    backend (``total``: passes of every run and chunk planned so far; a rerun adds its passes).

    ``client`` (a ``distributed.Client``, the ``dask`` extra): the chunks run as Dask tasks on its
    workers, each on its own device (:mod:`clvox.voxelizer.cluster`; at least one chunk per
    worker), planned on ``device`` here; the result is bit-identical to one device's.
    """
    t0 = time.perf_counter()
    one_of("backend", backend, BACKENDS)
    if backend.startswith("gl"):
        from .gl import renderer_rules

        rules = renderer_rules(rules)
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density, rules)
    if devices is not None and backend != "opencl":
        raise InputError(f"devices= needs backend='opencl', got backend={backend!r}")
    budget = _check_budget(memory_budget)
    if block_size is not None:
        GridSpec((0, 0, 0), 1.0, (1, 1, 1), block_size)  # validates the block size
    if voxel_size is None and budget is None:
        raise InputError("voxel_size=None (automatic sizing) needs a memory_budget in bytes")
    h = None if voxel_size is None else positive("voxel_size", voxel_size, unit="world units")
    if spacing is not None:
        spacing = positive("spacing", spacing, unit="world units")
    flag("chunked", chunked)
    callback("progress", progress)
    _check_client(client, backend, devices, chunked)
    engines, spec, stats = _prepare(scene_or_slices, h, spacing, settings, backend,
                                    _runtimes(backend, device, devices), bounds, block_size, budget)
    if backend == "opencl":
        counter = PassCounter(progress)
        for e in engines:
            e.progress = counter
    n_slices = len(engines[0].slices)
    check_limits(spec, n_slices, stats.max_radius, settings)
    t_input = time.perf_counter() - t0
    grid = _carry_out(engines, spec, budget, chunked, backend, client)
    grid.meta.times["input"] = t_input
    grid.meta.notes.extend(size_notes(stats, n_slices, spec.voxel_size, settings.raster_scale, grid.n_blocks))
    return grid


def voxelize_chunks(scene_or_slices, voxel_size: float, *, block_size: int | None = 32, msaa: int = 8,
                    interpolation: str = "centroid", axes: str = "xyz", raster_scale: int = 1,
                    density: str = "coverage", bounds=None, memory_budget: int | None = None,
                    spacing: float | None = None, device=None, devices=None, rules: str | None = None,
                    client=None) -> "Chunks":
    """Plan a chunked OpenCL voxelization (arguments as :func:`voxelize`; a Scene is resampled as
    there): runs the occupancy stage (and the marking pass where fragments extrapolate, see the
    module docstring) on the first device and splits the blocks into chunks that fit
    ``memory_budget`` and every device, at least one chunk per device.

    Iterating the returned :class:`Chunks` voxelizes the chunks, on every device of ``devices``
    at once, and yields each as a :class:`clvox.voxelizer.chunks.Chunk` ``(box, grid)`` when it is done
    (in completion order): ``grid`` is the :class:`SparseGrid` of the sub-box ``box.spec``, equal
    to that box of :func:`voxelize`'s grid, except that its fixed-point bits
    (``grid.meta["fixed_point_bits"]``) are its own: they differ only where some voxel of another
    chunk receives more than 65535 fragments. Only the chunks in flight are held in memory, so the
    grid may exceed host memory: :meth:`Chunks.save` streams them into a directory. With
    ``client`` (a ``distributed.Client``) the chunks run as Dask tasks on its workers, as in
    :func:`voxelize`, and come back as they finish; call :meth:`Chunks.close` when done.
    """
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density, rules)
    budget = _check_budget(memory_budget)
    _check_client(client, "opencl", devices, True)
    h = positive("voxel_size", voxel_size, unit="world units")
    if spacing is not None:
        spacing = positive("spacing", spacing, unit="world units")
    engines, spec, stats = _prepare(scene_or_slices, h, spacing, settings, "opencl",
                                    _runtimes("opencl", device, devices), bounds, block_size, budget)
    n_slices = len(engines[0].slices)
    check_limits(spec, n_slices, stats.max_radius, settings)
    if client is None:
        chunks = Chunks(engines, plan_chunks(engines, spec, budget))
    else:
        from .cluster import ClusterRunner, workers

        cplan = plan_chunks(engines, spec, budget, min_chunks=workers(client))
        chunks = Chunks(engines, cplan, ClusterRunner(client, engines[0].slices, cplan))
    notes = size_notes(stats, n_slices, spec.voxel_size, settings.raster_scale, chunks.meta["blocks_allocated"])
    if notes:
        chunks.meta["notes"] = notes
    return chunks


def _carry_out(engines: list, spec: GridSpec, budget, chunked: bool, backend: str, client=None) -> SparseGrid:
    """Stages 1-4 on one engine, or the chunks of ``engines`` (the module docstring), or of the
    workers of ``client``."""
    if backend != "opencl":
        return engines[0].run(spec, budget)
    if client is not None:
        from .cluster import ClusterRunner, workers

        plan = plan_chunks(engines, spec, budget, min_chunks=workers(client))
        runner = ClusterRunner(client, engines[0].slices, plan, engines[0].progress)
        try:
            return assemble(engines, plan, runner)
        finally:
            runner.close()
    if len(engines) == 1:
        grid = engines[0].run(spec, budget, chunked=chunked)
        if grid is not None:
            return grid
    elif not chunked:
        raise InputError(f"chunked=False needs one device; devices= names {len(engines)}")
    return assemble(engines, plan_chunks(engines, spec, budget))


# --------------------------------------------------------------------------------------------
# Arguments, slices and engines


def _check_budget(budget) -> int | None:
    return None if budget is None else int(positive("memory_budget", budget, unit="bytes"))


def _check_client(client, backend: str, devices, chunked: bool) -> None:
    """``client=`` runs OpenCL chunks on a cluster: refused with another backend, ``devices=`` or ``chunked=False``."""
    if client is None:
        return
    if backend != "opencl":
        raise InputError(f"client= needs backend='opencl', got backend={backend!r}")
    if devices is not None:
        raise InputError("give client= or devices=, not both (the cluster's workers are the devices)")
    if not chunked:
        raise InputError("client= voxelizes in chunks; chunked=False cannot run on a cluster")
    if not callable(getattr(client, "submit", None)) or not callable(getattr(client, "scheduler_info", None)):
        fail("client", "a distributed.Client", client, "voxelize")


def _runtimes(backend: str, device, devices) -> list:
    """Where to voxelize: ``[device]`` (a spec or runtime, None: the default), or a runtime for
    each of ``devices`` (a device named twice gets a runtime of its own)."""
    if devices is None:
        return [device]
    if device is not None:
        raise InputError("give device= or devices=, not both")
    from ..cl import Runtime, get_runtime, select_devices

    runtimes, seen = [], set()
    for d in select_devices(devices):
        rt = get_runtime(d)
        if id(rt) in seen:
            rt = Runtime.create(rt.device)
        seen.add(id(rt))
        runtimes.append(rt)
    return runtimes

def size_notes(stats: SliceStats, n_slices: int, voxel_size: float, raster_scale: int, n_blocks: int) -> list[str]:
    """Warnings for ``grid.meta.notes``: raster pixels (``voxel_size / raster_scale``) larger than
    the yarns' diameter (``stats`` of the ``n_slices`` slices), and a grid of ``n_blocks`` = 0."""
    notes = []
    diameter = 2.0 * stats.max_radius if n_slices else math.inf
    if voxel_size / raster_scale > diameter:
        extent = float(np.max(stats.hi - stats.lo))
        whole = f"; the whole cloth, {extent:.4g} across, fits in one voxel" if voxel_size >= extent else ""
        pixels = f" (raster pixels {voxel_size / raster_scale:.4g})" if raster_scale > 1 else ""
        notes.append(f"voxel size {voxel_size:.4g}{pixels} is larger than the yarns' diameter {diameter:.4g}{whole}: "
                     f"slices smaller than a raster pixel get a fragment only where they cover one of its samples, "
                     f"so the grid may miss much or all of the cloth; use a voxel size below "
                     f"{diameter * raster_scale:.4g} (clvox.plan picks one for a camera)")
    if n_blocks == 0:
        notes.append("the grid is empty: no fragment landed in it")
    return notes

def check_spacing(stats: SliceStats, spacing: float | None, voxel_size: float) -> None:
    """:class:`InputError` when the slices of ``stats`` (their device reductions,
    :func:`clvox.resampling.slice_stats`) lie further apart than ``spacing`` or, without it, than
    the largest hole-free spacing at ``voxel_size`` (HOLE_FREE_RATIO voxel). make_slices' 16-chord
    arc table places samples up to ~2 % further apart than asked on gentle curves, more on sharp
    ones: SPACING_TOLERANCE allows for it (Plan.make_slices resamples until they fit)."""
    far = float(stats.max_spacing)
    if far <= 0.0:
        return
    if spacing is not None:
        if far > SPACING_TOLERANCE * spacing:
            raise InputError(f"these slices are up to {far:g} apart (yarn {stats.widest_yarn()}), more than spacing "
                             f"{spacing:g}: resample with make_slices(scene, spacing={spacing:g})")
        return
    limit = HOLE_FREE_RATIO * voxel_size
    if far > SPACING_TOLERANCE * limit:
        raise InputError(f"these slices are up to {far:g} apart (yarn {stats.widest_yarn()}; {far / voxel_size:.3g} "
                         f"voxel at voxel_size {voxel_size:g}), more than the largest hole-free spacing {limit:g} "
                         f"({HOLE_FREE_RATIO} voxel): resample with make_slices(scene, "
                         f"spacing={SPACING_RATIO * voxel_size:g}), or pass spacing={far:g} to voxelize them anyway")


def _slices(obj, spacing: float | None, backend: str, device) -> Slices:
    """``obj`` as Slices: a Scene resampled at ``spacing`` (on ``device``, or by the numpy
    reference); a scene without yarns is refused, as :func:`clvox.plan` refuses it, and empty
    Slices give an empty grid."""
    if isinstance(obj, Slices):
        return obj
    if isinstance(obj, Scene):
        if obj.n_yarns == 0:
            raise InputError("voxelize: the scene has no yarns")
        return make_slices(obj, spacing=spacing, backend="numpy" if backend == "numpy" else "opencl", device=device)
    fail("scene_or_slices", "a clvox.Scene or clvox.Slices", obj, "voxelize")


def _stats(engines: list, backend: str) -> SliceStats:
    """The slices' reductions, on the OpenCL engine's device (else on the host)."""
    if backend == "opencl":
        return slice_stats(engines[0].slices, engines[0].rt)
    return slice_stats(engines[0].slices)

def _engines(slices: Slices, settings: RasterSettings, backend: str, runtimes: list) -> list:
    """The engines voxelizing ``slices``: one per runtime for OpenCL, else the backend's one."""
    if backend == "numpy":
        return [NumpyEngine(slices, settings)]
    if backend.startswith("gl"):
        from .gl import GLEngine

        return [GLEngine(slices, settings, runtimes[0], layout=backend[3:] or "auto")]
    if len(runtimes) > 1:
        slices.to_host()  # every other device uploads from the host copy, from its own thread
    engines = [OpenCLEngine(slices, settings, rt, upload=k > 0) for k, rt in enumerate(runtimes)]
    for k, eng in enumerate(engines):
        eng.index = k
    return engines


def _prepare(obj, h: float | None, spacing: float | None, settings: RasterSettings, backend: str, runtimes: list,
             bounds, block_size: int | None, budget: int | None):
    """(engines, grid spec, slice stats) of a voxelization: ``obj``'s slices (a Scene resampled at
    ``spacing``, by default SPACING_RATIO of the voxel size; Slices checked by
    :func:`check_spacing`), their device reductions and the grid of voxel size ``h`` or, with
    ``h=None``, the finest that fits ``budget``.

    Automatic sizing of a Scene without ``spacing`` resamples until the spacing matches the
    voxel size it finds: from slices at a quarter of the smallest radius (make_slices' default),
    each round finds the finest voxel size that fits with the current slices and resamples at
    SPACING_RATIO of it, until the slices lie between 0.9 and 1.02 times that spacing apart (the
    memory of the slices changes the voxel size only slightly, so this takes 2-3 rounds); the
    grid is then the one that fits with the slices it voxelizes."""
    device = runtimes[0]
    if h is not None:
        d = spacing if spacing is not None or isinstance(obj, Slices) else SPACING_RATIO * h
        engines = _engines(_slices(obj, d, backend, device), settings, backend, runtimes)
        stats = _stats(engines, backend)
        if isinstance(obj, Slices):
            check_spacing(stats, spacing, h)
        lo, hi, pad = _box(stats, bounds)
        return engines, grid_spec(engines[0], lo, hi, pad, h, block_size), stats
    resample = isinstance(obj, Scene) and spacing is None
    d = float(obj.radius.min()) / 4.0 if resample and obj.n_yarns else spacing
    for _ in range(AUTO_ROUNDS):
        engines = _engines(_slices(obj, d, backend, device), settings, backend, runtimes)
        stats = _stats(engines, backend)
        lo, hi, pad = _box(stats, bounds)
        finest = None
        if isinstance(obj, Slices) and spacing is None and stats.max_spacing > 0:
            finest = float(stats.max_spacing) / (SPACING_TOLERANCE * HOLE_FREE_RATIO)
        spec = auto_spec(engines[0], lo, hi, pad, block_size, budget, stats.max_radius, finest)
        want = SPACING_RATIO * spec.voxel_size
        if not resample or want / 1.1 <= d <= 1.02 * want:
            break
        d = want
    return engines, spec, stats


def _box(stats: SliceStats, bounds):
    """(lo, hi, pad_voxels) of the grid: the slices' bounds padded by a voxel, or ``bounds`` as given."""
    if bounds is None:
        return stats.lo.copy(), stats.hi.copy(), 1
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    except (TypeError, ValueError):
        raise InputError(f"bounds must be (lo, hi), two 3-vectors of world coordinates, got {bounds!r}") from None
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InputError(f"bounds must be (lo, hi), two finite 3-vectors, got {bounds!r}")
    if np.any(hi <= lo):
        raise InputError(f"bounds must have lo < hi on every axis, got lo {lo.tolist()}, hi {hi.tolist()}")
    return lo, hi, 0


def allocated_blocks(slices: Slices, specs, *, msaa: int = 8, interpolation: str = "centroid", axes: str = "xyz",
                     raster_scale: int = 1, density: str = "coverage", backend: str = "opencl", device=None,
                     keep: bool = False, rules: str | None = None) -> list[int]:
    """Blocks :func:`voxelize` allocates for ``slices`` on each grid of ``specs`` (one occupancy run
    each; empty blocks are dropped only later): with :func:`memory_estimate`, the bytes it needs.
    ``keep`` (OpenCL): each grid's occupancy stays on the device in ``slices.memo``, and a
    :func:`voxelize` of one of those grids with the same settings takes it instead of running it
    again; :func:`release_kept` drops those not wanted."""
    settings = RasterSettings(msaa, interpolation, axes, raster_scale, density, rules)
    if backend == "numpy":
        engine, stats = NumpyEngine(slices, settings), slice_stats(slices)
    else:
        engine = OpenCLEngine(slices, settings, device)
        stats = slice_stats(slices, engine.rt)
    counts = []
    for spec in specs:
        check_limits(spec, len(slices), stats.max_radius, settings)
        counts.append(engine.count_blocks(spec, keep) if backend == "opencl" else engine.count_blocks(spec))
    return counts
