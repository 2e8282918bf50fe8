"""Chunked voxelization: its overhead, and a grid of 4096 voxels a side streamed to files.

    python bench/chunked.py [--device SPEC] [--quick] [--size 4096] [--budget-gib 2] [--parts-dir DIR]

1. The big run: a bent plain weave whose longest axis spans ``--size`` voxels (4096: the paper's
   64^3 coarse grid of 64^3-voxel blocks, whose dense grid is 68 GB at one byte a voxel), voxelized
   by ``clvox.voxelize_chunks`` under ``memory_budget = --budget-gib`` and streamed to compact
   part files (``Chunks.save``), printing each chunk as it is written: time, peak RSS, blocks,
   chunks, the size of the files. Run first, so that the peak RSS is its own.
2. The overhead: one scene voxelized in one run and in about 4 and 16 chunks (budgets holding a
   quarter and a sixteenth of its kept blocks), in the same process, with "center" (the marking
   pass runs) and "centroid" (footprints from the occupancy): time, planning time, pixels
   rasterized against one run's, and whether the grids are bit-identical.

Scenes: ``size / 16`` ends and picks, 16 voxels apart, yarn radius 4 voxels, bent about y by one
radian over the cloth, one slice per voxel of yarn length; msaa 8, "center", density "last".
"""
from __future__ import annotations

import gc
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import Timer, parser, peak_rss_gib, write_results

import clvox
from clvox.cl import get_runtime
from clvox.voxelizer import memory_estimate
from clvox.voxelizer.common import FOOTPRINT_BYTES


SPACING = 1.0  # world units: the slice spacing voxelize accepts here (see weave_slices)


