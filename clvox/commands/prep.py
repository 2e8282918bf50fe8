"""``clvox prep``: scene file -> plan -> slices -> voxel grid -> Mitsuba 3 scene + preview image.

One scene: OUT_DIR holds the export (scene.xml, volumes/, export.json), preview.png,
camera.json and prep.json (the plan, the grid, the export and the time of every stage). A
numbered sequence (``frame_%04d.bcc``): OUT_DIR/frame_0001/ ... hold one such set per frame,
OUT_DIR holds camera.json and prep.json (every frame's status). Every frame is seen by the same
camera (the one given, else one framing all frames); without ``--common-grid`` each frame gets
its own plan. A frame that cannot be read or prepared is reported on stderr, skipped, listed in
the summary and prep.json, and the exit status is 3.

No lost work: OUT_DIR is built as a hidden staging directory beside it and takes its name only
when everything is written (:func:`clvox.export.outdir.staged_dir`, the mechanism the export
itself uses); a failed or interrupted run leaves the previous OUT_DIR as it was, and a
non-empty OUT_DIR is replaced only with ``--force``.

Common grid (``--common-grid``): one plan for all frames (the finest voxel size any frame needs,
the union of their bounds: the same grid origin, voxel size, shape and block size), and one
Mitsuba layout: the union of the frames' occupied bricks, so every frame's scene.xml has the
same boxes and only the volumes differ. That needs every frame's bricks before the first
export, so frames are voxelized twice (once for the union, once to export), except those whose
grids fit ``GRID_CACHE_BYTES`` of host memory together, which are kept from the first pass.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..checks import positive, positive_int
from ..errors import ClvoxError, InputError
from .camera_args import add_camera_arguments, camera_from_args, check_memory
from .load_args import add_loading_arguments, load, load_options

EXIT_FRAMES_FAILED = 3
GRID_CACHE_BYTES = 1 << 30
#: The default image size: the example (examples/scenes/twill.wif) is prepared in 21-29 s at it
#: on two shared CPU cores (PoCL, kernels cached; the very first run builds them: 99 s), 135 MB of
#: output; 400x300 took 55 s.
DEFAULT_SIZE = (320, 240)

EPILOG = """\
output: OUT_DIR/scene.xml + volumes/ + export.json (the Mitsuba 3 scene), preview.png,
  camera.json (reusable with --camera), prep.json (plan, grid, export, timings). A sequence:
  OUT_DIR/frame_0001/ ... each hold a frame's Mitsuba scene and preview.png; camera.json and
  prep.json (every frame's status) sit in OUT_DIR.

scene files: .wif (WIF 1.1 weaving drafts), .bcc (binary curve collections, C0 or PL),
  .obj (Wavefront polylines, `l` elements), .npz (clvox scenes or plain polylines); another
  extension is read by its content. A pattern with %d or %04d (quote it) is a numbered sequence.

examples:
  clvox prep examples/scenes/twill.wif -o out
  clvox prep examples/scenes/twill.wif --plan-only --quality final --size 1920x1080
  clvox prep cloth.bcc --radius 0.12 --twist 8 --eye 3 -4 5 --target 2 2 0 -o out --force
  clvox prep 'sim/frame_%04d.bcc' --common-grid -o anim
  clvox render out/scene.xml --spp 64 -o out/render.exr --png

The plan: voxels of about one pixel at the nearest cloth in view (--quality final: half a
pixel), slices 0.45 voxel apart (no holes), the grid cropped to what the camera sees, block size
and voxel size fitted to the memory budget (docs/planning.md). --plan-only prints it and writes
nothing. A --size whose memory (the voxelization the plan sized, then the preview image) would
exceed this machine's is refused before anything is allocated.

exit status: 0 done; 1 failed (device, memory); 2 bad input (a one-line reason on stderr);
3 some frames of a sequence could not be read or prepared and were skipped (listed in the
summary and prep.json); 130 interrupted. On any failure OUT_DIR is left as it was."""


def register(sub) -> None:
    p = sub.add_parser("prep", help="plan, voxelize and export a scene for Mitsuba 3, with a preview image",
                       description="Read a cloth scene, plan the voxelization for the camera, resample the yarns "
                                   "into slices, voxelize them on OpenCL, and write a Mitsuba 3 scene "
                                   "(volumes + scene.xml) and a preview image into OUT_DIR.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene file, or a numbered sequence pattern such as 'frames/frame_%%04d.bcc'")
    p.add_argument("-o", "--output", metavar="OUT_DIR", help="output directory (required unless --plan-only)")
    p.add_argument("--plan-only", action="store_true", help="print the plan and stop; write nothing")
    p.add_argument("--force", action="store_true", help="replace OUT_DIR if it exists and is not empty")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr (a bar per stage on a terminal, "
                                                        "a line per stage otherwise)")
    p.add_argument("--device", help="OpenCL device spec (see `clvox info`; default $CLVOX_DEVICE or the first)")

    add_loading_arguments(p)

    add_camera_arguments(p, "camera and light (default: framing the whole cloth)", size=DEFAULT_SIZE)

    pl = p.add_argument_group("plan")
    pl.add_argument("--quality", choices=["preview", "final"], default="preview",
                    help="preview: voxels of about a pixel (default); final: half a pixel")
    pl.add_argument("--memory-budget", type=_bytes_arg, metavar="SIZE",
                    help="device memory the voxelization may use, e.g. 2G, 512M (binary units; default: half "
                         "the device's)")
    pl.add_argument("--voxel-size", type=float, help="voxel edge in scene units instead of the planned one")
    pl.add_argument("--common-grid", action="store_true",
                    help="sequences: one grid and one Mitsuba brick layout for every frame (temporally coherent)")

    ex = p.add_argument_group("export")
    ex.add_argument("--layout", choices=["auto", "bricks", "dense"], default="auto",
                    help="auto (default): a few large boxes around the cloth, chosen by a measured cost model "
                         "(docs/formats.md); bricks: the occupied bricks merged exactly into boxes; dense: one "
                         "box over the grid")
    ex.add_argument("--brick-size", type=int, help="brick edge in voxels (default: the grid's block size)")
    ex.add_argument("--spp", type=int, default=64, help="samples per pixel stored in scene.xml (default 64)")
    ex.add_argument("--no-preview", action="store_true", help="skip preview.png")
    ex.add_argument("--save-grid", action="store_true", help="also write the voxel grid as grid.npz "
                                                             "(clvox.SparseGrid.load)")
    p.set_defaults(run=run)


# --------------------------------------------------------------------------------------------
# Argument types


_UNITS = {"": 1, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def parse_bytes(text: str) -> int:
    """Bytes of a size such as ``2G``, ``512M``, ``1.5GiB``, ``64k`` or ``1000000`` (binary units)."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgtb]?)(?:i?b)?\s*", text.lower())
    if not m or float(m.group(1)) <= 0:
        raise ValueError(f"a memory size looks like 2G, 512M or 1.5GiB, got {text!r}")
    return int(float(m.group(1)) * _UNITS[m.group(2)])


