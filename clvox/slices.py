"""Resampled yarns and their slices (paper sections 3.1-3.3).

Each yarn's control points are interpolated with a uniform Catmull-Rom spline that passes through
every knot with tangent (P[i+1] - P[i-1]) / 2. An open yarn's end segments use a reflected
phantom point, P[-1] = 2 P[0] - P[1] and P[n] = 2 P[n-1] - P[n-2], so its end tangents point
along the end chords; a closed yarn wraps around.

Samples: with ``samples_per_segment = m`` each segment gets m samples at t = j/m (j = 0..m-1),
uniform in t, and an open yarn one more at its last knot. With ``spacing = d`` a segment of arc
length L (a 16-chord estimate) gets max(1, ceil(L/d)) samples, evenly spaced in arc length.

At every sample sits a slice: a square of side 2 * radius centred on the sample, normal to the
yarn, with a frame of rows (side, up, forward) -- see ``kernels/resampling/frames.cl`` for its definition:
forward is the unit next-minus-current difference, up is parallel-transported along the yarn and
turned about forward by alpha = twist * (distance to the next sample).

Two backends compute the same maths: ``"opencl"`` (kernels/resampling/spline.cl, kernels/resampling/frames.cl) and
``"numpy"``, the float64 reference the tests compare against.
"""
from __future__ import annotations

import time

import numpy as np

from .errors import InputError
from .profile import SliceProfile
from .scene import Scene

ARC_STEPS = 16
FIELDS = {  # name: (dtype, per-slice shape)
    "centers": (np.float32, (3,)),
    "frames": (np.float32, (3, 3)),
    "yarn": (np.int32, ()),
    "radius": (np.float32, ()),
    "alpha": (np.float32, ()),
    "spacing": (np.float32, ()),
}


