"""Voxelization of plain weaves of the paper's sizes: one pass and the whole three-axis voxelization.

    python bench/voxelize.py [--device SPEC] [--configs far-low far-high ...] [--longest 2048]
                             [--block-size 64] [--msaa 8] [--interpolation center] [--density last]
                             [--raster-scale 1] [--crop 96] [--repeat 1]
    python bench/voxelize.py --quick            # a small weave at 256 voxels: a check that it runs

Per configuration of the paper's Table 1 (a plain weave with the paper's slice count; 25 slices
between crossings far, 50 close; far-low and far-high by default, and close-high, 35.2M slices,
on a GPU) at ``--longest`` voxels on the longest axis in sparse ``--block-size``^3 blocks: the
slices are made on the device once, then

* one voxelization pass: ``clvox.voxelize(axes="z")`` (``--single-axis``), the pass along the
  cloth's normal, the view of a camera above it (the paper's Table 1 times one pass, of
  visualization or voxelization: 71 / 150 / 120 / 400 ms on a GTX TITAN Black, far-low / far-high /
  close-low / close-high). The yarns lie in the cloth's plane, so their slices are nearly edge-on
  to this pass: few fragments for the pixels it visits. The three-axis run's rasterization / 3 is
  the mean pass;
* the whole voxelization: ``axes="xyz"``, three passes;

each with the breakdown of the whole ``clvox.voxelize(slices, ...)`` call (wall seconds = host
input: slice reductions and the grid's choice + device stages from the launcher's profiling
events: occupancy, rasterize, finalize + the host's compact + the host remainder none of them
covers; ``seconds`` in the JSON), fragments and fragments per
second of rasterization, blocks allocated and kept, the device memory it needed (the voxelizer's
own estimate of every buffer, clvox.voxelizer.memory_estimate) and the grid's size, and the
process's peak resident memory. Then the accuracy of the same three-axis run: the swept-volume
reference is computed on a crop of the grid (``--crop`` voxels square in x and y at the centre
of the cloth, all of z: the reference is numpy on the host, far too slow for the whole grid) and
compared with the run's voxels there (clvox.compare_to_reference). The output says so.

Memory: at 2048 voxels the cloth spans 32 x 32 blocks of 64^3, some 12-14 GB of pool (44 bytes
a voxel, 52 with density "last"); a configuration that does not fit the device is recorded as
skipped with the bytes it needs. On PoCL here one run of far-low or far-high took about one to
two minutes: the default is one run per configuration (``--repeat``), with progress printed.
Results: bench/results/voxelize-<device>.json (bench/_common.py; --quick: bench/results/quick/, marked
``"quick": true``).
"""
from __future__ import annotations

import cProfile
import gc
import pstats
import time
from pathlib import Path

import numpy as np
from _common import RESULTS, Timer, device_tag, parser, peak_rss_gib, write_results

import clvox
from clvox.cl import StageTimes, get_runtime, launcher
from clvox.errors import MemoryBudgetError
from clvox.types.raster import RasterSettings
from clvox.voxelizer import memory_estimate


# name: (slices, slices between crossings, the paper's one pass in ms)
PAPER = {
    "far-low": (2_500_000, 25, 71),
    "far-high": (17_600_000, 25, 150),
    "close-low": (4_080_000, 50, 120),
    "close-high": (35_200_000, 50, 400),
}
PAPER_DEVICE = "NVIDIA GeForce GTX TITAN Black (OpenGL), single-block grid"
QUICK = {"name": "quick", "warps": 16, "per_crossing": 25, "longest": 256, "crop": 48}


def weave(warps: int):
    profile = clvox.SliceProfile.plies(3, 40, res=64)
    return clvox.generate.plain_weave(warps, warps, spacing=1.0, radius=0.25, twist=4.0, profile=profile,
                                      warp_color=(0.9, 0.4, 0.3), weft_color=(0.3, 0.5, 0.9))


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run_voxelize(slices, h: float, axes: str, args, repeat: int):
    """((wall, device busy, slice reduction seconds), the grid) of the fastest of ``repeat`` voxelizations. Each run starts
    from slices without reductions (``slices.stats``), as a first call on new slices does."""
    best, grid = None, None
    lz = launcher(args.rt)
    spacing = float(slices.spacing.max())  # accepted however far apart: the paper's slices per crossing
    for i in range(repeat):
        gc.collect()
        slices.stats = None
        times = StageTimes()
        with Timer() as t, lz.stage(times, "call"):
            g = clvox.voxelize(slices, h, axes=axes, block_size=args.block_size, msaa=args.msaa,
                               interpolation=args.interpolation, density=args.density,
                               raster_scale=args.raster_scale, spacing=spacing, device=args.rt)
        busy = busy_seconds(times.entries[0][1])
        log(f"  axes={axes} run {i + 1}/{repeat}: {t.seconds:.2f} s, {g.meta['fragments']:,} fragments, "
            f"{g.meta['blocks_kept']} blocks")
        if best is None or t.seconds < best[0]:
            best, grid = (t.seconds, busy, float(slices.timings.get("stats", 0.0))), g
        del g
    return best, grid