def _bytes_arg(text: str) -> int:
    try:
        return parse_bytes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def is_sequence(pattern: str) -> bool:
    """Whether ``pattern`` names a numbered sequence (a %d / %0Nd field in its file name) rather than a file."""
    return not Path(pattern).is_file() and re.search(r"%0?\d*d", Path(pattern).name.replace("%%", "")) is not None


# --------------------------------------------------------------------------------------------
# The run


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


def run(args, progress=None) -> int:
    """Carry out ``clvox prep``; ``progress``: a ``_progress.Progress`` to report to (default: stderr's)."""
    from ..cl import get_runtime
    from ..export.outdir import check_destination
    from ..io import expand_sequence
    from ._progress import Progress

    if not args.plan_only and not args.output:
        raise InputError("give the output directory with -o OUT_DIR (or --plan-only to only print the plan)")
    if args.output and not args.plan_only:
        check_destination(args.output, args.force)
    positive_int("--spp", args.spp)
    if args.brick_size is not None:
        positive_int("--brick-size", args.brick_size, unit="voxels")
    if args.voxel_size is not None:
        positive("--voxel-size", args.voxel_size, unit="scene units")
    options = load_options(args)
    if progress is None:
        progress = Progress.for_stream(args.quiet)
    sequence = is_sequence(args.scene)
    if args.common_grid and not sequence:
        raise InputError("--common-grid applies to a numbered sequence (a pattern such as 'frame_%04d.bcc')")
    missing = []
    if sequence:
        found = expand_sequence(args.scene)
        width = max(4, max(len(str(n)) for n, _ in found))
        frames = [Frame(n, p, out=f"frame_{n:0{width}d}") for n, p in found]
        numbers = [n for n, _ in found]
        missing = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))
        if missing:
            shown = ", ".join(map(str, missing[:10])) + (", ..." if len(missing) > 10 else "")
            progress.note(f"clvox prep: {len(missing)} frame numbers between {numbers[0]} and {numbers[-1]} have no "
                          f"file: {shown}")
    else:
        frames = [Frame(None, Path(args.scene))]
    t_start = time.perf_counter()
    rt = get_runtime(args.device)

    _load(frames, options, progress, sequence)
    ok = [f for f in frames if f.error is None]
    if not ok:
        raise InputError(f"{args.scene}: none of the {len(frames)} frames could be read ({_first_error(frames)})")
    camera = _camera(args, [f.scene for f in ok])
    _plan(frames, camera, args, progress, rt)
    ok = [f for f in frames if f.error is None]
    if not ok:
        raise InputError(f"{args.scene}: no frame could be planned ({_first_error(frames)})")
    if args.plan_only:
        _print_plans(frames, sequence, args.common_grid)
        return EXIT_FRAMES_FAILED if len(ok) < len(frames) else 0

    from ..export.outdir import staged_dir

    with staged_dir(args.output, force=args.force) as stage:
        _prepare(frames, stage, camera, args, progress, rt, sequence)
        ok = [f for f in frames if f.error is None]
        if not ok:
            raise ClvoxError(f"{args.scene}: every frame failed ({_first_error(frames)})")
        _write_json(stage / "camera.json", camera.to_dict())
        _write_json(stage / "prep.json", _manifest(args, frames, camera, progress, missing,
                                                   time.perf_counter() - t_start))
    _summary(args, frames, progress, sequence, time.perf_counter() - t_start)
    return EXIT_FRAMES_FAILED if len(ok) < len(frames) else 0


