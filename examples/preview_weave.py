"""Preview a woven cloth: Kajiya-Kay shading with shadows, written to EXR (linear, premultiplied,
with depth) and PNG (sRGB), plus a close-up with the flat albedo and the fiber tangents.

    python examples/preview_weave.py [--out DIR] [--size 1280x720] [--sort radix|numpy] [--device SPEC]
"""
import argparse
from pathlib import Path

import clvox
p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--out", default="preview-out", help="output directory (default preview-out)")
p.add_argument("--size", default="1280x720", help="image size WxH")
p.add_argument("--sort", choices=["radix", "numpy"], default="radix",
               help="device radix sort (default) or the host reference sort")
p.add_argument("--device", help="OpenCL device spec (see `clvox info`)")
args = p.parse_args()
w, h = (int(v) for v in args.size.lower().split("x"))
out = Path(args.out)

scene = clvox.generate.plain_weave(24, 24, spacing=1.0, radius=0.3, twist=6.0,
                                   profile=clvox.SliceProfile.plies(3, 40, res=64),
                                   warp_color=(0.85, 0.45, 0.3), weft_color=(0.35, 0.5, 0.85))
slices = clvox.make_slices(scene, samples_per_segment=40, device=args.device)
lo, hi = slices.bounds()
light = clvox.Light(direction=(0.5, 0.8, -0.6), ambient=0.15)
print(scene, "->", slices)

far = clvox.Camera.framing(lo, hi, direction=(0.6, -1.0, 1.1), width=w, height=h)
image = clvox.preview(slices, far, light, sort=args.sort, device=args.device, background=(1, 1, 1))
clvox.write_exr(out / "weave.exr", image)
clvox.write_png(out / "weave.png", image)
print("weave.exr / weave.png:", image, {k: f"{v * 1e3:.1f} ms" for k, v in image.timings.items()
                                        if isinstance(v, float)})

mid = (lo + hi) / 2
close = clvox.Camera.look_at(mid + (1.5, -2.5, 2.0), mid, (0, 0, 1), 35, w, h)
for shading in ("kajiya-kay", "flat", "tangent"):
    im = clvox.preview(slices, close, light, shading=shading, shadows=shading == "kajiya-kay", sort=args.sort,
                       device=args.device, background=(1, 1, 1))
    clvox.write_png(out / f"close-{shading}.png", im)
    print(f"close-{shading}.png:", im)
