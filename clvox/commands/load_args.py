"""Scene-loading options shared by the commands that read a scene file (``clvox prep``, ``clvox view``).

:func:`add_loading_arguments` adds them; ``clvox.commands.prep.load_options(args)`` turns the
parsed values into ``clvox.load_scene`` keyword arguments. ``LOADING_DESTS`` names their
``argparse`` destinations, for a command that hands them on to another.
"""
from __future__ import annotations

import argparse
import re

LOADING_DESTS = ("radius", "twist", "profile", "color", "units", "repeats", "warp_spacing", "weft_spacing", "crimp",
                 "bend", "scale", "up_axis", "closed")


def add_loading_arguments(parser: argparse.ArgumentParser) -> None:
    """The group of loading options: what the file lacks, or overrides (docs/inputs.md)."""
    load = parser.add_argument_group("loading (what the file lacks, or overrides; docs/inputs.md)")
    load.add_argument("--radius", type=float, help="yarn radius, scene units (default: the file's, else 0.1)")
    load.add_argument("--twist", type=float, help="fiber twist, radians per scene unit (default: the file's, else 0)")
    load.add_argument("--profile", help="cross-section: 'disc', 'plies' or 'plies:N' (N plies of fibers), or an "
                                        "RGBA image (RGB albedo, A density) (default: the file's, else disc)")
    load.add_argument("--color", nargs=3, type=float, metavar=("R", "G", "B"),
                      help="yarn colour in [0, 1] for every yarn (default: the file's, else white)")
    load.add_argument("--units", help="WIF: the scene's length unit, mm (default), cm, m, in or um")
    load.add_argument("--repeats", type=_repeats, metavar="N|NxM",
                      help="WIF: repeats of the draft across x and y (default 1)")
    load.add_argument("--warp-spacing", type=float, help="WIF: distance between warp ends, scene units")
    load.add_argument("--weft-spacing", type=float, help="WIF: distance between weft picks, scene units")
    load.add_argument("--crimp", type=float, help="WIF: crossing height in yarn radii; 1 (default): yarns just "
                                                  "touch")
    load.add_argument("--bend", type=float, help="WIF: curvature (1/scene unit) wrapping the cloth around an axis "
                                                 "along y (default 0: flat)")
    load.add_argument("--scale", type=float, help="BCC/OBJ/npz polylines: multiply coordinates (default 1)")
    load.add_argument("--up-axis", choices=["x", "y", "z"], help="BCC/OBJ/npz: the file's up axis, turned into +z")
    closed = load.add_mutually_exclusive_group()
    closed.add_argument("--closed", dest="closed", action="store_const", const=True,
                        help="BCC/OBJ/npz: every yarn is a closed loop")
    closed.add_argument("--open", dest="closed", action="store_const", const=False,
                        help="BCC/OBJ/npz: no yarn is closed")


def _repeats(text: str):
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX]\s*(\d+)\s*)?", text)
    if not m:
        raise argparse.ArgumentTypeError(f"repeats must look like 4 or 4x2, got {text!r}")
    return int(m.group(1)) if m.group(2) is None else (int(m.group(1)), int(m.group(2)))
