"""Procedural woven cloth, with the crossings of warp and weft as control points.

Frame: warp ends run along +y at x = i * warp_spacing, weft picks along +x at
y = j * weft_spacing, the cloth's normal is +z. At a crossing where the warp is up, the warp's
control point sits at z = +crimp * radius and the weft's at -crimp * radius, and the other way
round where the weft is up: yarns of equal radius just touch at crossings when ``crimp = 1``.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError, OptionError
from ..types.profile import SliceProfile
from ..types.scene import Scene

#: The most crossings (ends x picks, after tiling) :func:`woven` builds: 2^26, some 3 GB of control points.
MAX_CROSSINGS = 2**26


def woven(warp_up, warp_spacing, weft_spacing=None, radius: float | None = None, *,
          repeats: tuple[int, int] = (1, 1), crimp: float = 1.0, bend: float = 0.0, twist: float = 0.0,
          profile: SliceProfile | None = None, warp_color=None, weft_color=None,
          warp_radius=None, weft_radius=None) -> Scene:
    """A woven :class:`Scene` from an interlacement matrix.

    ``warp_up`` is an (n_picks, n_ends) boolean array: ``warp_up[j, i]`` is True where warp end
    ``i`` passes over weft pick ``j``. It is tiled ``repeats = (along x, along y)`` times.

    ``warp_spacing`` is the space each warp end takes across the cloth (world units): one float,
    or one per end of the draft or of the tiled cloth; ``weft_spacing`` likewise per pick
    (default: ``warp_spacing``, which must then be one float). End i's centreline sits at
    ``x_i = x_(i-1) + (s_(i-1) + s_i) / 2`` from ``x_0 = 0`` (so ``x_i = i * s`` for one
    spacing), pick j's at ``y_j`` likewise.

    ``radius`` defaults to a quarter of the smallest spacing; ``warp_radius`` / ``weft_radius``
    (one float or one per end / pick, of the draft or of the tiled cloth) override it per yarn.
    Where end i and pick j cross, their control points sit at ``z = +-crimp * (r_i + r_j) / 2``
    (the upper one positive), so that they just touch when ``crimp = 1``.
    ``bend`` is a curvature (1/world unit) that wraps the cloth around an axis parallel to y
    (0: flat). ``warp_color`` and ``weft_color`` are an RGB triple or one per end / pick (of the
    draft or of the tiled cloth). Yarn order: all warp ends (by x), then all weft picks (by y).
    """
    up = np.asarray(warp_up, dtype=bool)
    if up.ndim != 2 or min(up.shape) < 1:
        raise InputError(f"warp_up must be a 2-D (picks, ends) array, got shape {up.shape}")
    rx, ry = check_repeats(repeats)
    draft_picks, draft_ends = up.shape
    if draft_picks * ry * draft_ends * rx > MAX_CROSSINGS:
        raise InputError(f"{draft_ends * rx} ends x {draft_picks * ry} picks ({draft_ends} x {draft_picks} tiled "
                         f"{rx} x {ry} times) exceed the {MAX_CROSSINGS} crossings a woven scene may have; "
                         f"use fewer repeats")
    up = np.tile(up, (ry, rx))
    n_picks, n_ends = up.shape
    if n_picks < 2 or n_ends < 2:
        raise InputError(f"a woven cloth needs at least 2 ends and 2 picks, got {n_ends} x {n_picks}")
    if weft_spacing is None:
        if np.ndim(warp_spacing) != 0:
            raise InputError("weft_spacing is needed when warp_spacing is given per end")
        weft_spacing = warp_spacing
    sx = per_thread_values(warp_spacing, draft_ends, rx, "warp_spacing")
    sy = per_thread_values(weft_spacing, draft_picks, ry, "weft_spacing")
    for name, s in (("warp_spacing", sx), ("weft_spacing", sy)):
        bad = np.flatnonzero(~(np.isfinite(s) & (s > 0)))
        if bad.size:
            raise InputError(f"{name} must be positive, got {s[bad[0]]} at thread {bad[0]}")
    if radius is None:
        r = 0.25 * min(sx.min(), sy.min())
    else:
        r = float(radius)
        if not (r > 0 and np.isfinite(r)):
            raise InputError(f"radius must be positive, got {radius}")
    rw = per_thread_values(r if warp_radius is None else warp_radius, draft_ends, rx, "warp_radius")
    rf = per_thread_values(r if weft_radius is None else weft_radius, draft_picks, ry, "weft_radius")
    for name, rr in (("warp_radius", rw), ("weft_radius", rf)):
        bad = np.flatnonzero(~(np.isfinite(rr) & (rr > 0)))
        if bad.size:
            raise InputError(f"{name} must be positive, got {rr[bad[0]]} at thread {bad[0]}")
    x = _centres(sx)
    y = _centres(sy)
    crimp, bend = _check_shape(crimp, bend, float(max(rw.max(), rf.max())), float(max(sx.max(), sy.max())),
                               float(x[-1] - x[0]))
    gx, gy = np.meshgrid(x, y)
    h = np.where(up, 1.0, -1.0) * crimp * 0.5 * (rw[None, :] + rf[:, None])
    warp_pts = np.stack([gx, gy, h], axis=-1)
    weft_pts = np.stack([gx, gy, -h], axis=-1)
    yarns = [warp_pts[:, i] for i in range(n_ends)] + [weft_pts[j, :] for j in range(n_picks)]
    if bend:
        yarns = [_wrap_cylinder(p, float(bend)) for p in yarns]
    color = None
    if warp_color is not None or weft_color is not None:
        wc = per_thread_rgb((1, 1, 1) if warp_color is None else warp_color, draft_ends, rx, "warp_color")
        fc = per_thread_rgb((1, 1, 1) if weft_color is None else weft_color, draft_picks, ry, "weft_color")
        color = np.concatenate([wc, fc])
    return Scene(yarns, radius=np.concatenate([rw, rf]), twist=twist, profile=profile, color=color)


#: The largest crossing height (crimp x radius), in thread spacings (the largest of either
#: system): the cloth stays a sheet.
MAX_CROSSING_SPACINGS = 2.0


def _check_shape(crimp, bend, r_max: float, s_max: float, width: float) -> tuple[float, float]:
    """``crimp`` and ``bend`` as floats, within the cloth they can shape (largest yarn radius
    ``r_max``, largest thread spacing ``s_max``, ``width`` across x): the crossing height
    crimp r_max at most MAX_CROSSING_SPACINGS s_max; the innermost yarn surface outside the bend's
    axis (curvature radius 1/|bend| > (1 + crimp) r_max, the centreline's height at a crossing
    plus the radius), and the cloth wrapped at most once around it (|bend| width <= 2 pi)."""
    values = []
    for name, v in (("crimp", crimp), ("bend", bend)):
        try:
            values.append(float(v))
        except (TypeError, ValueError):
            raise OptionError(name, v, "must be a number") from None
        if not np.isfinite(values[-1]):
            raise OptionError(name, v, "must be a finite number")
    c, k = values
    if c < 0:
        raise OptionError("crimp", crimp, "must be >= 0 (the crossing height in yarn radii)")
    if c * r_max > MAX_CROSSING_SPACINGS * s_max:
        raise OptionError("crimp", crimp, f"lifts the yarns {c * r_max:.4g} at crossings, more than "
                                          f"{MAX_CROSSING_SPACINGS:g} thread spacings ({s_max:.4g} each); crimp at "
                                          f"most {MAX_CROSSING_SPACINGS * s_max / r_max:.4g}")
    limit = 1.0 / ((1.0 + c) * r_max)
    if abs(k) >= limit:
        raise OptionError("bend", bend, f"curves the cloth tighter than its thickness: 1/|bend| = {1 / abs(k):.4g} "
                                        f"is within (1 + crimp) x radius = {(1 + c) * r_max:.4g} of the axis; "
                                        f"|bend| must be below {limit:.4g}")
    if width > 0 and abs(k) * width > 2 * np.pi:
        raise OptionError("bend", bend, f"wraps the cloth, {width:.4g} wide, more than once around its axis; "
                                        f"|bend| at most {2 * np.pi / width:.4g}")
    return c, k


def check_repeats(repeats) -> tuple[int, int]:
    """``repeats`` as (along x, along y): one positive int for both, or a pair."""
    try:
        reps = (repeats, repeats) if np.ndim(repeats) == 0 else tuple(repeats)
        ok = len(reps) == 2 and all(not isinstance(r, bool) and int(r) == r and int(r) >= 1 for r in reps)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise OptionError("repeats", repeats, "must be a positive integer or a pair of them")
    return int(reps[0]), int(reps[1])


def per_thread_values(value, n_draft: int, reps: int, name: str) -> np.ndarray:
    """One float, or one per thread of the draft (tiled ``reps`` times) or of the tiled cloth."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be numbers, got {value!r}") from None
    n = n_draft * reps
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape == (n_draft,):
        return np.tile(a, reps)
    if a.shape == (n,):
        return a.copy()
    raise InputError(f"{name} must be one value or one per thread ({n_draft} in the draft, {n} tiled), "
                     f"got shape {a.shape}")


