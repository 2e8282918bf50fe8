"""Preview frame time on plain weaves of the paper's sizes (paper section 5.1, Table 1).

    python bench/preview.py [--device SPEC] [--configs far-low far-high close-high] [--sizes 1280x720 1920x1080]
    python bench/preview.py --quick          # a small weave at small sizes, to check the script

Per configuration (slices, samples per crossing, far or close camera) and image size: the
frame time split into distances (projection and culling), sort (depth and tile sorts),
binning (scan, entries, tile ranges), compositing and shadows (the whole light-space pass),
best of ``--repeat`` frames after a warm-up frame; beside the paper's 71-400 ms per pass and
"1-2 FPS for 45.6M triangles with shadows". Accuracy of the same run: PSNR of the frame against
the reference path (sort="numpy", host sorts of the same keys) on the same slices, and of the
compositor against the GL build on a small weave. Frames are written as PNG beside the results.
"""
from __future__ import annotations

import gc
import importlib.util
import time
from pathlib import Path

import numpy as np

from _common import RESULTS, Timer, device_tag, parser, peak_rss_gib, write_results

import clvox
from clvox.cl import get_runtime
from clvox.types.image import psnr, write_png

# name: (slices, samples per crossing, view, paper ms per pass)
CONFIGS = {
    "far-low": (2_500_000, 25, "far", 71),
    "far-high": (17_600_000, 25, "far", 150),
    "close-high": (35_200_000, 50, "close", 400),
    "quick": (120_000, 25, "far", None),
    "quick-close": (120_000, 25, "close", None),
}
STAGES = ("distances", "sort", "binning", "compositing", "shadows")


def size_arg(text):
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def weave(n_slices: int, m: int) -> clvox.Scene:
    w = clvox.generate.plain_weave_size(n_slices, m)
    return clvox.generate.plain_weave(w, w, spacing=1.0, radius=0.25, twist=4.0,
                                      profile=clvox.SliceProfile.plies(3, 40, res=64),
                                      warp_color=(0.85, 0.45, 0.3), weft_color=(0.35, 0.5, 0.85))


def camera(slices, view: str, size) -> clvox.Camera:
    lo, hi = slices.bounds()
    w, h = size
    if view == "far":
        return clvox.Camera.framing(lo, hi, direction=(0.6, -1.0, 1.4), width=w, height=h)
    mid = (lo + hi) / 2  # close: a patch of about 12 crossings across, seen obliquely
    return clvox.Camera.look_at(mid + np.array([3.0, -6.0, 5.0]), mid, (0, 0, 1), 40, w, h, near=0.5, far=1e4)


def frame(slices, cam, light, rt, sort, shadows=True):
    im = clvox.preview(slices, cam, light, shadows=shadows, sort=sort, device=rt)
    t = im.timings
    stages = {k: float(t.get(k, 0.0)) for k in STAGES}
    return im, dict(stages, frame=float(t["total"] - t.get("download", 0.0)), download=float(t.get("download", 0.0)),
                    visible_slices=int(t["visible_slices"]), entries=int(t["entries"]))