class Slices:
    """The slices of a scene: per slice a centre, a frame, its yarn, radius, twist step and spacing.

    Fields (N slices; world units, radians):
      ``centers`` (N, 3) float32; ``frames`` (N, 3, 3) float32, rows (side, up, forward);
      ``yarn`` (N,) int32; ``radius`` (N,) float32; ``alpha`` (N,) float32, the twist angle to
      the next slice; ``spacing`` (N,) float32, the distance to the next slice (the last slice of
      an open yarn repeats its predecessor's values).
    Also ``profile`` (the shared :class:`SliceProfile`) and ``yarn_color`` (n_yarns, 3) float32.

    Data made on a device stays there (``device_arrays``) and is copied to the host on first
    access to a field; ``timings`` holds the seconds each stage took.
    """

    def __init__(self, profile: SliceProfile, yarn_color: np.ndarray, n: int, *, host: dict | None = None,
                 device: dict | None = None, runtime=None, timings: dict | None = None) -> None:
        self.profile = profile
        self.yarn_color = np.ascontiguousarray(yarn_color, dtype=np.float32).reshape(-1, 3)
        self._n = int(n)
        self._host = dict(host or {})
        self._device = dict(device or {})
        self._runtime = runtime
        self.timings = dict(timings or {})
        for name, arr in self._host.items():
            dtype, shape = FIELDS[name]
            if arr.shape != (self._n,) + shape or arr.dtype != dtype:
                raise InputError(f"slices field {name!r} must be {np.dtype(dtype).name} of shape "
                                 f"{(self._n,) + shape}, got {arr.dtype.name} {arr.shape}")

    @classmethod
    def from_arrays(cls, centers, frames, yarn=None, radius=1.0, alpha=0.0, spacing=None,
                    profile: SliceProfile | None = None, yarn_color=None) -> "Slices":
        """Slices from host arrays (for tests and hand-made slices); scalars are broadcast.

        ``spacing`` defaults to the distance between consecutive centres of the same yarn.
        """
        centers = np.ascontiguousarray(centers, dtype=np.float32).reshape(-1, 3)
        n = len(centers)
        frames = np.ascontiguousarray(frames, dtype=np.float32).reshape(n, 3, 3)
        yarn = np.zeros(n, np.int32) if yarn is None else np.ascontiguousarray(yarn, dtype=np.int32).reshape(n)
        if spacing is None:
            spacing = np.zeros(n, np.float32)
            if n > 1:
                d = np.linalg.norm(np.diff(centers, axis=0), axis=1)
                same = yarn[1:] == yarn[:-1]
                spacing[:-1] = np.where(same, d, 0.0)
        n_yarns = int(yarn.max()) + 1 if n else 0
        host = {
            "centers": centers, "frames": frames, "yarn": yarn,
            "radius": np.ascontiguousarray(np.broadcast_to(np.float32(radius), (n,)), dtype=np.float32),
            "alpha": np.ascontiguousarray(np.broadcast_to(np.float32(alpha), (n,)), dtype=np.float32),
            "spacing": np.ascontiguousarray(np.broadcast_to(np.asarray(spacing, np.float32), (n,))),
        }
        color = np.ones((n_yarns, 3)) if yarn_color is None else yarn_color
        return cls(profile or SliceProfile.disc(32), color, n, host=host)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        where = "device" if self._device and not self._host else "host"
        return f"Slices({self._n} slices, {len(self.yarn_color)} yarns, on {where})"

    def field(self, name: str) -> np.ndarray:
        """A field as a host array (copied from the device on first access)."""
        if name not in FIELDS:
            raise KeyError(f"unknown slices field {name!r}; fields are {', '.join(FIELDS)}")
        if name not in self._host:
            dtype, shape = FIELDS[name]
            t0 = time.perf_counter()
            arr = self._device[name].get().reshape((self._n,) + shape)
            self.timings["download"] = self.timings.get("download", 0.0) + time.perf_counter() - t0
            self._host[name] = arr
        return self._host[name]

    centers = property(lambda self: self.field("centers"))
    frames = property(lambda self: self.field("frames"))
    yarn = property(lambda self: self.field("yarn"))
    radius = property(lambda self: self.field("radius"))
    alpha = property(lambda self: self.field("alpha"))
    spacing = property(lambda self: self.field("spacing"))

    def device_arrays(self, runtime=None) -> dict:
        """The fields as flat pyopencl arrays on ``runtime``'s device (uploaded once, then cached)."""
        import pyopencl.array as cla

        from .cl import get_runtime

        rt = get_runtime(runtime if runtime is not None else self._runtime)
        if self._runtime is not rt:
            if self._device:
                for name in FIELDS:
                    self.field(name)
            self._device, self._runtime = {}, rt
        for name in FIELDS:
            if name not in self._device:
                flat = np.ascontiguousarray(self.field(name)).reshape(-1)
                self._device[name] = cla.to_device(rt.queue, flat) if flat.size else cla.empty(rt.queue, 1, flat.dtype)
        return self._device

    def to_host(self) -> "Slices":
        """Copy every field to the host (and keep the device copy)."""
        for name in FIELDS:
            self.field(name)
        return self

    def select(self, index) -> "Slices":
        """A host copy of a subset of the slices (a boolean mask or an index array)."""
        host = {name: np.ascontiguousarray(self.field(name)[index]) for name in FIELDS}
        return Slices(self.profile, self.yarn_color, len(host["yarn"]), host=host)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (lo, hi) of every slice square (world units)."""
        if self._n == 0:
            return np.zeros(3), np.zeros(3)
        f = self.frames
        ext = (np.abs(f[:, 0, :]) + np.abs(f[:, 1, :])) * self.radius[:, None]
        return (self.centers - ext).min(axis=0).astype(np.float64), (self.centers + ext).max(axis=0).astype(np.float64)

    def corners(self) -> np.ndarray:
        """(N, 4, 3) float32 slice-square corners at local (X, Y) = radius * (-1,-1), (1,-1), (1,1), (-1,1)."""
        f, c, r = self.frames, self.centers, self.radius[:, None]
        s, u = f[:, 0, :] * r, f[:, 1, :] * r
        return np.stack([c - s - u, c + s - u, c + s + u, c - s + u], axis=1)


# --------------------------------------------------------------------------------------------
# Segment tables (host side, shared by both backends)


def _check_sampling(scene: Scene, samples_per_segment, spacing) -> tuple[int | None, float | None]:
    if samples_per_segment is not None and spacing is not None:
        raise InputError("give samples_per_segment or spacing, not both")
    if samples_per_segment is None and spacing is None:
        return None, float(scene.radius.min()) / 4.0 if scene.n_yarns else 1.0
    if samples_per_segment is not None:
        m = samples_per_segment
        if int(m) != m or int(m) < 1:
            raise InputError(f"samples_per_segment must be a positive integer, got {m!r}")
        return int(m), None
    d = float(spacing)
    if not (np.isfinite(d) and d > 0):
        raise InputError(f"spacing must be a positive number (world units), got {spacing!r}")
    return None, d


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


def _arc_tables(quads: np.ndarray) -> np.ndarray:
    """Cumulative 16-chord arc length of each segment, (S, 17)."""
    t = np.broadcast_to(np.arange(ARC_STEPS + 1) / ARC_STEPS, (len(quads), ARC_STEPS + 1))
    p = catmull_rom(quads, t)
    return np.concatenate([np.zeros((len(quads), 1)),
                           np.cumsum(np.linalg.norm(np.diff(p, axis=1), axis=2), axis=1)], axis=1)


def sample_layout(scene: Scene, quads: np.ndarray, seg_yarn: np.ndarray, m: int | None, d: float | None):
    """Per segment: samples to write, first sample index, t divisor; per yarn: first sample, count."""
    last_of_open = np.zeros(len(quads), dtype=bool)
    nseg = scene.n_segments()
    ends = np.cumsum(nseg) - 1
    last_of_open[ends[~scene.closed & (nseg > 0)]] = True
    if m is not None:
        div = np.full(len(quads), float(m))
    else:
        arc = _arc_tables(quads)[:, -1]
        div = np.maximum(1.0, np.ceil(arc / d))
    count = div.astype(np.int64) + last_of_open
    first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    yarn_count = np.bincount(seg_yarn, weights=count, minlength=scene.n_yarns).astype(np.int64)
    yarn_first = np.concatenate([[0], np.cumsum(yarn_count)[:-1]]).astype(np.int64)
    return count, first, div, yarn_first, yarn_count


# --------------------------------------------------------------------------------------------
# Backends


def make_slices(scene: Scene, samples_per_segment: int | None = None, spacing: float | None = None, *,
                device=None, backend: str = "opencl") -> Slices:
    """Resample every yarn of ``scene`` and place a slice at each sample.

    Give ``samples_per_segment`` (samples per pair of control points, uniform in t) or
    ``spacing`` (world units, even in arc length); the default is a spacing of a quarter of the
    smallest yarn radius. ``backend`` is ``"opencl"`` (on ``device``, see
    :func:`clvox.cl.select_device`) or ``"numpy"`` (the float64 reference, rounded to float32).
    """
    if not isinstance(scene, Scene):
        raise InputError(f"make_slices needs a clvox.Scene, got {type(scene).__name__}")
    m, d = _check_sampling(scene, samples_per_segment, spacing)
    t0 = time.perf_counter()
    quads, seg_yarn = segment_quads(scene)
    count, first, div, yarn_first, yarn_count = sample_layout(scene, quads, seg_yarn, m, d)
    n = int(count.sum())
    if n >= 2**31:
        raise InputError(f"{n} slices exceed the 2^31 - 1 that one run handles; use a larger spacing "
                         f"or fewer samples per segment, or voxelize the scene in parts")
    timings = {"layout": time.perf_counter() - t0}
    if backend == "numpy":
        return _make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings)
    if backend != "opencl":
        raise InputError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
    return _make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, m is None, n, timings,
                               device)


def _make_slices_numpy(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings) -> Slices:
    t0 = time.perf_counter()
    seg = np.repeat(np.arange(len(quads)), count)
    j = np.arange(n) - np.repeat(first, count)
    f = j / div[seg]
    if arc:
        cum = _arc_tables(quads)[seg]
        target = f * cum[:, -1]
        k = np.clip((cum[:, 1:ARC_STEPS] <= target[:, None]).sum(axis=1), 0, ARC_STEPS - 1)
        lo, hi = cum[np.arange(n), k], cum[np.arange(n), k + 1]
        span = hi - lo
        frac = np.where(span > 0, np.clip((target - lo) / np.where(span > 0, span, 1), 0, 1), 0)
        t = (k + frac) / ARC_STEPS
    else:
        t = f
    centers = catmull_rom(quads[seg], t)
    timings["resample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames, spacing_ = _frames_numpy(centers, yarn_first, yarn_count, scene.closed, scene.twist)
    yarn = np.repeat(np.arange(scene.n_yarns), yarn_count)
    radius = scene.radius[yarn]
    alpha = scene.twist[yarn] * spacing_
    timings["frames"] = time.perf_counter() - t0
    host = {"centers": centers.astype(np.float32), "frames": frames.astype(np.float32),
            "yarn": yarn.astype(np.int32), "radius": radius.astype(np.float32),
            "alpha": alpha.astype(np.float32), "spacing": spacing_.astype(np.float32)}
    return Slices(scene.profile, scene.color, n, host=host, timings=timings)


def _frames_numpy(centers, yarn_first, yarn_count, closed, twist):
    """float64 reference of kernels/resampling/frames.cl, stepping all yarns in lock-step."""
    n = len(centers)
    nxt = np.arange(1, n + 1)
    last = yarn_first + yarn_count - 1
    nxt[last] = np.where(closed, yarn_first, last)
    d = centers[nxt] - centers
    dist = np.linalg.norm(d, axis=1)
    fwd = np.divide(d, dist[:, None], out=np.zeros_like(d), where=dist[:, None] > 0)
    open_last = last[~closed]
    has_prev = yarn_count[~closed] > 1
    fwd[open_last[has_prev]] = fwd[open_last[has_prev] - 1]
    dist[open_last[has_prev]] = dist[open_last[has_prev] - 1]
    zero = dist == 0  # repeated samples keep the previous forward vector (first: +x)
    frames = np.empty((n, 3, 3))
    y_alive = np.flatnonzero(yarn_count > 0)
    up = np.zeros((len(y_alive), 3))
    f_prev = np.tile([1.0, 0.0, 0.0], (len(y_alive), 1))
    a_prev = np.zeros(len(y_alive))
    for i in range(int(yarn_count.max()) if len(yarn_count) else 0):
        alive = i < yarn_count[y_alive]
        ys = y_alive[alive]
        g = yarn_first[ys] + i
        f = np.where(zero[g][:, None], f_prev[alive], fwd[g])
        fwd[g] = f
        u = up[alive]
        if i == 0:
            u = _initial_up(f)
        else:
            u = _rotate_about(_transport(u, f_prev[alive], f), f, a_prev[alive])
        u = u - np.sum(u * f, axis=1, keepdims=True) * f
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        frames[g, 0] = np.cross(u, f)
        frames[g, 1] = u
        frames[g, 2] = f
        up[alive], f_prev[alive] = u, f
        a_prev[alive] = twist[ys] * dist[g]
    return frames, dist


def _initial_up(f: np.ndarray) -> np.ndarray:
    a = np.abs(f)
    axis = np.where((a[:, 0] <= a[:, 1]) & (a[:, 0] <= a[:, 2]), 0, np.where(a[:, 1] <= a[:, 2], 1, 2))
    e = np.eye(3)[axis]
    u = e - np.sum(e * f, axis=1, keepdims=True) * f
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _transport(v, a, b):
    c = np.sum(a * b, axis=1, keepdims=True)
    k = np.cross(a, b)
    kv = np.cross(k, v)
    rot = v + kv + np.cross(k, kv) / np.where(c > -0.9999, 1.0 + c, 1.0)
    proj = v - np.sum(v * b, axis=1, keepdims=True) * b
    return np.where(c > -0.9999, rot, proj)


def _rotate_about(v, k, a):
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    return v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=1, keepdims=True) * (1 - c)


def _make_slices_opencl(scene, quads, count, first, div, yarn_first, yarn_count, arc, n, timings, device) -> Slices:
    import pyopencl.array as cla

    from .cl import get_runtime, round_up

    rt = get_runtime(device)
    q = rt.queue
    t0 = time.perf_counter()
    dev = {
        "quads": cla.to_device(q, quads.astype(np.float32).reshape(-1)),
        "seg_first": cla.to_device(q, first.astype(np.int32)),
        "seg_count": cla.to_device(q, count.astype(np.int32)),
        "seg_div": cla.to_device(q, div.astype(np.float32)),
        "yarn_first": cla.to_device(q, yarn_first.astype(np.int32)),
        "yarn_count": cla.to_device(q, yarn_count.astype(np.int32)),
        "yarn_closed": cla.to_device(q, scene.closed.astype(np.int32)),
        "yarn_twist": cla.to_device(q, scene.twist.astype(np.float32)),
        "yarn_radius": cla.to_device(q, scene.radius.astype(np.float32)),
    }
    out = {name: cla.empty(q, max(1, n * int(np.prod(shape, dtype=np.int64))), dtype)
           for name, (dtype, shape) in FIELDS.items()}
    q.finish()
    timings["upload"] = time.perf_counter() - t0
    n_seg, n_yarns = len(quads), scene.n_yarns
    local = 64
    t0 = time.perf_counter()
    if n_seg:
        k = rt.kernel("resampling/spline", "resample_segments", {"ARC_LENGTH": None} if arc else None)
        k(q, (round_up(n_seg, local),), (local,), dev["quads"].data, dev["seg_first"].data,
          dev["seg_count"].data, dev["seg_div"].data, out["centers"].data, np.int32(n_seg))
    q.finish()
    timings["resample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if n_yarns:
        k = rt.kernel("resampling/frames", "yarn_frames")
        k(q, (round_up(n_yarns, local),), (local,), out["centers"].data, dev["yarn_first"].data,
          dev["yarn_count"].data, dev["yarn_closed"].data, dev["yarn_twist"].data, dev["yarn_radius"].data,
          out["frames"].data, out["yarn"].data, out["radius"].data, out["alpha"].data, out["spacing"].data,
          np.int32(n_yarns))
    q.finish()
    timings["frames"] = time.perf_counter() - t0
    return Slices(scene.profile, scene.color, n, device=out, runtime=rt, timings=timings)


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