def per_thread_rgb(value, n_draft: int, reps: int, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    n = n_draft * reps
    if a.shape == (3,):
        return np.broadcast_to(a, (n, 3))
    if a.shape == (n_draft, 3):
        return np.tile(a, (reps, 1))
    if a.shape == (n, 3):
        return a
    raise InputError(f"{name} must be one RGB triple or one per thread ({n_draft} in the draft, {n} tiled), "
                     f"got shape {a.shape}")


def _centres(spacing: np.ndarray) -> np.ndarray:
    """Thread centrelines from the space each thread takes: x_0 = 0, x_i - x_(i-1) = (s_(i-1) + s_i) / 2."""
    if np.all(spacing == spacing[0]):
        return np.arange(len(spacing)) * spacing[0]
    return np.concatenate([[0.0], np.cumsum(0.5 * (spacing[1:] + spacing[:-1]))])


def plain_weave(warps: int, wefts: int, spacing: float = 1.0, radius: float | None = None, *,
                crimp: float = 1.0, bend: float = 0.0, twist: float = 0.0,
                profile: SliceProfile | None = None, warp_color=None, weft_color=None) -> Scene:
    """A plain weave of ``warps`` ends and ``wefts`` picks, ``spacing`` apart (world units).

    Each yarn has one control point per crossing; warp end i passes over pick j where i + j is
    even. With ``samples_per_segment = m`` it makes ``(warps + wefts) * ((n - 1) * m + 1)``
    slices (n = crossings per yarn): :func:`plain_weave_size` inverts that for a slice budget.
    """
    if int(warps) < 2 or int(wefts) < 2:
        raise InputError(f"plain_weave needs at least 2 warps and 2 wefts, got {warps} x {wefts}")
    i, j = np.meshgrid(np.arange(int(warps)), np.arange(int(wefts)))
    return woven((i + j) % 2 == 0, spacing, spacing, radius, crimp=crimp, bend=bend, twist=twist,
                 profile=profile, warp_color=warp_color, weft_color=weft_color)


def plain_weave_size(n_slices: int, samples_per_segment: int) -> int:
    """The square plain weave size W (W warps x W wefts) whose slice count is closest to ``n_slices``."""
    m = int(samples_per_segment)
    w = max(2, int(round(np.sqrt(n_slices / (2.0 * m)))))
    count = lambda k: 2 * k * ((k - 1) * m + 1)  # noqa: E731
    return min((k for k in (w - 1, w, w + 1) if k >= 2), key=lambda k: abs(count(k) - n_slices))


def single_yarn(direction=(1.0, 0.0, 0.0), length: float = 10.0, n_points: int = 5, radius: float = 1.0,
                twist: float = 0.0, profile: SliceProfile | None = None, origin=(0.0, 0.0, 0.0)) -> Scene:
    """One straight yarn of ``length`` along ``direction`` from ``origin`` (for tests and charts)."""
    d = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(d)
    if d.shape != (3,) or not np.isfinite(norm) or norm == 0:
        raise InputError(f"direction must be a non-zero 3-vector, got {direction!r}")
    t = np.linspace(0.0, float(length), int(n_points))
    pts = np.asarray(origin, dtype=np.float64) + t[:, None] * (d / norm)
    return Scene([pts], radius=radius, twist=twist, profile=profile)


def _wrap_cylinder(p: np.ndarray, k: float) -> np.ndarray:
    """Wrap the plane z = 0 onto a cylinder of curvature k about an axis parallel to y."""
    rad = 1.0 / k + p[:, 2]
    ang = k * p[:, 0]
    return np.stack([rad * np.sin(ang), p[:, 1], rad * np.cos(ang) - 1.0 / k], axis=1)
