"""Planning a voxelization from the camera: model no more than the picture needs (docs/planning.md).

:func:`plan` looks at a scene through a :class:`~clvox.Camera` and chooses

* the **voxel size** from the pixel footprint of the nearest cloth in view: a pixel at view depth
  z covers ``z * 2 tan(fov / 2) / height`` world units (``ortho_height / height`` for an
  orthographic camera); the voxel is ``VOXELS_PER_FOOTPRINT[quality]`` of it: 1 for
  ``"preview"`` (about a voxel per pixel), 1/2 for ``"final"`` (sub-pixel voxels, two per pixel
  side, so that a path tracer's pixel filter sees the yarn's shape, not the voxels). It is never
  coarser than the smallest yarn radius (a yarn then still spans two voxels), nor finer than the
  voxelizer's float32 and raster limits allow;
* the **slice spacing** ``SPACING_RATIO * voxel size``: slices further apart than about half a
  voxel leave holes (bench/holes.py measured the largest hole-free ratio at 0.5 for the default
  rasterization settings, across yarn directions, radii and bends; 0.45 keeps a margin);
* the **bounds**: the box of the cloth the camera can see. The yarns' centerlines are sampled
  on the host (Catmull-Rom, as the resampling does); a sample is kept when it lies within
  ``sqrt(2) * radius + gap`` (the slice square's half diagonal plus the distance to the next
  sample) of the view frustum, a superset of the samples whose slices can show in the picture.
  The bounds are their box grown by the same reach, cut to the whole cloth's box;
* the **block size** and the **pool** for the memory budget: for each block size of 8, 16, 32,
  64 the voxelizer's own occupancy pass (``allocated_blocks`` in clvox/voxelizer/) counts the
  blocks it will allocate, the voxelizer's ``memory_estimate`` turns them into bytes, and the
  block size needing the least memory wins. If even that exceeds the budget (default: half the
  device's global memory), the voxel size is coarsened until it fits, and the plan says so.

A plan of several scenes (the frames of an animation) is one common grid for all of them: the
finest voxel size any frame needs and the union of their bounds; its memory is that of the
frame needing the most.

``clvox.voxelize(scene, **plan.voxelize_args())`` voxelizes the plan; ``plan.make_slices(scene)``
gives the slices at the plan's spacing (for the preview, or to voxelize them several times).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from ..checks import fail, fmt_bytes, fmt_count, instance, one_of, positive
from ..cl import get_runtime
from ..errors import InputError, MemoryBudgetError
from ..resampling import Segments, make_slices, slice_stats
from ..resampling.common import catmull_rom_weights
from ..types.camera import Camera
from ..types.grid import GridSpec
from ..types.raster import RasterSettings
from ..types.scene import Scene
from ..voxelizer import allocated_blocks, memory_estimate, release_kept
from ..voxelizer.auto import BLOCK_SIZES
from ..voxelizer.common import (HOLE_FREE_RATIO, MAX_COORD_VOXELS, MAX_QUAD_PIXELS, MAX_RASTER, SPACING_RATIO,
                               SPACING_TOLERANCE)

QUALITIES = ("preview", "final")
VOXELS_PER_FOOTPRINT = {"preview": 1.0, "final": 0.5}  # voxel size / pixel footprint
BUDGET_FRACTION = 0.5  # default budget: this fraction of the device's global memory
SAMPLES_PER_SEGMENT = (8, 64)  # host samples per spline segment (visibility): at least, at most
OCCUPANCY_RUN_FACTOR = 4  # occupancy runs only on grids whose every-block bound is within 4x the limit
FIT_TOLERANCE = 1.02  # coarsening stops within 2 % of the finest voxel size that fits
RESAMPLE_TRIES = 4  # Plan.make_slices: resamplings at a tighter spacing, at most


@dataclass(frozen=True)
class Plan:
    """A voxelization plan (see the module docstring). Lengths in world units, memory in bytes.

    ``voxel_size``, ``block_size``, ``bounds`` (lo, hi) and ``spacing`` are what the voxelizer
    and the resampling take; ``shape`` the grid's voxels; the voxelizer allocates ``blocks`` of
    its ``blocks_total`` coarse cells (its occupancy pass: the blocks that fragments can reach;
    those they do reach, kept in the grid, are fewer); ``memory`` is the device bytes it needs by
    the voxelizer's ``memory_estimate`` (``memory_parts`` by buffer) for ``n_slices`` slices,
    against ``memory_budget``. ``footprint`` is a pixel's size at the nearest cloth in view,
    ``nearest`` its view depth (None for an orthographic camera); ``coarsened`` the factor by
    which the budget coarsened the voxel size (1.0: not at all); ``voxel_size_given``: the caller
    chose the voxel size. ``notes`` say why.
    """

    quality: str
    voxel_size: float
    block_size: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    spacing: float
    shape: tuple[int, int, int]
    blocks: int
    blocks_total: int
    n_slices: int
    memory: int
    memory_budget: int
    footprint: float
    nearest: float | None
    coarsened: float
    frames: int = 1
    voxel_size_given: bool = False
    memory_parts: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    _kept: dict = field(default_factory=dict, compare=False, repr=False)  # plan(keep=True): scene, slices

    # -- use ------------------------------------------------------------------------------------
    def voxelize_args(self) -> dict:
        """Keyword arguments of :func:`clvox.voxelize` that carry out this plan."""
        lo, hi = self.bounds
        return {"voxel_size": self.voxel_size, "block_size": self.block_size, "bounds": (lo, hi),
                "spacing": self.spacing, "memory_budget": self.memory_budget}

    def make_slices(self, scene: Scene, *, device=None):
        """The slices of ``scene`` at most the plan's spacing apart (:func:`clvox.make_slices`).

        The resampling spaces samples evenly along a 16-chord estimate of each segment's arc, so
        on sharply bent segments they land further apart than asked; where they would exceed
        the voxelizer's ``SPACING_TOLERANCE`` (a device reduction, :func:`clvox.resampling.slice_stats`),
        the scene is resampled at a spacing reduced by the excess (at most ``RESAMPLE_TRIES``
        times). Slices that ``plan(scene, ..., keep=True)`` made on ``device`` are the first try
        (handed over once, with the voxelizer's occupancy of the planned grid, which
        :func:`clvox.voxelize` then takes)."""
        slices = self._kept.get("slices")
        if slices is not None and self._kept["scene"] is scene and slices.runtime is get_runtime(device):
            self._kept.clear()
        else:
            slices = None
        d = self.spacing
        for attempt in range(RESAMPLE_TRIES):
            if slices is None:
                slices = make_slices(scene, spacing=d, device=device)
            widest = slice_stats(slices).max_spacing
            if widest <= SPACING_TOLERANCE * self.spacing or attempt == RESAMPLE_TRIES - 1:
                return slices
            d *= self.spacing / widest
            slices = None

    def spec(self) -> GridSpec:
        """The grid the voxelizer builds for this plan."""
        lo, hi = self.bounds
        return GridSpec.from_bounds(lo, hi, self.voxel_size, self.block_size, 0)

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    # -- output ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "_kept"}
        d["memory_parts"] = dict(self.memory_parts)
        d["bounds"] = [list(self.bounds[0]), list(self.bounds[1])]
        d["notes"] = list(self.notes)
        return d

    def rows(self) -> list[tuple[str, str]]:
        """(label, value) rows of :meth:`table`."""
        nx, ny, nz = self.shape
        lo, hi = self.bounds
        b = self.block_size
        depth = f" at depth {self.nearest:.4g}" if self.nearest is not None else " (orthographic)"
        return [
            ("quality", "voxel size given" if self.voxel_size_given else
             f"{self.quality} ({_frac(VOXELS_PER_FOOTPRINT[self.quality])} pixel voxels at the nearest cloth in view)"),
            ("voxel size", f"{self.voxel_size:.4g}" + (f" (coarsened x{self.coarsened:.2f} for the budget)"
                                                     if self.coarsened > 1 else "")),
            ("voxels", f"{nx} x {ny} x {nz} = {fmt_count(self.n_voxels)} in blocks of {b}^3"),
            ("blocks", f"{self.blocks} of {self.blocks_total} allocated by the occupancy pass "
                       f"({fmt_count(self.blocks * b**3)} voxels; fewer stay occupied)"),
            ("memory", f"{fmt_bytes(self.memory)} estimated, budget {fmt_bytes(self.memory_budget)}"),
            ("slices", fmt_count(self.n_slices) + (f" (largest of {self.frames} frames)" if self.frames > 1 else "")),
            ("slice spacing", f"{self.spacing:.4g} ({self.spacing / self.voxel_size:.2f} voxel)"),
            ("bounds", f"{_vec(lo)} .. {_vec(hi)}"),
            ("pixel footprint", f"{self.footprint:.4g}{depth}"),
        ]

    def table(self) -> str:
        """The plan as a short text table, then one ``why:`` line per note."""
        rows = self.rows()
        width = max(len(k) for k, _ in rows)
        return "\n".join([f"{k:<{width}}  {v}" for k, v in rows] + [f"why: {n}" for n in self.notes])

    def __str__(self) -> str:
        return self.table()


def plan(scene: Scene | Sequence[Scene], camera: Camera | None, *, memory_budget: int | None = None,
         quality: str = "preview", voxel_size: float | None = None, device=None, keep: bool = False) -> Plan:
    """Plan the voxelization of ``scene`` (or of every frame of a list of scenes) for ``camera``.

    ``camera`` None frames the whole cloth (:meth:`Camera.framing`, 640x480). ``quality``:
    ``"preview"`` (voxels of about a pixel) or ``"final"`` (half a pixel). ``memory_budget``:
    device bytes the voxelization may use (default: half of ``device``'s global memory); the
    voxel size is coarsened to fit it. ``voxel_size`` (world units) overrides the footprint's:
    the plan then keeps it and raises :class:`MemoryBudgetError` if it does not fit the budget.
    ``keep`` (one scene): the plan keeps the slices it made on ``device`` at its spacing and the
    voxelizer's occupancy of its grid, for :meth:`Plan.make_slices` to hand over and
    :func:`clvox.voxelize` to take, so that neither is computed twice (device memory: the
    slices and their pixel counts, until they are handed over and dropped).
    Raises :class:`InputError` when the camera sees none of the cloth and
    :class:`MemoryBudgetError` when no voxel size fits.
    """
    scenes = [scene] if isinstance(scene, Scene) else list(scene) if isinstance(scene, (list, tuple)) else None
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        fail("scene", "a clvox.Scene or a non-empty list of them", scene, "plan")
    one_of("quality", quality, QUALITIES)
    if camera is not None:
        instance("camera", camera, Camera, "None or a clvox.Camera", where="plan")
    if voxel_size is not None:
        voxel_size = positive("voxel_size", voxel_size, unit="world units")
    if any(s.n_yarns == 0 for s in scenes):
        raise InputError("plan: the scene has no yarns")
    clouds = [_Cloud(s) for s in scenes]
    whole = (np.min([c.lo for c in clouds], axis=0), np.max([c.hi for c in clouds], axis=0))
    if camera is None:
        camera = Camera.framing(*whole)
    settings = RasterSettings()
    limits = _device_limits(device)
    budget, budget_note = _budget(memory_budget, limits)
    notes = []

    # Visibility: the samples that can show in the picture, their box and the nearest depth.
    planes = frustum_planes(camera)
    forward = camera.basis()[2]
    boxes, depth = [], math.inf
    for c in clouds:
        seen = c.near_frustum(planes)
        if seen.any():
            p, reach = c.points[seen], c.reach[seen, None]
            boxes.append((np.maximum((p - reach).min(axis=0), c.lo), np.minimum((p + reach).max(axis=0), c.hi)))
            depth = min(depth, float(np.min((p - np.asarray(camera.eye)) @ forward - reach[:, 0])))
    if not boxes:
        raise InputError("the camera sees none of the cloth: aim it at the cloth (or leave the camera out to frame it)")
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    kept = float(np.prod(hi - lo)) / max(float(np.prod(whole[1] - whole[0])), 1e-300)
    notes.append("bounds: the whole cloth is in view" if kept > 0.999 else
                 f"bounds cropped to what the camera sees: {100 * kept:.0f} % of the cloth's box")

    # Voxel size from the footprint.
    factor = VOXELS_PER_FOOTPRINT[quality]
    if camera.projection == "perspective":
        nearest = max(depth, float(camera.near))
        footprint = nearest * 2.0 * math.tan(math.radians(camera.fov_deg) / 2.0) / camera.height
        where = f"at depth {nearest:.4g}, the nearest cloth in view"
    else:
        nearest = None
        footprint = float(camera.ortho_height) / camera.height
        where = "(orthographic)"
    h = factor * footprint
    r_min = min(float(s.radius.min()) for s in scenes)
    h_min = _finest_allowed(lo, hi, max(float(s.radius.max()) for s in scenes), settings)
    if voxel_size is not None:
        if voxel_size < h_min:
            raise InputError(f"voxel_size {voxel_size:g} is finer than the voxelizer's float32 and raster limits "
                             f"allow for these bounds ({h_min:.4g})")
        h = float(voxel_size)
        notes.append(f"voxel size {h:.4g} given ({h / footprint:.2f} of the pixel footprint {footprint:.4g} {where})")
    else:
        notes.append(f"voxel size {_frac(factor)} of the pixel footprint {footprint:.4g} {where} ({quality})")
    if voxel_size is None and h > r_min:
        notes.append(f"voxel size capped at the smallest yarn radius {r_min:.4g}: coarser voxels would fatten the "
                     f"yarns (the yarns are thinner than the picture's pixels)")
        h = r_min
    if h < h_min:
        notes.append(f"voxel size raised to {h_min:.4g}, the finest the voxelizer's float32 and raster limits allow "
                     f"for these bounds")
        h = h_min

    # Block size and budget.
    costs: dict = {}
    held: dict = {}  # keep: the slices (and kept occupancy) of the finest fitting voxel size tried

    def cost(h_try: float):
        if h_try not in costs:
            *costs[h_try], slices = _best_blocks(clouds, lo, hi, h_try, settings, limits, budget, device,
                                                 keep and len(scenes) == 1)
            if slices is not None and _fits(costs[h_try][1], budget, limits) and h_try < held.get("h", math.inf):
                if held:
                    release_kept(held["slices"])
                held.update(h=h_try, slices=slices)
            elif slices is not None:
                release_kept(slices)
        return costs[h_try]

    h_fit = h
    if not _fits(cost(h)[1], budget, limits):
        if voxel_size is not None:
            raise MemoryBudgetError(f"voxel size {h:.4g} needs {'up to ' if cost(h)[5] else ''}"
                                    f"{fmt_bytes(cost(h)[1].total)}, more than the memory budget {fmt_bytes(budget)}: "
                                    f"give a coarser voxel size, a larger budget, or leave the voxel size to the plan")
        h_fit = _coarsen(cost, h, budget, limits)
        if h_fit is None:
            raise MemoryBudgetError(f"no voxel size fits the memory budget {fmt_bytes(budget)}: even a coarse grid "
                                    f"needs more ({cost(h)[1].describe()} at voxel size {h:.4g})")
        need = ("up to " if cost(h)[5] else "") + fmt_bytes(cost(h)[1].total)
        notes.append(f"voxel size coarsened x{h_fit / h:.2f} to fit the budget: at {h:.4g} the voxelizer would "
                     f"need {need}")
    spec, est, n_blocks, n_slices, candidates, _ = cost(h_fit)
    notes.append(f"block size {spec.block_size}: the least memory among " + ", ".join(
        f"{b} ({'>= ' if how == 'skipped' else 'up to ' if how == 'bound' else ''}{fmt_bytes(m)})"
        for b, m, how in candidates))
    notes.append(budget_note)
    notes.append(f"slice spacing {SPACING_RATIO} voxel: measured hole-free up to {HOLE_FREE_RATIO} (docs/planning.md)")
    if len(scenes) > 1:
        notes.append(f"one grid for {len(scenes)} frames: the finest voxel size any needs, the union of their bounds")
    return Plan(quality=quality, voxel_size=float(h_fit), block_size=spec.block_size,
                bounds=(tuple(float(v) for v in lo), tuple(float(v) for v in hi)),
                spacing=float(SPACING_RATIO * h_fit), shape=spec.shape, blocks=int(n_blocks),
                blocks_total=int(np.prod(spec.coarse_shape)), n_slices=int(n_slices), memory=int(est.total),
                memory_budget=int(budget), footprint=float(footprint), nearest=nearest, coarsened=float(h_fit / h),
                frames=len(scenes), voxel_size_given=voxel_size is not None,
                memory_parts={k: int(v) for k, v in est.parts.items()}, notes=tuple(notes),
                _kept={"scene": scenes[0], "slices": held["slices"]} if held.get("h") == h_fit else {})


# --------------------------------------------------------------------------------------------
# Geometry


def frustum_planes(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The view frustum as 6 planes ``n . p >= o``: unit inward normals (6, 3) and offsets (6,).

    Order: left, right, bottom, top, near, far; world coordinates. ``n . p - o`` is a point's
    signed distance to each plane, positive inside.
    """
    r, u, f = (np.asarray(v, dtype=np.float64) for v in camera.basis())
    eye = np.asarray(camera.eye, dtype=np.float64)
    if camera.projection == "perspective":
        ty = math.tan(math.radians(camera.fov_deg) / 2.0)
        tx = ty * camera.aspect
        sides = [(tx * f + r) / math.hypot(1, tx), (tx * f - r) / math.hypot(1, tx),
                 (ty * f + u) / math.hypot(1, ty), (ty * f - u) / math.hypot(1, ty)]
        offsets = [float(n @ eye) for n in sides]
    else:
        hh = float(camera.ortho_height) / 2.0
        hw = hh * camera.aspect
        sides = [r, -r, u, -u]
        offsets = [float(r @ eye) - hw, -float(r @ eye) - hw, float(u @ eye) - hh, -float(u @ eye) - hh]
    normals = np.array(sides + [f, -f])
    offsets += [float(f @ eye) + float(camera.near), -float(f @ eye) - float(camera.far)]
    return normals, np.array(offsets)


class _Cloud:
    """Host samples of a scene's centerlines: points (P, 3), and per point the reach of its slices
    (sqrt(2) radius, the slice square's half diagonal, plus the distance to the next sample).

    Segments get enough samples (within SAMPLES_PER_SEGMENT) to lie about a quarter radius apart.
    ``segments`` (:class:`clvox.resampling.Segments`) hold each segment's arc length as
    :func:`clvox.make_slices` measures it, from which :meth:`n_slices` counts the slices of any
    spacing as make_slices lays them out; make_slices takes them instead of measuring again.
    """

    CHUNK = 1 << 16  # segments per step: bounds the temporary arrays

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.segments = seg = Segments.of(scene)
        quads = seg.quads
        radius = scene.radius[seg.yarn]
        chord = np.linalg.norm(quads[:, 2] - quads[:, 1], axis=1)
        self.k = k = int(np.clip(np.ceil(4.0 * float(np.max(chord / radius))), *SAMPLES_PER_SEGMENT))
        weights = catmull_rom_weights(np.arange(k + 1) / k)
        self.points = np.empty((len(quads), k + 1, 3))
        self.seg_reach = np.empty(len(quads))  # per segment: the reach of its samples' slices
        self.seg_centre = np.empty((len(quads), 3))  # and a ball holding its samples
        self.seg_ball = np.empty(len(quads))
        lo, hi = [], []
        for a in range(0, len(quads), self.CHUNK):
            pts = self.points[a:a + self.CHUNK]
            np.matmul(weights, quads[a:a + self.CHUNK], out=pts)
            d = np.diff(pts, axis=1)
            self.seg_reach[a:a + len(pts)] = math.sqrt(2.0) * radius[a:a + len(pts)] + np.sqrt(
                np.einsum("sij,sij->si", d, d).max(axis=1))
            centre = self.seg_centre[a:a + len(pts)] = 0.5 * (pts[:, 0] + pts[:, -1])
            off = pts - centre[:, None]
            self.seg_ball[a:a + len(pts)] = np.sqrt(np.einsum("sij,sij->si", off, off).max(axis=1))
            reach = self.seg_reach[a:a + len(pts), None]
            lo.append((pts.min(axis=1) - reach).min(axis=0))
            hi.append((pts.max(axis=1) + reach).max(axis=0))
        self.points = self.points.reshape(-1, 3)
        self.reach = np.repeat(self.seg_reach, k + 1)
        nseg = scene.n_segments()
        self.open_ends = int(np.count_nonzero(~scene.closed & (nseg > 0)))  # an open yarn's extra last sample
        self.lo, self.hi = np.min(lo, axis=0), np.max(hi, axis=0)

    def near_frustum(self, planes) -> np.ndarray:
        """Which samples lie within their reach of the frustum (a superset of those that can show):
        a segment whose ball lies that far inside every plane keeps all its samples, one whose
        ball lies beyond a plane none; the samples of the others are tested one by one."""
        normals, offsets = planes
        dist = self.seg_centre @ normals.T - offsets[None, :] + self.seg_reach[:, None]
        ball = self.seg_ball[:, None]
        inside, outside = np.all(dist >= ball, axis=1), np.any(dist < -ball, axis=1)
        keep = np.repeat(inside, self.k + 1)
        edge = np.flatnonzero(~inside & ~outside)
        for a in range(0, len(edge), self.CHUNK):
            idx = (edge[a:a + self.CHUNK, None] * (self.k + 1) + np.arange(self.k + 1)).reshape(-1)
            d = self.points[idx] @ normals.T - offsets
            keep[idx] = np.all(d >= -self.reach[idx, None], axis=1)
        return keep

    def n_slices(self, spacing: float) -> int:
        """Slices :func:`clvox.make_slices` makes at ``spacing``: max(1, ceil(arc / spacing)) per
        segment, plus the last knot of every open yarn (clvox.resampling.common.sample_layout)."""
        return int(np.maximum(1.0, np.ceil(self.segments.arc / spacing)).sum()) + self.open_ends


# --------------------------------------------------------------------------------------------
# Memory


def _device_limits(device) -> tuple[str, int, int]:
    rt = get_runtime(device)
    return rt.name, int(rt.device.global_mem_size), int(rt.device.max_mem_alloc_size)


def _budget(memory_budget, limits) -> tuple[int, str]:
    name, global_mem, _ = limits
    if memory_budget is None:
        budget = int(BUDGET_FRACTION * global_mem)
        return budget, f"memory budget {fmt_bytes(budget)}: half of the {fmt_bytes(global_mem)} of {name}"
    budget = int(positive("memory_budget", memory_budget, unit="bytes"))
    note = f"memory budget {fmt_bytes(budget)} (given)"
    if budget > global_mem:
        note += f", more than the {fmt_bytes(global_mem)} of {name}: the device's memory limits the plan"
    return budget, note


def _fits(est, budget: int, limits) -> bool:
    return est.total <= min(budget, limits[1]) and est.largest[1] <= limits[2]


def _best_blocks(clouds, lo, hi, h: float, settings: RasterSettings, limits, budget: int, device, keep: bool):
    """(spec, estimate, blocks, slices, [(block size, bytes, how)], upper, kept) of the block size
    needing least memory at ``h``; ``upper``: its estimate is the every-block bound, not a count;
    ``kept``: with ``keep`` (one frame), the slices the occupancy ran on, holding the occupancy of
    the chosen grid if it was counted (:func:`clvox.voxelizer.allocated_blocks`), else None.

    Block sizes are tried from the smallest. The voxelizer's occupancy pass counts, per frame, the
    blocks it allocates; it runs only where the grid with every block allocated needs at most
    OCCUPANCY_RUN_FACTOR times the memory limit, further out that bound stands in ("bound"), so
    that planning never runs the occupancy of a hopelessly large grid. Allocation nests: a block
    contains the smaller blocks of the same grid and the voxelizer flags it whenever it would flag
    one of them, so a larger block size allocates at least the voxels a smaller one does. A size
    whose pool cannot then be smaller than the best counted one is not run ("skipped").
    """
    spacing = SPACING_RATIO * h
    limit = min(budget, limits[1])
    n = [c.n_slices(spacing) for c in clouds]
    prof = clouds[0].scene.profile.shape
    n_yarns = max(c.scene.n_yarns for c in clouds)
    specs = {b: GridSpec.from_bounds(lo, hi, h, b, 0) for b in BLOCK_SIZES}
    cells = {b: int(np.prod(specs[b].coarse_shape, dtype=np.int64)) for b in BLOCK_SIZES}

    def estimate(b: int, blocks: int):
        return memory_estimate(specs[b], blocks, max(n), settings, prof, n_yarns)

    kept = {}  # a single frame's slices, made once for every block size

    def count(b: int) -> list:
        """Per frame: the blocks the occupancy pass allocates, or None where the grid is out of reach."""
        out = []
        for i, (c, n_c) in enumerate(zip(clouds, n)):
            if memory_estimate(specs[b], cells[b], n_c, settings, prof, n_yarns).total > OCCUPANCY_RUN_FACTOR * limit:
                out.append(None)
                continue
            slices = kept.get(i) or make_slices(c.scene, spacing=spacing, device=device, segments=c.segments)
            if len(clouds) == 1:
                kept[i] = slices
            out.append(allocated_blocks(slices, [specs[b]], device=device, keep=keep)[0])
        return out

    results = {}  # block size -> (estimate, blocks, how)
    counted = None  # (block size, per-frame counts) of the largest block size counted so far
    for b in BLOCK_SIZES:
        if counted is not None:
            b0, per0 = counted
            least = max(-(-k * b0**3 // b**3) for k in per0)
            bound = estimate(b, least)
            if bound.total >= min(e.total for e, _, how in results.values() if how == "counted"):
                results[b] = (bound, least, "skipped")
                continue
        per = count(b)
        if all(k is not None for k in per):
            results[b] = (estimate(b, max(per)), max(per), "counted")
            counted = (b, per)
        else:
            results[b] = (estimate(b, cells[b]), cells[b], "bound")
    tried = [b for b in BLOCK_SIZES if results[b][2] != "skipped"]
    allocatable = [b for b in tried if results[b][0].largest[1] <= limits[2]] or tried
    b = min(allocatable, key=lambda b: (results[b][0].total, -b))
    est, blocks, how = results[b]
    slices = kept.get(0) if keep else None
    if slices is not None:
        release_kept(slices, keep=specs[b])
    return (specs[b], est, blocks, max(n), [(k, e.total, w) for k, (e, _, w) in results.items()], how == "bound",
            slices)


def _coarsen(cost, h: float, budget: int, limits) -> float | None:
    """The finest voxel size above ``h`` (within FIT_TOLERANCE) whose estimate fits, or None.

    Steps up by the cube root of the excess (a grid's memory falls like h^-2 for cloth, a
    surface, and at most like h^-3), then bisects in log(h) between the last miss and the first fit.
    """
    limit = min(budget, limits[1])
    fail = h
    for _ in range(60):
        trial = fail * max(1.1, (cost(fail)[1].total / limit) ** (1.0 / 3.0))
        if _fits(cost(trial)[1], budget, limits):
            fit = trial
            break
        fail = trial
    else:
        return None
    while fit / fail > FIT_TOLERANCE:
        mid = math.sqrt(fit * fail)
        if _fits(cost(mid)[1], budget, limits):
            fit = mid
        else:
            fail = mid
    return fit


def _finest_allowed(lo, hi, r_max: float, settings: RasterSettings) -> float:
    """The finest voxel size :func:`clvox.voxelize` accepts for these bounds (its raster limits)."""
    s = settings.raster_scale
    coord = float(np.max(np.abs(np.concatenate([lo, hi]))))
    extent = float(np.max(np.asarray(hi) - np.asarray(lo)))
    return 1.001 * max(coord / MAX_COORD_VOXELS, extent * s / (MAX_RASTER - 2),
                       2.0 * math.sqrt(2.0) * r_max * s / (MAX_QUAD_PIXELS - 3), 1e-300)


# --------------------------------------------------------------------------------------------
# Formatting


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def _frac(x: float) -> str:
    return "1" if x == 1 else f"1/{1 / x:g}" if x < 1 else f"{x:g}"
