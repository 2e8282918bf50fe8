"""Slice generation (resampling + frames) on plain weaves of the paper's sizes.

    python bench/slices.py [--device SPEC] [--configs far-low far-high close-low close-high]

Per configuration of the paper's Table 1 (slices, samples per crossing): time of the host-side
layout, upload, resampling kernel, frames kernel and download, each reported apart, the device
memory of the slices, and the accuracy of the same run: the largest deviation of the OpenCL
slices from the float64 numpy reference, on a few yarns cut from the same scene.
"""
from __future__ import annotations

import gc

import numpy as np

from _common import Timer, parser, peak_rss_gib, write_results

import clvox
from clvox.cl import get_runtime
from clvox.resampling import device_arrays
from clvox.types.scene import Scene

# name: (slices, samples per crossing, paper slice generation s, paper yarn sampling s)
PAPER = {
    "far-low": (2_500_000, 25, 1.43, 0.12),
    "far-high": (17_600_000, 25, 8.67, 0.726),
    "close-low": (4_080_000, 50, 2.09, 0.18),
    "close-high": (35_200_000, 50, 17.32, 1.47),
}


def accuracy(scene: Scene, m: int, runtime, n_yarns: int = 6) -> dict:
    """Max deviation of OpenCL from the numpy reference on a few whole yarns of ``scene``."""
    pick = np.linspace(0, scene.n_yarns - 1, n_yarns).astype(int)
    sub = Scene([scene.yarn(i) for i in pick], radius=scene.radius[pick], twist=scene.twist[pick],
                profile=scene.profile)
    a = clvox.make_slices(sub, samples_per_segment=m, backend="numpy")
    b = clvox.make_slices(sub, samples_per_segment=m, device=runtime)
    r = float(scene.radius.min())
    return {"max_center_error_over_radius": float(np.abs(a.centers - b.centers).max() / r),
            "max_frame_error": float(np.abs(a.frames - b.frames).max()),
            "checked_slices": len(a)}


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", default=list(PAPER), choices=list(PAPER))
    p.add_argument("--repeat", type=int, default=2, help="runs per configuration (best is kept)")
    args = p.parse_args()
    rt = get_runtime(args.device)
    print(f"device: {rt.name}")
    rows = []
    for name in args.configs:
        n_target, m, paper_total, paper_sampling = PAPER[name]
        w = clvox.generate.plain_weave_size(n_target, m)
        scene = clvox.generate.plain_weave(w, w, spacing=1.0, radius=0.25, twist=4.0)
        clvox.make_slices(clvox.generate.plain_weave(3, 3), samples_per_segment=m, device=rt)  # build programs
        best = None
        for _ in range(args.repeat):
            gc.collect()
            with Timer() as total:
                sl = clvox.make_slices(scene, samples_per_segment=m, device=rt)
                sl.to_host()
            t = dict(sl.timings, total=total.seconds)
            if best is None or t["total"] < best["total"]:
                best = t
            n = len(sl)
            device_bytes = sum(a.nbytes for a in device_arrays(sl, rt).values())
            del sl
        acc = accuracy(scene, m, rt)
        row = {"config": name, "slices": n, "weave": f"{w}x{w}", "samples_per_crossing": m,
               "seconds": best, "kernel_seconds": best["resample"] + best["frames"],
               "device_MiB": device_bytes / 2**20, "host_peak_GiB": peak_rss_gib(),
               "paper": {"slices": n_target, "slice_generation_s": paper_total, "yarn_sampling_s": paper_sampling},
               "accuracy": acc}
        rows.append(row)
        s = best
        print(f"{name:11s} {n / 1e6:6.2f}M slices  layout {s['layout']:.3f}s  upload {s['upload']:.3f}s  "
              f"resample {s['resample']:.3f}s  frames {s['frames']:.3f}s  download {s['download']:.3f}s  "
              f"total {s['total']:.2f}s   (paper: {paper_total}s, sampling {paper_sampling}s)   "
              f"max |dc|/r {acc['max_center_error_over_radius']:.1e}, max |dframe| {acc['max_frame_error']:.1e}")
        del scene
    write_results("slices", rt, {"rows": rows}, args.out)


if __name__ == "__main__":
    main()
