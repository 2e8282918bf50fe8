"""Helpers shared by the scene readers: warnings, axis conventions, scaling, Scene construction."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..checks import positive
from ..errors import InputError
from ..types.scene import Scene

#: Radius (world units) given to yarns of curve files that carry none (BCC, OBJ, plain .npz).
DEFAULT_RADIUS = 0.1


class ReaderWarning(UserWarning):
    """A scene file was odd but readable: the message names the file (and section, line) and what was done."""


def warn(message: str) -> None:
    warnings.warn(message, ReaderWarning, stacklevel=3)


def axis_index(path: Path, up_axis) -> int:
    """``up_axis`` as 0, 1 or 2: accepts 0/1/2 or "x"/"y"/"z"."""
    names = {"x": 0, "y": 1, "z": 2}
    if isinstance(up_axis, str) and up_axis.lower() in names:
        return names[up_axis.lower()]
    if isinstance(up_axis, (int, np.integer)) and not isinstance(up_axis, bool) and 0 <= int(up_axis) <= 2:
        return int(up_axis)
    raise InputError(f"{path}: up_axis must be 'x', 'y', 'z' or 0, 1, 2; got {up_axis!r}")


def to_z_up(points: np.ndarray, up: int) -> np.ndarray:
    """Rotate coordinates whose up axis is ``up`` into clvox's frame (+z up) by a cyclic axis permutation.

    A cyclic permutation is a proper rotation (no mirroring): up = 1 (y up) maps (x, y, z) to
    (z, x, y), so the file's y becomes clvox's z; up = 2 leaves points unchanged.
    """
    if up == 2:
        return points
    order = [(up + 1) % 3, (up + 2) % 3, up]
    return points[:, order]


def from_z_up(points: np.ndarray, up: int) -> np.ndarray:
    """The inverse of :func:`to_z_up`."""
    if up == 2:
        return points
    out = np.empty_like(points)
    out[:, [(up + 1) % 3, (up + 2) % 3, up]] = points
    return out


def check_scale(path: Path, scale) -> float:
    """The reader's ``scale`` (scene units per file unit) as a positive float."""
    return positive("scale", scale, where=path)


def make_scene(path: Path, yarns, **kw) -> Scene:
    """``Scene(yarns, **kw)``, any InputError prefixed by the file's name; a ``None`` option takes Scene's default."""
    kw = {k: v for k, v in kw.items() if v is not None}
    if not yarns:
        raise InputError(f"{path}: the file holds no yarns")
    try:
        return Scene(yarns, **kw)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
