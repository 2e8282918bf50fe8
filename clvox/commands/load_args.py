"""Scene-loading options shared by the commands that read a scene file (``clvox prep``,
``clvox preview``, ``clvox view``).

The options fill what a file lacks or override it (``clvox.load_scene``'s keywords, docs/inputs.md).
:func:`add_loading_arguments` adds them, :func:`load_options` turns the parsed values into
``clvox.load_scene`` keyword arguments and :func:`load` reads a scene with them: an
:class:`~clvox.errors.OptionError` raised by a reader about one of them is shown with the
option's command-line name (``--radius 1e+06: ...``), so the message names what to change.
``OPTIONS`` maps each keyword (the option's ``argparse`` destination) to its option, for a command
that hands them on to another.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from ..errors import InputError, OptionError

#: ``clvox.load_scene`` keyword (the ``argparse`` destination) -> the command-line option that sets it.
OPTIONS = {"radius": "--radius", "twist": "--twist", "profile": "--profile", "color": "--color", "units": "--units",
           "repeats": "--repeats", "warp_spacing": "--warp-spacing", "weft_spacing": "--weft-spacing",
           "crimp": "--crimp", "bend": "--bend", "scale": "--scale", "up_axis": "--up-axis", "closed": "--closed"}


def repeats_arg(text: str):
    """argparse type of ``--repeats``: ``N`` or ``NxM``."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX]\s*(\d+)\s*)?", text)
    if not m:
        raise argparse.ArgumentTypeError(f"repeats must look like 4 or 4x2, got {text!r}")
    return int(m.group(1)) if m.group(2) is None else (int(m.group(1)), int(m.group(2)))


def add_loading_arguments(parser: argparse.ArgumentParser) -> None:
    """The group of loading options: what the file lacks, or overrides (docs/inputs.md)."""
    load = parser.add_argument_group("loading (what the file lacks, or overrides; docs/inputs.md)")
    load.add_argument("--radius", type=float, help="yarn radius, scene units (default: the file's, else 0.1)")
    load.add_argument("--twist", type=float, help="fiber twist, radians per scene unit (default: the file's, else 0)")
    load.add_argument("--profile", help="cross-section: 'disc', 'plies' or 'plies:N' (N plies of fibers, N <= "
                                        "the profile's limit), or an RGBA image (RGB albedo, A density) (default: "
                                        "the file's, else disc)")
    load.add_argument("--color", nargs=3, type=float, metavar=("R", "G", "B"),
                      help="yarn colour in [0, 1] for every yarn (default: the file's, else white)")
    load.add_argument("--units", help="WIF: the scene's length unit, mm (default), cm, m, in or um")
    load.add_argument("--repeats", type=repeats_arg, metavar="N|NxM",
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


def load_options(args) -> dict:
    """The ``clvox.load_scene`` options the user gave (the others keep the file's or the defaults)."""
    from ..types.profile import SliceProfile

    opts = {}
    for name in OPTIONS:
        value = getattr(args, name, None)
        if value is not None and name not in ("color", "profile"):
            opts[name] = value
    if args.color is not None:
        opts["color"] = tuple(args.color)
    if args.profile is not None:
        text = args.profile.strip()
        m = re.fullmatch(r"plies(?::(\d+))?", text.lower())
        if text.lower() == "disc":
            opts["profile"] = SliceProfile.disc(64)
        elif m:
            n = int(m.group(1) or 3)
            try:
                opts["profile"] = SliceProfile.plies(n)
            except InputError as exc:
                raise InputError(f"--profile {text}: {exc}") from None
        elif Path(text).is_file():
            opts["profile"] = text
        else:
            raise InputError(f"--profile {text!r}: not 'disc', 'plies', 'plies:N' or an existing image file")
    return opts


def load(path, options: dict):
    """``clvox.load_scene(path, **options)``; an option's error names its command-line option, and
    a scene without yarns is refused naming the file."""
    from ..io import load_scene

    try:
        scene = load_scene(path, **options)
    except OptionError as exc:
        raise InputError(exc.for_command_line(OPTIONS)) from None
    if scene.n_yarns == 0:
        raise InputError(f"{path}: the scene has no yarns")
    return scene
