"""The slices of a scene (paper section 3.3): per slice a centre, a frame, its yarn, radius, twist
step and spacing, on the host or on an OpenCL device (plain data: no device code here; the
arrays of a device are ``pyopencl.array.Array`` objects made by :mod:`clvox.resampling`)."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .profile import SliceProfile

FIELDS = {  # name: (dtype, per-slice shape)
    "centers": (np.float32, (3,)),
    "frames": (np.float32, (3, 3)),
    "yarn": (np.int32, ()),
    "radius": (np.float32, ()),
    "alpha": (np.float32, ()),
    "spacing": (np.float32, ()),
}


@dataclass(frozen=True)
class SliceStats:
    """The reductions over slices that planning, the voxelizer and the preview need (world units):
    ``lo``, ``hi`` (3,) float64, the box of every slice square (:func:`square_bounds`; zeros for
    no slices); ``max_radius`` and ``max_spacing`` (at least 0); ``yarn_spacing`` (n_yarns,)
    float64, each yarn's largest spacing (0 for a yarn without slices). NaN values are skipped.
    Made by :func:`clvox.resampling.slice_stats`: on the device the slices live on, else on the host."""

    lo: np.ndarray
    hi: np.ndarray
    max_radius: float
    max_spacing: float
    yarn_spacing: np.ndarray

    def widest_yarn(self) -> int:
        """The yarn whose slices lie furthest apart (-1 without yarns)."""
        return int(np.argmax(self.yarn_spacing)) if len(self.yarn_spacing) else -1


def square_bounds(centers: np.ndarray, frames: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) float64 of the squares c -+ (|side| + |up|) r of (N, 3) ``centers``, (N, 3, 3)
    ``frames`` and (N,) ``radius``, in float32 arithmetic as kernels/resampling/slice_stats.cl
    (zeros for N = 0; NaN skipped)."""
    if len(centers) == 0:
        return np.zeros(3), np.zeros(3)
    with np.errstate(over="ignore"):  # beyond float32's range: inf, as on the device
        ext = (np.abs(frames[:, 0, :]) + np.abs(frames[:, 1, :])) * radius[:, None]
        return (np.fmin.reduce(centers - ext, axis=0).astype(np.float64),
                np.fmax.reduce(centers + ext, axis=0).astype(np.float64))


class Slices:
    """The slices of a scene: per slice a centre, a frame, its yarn, radius, twist step and spacing.

    Fields (N slices; world units, radians):
      ``centers`` (N, 3) float32; ``frames`` (N, 3, 3) float32, rows (side, up, forward);
      ``yarn`` (N,) int32; ``radius`` (N,) float32; ``alpha`` (N,) float32, the twist angle to
      the next slice; ``spacing`` (N,) float32, the distance to the next slice (the last slice of
      an open yarn repeats its predecessor's values).
    Also ``profile`` (the shared :class:`SliceProfile`) and ``yarn_color`` (n_yarns, 3) float32.

    Data made on a device stays there (:func:`clvox.resampling.device_arrays`) and is copied to
    the host on first access to a field (``host_fields`` names those copied); ``timings`` holds
    the seconds each stage took; ``stats`` the :class:`SliceStats` once
    :func:`clvox.resampling.slice_stats` computed them (None before). ``reducer``: the function
    that computes them where the fields are on a device (given by :mod:`clvox.resampling`), so
    that :meth:`bounds` copies nothing. ``memo``: results a stage derived from these slices and
    keeps for a later one (the voxelizer's occupancy of a grid that :func:`clvox.plan` counted,
    taken by :func:`clvox.voxelize`). Fields are not to be changed in place.
    """

    def __init__(self, profile: SliceProfile, yarn_color: np.ndarray, n: int, *, host: dict | None = None,
                 device: dict | None = None, runtime=None, timings: dict | None = None,
                 stats: SliceStats | None = None, reducer=None) -> None:
        self.profile = profile
        self.stats = stats
        self.reducer = reducer
        self.yarn_color = np.ascontiguousarray(yarn_color, dtype=np.float32).reshape(-1, 3)
        self._n = int(n)
        self._host = dict(host or {})
        self._device = dict(device or {})
        self._runtime = runtime
        self.timings = dict(timings or {})
        self.memo: dict = {}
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

    @property
    def host_fields(self) -> tuple[str, ...]:
        """The fields held on the host (made there, or copied from the device on first access)."""
        return tuple(name for name in FIELDS if name in self._host)

    centers = property(lambda self: self.field("centers"))
    frames = property(lambda self: self.field("frames"))
    yarn = property(lambda self: self.field("yarn"))
    radius = property(lambda self: self.field("radius"))
    alpha = property(lambda self: self.field("alpha"))
    spacing = property(lambda self: self.field("spacing"))

    @property
    def runtime(self):
        """The OpenCL runtime whose device holds the fields made or uploaded there (None: host only)."""
        return self._runtime

    def device_cache(self, runtime, reducer=None) -> dict:
        """The dict of the fields' device copies on ``runtime`` (name -> flat pyopencl array), for
        :func:`clvox.resampling.device_arrays` to fill (``reducer``: see the class docstring).
        Moving to another runtime first copies the fields held on the old one to the host and
        drops those copies."""
        if self._runtime is not runtime:
            if self._device:
                self.to_host()
            self._device, self._runtime = {}, runtime
        if reducer is not None:
            self.reducer = reducer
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
        """Axis-aligned (lo, hi) float64 of every slice square (world units): those of ``stats``,
        computed by ``reducer`` where the fields are on a device (no copy to the host), else
        :func:`square_bounds` on the host."""
        if self.stats is None and self.reducer is not None and self._device:
            self.stats = self.reducer(self)
        if self.stats is not None:
            return self.stats.lo.copy(), self.stats.hi.copy()
        return square_bounds(self.centers, self.frames, self.radius)

    def corners(self) -> np.ndarray:
        """(N, 4, 3) float32 slice-square corners at local (X, Y) = radius * (-1,-1), (1,-1), (1,1), (-1,1)."""
        f, c, r = self.frames, self.centers, self.radius[:, None]
        s, u = f[:, 0, :] * r, f[:, 1, :] * r
        return np.stack([c - s - u, c + s - u, c + s + u, c - s + u], axis=1)
