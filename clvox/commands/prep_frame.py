"""One frame of ``clvox prep`` and each step of it on a device: its plan's options, slices and
voxelization, its share of a common brick layout, its export and preview (used by
:mod:`clvox.commands.prep` in this process and by :mod:`clvox.commands.prep_cluster` on a Dask
worker); a frame that fails is skipped and reported (:func:`skip`).
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path

from .camera_args import check_memory


@dataclass
class Frame:
    """One input file and what became of it."""

    number: int | None
    path: Path
    scene: object = None
    error: str | None = None
    plan: object = None
    out: str = "."
    slices: object = None
    results: dict = field(default_factory=dict)


def label(frame: Frame, stage: str) -> str:
    """A stage's name as progress shows it: ``frame N: stage`` in a sequence."""
    return stage if frame.number is None else f"frame {frame.number}: {stage}"


def skip(frame: Frame, exc: Exception, progress, sequence: bool) -> None:
    """Record a frame's failure (a sequence skips it, reported now and in the summary); a lone scene re-raises."""
    if not sequence:
        raise exc
    frame.error = str(exc)
    progress.note(f"clvox prep: frame {frame.number} ({frame.path}) skipped: {exc}")


def plan_options(args, rt) -> dict:
    """The keywords of :func:`clvox.plan` that prep's options give, on the device ``rt``."""
    return {"memory_budget": args.memory_budget, "quality": args.quality, "voxel_size": args.voxel_size, "device": rt}


def voxelize_frame(f: Frame, progress, rt, args, camera):
    from ..compositor import PreviewMemory, memory_estimate
    from ..voxelizer import voxelize

    with progress.stage("slices", label(f, "slices")):
        slices = f.plan.make_slices(f.scene, device=rt)
    # the voxelization the plan sized, and the preview drawn while its grid is held (host copy on a GPU)
    grid_host = 0 if rt.shares_host_memory else f.plan.memory_parts.get("block pool", 0)
    shown = PreviewMemory(0, 0, {}) if args.no_preview else memory_estimate(
        camera, slices, image_file=".png", global_mem=rt.device.global_mem_size, max_alloc=rt.device.max_mem_alloc_size)
    check_memory(args, camera, rt, shown, before=("voxelization", f.plan.memory, grid_host))
    with progress.stage("voxelize", label(f, "voxelize")) as update:
        grid = voxelize(slices, **f.plan.voxelize_args(), device=rt, progress=update)
    notes = list(grid.meta.get("notes", ()))
    for note in notes:
        progress.note(f"clvox prep: warning: {label(f, note)}")
    f.results["slices"] = len(slices)
    f.results["grid"] = {"origin": list(grid.spec.origin), "voxel_size": grid.voxel_size, "shape": list(grid.shape),
                         "block_size": grid.block_size, "blocks_allocated": int(grid.meta.get("blocks_allocated", 0)),
                         "blocks_kept": grid.n_blocks, "bytes": grid.memory_bytes, "notes": notes}
    f.slices = slices
    return grid


def occupied(grid, args):
    """The occupied bricks of ``grid`` at the export's brick size (a common layout's share of it)."""
    from ..export.layout import occupied_bricks
    from ..export.mitsuba3 import default_brick_size

    return occupied_bricks(grid, args.brick_size or default_brick_size(grid, args.layout))


def union_note(union, frames, progress):
    """``union`` of the frames' bricks (None where no brick is occupied), announced."""
    import numpy as np

    if union is not None and not union.any():
        union = None
    f_count = sum(1 for f in frames if f.error is None)
    if union is not None:
        progress.note(f"common grid: {int(np.count_nonzero(union))} bricks occupied in some of {f_count} frames")
    return union


def export_frame(f: Frame, grid, out: Path, camera, light, args, progress, rt, bricks) -> None:
    from .. import export, preview
    from ..types.image import write_png

    with progress.stage("export", label(f, "export"), unit="bytes") as update:
        result = export.mitsuba(grid, out, layout=args.layout, brick_size=args.brick_size, camera=camera,
                                light=light, spp=args.spp, progress=update, bricks=bricks)
    f.results["export"] = {"layout": result.layout, "brick_size": result.brick_size, "bricks": result.n_bricks,
                           "media": result.n_media, "volume_bytes": result.volume_bytes, "variant": result.variant,
                           "notes": list(result.notes)}
    if args.save_grid:
        with progress.stage("save grid", label(f, "save grid")):
            grid.save(out / "grid.npz")
    if not args.no_preview:
        # the device radix sort where this build has it (clvox.sorting), else the host sort
        sort = "radix" if importlib.util.find_spec("clvox.sorting") else "numpy"
        with progress.stage("preview", label(f, "preview")):
            image = preview(f.slices, camera, light, sort=sort, device=rt)
            write_png(out / "preview.png", image)
        f.results["preview"] = str(Path(f.out) / "preview.png")
    f.slices = None
