"""The GL build against the OpenCL voxelizer: speed side by side, with the agreement of the same run.

    python bench/gl_vs_cl.py [--device SPEC] [--configs small medium ...] [--msaa 4] [--layouts auto]
    python bench/gl_vs_cl.py --quick

Per configuration (a plain weave, slices half a voxel apart): the slices are made once on the
OpenCL device and copied to the host (both backends then have what they need: the device arrays
for OpenCL, the host arrays the GL build uploads as instance attributes). Then, on the same
machine, one after the other: ``clvox.voxelize(backend="opencl")`` and ``backend="gl"`` (per GL
layout asked for), each after a warm-up run on a small scene (programs compiled, contexts made),
best of ``--repeat`` runs (default 2: the first run at a new size pays for fresh host memory
pages, on both sides). Reported: wall seconds of each, their ratio GL / OpenCL, the stage
times each backend records (OpenCL: occupancy, rasterize, compact; GL: occupancy (OpenCL),
upload, draw, download, compose), and the agreement of the two grids (clvox.compare).

Here that is PoCL against Mesa llvmpipe (both on the CPU); on the GPU machine NVIDIA's OpenCL
(``--device nvidia``) against NVIDIA's GL (``CLVOX_GL_LIBGL`` / ``CLVOX_GL_LIBEGL`` set by the
device recipe), where ``--layouts buffer bindless`` times both GL pool layouts.
"""
from __future__ import annotations

import gc
import time

from _common import Timer, parser, peak_rss_gib, write_results

import clvox
from clvox.cl import get_runtime

# name: (warps = wefts, voxel size); slices half a voxel apart
CONFIGS = {
    "tiny": (4, 1 / 16),
    "small": (8, 1 / 32),
    "medium": (24, 1 / 32),
    "large": (64, 1 / 32),
    "xlarge": (128, 1 / 48),
}
QUICK = ["tiny", "small"]


def scene(warps: int):
    profile = clvox.SliceProfile.plies(3, 40, res=64)
    return clvox.generate.plain_weave(warps, warps, spacing=1.0, radius=0.25, twist=6.0, profile=profile,
                                      warp_color=(0.9, 0.4, 0.3), weft_color=(0.3, 0.5, 0.9))


def timed(fn, repeat: int):
    """(best wall seconds over ``repeat`` runs, the last run's result)."""
    best, out = float("inf"), None
    for _ in range(repeat):
        out = None
        gc.collect()
        with Timer() as t:
            out = fn()
        best = min(best, t.seconds)
    return best, out


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", default=None, choices=list(CONFIGS))
    p.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)} (a check that it runs)")
    p.add_argument("--msaa", type=int, default=4)
    p.add_argument("--interpolation", default="center", choices=["center", "centroid", "sample"])
    p.add_argument("--density", default="max", choices=["last", "max", "mean", "coverage"])
    p.add_argument("--block-size", type=int, default=32)
    p.add_argument("--layouts", nargs="+", default=["auto"], choices=["auto", "buffer", "bindless"])
    p.add_argument("--repeat", type=int, default=2,
                   help="runs per backend, best wall time kept (the first run of a size pays for fresh memory)")
    args = p.parse_args()
    configs = QUICK if args.quick else (args.configs or ["small", "medium", "large"])
    rt = get_runtime(args.device)
    from clvox.voxelizer.gl import get_voxelizer, renderer_rules

    gl = get_voxelizer()
    print(f"OpenCL: {rt.name}\nGL:     {gl.renderer} (bindless textures: {gl.bindless}, tile {gl.max_tile})")
    settings = dict(msaa=args.msaa, interpolation=args.interpolation, density=args.density,
                    block_size=args.block_size, rules=renderer_rules())
    warm = clvox.make_slices(scene(2), spacing=1 / 32, device=rt)
    clvox.voxelize(warm, 1 / 16, device=rt, **settings)
    for layout in args.layouts:
        clvox.voxelize(warm, 1 / 16, device=rt, backend=_backend(layout), **settings)

    rows = []
    for name in configs:
        warps, h = CONFIGS[name]
        sc = scene(warps)
        t0 = time.perf_counter()
        sl = clvox.make_slices(sc, spacing=h / 2, device=rt)
        sl.to_host()
        t_slices = time.perf_counter() - t0
        cl_s, cl_grid = timed(lambda: clvox.voxelize(sl, h, device=rt, **settings), args.repeat)
        cl_meta = cl_grid.meta
        row = {"config": name, "weave": f"{warps}x{warps}", "slices": len(sl), "voxel_size": h,
               "slice_seconds": t_slices, "settings": {**settings},
               "opencl": {"seconds": cl_s, **_times(cl_meta), "fragments": cl_meta.get("fragments"),
                          "blocks": cl_meta.get("blocks_kept"), "device": rt.name},
               "grid_shape": list(cl_grid.shape), "gl": {}}
        for layout in args.layouts:
            try:
                gl_s, gl_grid = timed(lambda: clvox.voxelize(sl, h, device=rt, backend=_backend(layout), **settings),
                                      args.repeat)
            except clvox.ClvoxError as exc:
                row["gl"][layout] = {"error": str(exc)}
                print(f"{name:7s} GL {layout}: {exc}")
                continue
            gl_meta = gl_grid.meta
            entry = {"seconds": gl_s, "ratio_gl_over_opencl": gl_s / cl_s, **_times(gl_meta),
                     "draw_over_opencl_rasterize": gl_meta["time_draw"] / max(cl_meta["time_rasterize"], 1e-12),
                     "fragments": gl_meta.get("fragments"), "blocks": gl_meta.get("blocks_kept"),
                     "layout": gl_meta.get("layout"), "renderer": gl.renderer, "tiles": gl_meta.get("tiles")}
            cmp = clvox.compare(cl_grid, gl_grid, sl if len(sl) <= 20000 else None, names=("opencl", "gl"))
            entry["agreement"] = cmp.as_dict()
            entry["same_fragments"] = gl_meta.get("fragments") == cl_meta.get("fragments")
            row["gl"][layout] = entry
            agree = entry["agreement"]
            print(f"{name:7s} {len(sl) / 1e3:8.1f}k slices  OpenCL {cl_s:7.3f}s  GL[{entry['layout']}] {gl_s:7.3f}s  "
                  f"GL/CL {gl_s / cl_s:5.2f}  (GL draw {gl_meta['time_draw']:.3f}s vs CL rasterize "
                  f"{cl_meta['time_rasterize']:.3f}s)  agreement {100 * agree['agreement']:.4f}%  "
                  f"IoU {100 * agree['iou']:.3f}%  page tables "
                  f"{'equal' if agree['same_page_table'] else 'differ'}  fragments "
                  f"{'equal' if entry['same_fragments'] else 'differ'}")
            del gl_grid
        del cl_grid, sl
        row["host_peak_GiB"] = peak_rss_gib()
        rows.append(row)
    write_results("gl_vs_cl", rt, {"gl_renderer": gl.renderer, "gl_bindless": gl.bindless, "rows": rows}, args.out)


def _backend(layout: str) -> str:
    return "gl" if layout == "auto" else f"gl-{layout}"


def _times(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k.startswith("time_")}


if __name__ == "__main__":
    main()
