"""Camera options shared by the commands that render a view (``clvox preview``, ``clvox prep``)."""
from __future__ import annotations

import argparse
import re

from ..errors import InputError


def image_size(text: str) -> tuple[int, int]:
    """argparse type of ``WxH`` (e.g. ``1280x720``)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise argparse.ArgumentTypeError(f"size must look like 1280x720, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def add_camera_arguments(parser: argparse.ArgumentParser, title: str) -> None:
    """``--camera FILE.json`` or ``--eye/--target/--up/--fov/--size``, and ``--light-dir``."""
    cam = parser.add_argument_group(title)
    cam.add_argument("--camera", metavar="FILE.json", help="camera JSON (fields of clvox.Camera: eye, target, up, "
                                                           "fov_deg, width, height, ...); overrides the rest")
    cam.add_argument("--eye", nargs=3, type=float, metavar=("X", "Y", "Z"), help="camera position (scene units)")
    cam.add_argument("--target", nargs=3, type=float, metavar=("X", "Y", "Z"),
                     help="point looked at (default: the cloth's centre; needs --eye)")
    cam.add_argument("--up", nargs=3, type=float, default=(0.0, 0.0, 1.0), metavar=("X", "Y", "Z"),
                     help="up direction (default 0 0 1)")
    cam.add_argument("--fov", type=float, default=35.0, help="vertical field of view, degrees (default 35)")
    cam.add_argument("--size", type=image_size, default=(1280, 720), metavar="WxH",
                     help="image size (default 1280x720)")
    cam.add_argument("--light-dir", nargs=3, type=float, default=(-0.3, 0.4, -1.0), metavar=("X", "Y", "Z"),
                     help="direction the (directional) light travels (default -0.3 0.4 -1)")


def camera_from_args(args, scene_bounds):
    """The camera the options describe; without ``--camera`` or ``--eye`` one framing ``scene_bounds``."""
    from ..types.camera import Camera

    if args.camera:
        return Camera.from_json(args.camera)
    w, h = args.size
    lo, hi = scene_bounds
    if args.eye is None:
        if args.target is not None:
            raise InputError("--target needs --eye")
        return Camera.framing(lo, hi, fov_deg=args.fov, width=w, height=h, up=args.up)
    target = args.target if args.target is not None else (lo + hi) / 2
    return Camera.look_at(args.eye, target, args.up, args.fov, w, h)