def _first_error(frames) -> str:
    return next(f.error for f in frames if f.error is not None)


def _label(frame: Frame, stage: str) -> str:
    return stage if frame.number is None else f"frame {frame.number}: {stage}"


def _fail(frame: Frame, exc: Exception, progress, sequence: bool) -> None:
    """Record a frame's failure (a sequence skips it, reported now and in the summary); a lone scene re-raises."""
    if not sequence:
        raise exc
    frame.error = str(exc)
    progress.note(f"clvox prep: frame {frame.number} ({frame.path}) skipped: {exc}")


def _load(frames, options, progress, sequence: bool) -> None:

    with progress.stage("load", f"load {len(frames)} frames" if sequence else "load") as update:
        for i, f in enumerate(frames):
            try:
                f.scene = load(f.path, options)
            except InputError as exc:
                _fail(f, exc, progress, sequence)
            update(i + 1, len(frames))


def _camera(args, scenes):
    import numpy as np

    lo = np.min([s.bounds()[0] for s in scenes], axis=0)
    hi = np.max([s.bounds()[1] for s in scenes], axis=0)
    return camera_from_args(args, (lo, hi))


def _plan(frames, camera, args, progress, rt) -> None:
    from ..planning import plan

    kw = {"memory_budget": args.memory_budget, "quality": args.quality, "voxel_size": args.voxel_size, "device": rt}
    ok = [f for f in frames if f.error is None]
    if len(frames) == 1 and not args.plan_only:
        kw["keep"] = True  # the plan's slices and occupancy are voxelized, not made again
    if args.common_grid:
        with progress.stage("plan", f"plan one grid for {len(ok)} frames"):
            common = plan([f.scene for f in ok], camera, **kw)
        for f in ok:
            f.plan = common
        return
    with progress.stage("plan") as update:
        for i, f in enumerate(ok):
            try:
                f.plan = plan(f.scene, camera, **kw)
            except ClvoxError as exc:
                _fail(f, exc, progress, f.number is not None)
            update(i + 1, len(ok))