def busy_seconds(events) -> float:
    """Seconds the device was busy with ``events`` (the union of their profiled spans)."""
    spans = sorted((e.profile.start, e.profile.end) for e in events)
    busy, end = 0, None
    for a, b in spans:
        if end is None or a > end:
            busy += b - a
            end = b
        elif b > end:
            busy += b - end
            end = b
    return busy * 1e-9


def stage_seconds(grid, seconds: tuple[float, float, float]) -> dict:
    """The whole call: ``total`` wall seconds = ``device_busy`` (the union of the profiled spans of
    every command the call enqueued) + ``host_remainder`` (the device idle: host work, launches,
    waits); and by stage, as the voxelizer reports them: ``input`` (host: slice reductions and the
    grid's choice; ``slice_stats``, the reductions' device seconds, is part of it), the device
    stages from the launcher's profiling events (occupancy, rasterize, finalize), the host's
    ``compact`` (compaction and copy back, which also waits for finalize), and any other."""
    wall, busy, reductions = seconds
    out = {k: float(v) for k, v in grid.meta.times.items()}
    out["slice_stats"] = reductions
    out["device_busy"] = busy
    out["host_remainder"] = wall - busy
    out["total"] = wall
    return out


def breakdown(seconds: dict) -> str:
    """``seconds`` (:func:`stage_seconds`) as one line, in ms."""
    stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in seconds.items()
                       if k not in ("total", "device_busy", "host_remainder"))
    return (f"{seconds['total'] * 1e3:.1f} ms wall = device busy {seconds['device_busy'] * 1e3:.1f} + host "
            f"remainder {seconds['host_remainder'] * 1e3:.1f}; by stage (ms): {stages}")


def host_profile(slices, h: float, args, top: int) -> list[dict]:
    """The ``top`` host functions by own time (cProfile) of one more three-axis call: where the
    host remainder goes. Not timed with the runs above (the profiler slows Python down)."""
    slices.stats = None
    prof = cProfile.Profile()
    prof.enable()
    clvox.voxelize(slices, h, axes="xyz", block_size=args.block_size, msaa=args.msaa,
                   interpolation=args.interpolation, density=args.density, raster_scale=args.raster_scale,
                   device=args.rt)
    prof.disable()
    stats = pstats.Stats(prof).stats
    rows = sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]
    return [{"function": f"{Path(f).name}:{line}({name})", "calls": int(nc), "own_s": tt, "cumulative_s": ct}
            for (f, line, name), (_, nc, tt, ct, _) in rows]


def device_bytes(grid, n_slices: int, args, profile_shape, n_yarns: int) -> dict:
    settings = RasterSettings(args.msaa, args.interpolation, grid.meta["axes"], args.raster_scale, args.density)
    est = memory_estimate(grid.spec, int(grid.meta["blocks_allocated"]), n_slices, settings, profile_shape,
                              n_yarns)
    return {"total": est.total, "parts": {k: int(v) for k, v in est.parts.items()}}


def crop_spec(grid, crop: int) -> clvox.GridSpec:
    """A crop of ``crop`` x ``crop`` voxels in x and y at the centre of the grid, all of z (voxel-aligned)."""
    nx, ny, nz = grid.shape
    cx, cy = min(crop, nx), min(crop, ny)
    i0, j0 = (nx - cx) // 2, (ny - cy) // 2
    origin = np.asarray(grid.origin) + np.array([i0, j0, 0]) * grid.voxel_size
    return clvox.GridSpec(tuple(origin), grid.voxel_size, (cx, cy, nz), 16)