def weave_slices(size: int, rt):
    """The bent weave of ``size`` voxels on its longest axis, its slices and the voxel size. The
    slices keep make_slices' default spacing (a quarter radius, about one voxel at 2048 voxels), the
    workload the results in bench/results were measured with: every voxelize call here passes
    ``spacing=`` (SPACING) to accept them."""
    w = max(4, size // 16)
    scene = clvox.generate.plain_weave(w, w, spacing=1.0, radius=0.25, bend=1.0 / w, twist=4.0)
    slices = clvox.make_slices(scene, device=rt)
    lo, hi = slices.bounds()
    return slices, float(np.max(hi - lo)) / (size - 2)  # the grid adds a voxel each side


def big_run(args, rt) -> dict:
    slices, h = weave_slices(args.size, rt)
    budget = int(args.budget_gib * 2**30)
    parts_dir = Path(args.parts_dir) if args.parts_dir else Path(tempfile.mkdtemp(prefix="clvox-chunks-"))
    print(f"big run: {len(slices)} slices, voxel size {h:.5g}, block 64^3, budget {args.budget_gib:g} GiB, "
          f"parts in {parts_dir}")
    t0 = time.perf_counter()
    run = clvox.voxelize_chunks(slices, h, block_size=64, memory_budget=budget, spacing=SPACING, device=rt)
    t_plan = time.perf_counter() - t0
    shape = run.spec.shape
    cells = int(np.prod(run.spec.coarse_shape))
    print(f"  grid {shape[0]}x{shape[1]}x{shape[2]} voxels ({np.prod(shape, dtype=np.float64) / 1e9:.1f} G voxels, "
          f"{cells} coarse cells), {run.meta['blocks_allocated']} blocks allocated, {len(run)} chunks of at most "
          f"{run.meta['chunk_capacity_blocks']} blocks, planned in {t_plan:.1f} s")
    stats = {"pixels": 0, "fragments": 0, "fragments_composed": 0, "blocks": 0, "raster_s": 0.0}

    def progress(k, chunk, path):
        m = chunk.grid.meta
        for key in ("pixels", "fragments", "fragments_composed"):
            stats[key] += m[key]
        stats["blocks"] += chunk.grid.n_blocks
        stats["raster_s"] += m["time_rasterize"]
        print(f"  chunk {k + 1}/{len(run)}: blocks {chunk.box.lo}-{chunk.box.hi}, {chunk.grid.n_blocks} kept of "
              f"{m['blocks_allocated']}, {m['slices']} slices, {path.stat().st_size / 2**20:.0f} MiB; "
              f"{time.perf_counter() - t0:.0f} s, peak RSS {peak_rss_gib():.2f} GiB", flush=True)

    manifest = run.save(parts_dir, progress)
    total = time.perf_counter() - t0
    out = {"size": args.size, "slices": len(slices), "voxel_size": h, "block_size": 64, "budget_bytes": budget,
           "grid_shape": list(shape), "coarse_shape": list(run.spec.coarse_shape),
           "dense_bytes_one_byte_per_voxel": int(np.prod(shape, dtype=np.int64)),
           "dense_bytes_4096_cubed": 4096**3, "blocks_allocated": run.meta["blocks_allocated"],
           "blocks_kept": manifest["blocks"], "chunks": len(run),
           "chunk_capacity_blocks": run.meta["chunk_capacity_blocks"],
           "pixels": stats["pixels"], "pixels_unchunked": run.meta["pixels_unchunked"],
           "fragments_composed": stats["fragments_composed"], "output_bytes": manifest["bytes"],
           "pool_bytes_in_memory": manifest["blocks"] * 64**3 * 44, "time_plan_s": t_plan,
           "time_rasterize_s": stats["raster_s"], "time_total_s": total, "peak_rss_gib": peak_rss_gib()}
    print(f"  done in {total:.0f} s: {manifest['blocks']} blocks kept ({out['pool_bytes_in_memory'] / 2**30:.1f} GiB "
          f"as float32 fields), files {manifest['bytes'] / 2**30:.2f} GiB, peak RSS {out['peak_rss_gib']:.2f} GiB, "
          f"pixels x{stats['pixels'] / max(1, run.meta['pixels_unchunked']):.3f} of one run")
    if not args.keep and not args.parts_dir:
        shutil.rmtree(parts_dir, ignore_errors=True)
    return out


def identical(a, b) -> bool:
    return bool(np.array_equal(a.page_table, b.page_table)
                and all(a.fields[k].tobytes() == b.fields[k].tobytes() for k in b.fields))


def overhead(args, rt) -> list[dict]:
    slices, h = weave_slices(args.overhead_size, rt)
    rows = []
    for interpolation in ("center", "centroid"):
        kw = dict(block_size=32, interpolation=interpolation, spacing=SPACING, device=rt)
        clvox.voxelize(slices, h * 8, **kw)  # build the programs
        gc.collect()
        with Timer() as t:
            whole = clvox.voxelize(slices, h, **kw)
        base = {"slices": len(slices), "size": args.overhead_size, "interpolation": interpolation,
                "blocks_allocated": whole.meta["blocks_allocated"], "blocks": whole.n_blocks}
        t_one = t.seconds
        rows.append({**base, "budget": None, "chunks": 1, "time_s": t_one, "pixels": whole.meta["pixels"],
                     "identical": True})
        print(f"overhead, {interpolation}: {len(slices)} slices, grid {whole.shape}, {whole.n_blocks} blocks of 32^3 "
              f"kept ({whole.meta['blocks_allocated']} allocated): one run {t.seconds:.2f} s")
        for want in (4, 16):
            budget = chunk_budget(whole, slices, -(-whole.n_blocks // want))
            gc.collect()
            with Timer() as t:
                g = clvox.voxelize(slices, h, memory_budget=budget, **kw)
            same = identical(g, whole)
            rows.append({**base, "budget": budget, "chunks": g.meta["chunks"], "time_s": t.seconds,
                         "pixels": g.meta["pixels"], "identical": same, "marking_pass": g.meta["marking_pass"],
                         "time_plan_s": g.meta["time_occupancy"] + g.meta["time_plan"] + g.meta.get("time_mark", 0)})
            print(f"  {g.meta['chunks']} chunks: {t.seconds:.2f} s (x{t.seconds / t_one:.2f}), "
                  f"planning {rows[-1]['time_plan_s']:.2f} s (marking pass: {g.meta['marking_pass']}), "
                  f"pixels x{g.meta['pixels'] / whole.meta['pixels']:.3f}, bit-identical: {same}")
            del g
    return rows


def chunk_budget(grid, slices, blocks: int) -> int:
    """The memory_budget whose chunks hold ``blocks`` blocks of ``grid``."""
    s = clvox.types.raster.RasterSettings(grid.meta["msaa"], grid.meta["interpolation"], grid.meta["axes"],
                                    grid.meta["raster_scale"], grid.meta["density_mode"])
    est = memory_estimate(grid.spec, blocks, len(slices), s, slices.profile.shape, len(slices.yarn_color))
    return est.total + len(slices) * len(s.pass_axes) * FOOTPRINT_BYTES


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--quick", action="store_true", help="small sizes (512-voxel big run, 256-voxel overhead scene)")
    p.add_argument("--size", type=int, default=None, help="voxels on the big run's longest axis (default 4096)")
    p.add_argument("--budget-gib", type=float, default=2.0, help="memory_budget of the big run, GiB (default 2)")
    p.add_argument("--overhead-size", type=int, default=None, help="voxels on the overhead scene's longest axis "
                                                                    "(default 1024)")
    p.add_argument("--parts-dir", default=None, help="where the big run's parts go (default: a temporary directory, "
                                                     "removed afterwards)")
    p.add_argument("--keep", action="store_true", help="keep the temporary parts directory")
    p.add_argument("--skip-big", action="store_true", help="only the overhead measurement")
    args = p.parse_args()
    args.size = args.size or (512 if args.quick else 4096)
    args.overhead_size = args.overhead_size or (256 if args.quick else 1024)
    rt = get_runtime(args.device)
    print(f"device: {rt.name}")
    payload = {"quick": args.quick}
    if not args.skip_big:
        payload["big"] = big_run(args, rt)
        gc.collect()
    payload["overhead"] = overhead(args, rt)
    write_results("chunked", rt, payload, args.out)


if __name__ == "__main__":
    main()