def gl_accuracy(rt) -> dict:
    try:
        from clvox.compositor.gl import gl_preview
    except Exception as exc:  # no moderngl
        return {"skipped": str(exc)}
    sl = clvox.make_slices(weave(20_000, 25), samples_per_segment=25, device=rt)
    cam = camera(sl, "far", (320, 180))
    light = clvox.Light(direction=(0.4, 0.6, -0.7))
    ours = clvox.preview(sl, cam, light, sort="numpy", device=rt, shadow_size=512)
    try:
        theirs = gl_preview(sl, cam, light, shadow_size=512)
    except Exception as exc:  # no GL context on this machine
        return {"skipped": str(exc)}
    return {"slices": len(sl), "size": "320x180", "psnr_db": psnr(ours.rgba, theirs.rgba)}


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", choices=list(CONFIGS),
                   help="default: far-low far-high, and close-high (35.2M slices) on a GPU")
    p.add_argument("--sizes", nargs="+", type=size_arg, default=[(1280, 720), (1920, 1080)])
    p.add_argument("--repeat", type=int, default=3, help="frames per case (the best is kept)")
    p.add_argument("--sort", choices=["radix", "numpy"], default="radix")
    p.add_argument("--quick", action="store_true", help="a 120k-slice weave, far and close, at 320x180 and 640x360")
    args = p.parse_args()
    if args.quick:
        args.configs, args.sizes, args.repeat = ["quick", "quick-close"], [(320, 180), (640, 360)], 2
    rt = get_runtime(args.device)
    if args.configs is None:
        args.configs = ["far-low", "far-high"] + (["close-high"] if rt.is_gpu else [])
    sort = args.sort
    if sort == "radix":
        if importlib.util.find_spec("clvox.sorting") is None:
            print("clvox.sorting is not available: timing the reference sort (sort='numpy', host sorts) instead")
            sort = "numpy"
    print(f"device: {rt.name}, sort: {sort}")
    light = clvox.Light(direction=(0.4, 0.6, -0.7))
    frames_dir = (Path(args.out).parent if args.out else RESULTS) / "preview-frames"
    rows = []
    for name in args.configs:
        n_target, m, view, paper_ms = CONFIGS[name]
        with Timer() as t_slices:
            slices = clvox.make_slices(weave(n_target, m), samples_per_segment=m, device=rt)
        print(f"{name}: {len(slices) / 1e6:.2f}M slices ({t_slices.seconds:.1f} s to make)")
        for size in args.sizes:
            cam = camera(slices, view, size)
            frame(slices, cam, light, rt, sort)  # warm-up: kernel builds, pools
            best, image = None, None
            for _ in range(args.repeat):
                gc.collect()
                im, t = frame(slices, cam, light, rt, sort)
                if best is None or t["frame"] < best["frame"]:
                    best, image = t, im
            _, plain = frame(slices, cam, light, rt, sort, shadows=False)
            ref, _ = frame(slices, cam, light, rt, "numpy") if sort != "numpy" else (image, None)
            tag = f"{name}-{size[0]}x{size[1]}-{device_tag(rt)}"
            png = write_png(frames_dir / f"{tag}.png", image, background=(1, 1, 1))
            row = {"config": name, "slices": len(slices), "samples_per_crossing": m, "view": view,
                   "size": f"{size[0]}x{size[1]}", "sort": sort, "seconds": best,
                   "frame_no_shadows_s": plain["frame"], "fps": 1.0 / best["frame"],
                   "paper_ms_per_pass": paper_ms,
                   "accuracy": {"psnr_vs_numpy_sort_db": psnr(image.rgba, ref.rgba)},
                   "png": str(png), "host_peak_GiB": peak_rss_gib()}
            rows.append(row)
            s = best
            print(f"  {row['size']:>9s}: frame {s['frame'] * 1e3:8.1f} ms ({row['fps']:.1f} fps)  "
                  + "  ".join(f"{k} {s[k] * 1e3:.1f}" for k in STAGES)
                  + f"  | no shadows {plain['frame'] * 1e3:.1f} ms | {s['visible_slices'] / 1e6:.2f}M visible, "
                  f"{s['entries'] / 1e6:.2f}M entries | "
                  f"PSNR vs numpy sort {row['accuracy']['psnr_vs_numpy_sort_db']:.1f}"
                  + (f" | paper {paper_ms} ms/pass" if paper_ms else ""))
        del slices
    t0 = time.perf_counter()
    acc = gl_accuracy(rt)
    print(f"GL comparison ({time.perf_counter() - t0:.1f} s): {acc}")
    write_results("preview", rt, {"rows": rows, "gl_accuracy": acc,
                                  "paper": {"ms_per_pass": {"2.5M": 71, "17.6M": 150, "35.2M": 400},
                                            "shirt_45.6M_triangles_with_shadows_fps": "1-2"},
                                  "gpu_target": "17.6M slices at 1920x1080 with shadows above 30 fps"},
                  args.out)


if __name__ == "__main__":
    main()
