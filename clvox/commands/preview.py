"""``clvox preview``: render a Kajiya-Kay preview of a scene's slices to EXR or PNG."""
from __future__ import annotations

import argparse

from .camera_args import add_camera_arguments, camera_from_args, check_memory
from .load_args import add_loading_arguments, load, load_options

EPILOG = """\
examples:
  clvox preview weave.npz -o weave.png
  clvox preview weave.npz --eye 3 -4 5 --target 2 2 0 --fov 30 --size 1920x1080 -o weave.exr
  clvox preview weave.npz --camera view.json --light-dir 0.3 0.5 -1 --no-shadows -o flat.png
  clvox preview draft.wif --repeats 4 --profile plies --twist 3 -o draft.png

The camera file is a JSON object with the fields of clvox.Camera (eye, target, up, fov_deg, width,
height, projection, ortho_height, near, far), e.g. as written by json.dump(camera.to_dict()).
Without --camera or --eye the camera frames the whole cloth. EXR files hold linear premultiplied
RGBA, depth Z and coverage; PNG files 8-bit sRGB with alpha (or opaque with --background).
The loading options are those of `clvox prep` (docs/inputs.md). An image whose buffers would not
fit this machine's memory is refused before anything is allocated."""


def register(sub) -> None:
    p = sub.add_parser("preview", help="render a Kajiya-Kay preview image of a scene",
                       description="Resample the scene's yarns into slices and composite them with Kajiya-Kay "
                                   "shading and shadows (the paper's interactive preview) into an image.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene file (clvox .npz or any format clvox.load_scene reads)")
    p.add_argument("-o", "--output", required=True, help="output image, .exr or .png")
    add_loading_arguments(p)
    add_camera_arguments(p, "camera and light (default: framing the whole cloth)")
    look = p.add_argument_group("look")
    look.add_argument("--shading", choices=["kajiya-kay", "flat", "tangent"], default="kajiya-kay")
    look.add_argument("--no-shadows", action="store_true", help="skip the shadow pass")
    look.add_argument("--shadow-size", type=int,
                      help="shadow map size in pixels (default 256 for images up to 512 pixels a side, else 512)")
    look.add_argument("--background", nargs=3, type=float, metavar=("R", "G", "B"),
                      help="opaque background colour in [0, 1] (default transparent)")
    sl = p.add_argument_group("slices")
    sl.add_argument("--samples-per-segment", type=int, help="slices per pair of control points")
    sl.add_argument("--spacing", type=float, help="distance between slices (world units; default radius / 4)")
    p.add_argument("--sort", choices=["radix", "numpy"], default="radix",
                   help="sort on the device (radix, default) or on the host (numpy, the reference)")
    p.add_argument("--device", help="OpenCL device spec (see `clvox info`)")
    p.add_argument("--timings", action="store_true", help="print the time of each stage")
    p.set_defaults(run=run)


def run(args) -> int:
    from pathlib import Path

    from .. import make_slices, preview
    from ..cl import get_runtime
    from ..compositor import memory_estimate
    from ..errors import InputError
    from ..types.camera import Light
    from ..types.image import write_image

    suffix = Path(args.output).suffix.lower()
    if suffix not in (".exr", ".png"):
        raise InputError(f"-o {args.output}: unknown image type {suffix!r}; use .exr or .png")
    rt = get_runtime(args.device)
    scene = load(args.scene, load_options(args))
    slices = make_slices(scene, args.samples_per_segment, args.spacing, device=rt)
    camera = camera_from_args(args, slices.bounds())
    check_memory(args, camera, rt, memory_estimate(camera, slices, shadows=not args.no_shadows,
                                                   shadow_size=args.shadow_size, image_file=suffix,
                                                   global_mem=rt.device.global_mem_size,
                                                   max_alloc=rt.device.max_mem_alloc_size))
    background = (0.0, 0.0, 0.0, 0.0) if args.background is None else (*args.background, 1.0)
    image = preview(slices, camera, Light(direction=args.light_dir), shading=args.shading,
                    shadows=not args.no_shadows, shadow_size=args.shadow_size, background=background,
                    sort=args.sort, device=rt)
    write_image(args.output, image)
    print(f"{args.output}: {camera.width}x{camera.height}, {len(slices)} slices, "
          f"coverage {float(image.coverage.mean()):.3f}")
    if args.timings:
        for stage, value in image.timings.items():
            print(f"  {stage:12s} {value * 1e3:9.2f} ms" if isinstance(value, float) else f"  {stage:12s} {value}")
    return 0
