"""Offline rendering of a woven cloth, the shape of the paper's Table 2: which layout of a grid renders fastest.

    python bench/render.py [--grid GRID.npz] [--quick | --large] [--voxels N] [--size WxH] [--spp N]
                           [--bricks 16 32] [--medium-voxels 0 65536 ...] [--variant auto|llvm_ad_rgb|scalar_rgb]

For each layout -- the dense single block, bricks of each ``--bricks`` size one cube per brick,
the same bricks merged exactly into fewer boxes, the default layout (``auto``: the media of the
cost model, :func:`clvox.export.layout.split_boxes`, each filled with cubes over its occupied
bricks) and the cost model at each ``--medium-voxels`` (``auto-k<K>``) -- it exports the grid
with ``clvox.export.mitsuba`` and renders it with Mitsuba 3 through ``clvox.render``: same
camera, image size, spp and variant for every layout (``llvm_ad_rgb`` if it runs here, else
``scalar_rgb``; recorded). Per layout: media and cubes, voxels stored (aprons included), file
size of the Mitsuba 3 ``.vol`` files and of the paper's 3-byte-per-voxel format over the same
voxels, export time, render time (and the first pass alone, which includes LLVM's compile, and
an estimate without it from the other passes), the render's CPU time (the child process's:
steadier than wall time on a shared machine), and the image difference from the dense render of
the same run (RMSE, PSNR with the dense image's peak). A second dense render with another seed
gives the noise floor those differences are to be read against.

Input: ``--grid`` a saved :class:`clvox.types.grid.SparseGrid` (from the voxelizer). Without it the
benchmark builds a SYNTHETIC woven grid: a plain weave from ``clvox.generate`` bent around a
cylinder (so most of its bounding box is empty, like a garment), each yarn a tube of density
around its Catmull-Rom centerline, fiber moments along the tangent, filled by numpy -- not the
voxelizer's output. Results go through ``bench/_common.py`` (``bench/results/render-host.json``)
and the images to ``bench/results/render/*.png``. ``--device`` is accepted for uniformity and
unused: Mitsuba renders on the CPU (LLVM or scalar).

Notes: LLVM's compile time grows with the number of media (bricks). Dr.Jit keeps compiled
kernels in an on-disk cache, so a repeated render of the same scene shows no compile in its
first pass: every render here starts with an empty cache (:func:`cold_kernel_cache`). The default size (256 voxels, 320x240, 16 spp) suits two cores; ``--large`` (512 voxels,
1024x768, 32 spp) takes a while: split it with ``--layouts`` (the dense reference always runs)
to keep each command short.
"""
from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import RESULTS, Timer, parser, peak_rss_gib, write_results

import clvox
from clvox.types.camera import Camera
from clvox.types.grid import GridSpec, SparseGrid
from clvox.rendering import choose_variant, write_png

QUICK = dict(voxels=80, size=(128, 96), spp=8, bricks=[16, 32], weave=8, medium_voxels=[])
DEFAULT = dict(voxels=256, size=(320, 240), spp=16, bricks=[16, 32], weave=24, medium_voxels=[0, 1 << 16])
LARGE = dict(voxels=512, size=(1024, 768), spp=32, bricks=[32, 64], weave=48, medium_voxels=[0, 1 << 16])


