"""What the grid encodings cost against the float32 result, and the bytes they take.

    python bench/encodings.py [--device SPEC] [--quick] [--paper-longest 512] [--render-size 320x180]
                              [--spp 32] [--no-render]

Grids, each voxelized once in the float32 layout (the reference) and once in the default compact
encoding, side by side in the same run:

* ``twill``: the plan of issue 13's job, ``clvox prep examples/scenes/twill.wif --repeats 4
  --profile plies --twist 3 --size 640x360`` (clvox.plan: its voxel size, bounds, spacing), in
  blocks of 8 (the plan's choice), 16 and 32;
* ``far-low``: the paper's Table 1 far-low plain weave (2.5M slices, bench/voxelize.py's weave) at
  ``--paper-longest`` voxels on its longest axis, in blocks of 16, 32 and 64.

Per grid and block size: occupied voxels (some fragment hit them), their share of the kept
blocks' voxels, bytes per occupied voxel of the float32 grid and of the compact grid as
``clvox.voxelize`` returns it, the voxelize wall time in each encoding (the compact one with its
device ``encode`` stage) and the time of the compact grid's download (``to_host``), and whether
the device's compact grid equals the numpy encoder's (bit for bit).

Per candidate encoding, on the twill grid of the plan's block size: density 8/12/16 bits, albedo
8 bits a channel, the hemi-octahedral direction in 16, 24 or 32 bits, with or without the 8-bit
spread (the compact encoding is density 16, direction 32, spread 8): over the occupied voxels,
density max |error| and RMS, albedo max and RMS, the angle (degrees, mean / p95 / max) between
the decoded direction and the float32 moments' principal eigenvector, the spread (q = the largest
eigenvalue of the moments over their trace; without the spread byte q = 1) max |error| and RMS,
and the SGGX matrices the
export writes (sigma 0.5; for the compact encoding the closed form of its codes, for the others
clvox.export.volumes.normalized_sggx of the decoded moments): mean and max |dS| over the six
entries. Then (unless ``--no-render``) Mitsuba 3 renders of the dense export of the float32 grid
(seeds 1 and 2: the noise floor), of the compact grid and of the cheaper candidates at seed 1:
RMSE and PSNR against the float32 image of seed 1. Results: bench/results/encodings-<device>.json
(--quick: bench/results/quick/).
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import numpy as np
from _common import RESULTS, ROOT, Timer, device_tag, parser, peak_rss_gib, write_results
from voxelize import PAPER, weave

import clvox
from clvox.cl import get_runtime
from clvox.export.volumes import normalized_sggx, voxel_tables
from clvox.rendering import choose_variant
from clvox.types import encoding as enc
from clvox.types.grid import SparseGrid, moments_matrix

TWILL = ["prep", str(ROOT / "examples/scenes/twill.wif"), "--repeats", "4", "--profile", "plies", "--twist", "3",
         "--size", "640x360", "--plan-only"]
CANDIDATES = {  # name: (density bits, direction bits a coordinate, spread)
    "compact": (16, 16, True),
    "no-spread": (16, 16, False),
    "density-8": (8, 16, True),
    "direction-24": (16, 12, True),
    "direction-16": (16, 8, True),
    "small (d8 dir16 no spread)": (8, 8, False),
}
RENDERED = ("compact", "no-spread", "density-8", "direction-16", "small (d8 dir16 no spread)")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def twill_job(rt, quick: bool):
    """(scene, slices, voxelize arguments, camera) of issue 13's twill job (``--repeats 1`` with --quick)."""
    from clvox.commands.prep import _camera, load_options, register
    from clvox.io import load_scene

    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    argv = list(TWILL)
    if quick:
        argv[argv.index("--repeats") + 1] = "1"
    args = p.parse_args(argv)
    scene = load_scene(args.scene, **load_options(args))
    camera = _camera(args, [scene])
    plan = clvox.plan(scene, camera, device=rt)
    return scene, plan.make_slices(scene, device=rt), plan.voxelize_args(), camera


def paper_job(rt, longest: int, quick: bool):
    n_target, per_crossing, _ = PAPER["far-low"]
    warps = 8 if quick else clvox.generate.plain_weave_size(n_target, per_crossing)
    scene = weave(warps)
    slices = clvox.make_slices(scene, samples_per_segment=per_crossing, device=rt)
    lo, hi = slices.bounds()
    h = float(np.max(hi - lo)) / (longest - 2)
    return scene, slices, {"voxel_size": h}