def accuracy(scene, grid, crop: int, supersample: int) -> dict:
    spec = crop_spec(grid, crop)
    with Timer() as t:
        ref = clvox.swept_volume(scene, spec, supersample=supersample)
    m = clvox.compare_to_reference(grid, ref)
    m["crop"] = {"origin": list(spec.origin), "shape": list(spec.shape), "reference_seconds": t.seconds,
                 "yarns": len(ref.meta["yarns"]),
                 "note": f"accuracy on a {spec.shape[0]}x{spec.shape[1]}x{spec.shape[2]}-voxel crop at the centre of "
                         f"the same run's grid (the swept-volume reference is numpy on the host)"}
    return m


def bench_config(name: str, warps: int, per_crossing: int, longest: int, crop: int, args) -> dict:
    n_paper, _, pass_ms = PAPER.get(name, (None, per_crossing, None))
    scene = weave(warps)
    log(f"{name}: {warps}x{warps} plain weave, {per_crossing} slices between crossings")
    with Timer() as t_sl:
        slices = clvox.make_slices(scene, samples_per_segment=per_crossing, device=args.rt)
    n = len(slices)
    lo, hi = slices.bounds()
    h = float(np.max(hi - lo)) / (longest - 2)  # the grid pads one voxel on each side
    while max(clvox.GridSpec.from_bounds(lo, hi, h, args.block_size).shape) > longest:
        h *= 1.0 + 1e-4
    row = {"config": name, "slices": n, "weave": f"{warps}x{warps}", "samples_per_crossing": per_crossing,
           "voxel_size": h, "block_size": args.block_size, "msaa": args.msaa, "interpolation": args.interpolation,
           "density": args.density, "raster_scale": args.raster_scale, "axes": "xyz", "passes": 3, "slices_seconds": t_sl.seconds,
           "paper": {"slices": n_paper, "pass_ms": pass_ms, "device": PAPER_DEVICE}}
    log(f"  {n:,} slices in {t_sl.seconds:.2f} s; voxel size {h:.4g} (longest axis {longest} voxels)")
    try:
        wall1, g1 = run_voxelize(slices, h, args.single_axis, args, args.repeat)
        row["single_pass"] = {"axis": args.single_axis, "seconds": stage_seconds(g1, wall1),
                              "fragments": int(g1.meta["fragments"]),
                              "fragments_per_s": g1.meta["fragments"] / max(g1.meta["time_rasterize"], 1e-12)}
        del g1
        wall, grid = run_voxelize(slices, h, "xyz", args, args.repeat)
    except MemoryBudgetError as exc:
        log(f"  skipped: {exc}")
        row["skipped"] = str(exc)
        return row
    m = grid.meta
    row.update({
        "grid": list(grid.shape), "voxels_longest_axis": int(max(grid.shape)), "seconds": stage_seconds(grid, wall),
        "fragments": int(m["fragments"]), "fragments_composed": int(m["fragments_composed"]),
        "fragments_per_s": m["fragments"] / max(m["time_rasterize"], 1e-12),
        "blocks_allocated": int(m["blocks_allocated"]), "blocks_kept": int(m["blocks_kept"]),
        "coarse_cells": int(grid.page_table.size), "device": device_bytes(grid, n, args, scene.profile.shape,
                                                                           scene.n_yarns),
        "grid_bytes": grid.memory_bytes, "fixed_point_bits": int(m["fixed_point_bits"]),
    })
    row["device_bytes"] = row["device"]["total"]
    log(f"  accuracy: swept-volume reference on a crop of {crop} voxels")
    row["accuracy"] = accuracy(scene, grid, crop, args.supersample)
    row["host_peak_GiB"] = peak_rss_gib()
    del grid
    if args.host_profile:
        log(f"  host profile of one more three-axis call (top {args.host_profile} functions by own time)")
        row["host_profile"] = host_profile(slices, h, args, args.host_profile)
    report(row)
    return row


