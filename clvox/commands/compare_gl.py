"""``clvox compare-gl``: voxelize a scene with the OpenCL kernels and with the paper's OpenGL
pipeline (headless EGL), and report how far the two grids agree."""
from __future__ import annotations

import argparse
import json

HELP = """\
Voxelize SCENE twice, with the OpenCL kernels (--device) and with the GL build (the paper's
OpenGL pipeline on a headless EGL context: Mesa llvmpipe on a CPU machine, NVIDIA's driver on a
GPU; CLVOX_GL_LIBGL / CLVOX_GL_LIBEGL name the libraries where needed), with the same settings,
the OpenCL kernels following the GL renderer's rule set (fill rule, centroid, sample patterns:
clvox.types.raster.RULE_SETS), and print how far they agree: occupancy agreement and IoU, whether the page tables are equal,
density, albedo and fiber-direction differences, and where the occupancy differs (slices nearly
edge-on to a pass axis, voxels at the border of a slice quad, ...).

SCENE is a scene file (.npz, see `clvox.save_scene`) or the name of a built-in test scene:
{scenes}."""


def register(sub) -> None:
    from ..evaluation.gl_agreement import SCENES

    p = sub.add_parser("compare-gl", help="compare the OpenCL and the OpenGL voxelization of a scene",
                       description=HELP.format(scenes=", ".join(SCENES)),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", metavar="SCENE", help="scene file or built-in scene name")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxel edge in world units (default: 1/8 for built-in scenes, else half the "
                        "smallest yarn radius)")
    p.add_argument("--block-size", type=int, default=8, help="voxels per block side, a power of two (default 8)")
    p.add_argument("--msaa", type=int, default=4,
                   help="samples per pixel: 1, 2, 4, 8 or 16, those the GL offers (default 4)")
    p.add_argument("--interpolation", default="center", choices=["center", "centroid", "sample"],
                   help="where fragment attributes are taken (default center)")
    p.add_argument("--density", default="max", choices=["last", "max", "mean", "coverage"],
                   help="how fragments compose a voxel's density (default max; 'last' is order-dependent in GL)")
    p.add_argument("--axes", default="xyz", help="pass axes, e.g. xyz, z, or dominant (default xyz)")
    p.add_argument("--raster-scale", type=int, default=1, help="raster pixels per voxel (default 1)")
    p.add_argument("--spacing", type=float, default=None,
                   help="slice spacing along the yarns in world units (default half the voxel size)")
    p.add_argument("--layout", default="auto", choices=["auto", "buffer", "bindless"],
                   help="GL block pool layout (default: bindless where the GL has bindless textures)")
    p.add_argument("--device", help="OpenCL device spec (see `clvox info`)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..errors import InputError
    from ..files import atomic_path
    from ..evaluation.gl_agreement import SCENES, VOXEL, gl_vs_opencl, scene, slices_of
    from ..io import load_scene

    if args.scene in SCENES:
        sc = scene(args.scene)
        h = args.voxel_size or VOXEL
    else:
        from pathlib import Path

        if not Path(args.scene).exists():
            raise InputError(f"{args.scene}: no such scene file, nor a built-in scene ({', '.join(SCENES)})")
        sc = load_scene(args.scene)
        h = args.voxel_size or float(sc.radius.min()) / 2
    if not h > 0:
        raise InputError(f"--voxel-size must be positive, got {h}")
    sl = slices_of(sc, spacing=args.spacing or h / 2, device=args.device)
    a, b, c = gl_vs_opencl(sl, h, block_size=args.block_size, device=args.device, layout=args.layout,
                           msaa=args.msaa, interpolation=args.interpolation, density=args.density, axes=args.axes,
                           raster_scale=args.raster_scale)
    print(f"scene {args.scene}: {sc.n_yarns} yarns, {len(sl)} slices, voxel size {h:g}, blocks of "
          f"{args.block_size}^3; msaa {args.msaa}, {args.interpolation}, density {args.density}, axes {args.axes}, "
          f"raster scale {args.raster_scale}; rule set {a.meta['rules']}")
    print(f"opencl: {a.meta['device']}, {a.meta['fragments']} fragments, {a.n_blocks} blocks, "
          f"{a.meta['time_rasterize'] * 1e3:.1f} ms rasterize")
    print(f"gl:     {b.meta['device']} ({b.meta['layout']} layout), {b.meta['fragments']} fragments, "
          f"{b.n_blocks} blocks, {b.meta['time_rasterize'] * 1e3:.1f} ms rasterize")
    print(c.report())
    if args.density == "last":
        print("note: with density 'last' GL keeps whichever fragment its rasterizer ran last (GL does not order "
              "the side effects of fragments), so densities are not comparable voxel by voxel")
    if args.json:
        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump({"scene": args.scene, "voxel_size": h, "opencl": _meta(a), "gl": _meta(b),
                       "comparison": c.as_dict()}, fh, indent=2, default=float)
    return 0


def _meta(grid) -> dict:
    return {k: (v.item() if hasattr(v, "item") else v) for k, v in grid.meta.items()}