def block_rows(name: str, slices, kw: dict, blocks, rt) -> tuple[list, SparseGrid]:
    """Per block size: bytes and times of both encodings; and the float32 grid of the first block size."""
    rows, first = [], None
    for b in blocks:
        args = {**kw, "block_size": b, "device": rt}
        with Timer() as t_wide:
            wide = clvox.voxelize(slices, **args, encoding="float32")
        with Timer() as t_compact:
            grid = clvox.voxelize(slices, **args)
        on_device = grid.on_device
        with Timer() as t_down:
            grid.to_host()
        occupied = grid.n_occupied
        kept = grid.n_blocks * b**3
        same = all(grid.stored[k].tobytes() == v.tobytes() for k, v in wide.encode("compact").stored.items())
        row = {"grid": name, "block_size": b, "shape": list(grid.shape), "voxel_size": grid.voxel_size,
               "blocks_kept": grid.n_blocks, "occupied_voxels": occupied, "fill": occupied / max(1, kept),
               "float32_bytes": wide.memory_bytes, "compact_bytes": grid.memory_bytes,
               "float32_bytes_per_occupied": wide.memory_bytes / max(1, occupied),
               "compact_bytes_per_occupied": grid.memory_bytes / max(1, occupied),
               "voxelize_float32_s": t_wide.seconds, "voxelize_compact_s": t_compact.seconds,
               "encode_s": float(grid.meta["time_encode"]), "download_s": t_down.seconds,
               "returned_on_device": on_device, "device_equals_numpy_encoder": same}
        log(f"{name} B={b}: {occupied:,} occupied voxels ({100 * row['fill']:.1f} % of {grid.n_blocks} kept blocks), "
            f"float32 {row['float32_bytes_per_occupied']:.1f} B/occupied voxel, compact "
            f"{row['compact_bytes_per_occupied']:.2f}; voxelize {t_wide.seconds:.2f} s float32, "
            f"{t_compact.seconds:.2f} s compact (encode {row['encode_s'] * 1e3:.0f} ms), download "
            f"{t_down.seconds * 1e3:.0f} ms; device == numpy encoder: {same}")
        rows.append(row)
        if first is None:
            first = wide
    return rows, first


def candidate(wide: SparseGrid, dens_bits: int, dir_bits: int, spread: bool) -> SparseGrid:
    """The float32 grid holding what a candidate encoding decodes to (albedo always 8 bits)."""
    occ = wide.pool("occupied")
    pools = {k: wide.pool(k).copy() for k in ("density", "albedo", "moments")}
    pools["density"][occ] = enc.dequantize_density(enc.quantize_density(pools["density"][occ], dens_bits), dens_bits)
    pools["albedo"][occ] = enc.dequantize(enc.quantize(pools["albedo"][occ], 8), 8)
    direction, spread_codes = enc.principal_codes(pools["moments"][occ], dir_bits)
    if not spread:
        spread_codes = np.where(spread_codes > 0, 255, 0).astype(np.uint8)  # q = 1: M = d d^T
    pools["moments"][occ] = enc.decode_moments(direction, spread_codes, dir_bits)
    pools["hits"] = wide.pool("hits")
    return SparseGrid(wide.spec, wide.page_table, pools, wide.meta)


def errors(wide: SparseGrid, cand: SparseGrid, sigma: float = 0.5, written: np.ndarray | None = None) -> dict:
    """Errors of ``cand`` against ``wide`` over the occupied voxels; ``written``: the SGGX matrices
    the export writes for ``cand`` (default: those of its moments, as for a float32 grid)."""
    occ = wide.pool("occupied")
    out = {}
    for name in ("density", "albedo"):
        e = np.abs(cand.pool(name)[occ].astype(np.float64) - wide.pool(name)[occ])
        out[f"{name}_max"], out[f"{name}_rms"] = float(e.max()), float(np.sqrt(np.mean(e**2)))
    m = wide.pool("moments")[occ].astype(np.float64)
    nonzero = np.any(m != 0, axis=1)
    lam, vecs = np.linalg.eigh(moments_matrix(m[nonzero]))
    ref = vecs[:, :, 2]
    lc, vc = np.linalg.eigh(moments_matrix(cand.pool("moments")[occ][nonzero].astype(np.float64)))
    got = vc[:, :, 2]
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(ref, got), axis=1), np.abs(np.sum(ref * got, axis=1))))
    out.update(direction_mean_deg=float(ang.mean()), direction_p95_deg=float(np.percentile(ang, 95)),
               direction_max_deg=float(ang.max()))
    # spread: q = lambda_1 / trace, the share of the moments along the principal direction
    dq = np.abs(lc[:, 2] / lc.sum(axis=1) - lam[:, 2] / lam.sum(axis=1))
    out.update(spread_max=float(dq.max()), spread_rms=float(np.sqrt(np.mean(dq**2))))
    s0 = normalized_sggx(wide.pool("moments")[occ], np.ones(int(occ.sum()), bool), sigma)
    s1 = normalized_sggx(cand.pool("moments")[occ], np.ones(int(occ.sum()), bool), sigma) if written is None \
        else written
    ds = np.abs(s1.astype(np.float64) - s0)
    out.update(sggx_mean_abs=float(ds.mean()), sggx_max_abs=float(ds.max()),
               sggx_p99_abs=float(np.percentile(ds.max(axis=1), 99)))
    return out


def written_sggx(wide: SparseGrid, sigma: float = 0.5) -> np.ndarray:
    """The SGGX matrices the export writes for the compact encoding of ``wide``, per occupied voxel
    in pool order: the closed form of the decoded direction and spread (clvox.export.volumes)."""
    return voxel_tables(wide.encode("compact"), sggx_sigma=sigma).values["sggx"][1:]