def report(row: dict) -> None:
    s, one, acc = row["seconds"], row["single_pass"], row["accuracy"]
    paper = row["paper"]["pass_ms"]
    lines = [
        f"{row['config']:10s} {row['slices'] / 1e6:6.2f}M slices  grid {'x'.join(map(str, row['grid']))} "
        f"({row['blocks_kept']}/{row['coarse_cells']} blocks of {row['block_size']}^3, "
        f"{row['blocks_allocated']} allocated)",
        f"  one pass ({one['axis']}): rasterize {one['seconds']['rasterize'] * 1e3:.0f} ms, whole call "
        f"{one['seconds']['total']:.2f} s, {one['fragments_per_s'] / 1e6:.1f} M fragments/s"
        + (f"   (paper: {paper} ms per pass)" if paper else ""),
        f"  three axes: occupancy {s['occupancy']:.2f} s, rasterize {s['rasterize']:.2f} s "
        f"({s['rasterize'] / 3 * 1e3:.0f} ms per pass), finalize {s['finalize']:.2f} s, "
        f"compact {s['compact']:.2f} s, total {s['total']:.2f} s; {row['fragments'] / 1e6:.1f} M fragments, "
        f"{row['fragments_per_s'] / 1e6:.1f} M fragments/s",
        f"  whole three-axis call: {breakdown(s)}",
        f"  whole one-pass call: {breakdown(one['seconds'])}",
        *(f"    host {p['own_s'] * 1e3:8.1f} ms own, {p['cumulative_s'] * 1e3:8.1f} ms cumulative, "
          f"{p['calls']:6d} calls  {p['function']}" for p in row.get("host_profile", [])),
        f"  memory: device {row['device_bytes'] / 2**30:.2f} GiB (estimate), grid {row['grid_bytes'] / 2**30:.2f} "
        f"GiB, host peak {row['host_peak_GiB']:.2f} GiB",
        f"  {acc['crop']['note']}: IoU {acc['iou']:.3f}, recall {acc['recall']:.3f}, density RMSE "
        f"{acc['density_rmse']:.3f} (mode error {acc['density_error']:.3f}), orientation "
        f"{acc['orientation_mean_deg']:.2f} deg mean / {acc['orientation_p95_deg']:.2f} p95 (moments "
        f"{acc['orientation_moments_deg']:.2f} deg), outside "
        f"{acc['outside']} ({100 * acc['outside_fraction']:.2f}%), holes {acc['holes']}/{acc['core_voxels']}",
    ]
    print("\n".join(lines), flush=True)


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", choices=list(PAPER), default=None,
                   help="default: far-low far-high, and close-high on a GPU")
    p.add_argument("--quick", action="store_true", help="a 16x16 weave at 256 voxels (a check, not a measurement)")
    p.add_argument("--longest", type=int, default=2048, help="voxels on the grid's longest axis (default 2048)")
    p.add_argument("--block-size", type=int, default=64)
    p.add_argument("--msaa", type=int, default=8)
    p.add_argument("--interpolation", default="center", choices=["center", "centroid", "sample"])
    p.add_argument("--density", default="last", choices=["last", "max", "mean", "coverage"])
    p.add_argument("--raster-scale", type=int, default=1, help="raster pixels per voxel (default 1)")
    p.add_argument("--crop", type=int, default=96, help="side in voxels of the crop the accuracy is measured on")
    p.add_argument("--supersample", type=int, default=4, help="reference points per voxel and axis")
    p.add_argument("--repeat", type=int, default=1, help="runs per configuration and axes (best is kept)")
    p.add_argument("--host-profile", type=int, default=12, metavar="K",
                   help="the K host functions of most own time in one more three-axis call (cProfile; 0: skip)")
    p.add_argument("--single-axis", default="z", choices=list("xyz"),
                   help="the axis of the one-pass run (default z, the cloth's normal: the camera's view from above)")
    args = p.parse_args()
    args.rt = get_runtime(args.device)
    log(f"device: {args.rt.name}")
    clvox.voxelize(weave(2), 0.05, device=args.rt, msaa=args.msaa, interpolation=args.interpolation,
                   density=args.density, block_size=args.block_size, raster_scale=args.raster_scale)  # build
    rows = []
    if args.quick:
        q = QUICK
        rows.append(bench_config(q["name"], q["warps"], q["per_crossing"], q["longest"], q["crop"], args))
    else:
        names = args.configs or (["far-low", "far-high"] + (["close-high"] if args.rt.is_gpu else []))
        for name in names:
            n_target, per_crossing, _ = PAPER[name]
            warps = clvox.generate.plain_weave_size(n_target, per_crossing)
            rows.append(bench_config(name, warps, per_crossing, args.longest, args.crop, args))
            gc.collect()
    out = args.out or (str(RESULTS / "quick" / f"voxelize-{device_tag(args.rt)}.json") if args.quick else None)
    write_results("voxelize", args.rt, {"quick": bool(args.quick), "rows": rows}, out)


if __name__ == "__main__":
    main()
