"""What the resampling builds share (paper sections 3.1-3.2): the Catmull-Rom segments of the yarns,
their arc-length tables, the sample layout, and the fiber direction of paper eq. 1.

Each yarn's control points are interpolated with a uniform Catmull-Rom spline that passes through
every knot with tangent (P[i+1] - P[i-1]) / 2. An open yarn's end segments use a reflected
phantom point, P[-1] = 2 P[0] - P[1] and P[n] = 2 P[n-1] - P[n-2], so its end tangents point
along the end chords; a closed yarn wraps around. All of it is float64 on the host.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import positive, positive_int
from ..errors import InputError
from ..types.scene import Scene

ARC_STEPS = 16
ARC_CHUNK = 1 << 16  # segments per step of arc_lengths: bounds its temporaries


# --------------------------------------------------------------------------------------------
# Segment tables


def check_sampling(scene: Scene, samples_per_segment, spacing) -> tuple[int | None, float | None]:
    if samples_per_segment is not None and spacing is not None:
        raise InputError("give samples_per_segment or spacing, not both")
    if samples_per_segment is None and spacing is None:
        return None, float(scene.radius.min()) / 4.0 if scene.n_yarns else 1.0
    if samples_per_segment is not None:
        return positive_int("samples_per_segment", samples_per_segment), None
    return None, positive("spacing", spacing, unit="world units")


def segment_quads(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Control quadruples (S, 4, 3) float64 of every spline segment, and each segment's yarn (S,).

    Segments are ordered by yarn, then along it; phantom end points are reflected (module docs).
    """
    counts = np.diff(scene.offsets)
    nseg = scene.n_segments()
    seg_yarn = np.repeat(np.arange(scene.n_yarns), nseg)
    k = np.arange(nseg.sum()) - np.repeat(np.cumsum(nseg) - nseg, nseg)  # segment index in its yarn
    n = counts[seg_yarn]
    base = scene.offsets[:-1][seg_yarn]
    closed = scene.closed[seg_yarn]
    pts = scene.points
    quads = np.empty((len(k), 4, 3))
    for slot, off in enumerate((-1, 0, 1, 2)):
        j = k + off
        wrapped = np.mod(j, n)
        inside = (j >= 0) & (j < n)
        idx = np.where(closed | inside, wrapped, np.clip(j, 0, n - 1))
        quads[:, slot] = pts[base + idx]
        lo, hi = ~closed & (j < 0), ~closed & (j >= n)
        if lo.any():  # P[-1] = 2 P[0] - P[1]
            quads[lo, slot] = 2.0 * pts[base[lo]] - pts[base[lo] + 1]
        if hi.any():  # P[n] = 2 P[n-1] - P[n-2]
            quads[hi, slot] = 2.0 * pts[base[hi] + n[hi] - 1] - pts[base[hi] + n[hi] - 2]
    return quads, seg_yarn


