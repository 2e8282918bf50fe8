"""The child process of :mod:`clvox.rendering`: ``python -m clvox.rendering.mitsuba_child``.

``--probe``: render a tiny heterogeneous volume with ``llvm_ad_rgb``; prints ``probe ok``.
Otherwise: ``SCENE --variant V --out IMAGE.npy --timings T.json [--spp N] [--seed S]
[--passes P]`` renders SCENE in P equal passes and writes the mean image (linear RGB float32,
(H, W, 3)) and the timings; it prints ``PROGRESS_TAG done P`` on stdout once the scene is loaded
(done 0) and after each pass. Exit status 2 with a one-line reason on stdout when the variant or
the scene cannot be loaded.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import PROGRESS_TAG, split_passes


def probe() -> int:
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    grid = mi.VolumeGrid(np.full((2, 2, 2, 1), 0.5, np.float32))
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "volpath", "max_depth": 4},
        "sensor": {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8}},
        "light": {"type": "constant"},
        "medium": {"type": "heterogeneous", "id": "m", "sigma_t": {"type": "gridvolume", "grid": grid}},
        "cube": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "m"}},
    })
    img = np.array(mi.render(scene, spp=4))
    if not (np.all(np.isfinite(img)) and img.sum() > 0):
        print("probe rendered a bad image", file=sys.stderr)
        return 1
    print("probe ok")
    return 0


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m clvox.rendering.mitsuba_child")
    p.add_argument("scene")
    p.add_argument("--variant", required=True)
    p.add_argument("--spp", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--passes", type=int, default=8)
    p.add_argument("--out", required=True)
    p.add_argument("--timings", required=True)
    a = p.parse_args(argv)
    import mitsuba as mi

    try:
        mi.set_variant(a.variant)
    except Exception as exc:  # Mitsuba raises plain exceptions for unknown variants
        print(f"variant {a.variant} is not available in this Mitsuba build ({exc})")
        return 2
    t0 = time.perf_counter()
    try:
        scene = mi.load_file(a.scene, **({"spp": a.spp} if a.spp else {}))
    except Exception as exc:  # a bad scene file: report Mitsuba's own message in one line
        print(f"Mitsuba could not load the scene: {' '.join(str(exc).split())}")
        return 2
    load_s = time.perf_counter() - t0
    spp = a.spp or scene.sensors()[0].sampler().sample_count()
    n, per = split_passes(spp, max(1, a.passes))
    acc, times = None, []
    print(f"{PROGRESS_TAG} 0 {n}", flush=True)
    for i in range(n):
        t = time.perf_counter()
        img = np.array(mi.render(scene, spp=per, seed=a.seed * 100003 + i), dtype=np.float64)
        times.append(time.perf_counter() - t)
        acc = img if acc is None else acc + img
        print(f"{PROGRESS_TAG} {i + 1} {n}", flush=True)
    image = (acc / n).astype(np.float32)
    if image.ndim == 3 and image.shape[2] > 3:
        image = image[..., :3]
    np.save(a.out, np.ascontiguousarray(image))
    Path(a.timings).write_text(json.dumps({"load_s": load_s, "first_pass_s": times[0], "render_s": sum(times),
                                           "passes": n, "spp": spp}))
    return 0


if __name__ == "__main__":
    sys.exit(probe() if sys.argv[1:] == ["--probe"] else main(sys.argv[1:]))