def bytes_per_voxel(dens_bits: int, dir_bits: int, spread: bool) -> int:
    return dens_bits // 8 + 3 + (2 * dir_bits + 7) // 8 + (1 if spread else 0)


def render_rows(grids: dict, camera, size, spp: int) -> list:
    """Dense exports rendered with Mitsuba 3; RMSE / PSNR against the float32 image of seed 1."""
    w, h = size
    cam = clvox.Camera.look_at(camera.eye, camera.target, camera.up, camera.fov_deg, w, h)
    work = tempfile.mkdtemp(prefix="clvox-bench-encodings-")
    rows, ref, variant = [], None, None
    try:
        plan = [("float32", 1), ("float32 seed 2 (noise floor)", 2)] + [(n, 1) for n in grids if n != "float32"]
        for name, seed in plan:
            grid = grids[name.split(" seed")[0]]
            out = f"{work}/{len(rows)}"
            with Timer() as t_exp:
                res = clvox.export.mitsuba(grid, out, layout="dense", camera=cam, spp=spp)
            if variant is None:
                variant, _ = choose_variant(res.scene_xml, None)
            info: dict = {}
            img = clvox.render(res.scene_xml, spp=spp, variant=variant, seed=seed, info=info, log=lambda m: None)
            img = img.astype(np.float64)
            if ref is None:
                ref = img
            mse = float(np.mean((img - ref) ** 2))
            row = {"grid": name, "seed": seed, "variant": info["variant"], "export_s": t_exp.seconds,
                   "render_s": info["render_s"], "rmse": float(np.sqrt(mse)),
                   "psnr_db": float(10 * np.log10(ref.max() ** 2 / mse)) if mse > 0 else None,
                   "mean_rel_diff": float((img.mean() - ref.mean()) / max(ref.mean(), 1e-12))}
            psnr = "-" if row["psnr_db"] is None else f"{row['psnr_db']:.1f}"
            log(f"render {name}: RMSE {row['rmse']:.3g}, PSNR {psnr} dB ({info['variant']}, {row['render_s']:.1f} s)")
            rows.append(row)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--quick", action="store_true", help="a one-repeat twill and an 8x8 weave (a check)")
    p.add_argument("--paper-longest", type=int, default=512, help="far-low: voxels on the longest axis")
    p.add_argument("--render-size", default="320x180", help="image WxH of the renders")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the renders")
    p.add_argument("--no-render", action="store_true", help="skip the Mitsuba renders")
    args = p.parse_args()
    rt = get_runtime(args.device)
    log(f"device: {rt.name}")
    scene, slices, kw, camera = twill_job(rt, args.quick)
    clvox.voxelize(slices, kw["voxel_size"] * 8, device=rt)  # build the programs
    rows, wide = block_rows("twill", slices, kw, (8, 16, 32), rt)
    _, paper_slices, paper_kw = paper_job(rt, 128 if args.quick else args.paper_longest, args.quick)
    paper_rows, _ = block_rows("far-low", paper_slices, paper_kw, (16, 32, 64), rt)
    del paper_slices
    cands, grids = [], {"float32": wide}
    for name, (dbits, rbits, spread) in CANDIDATES.items():
        with Timer() as t:
            cand = candidate(wide, dbits, rbits, spread)
        row = {"encoding": name, "density_bits": dbits, "albedo_bits": 8, "direction_bits": 2 * rbits,
               "spread_bits": 8 if spread else 0, "bytes_per_occupied_voxel_values": bytes_per_voxel(dbits, rbits, spread),
               **errors(wide, cand, written=written_sggx(wide) if name == "compact" else None),
               "numpy_seconds": t.seconds}
        log(f"{name}: {row['bytes_per_occupied_voxel_values']} B/voxel; density max {row['density_max']:.2g} rms "
            f"{row['density_rms']:.2g}; albedo max {row['albedo_max']:.2g} rms {row['albedo_rms']:.2g}; direction "
            f"{row['direction_mean_deg']:.3g} / {row['direction_p95_deg']:.3g} / {row['direction_max_deg']:.3g} deg; "
            f"spread max {row['spread_max']:.2g} rms {row['spread_rms']:.2g}; "
            f"SGGX |dS| mean {row['sggx_mean_abs']:.2g} p99 {row['sggx_p99_abs']:.2g} max {row['sggx_max_abs']:.2g}")
        cands.append(row)
        if name in RENDERED:
            grids[name] = wide.encode("compact") if name == "compact" else cand  # the compact grid itself
    renders = []
    if not args.no_render:
        size = tuple(int(v) for v in args.render_size.lower().split("x"))
        renders = render_rows(grids, camera, (64, 36) if args.quick else size, 4 if args.quick else args.spp)
    out = args.out or (str(RESULTS / "quick" / f"encodings-{device_tag(rt)}.json") if args.quick else None)
    write_results("encodings", rt, {"quick": bool(args.quick), "twill_job": " ".join(TWILL[:-1]),
                                    "block_sizes": rows + paper_rows, "candidates": cands, "renders": renders,
                                    "host_peak_GiB": peak_rss_gib()}, out)


if __name__ == "__main__":
    main()