def catmull_rom(quads: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom points of segments ``quads`` (S, 4, 3) at parameters ``t`` (S,) or (S, k)."""
    p0, p1, p2, p3 = (quads[:, i] for i in range(4))
    q0, q2, q3 = p0 - p1, p2 - p1, p3 - p1
    t = np.asarray(t, dtype=np.float64)
    tt = t[..., None]
    a, b, c = q2 - q0, 2 * q0 + 4 * q2 - q3, -q0 - 3 * q2 + q3
    if t.ndim == 2:
        a, b, c, p1 = a[:, None], b[:, None], c[:, None], p1[:, None]
    return p1 + 0.5 * (tt * (a + tt * (b + tt * c)))


def catmull_rom_tangent(quads: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit tangents (the normalised derivative) of segments ``quads`` (S, 4, 3) at parameters ``t``
    (S,); zero where the derivative vanishes."""
    p0, p1, p2, p3 = (quads[:, i] for i in range(4))
    q0, q2, q3 = p0 - p1, p2 - p1, p3 - p1
    tt = np.asarray(t, dtype=np.float64)[:, None]
    a, b, c = q2 - q0, 2 * q0 + 4 * q2 - q3, -q0 - 3 * q2 + q3
    d = 0.5 * (a + tt * (2 * b + 3 * tt * c))
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.divide(d, n, out=np.zeros_like(d), where=n > 0)


def catmull_rom_weights(t: np.ndarray) -> np.ndarray:
    """(T, 4) weights of the control points at parameters ``t`` (T,): ``weights @ quads`` is
    :func:`catmull_rom` of every segment at every t, (S, T, 3), to rounding (one matrix product:
    the quick form where many segments share their parameters)."""
    t = np.asarray(t, dtype=np.float64)
    t2, t3 = t * t, t * t * t
    return 0.5 * np.stack([-t + 2 * t2 - t3, 2 - 5 * t2 + 3 * t3, t + 4 * t2 - 3 * t3, t3 - t2], axis=1)


def arc_tables(quads: np.ndarray) -> np.ndarray:
    """Cumulative 16-chord arc length of each segment, (S, 17)."""
    d = np.diff(catmull_rom_weights(np.arange(ARC_STEPS + 1) / ARC_STEPS) @ quads, axis=1)
    chords = np.sqrt(np.einsum("sij,sij->si", d, d))
    return np.concatenate([np.zeros((len(quads), 1)), np.cumsum(chords, axis=1)], axis=1)


def arc_lengths(quads: np.ndarray) -> np.ndarray:
    """Each segment's 16-chord arc length (S,), the last column of :func:`arc_tables` (the same
    values), ARC_CHUNK segments at a time."""
    return np.concatenate([arc_tables(quads[a:a + ARC_CHUNK])[:, -1] for a in range(0, len(quads), ARC_CHUNK)]
                          or [np.zeros(0)])


@dataclass(frozen=True)
class Segments:
    """The spline segments of a scene: control quadruples ``quads`` (S, 4, 3) float64
    (:func:`segment_quads`), each one's ``yarn`` (S,) and its 16-chord ``arc`` length (S,), world
    units. Made once by whoever needs them (:func:`clvox.plan` counts slices with the arcs) and
    handed to :func:`clvox.make_slices`, which then does not compute them again."""

    quads: np.ndarray
    yarn: np.ndarray
    arc: np.ndarray

    @classmethod
    def of(cls, scene: Scene) -> "Segments":
        quads, seg_yarn = segment_quads(scene)
        return cls(quads, seg_yarn, arc_lengths(quads))


def sample_layout(scene: Scene, quads: np.ndarray, seg_yarn: np.ndarray, m: int | None, d: float | None,
                  arc: np.ndarray | None = None):
    """Per segment: samples to write, first sample index, t divisor; per yarn: first sample, count
    (``arc``: the segments' :func:`arc_lengths`, where the caller has them)."""
    last_of_open = np.zeros(len(quads), dtype=bool)
    nseg = scene.n_segments()
    ends = np.cumsum(nseg) - 1
    last_of_open[ends[~scene.closed & (nseg > 0)]] = True
    if m is not None:
        div = np.full(len(quads), float(m))
    else:
        arc = arc_lengths(quads) if arc is None else arc
        div = np.maximum(1.0, np.ceil(arc / d))
    count = div.astype(np.int64) + last_of_open
    first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    yarn_count = np.bincount(seg_yarn, weights=count, minlength=scene.n_yarns).astype(np.int64)
    yarn_first = np.concatenate([[0], np.cumsum(yarn_count)[:-1]]).astype(np.int64)
    return count, first, div, yarn_first, yarn_count


# --------------------------------------------------------------------------------------------
# Fiber orientation (paper eq. 1)


def fiber_direction_local(x, y, alpha, spacing) -> np.ndarray:
    """Unit fiber direction in a slice's local frame (side, up, forward), paper eq. 1.

    ``x``, ``y``: local position (world units); ``alpha``: twist angle to the next slice
    (radians); ``spacing``: distance to the next slice (world units). Broadcasts; (..., 3).
    """
    x, y, alpha, spacing = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, alpha, spacing)))
    c, s = np.cos(alpha), np.sin(alpha)
    d = np.stack([(1 - c) * x - s * y, s * x + (1 - c) * y, spacing], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def orientation_texture(profile_shape: tuple[int, int], radius: float, alpha: float, spacing: float) -> np.ndarray:
    """The orientation texture of paper eq. 1: (H, W, 3) float32 unit fiber directions in the
    slice's local frame, evaluated at each texel centre, for one twist step and spacing."""
    h, w = profile_shape
    x = ((np.arange(w) + 0.5) / w * 2 - 1) * radius
    y = ((np.arange(h) + 0.5) / h * 2 - 1) * radius
    gx, gy = np.meshgrid(x, y)
    return fiber_direction_local(gx, gy, alpha, spacing).astype(np.float32)
