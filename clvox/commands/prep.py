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

A cluster (``--workers N``: a Dask ``LocalCluster`` of N worker processes, started and closed
here; ``--scheduler ADDRESS``: a running one; the ``dask`` extra): the frames of a sequence are
read and framed here, then planned (here once with ``--common-grid``), voxelized, exported and
previewed by the workers, each on its own device (``--device``: one spec, or one per worker
separated by commas, a spec matching several devices giving worker k the k-th;
:mod:`clvox.distributed.cluster`). Each worker reads its frame's file, so the scene files and
OUT_DIR must be at the same paths on every worker's host. Each frame is written by its worker
into its own staged folder (:func:`staged_dir` inside OUT_DIR's staging directory), so a worker
killed mid-frame leaves no partial folder and Dask runs the frame again on another worker; the
frames are byte for byte those of the in-process run. Progress: a line per frame done (its
worker's device and seconds) and the frames done / total. Ctrl-C cancels the frames not done,
stops a local cluster (elsewhere waits for the frames running), and leaves OUT_DIR as it was.

Common grid (``--common-grid``): one plan for all frames (the finest voxel size any frame needs,
the union of their bounds: the same grid origin, voxel size, shape and block size), and one
Mitsuba layout: the union of the frames' occupied bricks, so every frame's scene.xml has the
same boxes and only the volumes differ. That needs every frame's bricks before the first
export, so frames are voxelized twice (once for the union, once to export), except those whose
grids fit ``GRID_CACHE_BYTES`` of host memory together, which are kept from the first pass.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import re
import time
from pathlib import Path

from ..checks import positive, positive_int
from ..errors import ClvoxError, InputError
from .camera_args import add_camera_arguments, camera_from_args
from .load_args import add_loading_arguments, load, load_options
from .prep_frame import Frame, export_frame, occupied, plan_options, skip, union_note, voxelize_frame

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
  clvox prep 'sim/frame_%04d.bcc' -o anim --workers 2            (a local Dask cluster)
  clvox prep 'sim/frame_%04d.bcc' -o /shared/anim --scheduler tcp://head:8786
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

    cl = p.add_argument_group("cluster (sequences; needs the dask extra: pip install 'clvox[dask]')")
    cl.add_argument("--workers", type=int, metavar="N",
                    help="prepare the frames on a local Dask cluster of N worker processes, one device each "
                         "(--device: one spec, or one per worker separated by commas, e.g. 0:0,0:1; a spec matching "
                         "several devices, e.g. gpu, gives worker k the k-th)")
    cl.add_argument("--scheduler", metavar="ADDRESS",
                    help="prepare the frames on the running Dask cluster at ADDRESS (tcp://host:8786); every "
                         "worker must see the scene files' host and write OUT_DIR's path (a shared filesystem)")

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


def run(args, progress=None, client=None) -> int:
    """Carry out ``clvox prep``; ``progress``: a ``_progress.Progress`` to report to (default:
    stderr's); ``client``: a ``distributed.Client`` whose workers prepare the frames of a sequence
    (else ``--workers`` / ``--scheduler`` start or reach one)."""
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
    clustered = client is not None or args.workers is not None or args.scheduler is not None
    if clustered and not args.plan_only:
        _check_cluster_args(args, sequence, client)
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
    if clustered and not args.plan_only:
        from ..distributed.cluster import device_specs

        rt = get_runtime(device_specs(args.device)[0] if args.device else None) if args.common_grid else None
    else:
        rt = get_runtime(args.device)

    _load(frames, options, progress, sequence)
    ok = [f for f in frames if f.error is None]
    if not ok:
        raise InputError(f"{args.scene}: none of the {len(frames)} frames could be read ({_first_error(frames)})")
    camera = _camera(args, [f.scene for f in ok])
    if clustered and not args.plan_only:
        return _run_on_cluster(args, frames, camera, progress, rt, client, missing, t_start)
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
        _write_manifests(stage, args, frames, camera, progress, missing, t_start)
    _summary(args, frames, progress, sequence, time.perf_counter() - t_start)
    return EXIT_FRAMES_FAILED if any(f.error is not None for f in frames) else 0


def _write_manifests(stage: Path, args, frames, camera, progress, missing: list, t_start: float) -> None:
    """camera.json and prep.json into ``stage``; a run whose every frame failed is an error instead."""
    if all(f.error is not None for f in frames):
        raise ClvoxError(f"{args.scene}: every frame failed ({_first_error(frames)})")
    _write_json(stage / "camera.json", camera.to_dict())
    _write_json(stage / "prep.json", _manifest(args, frames, camera, progress, missing, time.perf_counter() - t_start))


def _first_error(frames) -> str:
    return next(f.error for f in frames if f.error is not None)


def _load(frames, options, progress, sequence: bool) -> None:

    with progress.stage("load", f"load {len(frames)} frames" if sequence else "load") as update:
        for i, f in enumerate(frames):
            try:
                f.scene = load(f.path, options)
            except InputError as exc:
                skip(f, exc, progress, sequence)
            update(i + 1, len(frames))


def _camera(args, scenes):
    import numpy as np

    lo = np.min([s.bounds()[0] for s in scenes], axis=0)
    hi = np.max([s.bounds()[1] for s in scenes], axis=0)
    return camera_from_args(args, (lo, hi))


def _plan(frames, camera, args, progress, rt) -> None:
    from ..planning import plan

    kw = plan_options(args, rt)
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
                skip(f, exc, progress, f.number is not None)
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
                grid = voxelize_frame(f, progress, rt, args, camera)
            export_frame(f, grid, stage / f.out if sequence else stage, camera, light, args, progress, rt, bricks)
        except ClvoxError as exc:
            skip(f, exc, progress, sequence)


def _common_bricks(frames, args, progress, rt, cache: dict, camera):
    """The union of the frames' occupied bricks (first pass); grids that fit GRID_CACHE_BYTES are kept."""
    union, kept = None, 0
    for f in frames:
        try:
            grid = voxelize_frame(f, progress, rt, args, camera)
        except ClvoxError as exc:
            skip(f, exc, progress, True)
            continue
        occ = occupied(grid, args)
        union = occ if union is None else union | occ
        if kept + grid.memory_bytes <= GRID_CACHE_BYTES:
            cache[f.out] = grid
            kept += grid.memory_bytes
        else:
            f.slices = None
    return union_note(union, frames, progress)


# --------------------------------------------------------------------------------------------
# On a Dask cluster (the module docstring)


def _check_cluster_args(args, sequence: bool, client) -> None:
    from ..distributed.cluster import require

    if not sequence:
        raise InputError("--workers and --scheduler apply to a numbered sequence (a pattern such as "
                         "'frame_%04d.bcc'); one scene runs here")
    if client is None and args.workers is not None and args.scheduler is not None:
        raise InputError("give --workers N or --scheduler ADDRESS, not both")
    if args.workers is not None:
        positive_int("--workers", args.workers, unit="worker processes")
    require()


def _run_on_cluster(args, frames, camera, progress, rt, client, missing: list, t_start: float) -> int:
    """The frames voxelized, exported and previewed as Dask tasks (planned here once with --common-grid)."""
    from ..distributed.cluster import open_client
    from ..export.outdir import remove_dead_stages, staged_dir
    from .prep_cluster import prepare_on, wait_for_running_frames

    if args.common_grid:
        _plan(frames, camera, args, progress, rt)
    own = client is None  # a local cluster or a scheduler named on the command line: closed here
    with staged_dir(args.output, force=args.force) as stage:
        with contextlib.ExitStack() as stack:
            if own:
                with progress.stage("cluster", f"start {args.workers} workers" if args.workers else
                                    f"connect to {args.scheduler}"):
                    client = stack.enter_context(open_client(args.workers, args.scheduler, args.device))
            try:
                prepare_on(client, frames, stage.resolve(), camera, args, progress)
            except KeyboardInterrupt:
                if not (own and args.workers):  # closing a local cluster stops its workers; others finish
                    wait_for_running_frames(client)
                raise
        remove_dead_stages(stage)  # frames of killed workers, done again elsewhere
        _write_manifests(stage, args, frames, camera, progress, missing, t_start)
    _summary(args, frames, progress, True, time.perf_counter() - t_start)
    return EXIT_FRAMES_FAILED if any(f.error is not None for f in frames) else 0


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