def _print_plans(frames, sequence: bool, common: bool) -> None:
    ok = [f for f in frames if f.error is None]
    if not sequence or common:
        print(ok[0].plan.table())
    else:
        for f in ok:
            print(f"frame {f.number} ({f.path}):")
            print("  " + f.plan.table().replace("\n", "\n  "))
    for f in frames:
        if f.error is not None:
            print(f"frame {f.number} ({f.path}): FAILED: {f.error}")


def _prepare(frames, stage: Path, camera, args, progress, rt, sequence: bool) -> None:
    """Slices, voxelization, export and preview of every frame still standing, into ``stage``."""
    from ..types.camera import Light

    light = Light(direction=tuple(args.light_dir))
    ok = [f for f in frames if f.error is None]
    bricks, cache = None, {}
    if args.common_grid:
        bricks = _common_bricks(ok, args, progress, rt, cache, camera)
    for f in ok:
        if f.error is not None:
            continue
        try:
            grid = cache.pop(f.out, None)
            if grid is None:
                grid = _voxelize(f, progress, rt, args, camera)
            _export(f, grid, stage / f.out if sequence else stage, camera, light, args, progress, rt, bricks)
        except ClvoxError as exc:
            _fail(f, exc, progress, sequence)


def _voxelize(f: Frame, progress, rt, args, camera):
    from ..compositor import PreviewMemory, memory_estimate
    from ..voxelizer import voxelize

    with progress.stage("slices", _label(f, "slices")):
        slices = f.plan.make_slices(f.scene, device=rt)
    # the voxelization the plan sized, and the preview drawn while its grid is held (host copy on a GPU)
    grid_host = 0 if rt.shares_host_memory else f.plan.memory_parts.get("block pool", 0)
    shown = PreviewMemory(0, 0, {}) if args.no_preview else memory_estimate(
        camera, slices, image_file=".png", global_mem=rt.device.global_mem_size, max_alloc=rt.device.max_mem_alloc_size)
    check_memory(args, camera, rt, shown, before=("voxelization", f.plan.memory, grid_host))
    with progress.stage("voxelize", _label(f, "voxelize")) as update:
        grid = voxelize(slices, **f.plan.voxelize_args(), device=rt, progress=update)
    notes = list(grid.meta.get("notes", ()))
    for note in notes:
        progress.note(f"clvox prep: warning: {_label(f, note)}")
    f.results["slices"] = len(slices)
    f.results["grid"] = {"origin": list(grid.spec.origin), "voxel_size": grid.voxel_size, "shape": list(grid.shape),
                         "block_size": grid.block_size, "blocks_allocated": int(grid.meta.get("blocks_allocated", 0)),
                         "blocks_kept": grid.n_blocks, "bytes": grid.memory_bytes, "notes": notes}
    f.slices = slices
    return grid


def _common_bricks(frames, args, progress, rt, cache: dict, camera):
    """The union of the frames' occupied bricks (first pass); grids that fit GRID_CACHE_BYTES are kept."""
    import numpy as np

    from ..export.layout import occupied_bricks
    from ..export.mitsuba3 import default_brick_size

    union, kept = None, 0
    for f in frames:
        try:
            grid = _voxelize(f, progress, rt, args, camera)
        except ClvoxError as exc:
            _fail(f, exc, progress, True)
            continue
        occ = occupied_bricks(grid, args.brick_size or default_brick_size(grid, args.layout))
        union = occ if union is None else union | occ
        if kept + grid.memory_bytes <= GRID_CACHE_BYTES:
            cache[f.out] = grid
            kept += grid.memory_bytes
        else:
            f.slices = None
    if union is not None and not union.any():
        union = None
    f_count = sum(1 for f in frames if f.error is None)
    if union is not None:
        progress.note(f"common grid: {int(np.count_nonzero(union))} bricks occupied in some of {f_count} frames")
    return union


