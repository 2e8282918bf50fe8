"""``clvox render``: path-trace an exported scene with Mitsuba 3 and write an OpenEXR (and PNG) image."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..checks import positive_int
from ..errors import InputError

DESCRIPTION = """\
Render a scene.xml written by clvox's Mitsuba 3 export (or any Mitsuba 3 scene) and write the
image as linear OpenEXR, optionally also as an sRGB PNG.

The Mitsuba variant: llvm_ad_rgb when a probe render works on this machine (it needs an LLVM
that Dr.Jit accepts: Debian's libllvm19; set DRJIT_LIBLLVM_PATH to pick one) and the scene has
few media; otherwise scalar_rgb. The choice and its reason are printed on stderr, with progress
(a bar on a terminal, a line per stage otherwise).

Exposure: the EXR holds the scene's radiance unscaled (for a clvox export: the cloth lit by a
directional light of irradiance 1 and an ambient term). The PNG is scaled by 2^EXPOSURE first;
--exposure auto (the default) picks the stops that bring the log-average luminance of the
covered pixels (those not black) to 0.18, mid grey, and prints them.

examples:
  clvox render out/scene.xml --spp 64 -o cloth.exr
  clvox render out/scene.xml --spp 256 -o cloth.exr --png cloth.png --exposure 1
  clvox render out/scene.xml --variant scalar_rgb -o cloth.exr"""


def exposure_arg(text: str):
    """argparse type of ``--exposure``: ``auto`` or a finite number of stops."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a number of stops, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be 'auto' or a finite number of stops, got {text!r}")
    return value


def register(sub) -> None:
    p = sub.add_parser("render", help="path-trace an exported scene with Mitsuba 3", description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="the scene.xml to render (from the export's output directory)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the scene's, 64 for clvox exports)")
    p.add_argument("-o", "--output", default=None,
                   help="OpenEXR image to write (default: render.exr beside the scene)")
    p.add_argument("--png", nargs="?", const="", default=None, metavar="PATH",
                   help="also write an sRGB PNG (default path: the output with .png)")
    p.add_argument("--exposure", type=exposure_arg, default="auto", metavar="auto|STOPS",
                   help="PNG only: scale by 2^STOPS before sRGB; auto (default): the cloth's log-average "
                        "luminance to mid grey 0.18")
    p.add_argument("--variant", default="auto",
                   help="Mitsuba variant: auto (default), llvm_ad_rgb, scalar_rgb, or another installed one")
    p.add_argument("--seed", type=int, default=0, help="random seed of the sampler (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..rendering import auto_exposure, render, write_exr, write_png
    from ._progress import Progress

    scene = Path(args.scene)
    if args.spp is not None:
        positive_int("--spp", args.spp)
    out = Path(args.output) if args.output else scene.parent / "render.exr"
    if out.suffix.lower() != ".exr":
        raise InputError(f"--output {out}: the image is written as OpenEXR, give a .exr path (PNG: --png)")
    progress = Progress.for_stream(args.quiet)
    log = (lambda msg: None) if args.quiet else progress.note
    info: dict = {}
    with progress.stage("render", "render (load, compile, passes)") as update:
        image = render(scene, spp=args.spp, variant=args.variant, seed=args.seed, progress=update, log=log,
                       info=info)
    write_exr(out, image)
    written = [str(out)]
    if args.png is not None:
        png = Path(args.png) if args.png else out.with_suffix(".png")
        stops = auto_exposure(image) if args.exposure == "auto" else args.exposure
        write_png(png, image, stops)
        written.append(str(png))
        if args.exposure == "auto":
            log(f"render: PNG exposure {stops:+.2f} stops (auto: the covered pixels' log-average luminance to 0.18; "
                f"the EXR is unscaled)")
    h, w = image.shape[:2]
    log(f"render: {w}x{h}, {info.get('spp')} spp, {info.get('variant')}, "
        f"{info.get('load_s', 0) + info.get('render_s', 0):.1f} s; wrote {', '.join(written)}")
    return 0
