"""Camera options shared by the commands that render a view (``clvox preview``, ``clvox prep``, ``clvox view``)."""
from __future__ import annotations

import argparse
import math
import re

from ..errors import InputError


def image_size(text: str) -> tuple[int, int]:
    """argparse type of ``WxH`` (e.g. ``1280x720``)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise argparse.ArgumentTypeError(f"size must look like 1280x720, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def field_of_view(text: str) -> float:
    """argparse type of ``--fov``: degrees, finite, strictly between 0 and 180."""
    try:
        fov = float(text)
    except ValueError:
        fov = math.nan
    if not (math.isfinite(fov) and 0.0 < fov < 180.0):
        raise argparse.ArgumentTypeError(f"must be a finite number of degrees with 0 < fov < 180, got {text!r}")
    return fov


def add_camera_arguments(parser: argparse.ArgumentParser, title: str, size=(1280, 720)) -> None:
    """``--camera FILE.json`` or ``--eye/--target/--up/--fov/--size`` (default ``size``), and ``--light-dir``."""
    cam = parser.add_argument_group(title)
    cam.add_argument("--camera", metavar="FILE.json", help="camera JSON (fields of clvox.Camera: eye, target, up, "
                                                           "fov_deg, width, height, ...); overrides the rest")
    cam.add_argument("--eye", nargs=3, type=float, metavar=("X", "Y", "Z"), help="camera position (scene units)")
    cam.add_argument("--target", nargs=3, type=float, metavar=("X", "Y", "Z"),
                     help="point looked at (default: the cloth's centre; needs --eye)")
    cam.add_argument("--up", nargs=3, type=float, default=(0.0, 0.0, 1.0), metavar=("X", "Y", "Z"),
                     help="up direction (default 0 0 1)")
    cam.add_argument("--fov", type=field_of_view, default=35.0,
                     help="vertical field of view, degrees, 0 < fov < 180 (default 35)")
    cam.add_argument("--size", type=image_size, default=size, metavar="WxH",
                     help=f"image size (default {size[0]}x{size[1]})")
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


def check_memory(args, camera, rt, preview, before=None) -> None:
    """Refuse, before any allocation, a ``--size`` whose memory exceeds this machine.

    ``preview`` is the compositor's :class:`~clvox.compositor.PreviewMemory`; ``before`` optional
    ``(name, device bytes, host bytes)`` of an earlier stage (``clvox prep``: the voxelization the
    plan sized, and on a GPU the grid's host copy, which the preview runs beside). On a device that
    shares host memory (PoCL) all of it adds up against the host's available memory (the grid's
    pool stays there); on a GPU the device holds the larger of the two stages' buffers (the
    voxelizer's are released before the preview) against its global memory, the host the sum of
    the host bytes against its own.
    """
    from ..cl import host_memory_available
    from ..checks import fmt_bytes

    name, dev_before, host_before = before or ("", 0, 0)
    parts = {name: dev_before + host_before} if name else {}
    parts.update(preview.parts)
    host = host_before + preview.host
    avail = host_memory_available()
    where = "of memory available on this machine"
    if rt.shares_host_memory:
        checks = [(dev_before + preview.device + host, avail, where)]
    else:
        checks = [(max(dev_before, preview.device), int(rt.device.global_mem_size), f"of device memory on {rt.name}"),
                  (host, avail, where)]
    source = f"--camera {args.camera} ({camera.width}x{camera.height})" if args.camera else \
        f"--size {camera.width}x{camera.height}"
    for need, limit, what in checks:
        if need > limit:
            shown = ", ".join(f"{k} {fmt_bytes(v)}" for k, v in parts.items() if v)
            raise InputError(f"{source}: needs about {fmt_bytes(need)} ({shown}), more than the {fmt_bytes(limit)} "
                             f"{what}; give a smaller --size" + (", a smaller --memory-budget or --no-preview"
                                                                  if name else ""))
