"""1D colour maps for the volume ray-caster (paper section 3.6).

A colour map is an (N, 3) float32 table of linear RGB in [0, 1], N >= 2, read with linear
interpolation: value v in [0, 1] maps to position v (N - 1) in the table. Built in: ``"viridis"``
and ``"magma"`` (17-stop piecewise-linear versions of matplotlib's, within 0.03 of them) and
``"gray"``; any other name is looked up in matplotlib when it is installed.
"""
from __future__ import annotations

import numpy as np

from ..checks import fail
from ..errors import InputError

_STOPS = {
    "viridis": (
        (0.2670, 0.0049, 0.3294), (0.2823, 0.0950, 0.4173), (0.2788, 0.1755, 0.4834), (0.2590, 0.2515, 0.5247),
        (0.2297, 0.3224, 0.5457), (0.1994, 0.3876, 0.5546), (0.1727, 0.4488, 0.5579), (0.1490, 0.5081, 0.5573),
        (0.1276, 0.5669, 0.5506), (0.1206, 0.6258, 0.5335), (0.1579, 0.6838, 0.5017), (0.2461, 0.7389, 0.4520),
        (0.3692, 0.7889, 0.3829), (0.5160, 0.8312, 0.2943), (0.6785, 0.8637, 0.1895), (0.8456, 0.8873, 0.0997),
        (0.9932, 0.9062, 0.1439),
    ),
    "magma": (
        (0.0015, 0.0005, 0.0139), (0.0396, 0.0311, 0.1335), (0.1131, 0.0655, 0.2768), (0.2117, 0.0620, 0.4186),
        (0.3167, 0.0717, 0.4854), (0.4147, 0.1104, 0.5047), (0.5128, 0.1482, 0.5076), (0.6136, 0.1818, 0.4985),
        (0.7164, 0.2150, 0.4753), (0.8169, 0.2559, 0.4365), (0.9043, 0.3196, 0.3881), (0.9609, 0.4183, 0.3596),
        (0.9867, 0.5356, 0.3822), (0.9961, 0.6537, 0.4462), (0.9969, 0.7696, 0.5349), (0.9924, 0.8843, 0.6401),
        (0.9871, 0.9914, 0.7495),
    ),
    "gray": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}


def colormap_table(colormap) -> np.ndarray:
    """The (N, 3) float32 table of a colour map name or an (N, 3) array of RGB in [0, 1]."""
    if isinstance(colormap, str):
        if colormap in _STOPS:
            return np.asarray(_STOPS[colormap], np.float32)
        try:
            import matplotlib
        except ImportError:
            raise InputError(f"colormap {colormap!r} is not a colour map built in ({', '.join(_STOPS)}), "
                             f"and matplotlib (for the others) is not installed") from None
        try:
            cmap = matplotlib.colormaps[colormap]
        except KeyError:
            raise InputError(f"colormap {colormap!r} is not a colour map: built in are {', '.join(_STOPS)}, "
                             f"and any matplotlib colour map name") from None
        return np.ascontiguousarray(cmap(np.linspace(0, 1, 256))[:, :3], np.float32)
    try:
        table = np.asarray(colormap, dtype=np.float64)
    except (TypeError, ValueError):
        fail("colormap", "a colour map name or an (N >= 2, 3) table of RGB in [0, 1]", colormap)
    if table.ndim != 2 or table.shape[1] != 3 or len(table) < 2:
        raise InputError(f"a colormap table must have shape (N >= 2, 3), got shape {table.shape}")
    if not np.all(np.isfinite(table)) or table.min() < 0 or table.max() > 1:
        raise InputError("colormap table values must be finite and lie in [0, 1]")
    return np.ascontiguousarray(table, np.float32)


def apply_colormap(table: np.ndarray, v) -> np.ndarray:
    """Colours (..., 3) of values v in [0, 1] (clipped), linearly interpolated in ``table``."""
    x = np.clip(np.asarray(v, np.float64), 0, 1) * (len(table) - 1)
    i = np.minimum(np.floor(x).astype(np.int64), len(table) - 2)
    f = (x - i)[..., None]
    t = table.astype(np.float64)
    return t[i] * (1 - f) + t[i + 1] * f