def synthetic_woven_grid(weave: int, voxels: int, block: int = 32, radius: float = 0.36) -> SparseGrid:
    """A SYNTHETIC plain weave of ``weave`` x ``weave`` yarns, bent half way around a cylinder and
    tilted (so, like a garment, it fills little of its bounding box), ``voxels`` voxels along the
    box's longest axis (see the module docstring)."""
    bend = 0.9 * np.pi / (weave - 1)
    cloth = clvox.generate.plain_weave(weave, weave, spacing=1.0, radius=radius, bend=bend,
                                       warp_color=(0.75, 0.22, 0.15), weft_color=(0.2, 0.35, 0.75))
    a, b = np.radians(35.0), np.radians(25.0)
    rot = (np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
           @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]))
    scene = clvox.Scene([p @ rot.T for p in cloth.yarns], radius=cloth.radius, twist=cloth.twist,
                        profile=cloth.profile, color=cloth.color)
    lo, hi = scene.bounds()
    h = float(np.max(hi - lo)) / voxels
    spec = GridSpec.from_bounds(lo - radius, hi + radius, h, block)
    sl = clvox.make_slices(scene, spacing=h / 2, backend="numpy")
    centers, forward = sl.centers.astype(np.float64), sl.frames[:, 2].astype(np.float64)
    nx, ny, nz = spec.shape
    dist = np.full((nz, ny, nx), np.inf, np.float32)
    tangent = np.zeros((nz, ny, nx, 3), np.float32)
    yarn_of = np.full((nz, ny, nx), -1, np.int32)
    rv = int(np.ceil(radius / h)) + 1
    off = np.stack(np.meshgrid(*[np.arange(-rv, rv + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for y in range(scene.n_yarns):
        sel = np.flatnonzero(sl.yarn == y)
        for chunk in np.array_split(sel, max(1, len(sel) // 256)):
            c = centers[chunk]
            ijk = spec.voxel_of(c)[:, None, :] + off[None]  # (n, stamp, 3)
            inside = np.all((ijk >= 0) & (ijk < np.asarray(spec.shape)), axis=-1)
            pos = spec.lo + (ijk + 0.5) * h
            d = np.linalg.norm(pos - c[:, None, :], axis=-1)
            keep = inside & (d < radius + h)
            ii, dd = ijk[keep], d[keep].astype(np.float32)
            t = np.broadcast_to(forward[chunk][:, None, :], ijk.shape)[keep]
            order = np.argsort(-dd)  # the nearest sample is written last
            ii, dd, t = ii[order], dd[order], t[order]
            k, j, i = ii[:, 2], ii[:, 1], ii[:, 0]
            better = dd < dist[k, j, i]
            k, j, i, dd, t = k[better], j[better], i[better], dd[better], t[better]
            dist[k, j, i] = dd
            tangent[k, j, i] = t
            yarn_of[k, j, i] = y
    density = np.clip((radius - dist) / (1.5 * h) + 0.5, 0.0, 1.0).astype(np.float32)
    occ = density > 0
    albedo = np.zeros(density.shape + (3,), np.float32)
    albedo[occ] = scene.color[yarn_of[occ]]
    t = tangent / np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-12)
    moments = np.stack([t[..., 0] ** 2, t[..., 1] ** 2, t[..., 2] ** 2, t[..., 0] * t[..., 1], t[..., 0] * t[..., 2],
                        t[..., 1] * t[..., 2]], axis=-1) * occ[..., None]
    grid = SparseGrid.from_dense(spec, {"density": density, "albedo": albedo, "moments": moments.astype(np.float32),
                                        "hits": occ.astype(np.uint32)})
    grid.meta["synthetic"] = f"plain weave {weave}x{weave}, bent, numpy tubes (not the voxelizer)"
    return grid


@contextlib.contextmanager
def cold_kernel_cache():
    """Renders in the block start with an empty Dr.Jit kernel cache (it lives in ``$HOME/.drjit``:
    the render's child process gets a fresh, temporary HOME), so every first pass includes its
    compile, as a user's first render of a new scene does."""
    home = os.environ.get("HOME")
    with tempfile.TemporaryDirectory(prefix="clvox-bench-home-") as tmp:
        os.environ["HOME"] = tmp
        try:
            yield
        finally:
            if home is None:
                del os.environ["HOME"]
            else:
                os.environ["HOME"] = home


def _children_cpu() -> float:
    """CPU seconds (user + system) of this process's finished children: the render runs in one.
    On a shared machine a render's CPU time varies less than its wall time."""
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def layouts(bricks: list[int], medium_voxels: list[float]) -> list[tuple[str, dict]]:
    out = [("dense", dict(layout="dense")), ("dense-seed2", dict(layout="dense")), ("auto", dict(layout="auto"))]
    out += [(f"auto-k{int(k) if float(k).is_integer() else k}", dict(layout="auto", medium_voxels=k))
            for k in medium_voxels]
    out += [(f"bricks{b}", dict(layout="bricks", brick_size=b, merge=False)) for b in bricks]
    out += [(f"merged{b}", dict(layout="bricks", brick_size=b, merge=True)) for b in bricks]
    return out


def box_voxels(result) -> tuple[int, int]:
    """Voxels inside the exported boxes (what the paper's format would store), and with their aprons."""
    boxes = json.loads((result.out_dir / "export.json").read_text())["boxes"]
    apron = 0 if result.layout == "dense" else 1
    inner = sum(int(np.prod(np.subtract(b["hi"], b["lo"]))) for b in boxes)
    outer = sum(int(np.prod(np.subtract(b["hi"], b["lo"]) + 2 * apron)) for b in boxes)
    return inner, outer


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--grid", help="a saved SparseGrid (.npz); default: a synthetic woven grid")
    p.add_argument("--quick", action="store_true", help="small grid, image and spp (a check, not a measurement)")
    p.add_argument("--large", action="store_true", help="512 voxels, 1024x768, 32 spp (the former full size)")
    p.add_argument("--voxels", type=int, help="synthetic grid: voxels along the longest axis")
    p.add_argument("--weave", type=int, help="synthetic grid: yarns each way")
    p.add_argument("--size", help="image WxH")
    p.add_argument("--spp", type=int, help="samples per pixel")
    p.add_argument("--bricks", type=int, nargs="+", help="brick sizes (voxels a side)")
    p.add_argument("--medium-voxels", type=float, nargs="*", help="cost-model layouts at these voxels per medium")
    p.add_argument("--variant", default="auto", help="Mitsuba variant for every layout (default: auto)")
    p.add_argument("--layouts", nargs="+", help="run only these layouts (names as printed: dense-seed2, bricks32, "
                                                "merged64, ...); the dense reference always runs")
    p.add_argument("--max-media", type=int, default=2000, help="skip layouts with more media than this (default 2000)")
    p.add_argument("--workdir", help="where the exports are written (default: a temporary directory, removed)")
    p.add_argument("--images", help="directory of the PNG images (default bench/results/render)")
    args = p.parse_args()
    cfg = dict(QUICK if args.quick else LARGE if args.large else DEFAULT)
    for k in ("voxels", "spp", "bricks", "weave", "medium_voxels"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    if args.size:
        cfg["size"] = tuple(int(v) for v in args.size.lower().split("x"))

    with Timer() as t_grid:
        grid = SparseGrid.load(args.grid) if args.grid else synthetic_woven_grid(cfg["weave"], cfg["voxels"])
    source = args.grid or grid.meta["synthetic"]
    print(f"grid: {grid} ({'SYNTHETIC: ' if not args.grid else ''}{source}; {t_grid.seconds:.1f} s)")
    w, h = cfg["size"]
    cam = Camera.framing(grid.spec.lo, grid.spec.hi, direction=(0.35, -1.0, 0.8), fov_deg=30, width=w, height=h)
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="clvox-bench-render-"))
    images_dir = Path(args.images) if args.images else RESULTS / "render"
    images_dir.mkdir(parents=True, exist_ok=True)
    rows, ref, exposure = [], None, 0.0
    variant = None
    try:
        plan = layouts(cfg["bricks"], cfg["medium_voxels"])
        if args.layouts:
            plan = [(n, kw) for n, kw in plan if n == "dense" or n in args.layouts]
        for name, kw in plan:
            out = work / name
            with Timer() as t_exp:
                res = clvox.export.mitsuba(grid, out, camera=cam, spp=cfg["spp"], force=True, **kw)
            if variant is None:
                variant, _ = choose_variant(res.scene_xml, None if args.variant == "auto" else args.variant)
            inner, stored = box_voxels(res)
            row = {"layout": name, "media": res.n_media, "cubes": res.n_cubes, "bricks_occupied": res.n_bricks,
                   "brick_size": res.brick_size, "voxels_stored": stored, "vol_MiB": res.volume_bytes / 2**20,
                   "paper_format_MiB": 3 * inner / 2**20, "export_s": t_exp.seconds,
                   "export_MB_s": res.volume_bytes / 1e6 / t_exp.seconds}
            if res.n_media > args.max_media:
                row["skipped"] = f"{res.n_media} media > --max-media {args.max_media}"
                print(f"{name:12s} skipped: {row['skipped']}")
                rows.append(row)
                continue
            info: dict = {}
            seed = 1 if name == "dense" else 2  # the noise floor: dense-seed2 against dense
            t0, cpu0 = time.perf_counter(), _children_cpu()
            with cold_kernel_cache():
                img = clvox.render(res.scene_xml, spp=cfg["spp"], variant=variant, seed=seed, info=info,
                                   log=lambda m: None)
            wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
            if ref is None:
                ref = img.astype(np.float64)
                exposure = float(-np.log2(max(np.percentile(ref, 99.5), 1e-6) / 0.9))
            diff = img.astype(np.float64) - ref
            mse = float(np.mean(diff ** 2))
            n = info["passes"]
            steady = (info["render_s"] - info["first_pass_s"]) * n / (n - 1) if n > 1 else info["render_s"]
            row.update(variant=info["variant"], render_s=info["render_s"], render_cpu_s=cpu, first_pass_s=info["first_pass_s"],
                       steady_render_s=steady, load_s=info["load_s"], wall_s=wall, passes=n,
                       rmse=float(np.sqrt(mse)), psnr_db=float(10 * np.log10(ref.max() ** 2 / mse)) if mse > 0 else None,
                       mean_rel_diff=float((img.mean() - ref.mean()) / max(ref.mean(), 1e-12)))
            write_png(images_dir / f"{name}.png", img, exposure)
            rows.append(row)
            print(f"{name:12s} media {res.n_media:4d} cubes {res.n_cubes:5d}  voxels {stored / 1e6:6.2f}M  .vol {row['vol_MiB']:8.1f} MiB  paper fmt "
                  f"{row['paper_format_MiB']:7.1f} MiB  export {t_exp.seconds:6.1f}s  render {row['render_s']:7.1f}s "
                  f"(1st pass {row['first_pass_s']:5.1f}s, without compile ~{steady:6.1f}s; CPU {cpu:6.1f}s)  "
                  f"RMSE {row['rmse']:.2e}  "
                  f"PSNR {row['psnr_db'] if row['psnr_db'] is None else round(row['psnr_db'], 1)} dB", flush=True)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    dense = next(r for r in rows if r["layout"] == "dense")
    for r in rows:
        if "render_s" in r:
            r["speedup_vs_dense"] = dense["render_s"] / r["render_s"]
            r["cpu_speedup_vs_dense"] = dense["render_cpu_s"] / r["render_cpu_s"]
            r["steady_speedup_vs_dense"] = dense["steady_render_s"] / r["steady_render_s"]
            r["size_vs_dense"] = r["vol_MiB"] / dense["vol_MiB"]
    payload = {"grid": {"source": source, "synthetic": not args.grid, "shape": list(grid.shape),
                        "voxel_size": grid.voxel_size, "blocks": grid.n_blocks, "block_size": grid.block_size},
               "image": [w, h], "spp": cfg["spp"], "variant": variant, "quick": args.quick, "large": args.large, "rows": rows,
               "host_peak_GiB": peak_rss_gib(), "images": str(images_dir)}
    write_results("render" + ("-quick" if args.quick else "-large" if args.large else ""), None, payload, args.out)


if __name__ == "__main__":
    main()
