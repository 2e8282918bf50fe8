"""The scene: yarn centerlines with their radius, twist, slice profile and colour.

World units are the scene's own (millimetres, say); every length in clvox is in them.
A yarn is a polyline of centerline control points (the crossings of a weave, or a yarn-level
simulation's nodes) that the Catmull-Rom resampling passes through.
"""
from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np

from ..errors import InputError
from .profile import SliceProfile


#: The largest |coordinate| and the range of radii (scene units) a scene may have: the device
#: works in float32, whose squared distances (the preview's sort keys) overflow beyond about 1e19
#: and underflow below 1e-19; these bounds keep four orders of magnitude clear of both.
MAX_COORDINATE = 1e15
RADIUS_RANGE = (1e-15, 1e15)


class DuplicatePointWarning(UserWarning):
    """Consecutive duplicate control points were removed from a yarn."""


class Scene:
    """Yarns of a cloth, validated on construction.

    Parameters
    ----------
    yarns : sequence of (n_i, 3) arrays of centerline control points, world units. Consecutive
        duplicate points are removed with a :class:`DuplicatePointWarning`; a yarn must keep at
        least 2 points (3 if closed).
    radius : yarn radius in world units, one float or one per yarn (> 0).
    twist : fiber twist in radians per world unit of arc length, one float or one per yarn.
    profile : the cross-section :class:`SliceProfile` shared by all yarns (default: a 32x32 disc).
    closed : whether yarns are closed loops, one bool or one per yarn.
    color : optional RGB tint in [0, 1], one triple or one per yarn, multiplied into the albedo.

    Storage: ``points`` (P, 3) float64, all yarns concatenated; yarn ``i`` is
    ``points[offsets[i]:offsets[i+1]]``. ``radius``, ``twist`` (float64) and ``closed`` (bool)
    are (n_yarns,) arrays, ``color`` (n_yarns, 3).
    """

    def __init__(self, yarns: Sequence, radius: float | Sequence[float] = 0.1, twist: float | Sequence[float] = 0.0,
                 profile: SliceProfile | None = None, closed: bool | Sequence[bool] = False,
                 color: Sequence | None = None) -> None:
        yarns = list(yarns)
        n = len(yarns)
        self.closed = _per_yarn(closed, n, "closed", bool)
        cleaned = [_clean_yarn(i, pts, bool(self.closed[i])) for i, pts in enumerate(yarns)]
        counts = np.array([len(p) for p in cleaned], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.points = np.concatenate(cleaned) if cleaned else np.zeros((0, 3))
        self.radius = _per_yarn(radius, n, "radius", float)
        bad = np.flatnonzero(~(np.isfinite(self.radius) & (self.radius > 0)))
        if bad.size:
            raise InputError(f"yarn {bad[0]}: radius must be a positive finite number, got {self.radius[bad[0]]}")
        bad = np.flatnonzero((self.radius < RADIUS_RANGE[0]) | (self.radius > RADIUS_RANGE[1]))
        if bad.size:
            raise InputError(f"yarn {bad[0]}: radius {self.radius[bad[0]]:g} is outside {RADIUS_RANGE[0]:g}.."
                             f"{RADIUS_RANGE[1]:g} scene units (float32 range); scale the scene")
        self.twist = _per_yarn(twist, n, "twist", float)
        bad = np.flatnonzero(~np.isfinite(self.twist))
        if bad.size:
            raise InputError(f"yarn {bad[0]}: twist must be finite, got {self.twist[bad[0]]}")
        if profile is None:
            profile = SliceProfile.disc(32)
        elif not isinstance(profile, SliceProfile):
            raise InputError(f"profile must be a clvox.SliceProfile, got {type(profile).__name__}")
        self.profile = profile
        c = np.ones((n, 3)) if color is None else np.asarray(color, dtype=np.float64)
        if c.shape == (3,):
            c = np.broadcast_to(c, (n, 3))
        if c.shape != (n, 3):
            raise InputError(f"color must be one RGB triple or one per yarn, shape ({n}, 3); got {c.shape}")
        bad = np.argwhere(~(np.isfinite(c) & (c >= 0) & (c <= 1)))
        if bad.size:
            raise InputError(f"yarn {bad[0][0]}: color must lie in [0, 1], got {c[bad[0][0]].tolist()}")
        self.color = np.array(c)

    @property
    def n_yarns(self) -> int:
        return len(self.offsets) - 1

    def yarn(self, i: int) -> np.ndarray:
        """Control points of yarn ``i``, (n_i, 3) (a read-only view)."""
        v = self.points[self.offsets[i]:self.offsets[i + 1]]
        v.flags.writeable = False
        return v

    @property
    def yarns(self) -> list[np.ndarray]:
        return [self.yarn(i) for i in range(self.n_yarns)]

    def n_segments(self) -> np.ndarray:
        """Spline segments per yarn: n_i - 1 for an open yarn, n_i for a closed one."""
        counts = np.diff(self.offsets)
        return counts - 1 + self.closed.astype(np.int64)

    def bounds(self, pad_radius: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (lo, hi) of the control points, grown by each yarn's radius.

        Catmull-Rom segments can overshoot their control points slightly; the voxelizer takes
        its bounds from the resampled slices, not from this.
        """
        if self.n_yarns == 0:
            return np.zeros(3), np.zeros(3)
        if not pad_radius:
            return self.points.min(axis=0), self.points.max(axis=0)
        r = np.repeat(self.radius, np.diff(self.offsets))[:, None]
        return (self.points - r).min(axis=0), (self.points + r).max(axis=0)

    def __repr__(self) -> str:
        return (f"Scene({self.n_yarns} yarns, {len(self.points)} control points, "
                f"radius {_span(self.radius)}, twist {_span(self.twist)} rad/unit, profile {self.profile.shape})")


def _span(a: np.ndarray) -> str:
    if a.size == 0:
        return "-"
    lo, hi = float(a.min()), float(a.max())
    return f"{lo:g}" if lo == hi else f"{lo:g}..{hi:g}"


def _per_yarn(value, n: int, name: str, kind) -> np.ndarray:
    arr = np.asarray(value)
    if kind is bool:
        ok = arr.dtype == bool or (np.issubdtype(arr.dtype, np.integer) and np.isin(arr, (0, 1)).all())
    else:
        ok = np.issubdtype(arr.dtype, np.number) and not np.issubdtype(arr.dtype, np.complexfloating) \
            and arr.dtype != bool
    if not ok:
        what = "True or False" if kind is bool else "numbers"
        raise InputError(f"{name} must be {what}, one or one per yarn ({n}), got {value!r}")
    if arr.ndim == 0:
        return np.full(n, kind(arr.item()), dtype=np.float64 if kind is float else bool)
    if arr.shape != (n,):
        raise InputError(f"{name} must be one value or one per yarn ({n}), got shape {arr.shape}")
    return arr.astype(np.float64 if kind is float else bool)


def _clean_yarn(i: int, pts, closed: bool) -> np.ndarray:
    try:
        p = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"yarn {i}: control points must be numbers, shape (n, 3)") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"yarn {i}: control points must have shape (n, 3), got {p.shape}")
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():
        j = int(np.flatnonzero(~finite)[0])
        raise InputError(f"yarn {i}, point {j}: coordinate is not finite ({p[j].tolist()})")
    far = np.abs(p).max(axis=1) > MAX_COORDINATE
    if far.any():
        j = int(np.flatnonzero(far)[0])
        raise InputError(f"yarn {i}, point {j}: coordinate {np.abs(p[j]).max():g} is beyond +-{MAX_COORDINATE:g} "
                         f"scene units (float32 range); scale or move the scene")
    if len(p) > 1:
        dup = np.flatnonzero((p[1:] == p[:-1]).all(axis=1)) + 1
        if closed and len(p) > 2 and (p[-1] == p[0]).all():
            dup = np.append(dup, len(p) - 1)
        if dup.size:
            warnings.warn(f"yarn {i}: removed {dup.size} consecutive duplicate control point(s) "
                          f"at index {', '.join(str(int(d)) for d in np.unique(dup)[:5])}"
                          f"{' ...' if dup.size > 5 else ''}", DuplicatePointWarning, stacklevel=4)
            p = np.delete(p, np.unique(dup), axis=0)
    need = 3 if closed else 2
    if len(p) < need:
        raise InputError(f"yarn {i}: needs at least {need} distinct control points"
                         f"{' (closed)' if closed else ''}, has {len(p)}")
    return p