def _export(f: Frame, grid, out: Path, camera, light, args, progress, rt, bricks) -> None:
    from .. import export, preview
    from ..types.image import write_png

    with progress.stage("export", _label(f, "export"), unit="bytes") as update:
        result = export.mitsuba(grid, out, layout=args.layout, brick_size=args.brick_size, camera=camera,
                                light=light, spp=args.spp, progress=update, bricks=bricks)
    f.results["export"] = {"layout": result.layout, "brick_size": result.brick_size, "bricks": result.n_bricks,
                           "media": result.n_media, "volume_bytes": result.volume_bytes, "variant": result.variant,
                           "notes": list(result.notes)}
    if args.save_grid:
        with progress.stage("save grid", _label(f, "save grid")):
            grid.save(out / "grid.npz")
    if not args.no_preview:
        # the device radix sort where this build has it (clvox.sorting), else the host sort
        sort = "radix" if importlib.util.find_spec("clvox.sorting") else "numpy"
        with progress.stage("preview", _label(f, "preview")):
            image = preview(f.slices, camera, light, sort=sort, device=rt)
            write_png(out / "preview.png", image)
        f.results["preview"] = str(Path(f.out) / "preview.png")
    f.slices = None


def _write_json(path: Path, data: dict) -> None:
    from ..files import write_bytes_atomic

    write_bytes_atomic(path, (json.dumps(data, indent=2, default=_jsonable) + "\n").encode())


def _jsonable(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _manifest(args, frames, camera, progress, missing: list, seconds: float) -> dict:
    entries = []
    for f in frames:
        e = {"file": str(f.path), "status": "failed" if f.error else "ok"}
        if f.number is not None:
            e.update({"frame": f.number, "dir": f.out})
        if f.error:
            e["error"] = f.error
        else:
            e["plan"] = f.plan.to_dict()
            e.update(f.results)
        entries.append(e)
    return {"format": "clvox-prep", "version": 1, "scene": args.scene, "common_grid": bool(args.common_grid),
            "camera": camera.to_dict(), "frames": entries, "missing_frames": missing, "seconds": dict(progress.times),
            "total_seconds": seconds}


def _summary(args, frames, progress, sequence: bool, seconds: float) -> None:
    """The closing table on stdout."""
    from ..checks import fmt_bytes, fmt_count

    out = Path(args.output)
    ok = [f for f in frames if f.error is None]
    if not sequence:
        f = ok[0]
        g, e, p = f.results["grid"], f.results["export"], f.plan
        s = f.scene
        rows = [("scene", f"{f.path}: {s.n_yarns} yarns, {len(s.points)} control points"),
                ("plan", f"voxel {p.voxel_size:.4g}, {g['shape'][0]} x {g['shape'][1]} x {g['shape'][2]} in blocks "
                         f"of {g['block_size']}^3, slices {p.spacing:.4g} apart"),
                ("slices", fmt_count(f.results["slices"])),
                ("grid", f"{g['blocks_kept']} blocks kept of {g['blocks_allocated']} allocated, "
                         f"{fmt_bytes(g['bytes'])}"),
                ("export", f"{e['layout']}, {e['media']} media, {fmt_bytes(e['volume_bytes'])} of volumes, "
                           f"render with {e['variant']}"),
                ("output", str(out) + (f" (preview {out / 'preview.png'})" if "preview" in f.results else "")),
                ("time", ", ".join(f"{k} {v:.2f} s" for k, v in progress.times.items()) + f"; total {seconds:.1f} s")]
        width = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
        print(f"next: clvox render {out / 'scene.xml'} --spp {args.spp} -o {out / 'render.exr'} --png")
        return
    print(f"{'frame':>6}  {'file':<24} {'status':<7} {'voxel':>8} {'slices':>8} {'blocks':>7} {'volumes':>10}  dir")
    for f in frames:
        if f.error is not None:
            print(f"{f.number:>6}  {f.path.name:<24} {'FAILED':<7} {f.error}")
            continue
        g, e = f.results["grid"], f.results["export"]
        print(f"{f.number:>6}  {f.path.name:<24} {'ok':<7} {g['voxel_size']:>8.4g} {fmt_count(f.results['slices']):>8} "
              f"{g['blocks_kept']:>7} {fmt_bytes(e['volume_bytes']):>10}  {out / f.out}")
    failed = len(frames) - len(ok)
    print(f"{len(ok)} of {len(frames)} frames prepared" + (f", {failed} FAILED (skipped)" if failed else "")
          + (", one common grid and brick layout" if args.common_grid else "") + f"; {seconds:.1f} s "
          f"({', '.join(f'{k} {v:.1f} s' for k, v in progress.times.items())})")
    print(f"next: clvox render {out / ok[0].out / 'scene.xml'} --spp {args.spp} -o {out / ok[0].out / 'render.exr'} "
          f"--png")
