"""The GL rasterization rules every voxelizer backend follows (docs/rasterization.md).

The sample patterns, the subpixel precision and the fill-rule switch live once, in
``kernels/common.cl``; this module reads them from there so that the OpenCL kernels, the numpy
reference and the GL build use the same values.

Frames. Pass axis a rasterizes onto the plane of the axes (u, v) = ((a + 1) % 3, (a + 2) % 3)
(x -> (y, z), y -> (z, x), z -> (x, y)). Window coordinates are GL's: origin at the raster's lower
left corner, y (along v) up, in pixels of size voxel_size / raster_scale. Sample positions are
given within a pixel in 1/256 pixel, origin at the pixel's lower left.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..checks import fail, one_of, positive_int
from ..errors import InputError
from ..files import kernel_dir

MSAA_COUNTS = (1, 4, 8, 16)
INTERPOLATIONS = ("center", "centroid", "sample")
DENSITY_MODES = ("last", "max", "mean", "coverage")  # in the order of the kernels' codes (rasterize.cl)
AXIS_NAMES = "xyz"
FIXED_POINT_BITS = 16
MIN_FIXED_POINT_BITS = 8


@lru_cache(maxsize=None)
def _common_header() -> str:
    return (kernel_dir() / "common.cl").read_text()


def _define(name: str) -> int:
    m = re.search(rf"^\s*#define\s+{name}\s+(-?\d+)\s*$", _common_header(), re.M)
    if not m:
        raise RuntimeError(f"kernels/common.cl defines no {name}")
    return int(m.group(1))


@lru_cache(maxsize=None)
def _sample_table() -> dict[int, np.ndarray]:
    m = re.search(r"clvox_sample_xy\s*\[[^\]]*\]\s*=\s*\{(.*?)\};", _common_header(), re.S)
    if not m:
        raise RuntimeError("kernels/common.cl has no clvox_sample_xy table")
    body = re.sub(r"/\*.*?\*/", "", m.group(1), flags=re.S)
    values = np.array([int(v) for v in body.replace("\n", " ").split(",") if v.strip()], dtype=np.int64)
    pairs = values.reshape(-1, 2)
    table, first = {}, 0
    for count in MSAA_COUNTS:
        table[count] = pairs[first:first + count]
        first += count
    if first != len(pairs):
        raise RuntimeError(f"clvox_sample_xy holds {len(pairs)} samples, expected {first}")
    return table


SUBPIXEL_BITS = _define("CLVOX_SUBPIXEL_BITS")
SUBPIXEL_ONE = 1 << SUBPIXEL_BITS
FILL_TOP = bool(_define("CLVOX_FILL_TOP"))
CENTROID_FIRST = bool(_define("CLVOX_CENTROID_FIRST"))


def sample_pattern(msaa: int) -> np.ndarray:
    """(msaa, 2) int64 sample positions of a pattern in 1/256 pixel (x, y), GL's pixel frame."""
    return _sample_table()[check_msaa(msaa)].copy()


def sample_positions(msaa: int) -> np.ndarray:
    """(msaa, 2) float sample positions in pixels, as ``glGetMultisamplefv(GL_SAMPLE_POSITION)`` reports."""
    return sample_pattern(msaa) / SUBPIXEL_ONE


def check_msaa(msaa) -> int:
    """``msaa`` as an int, one of :data:`MSAA_COUNTS`."""
    return int(one_of("msaa", msaa, MSAA_COUNTS, unit="samples per pixel", types=(int, np.integer)))


def pass_plane(axis: int) -> tuple[int, int]:
    """The raster axes (u, v) of pass axis ``axis`` (0 x, 1 y, 2 z)."""
    return (axis + 1) % 3, (axis + 2) % 3


def fixed_point_headroom(bits: int) -> int:
    """Fragments per voxel that 32-bit fixed-point sums with ``bits`` fraction bits can hold.

    A value in [0, 1] (a density, an albedo channel, a diagonal moment, up to float rounding)
    rounds to at most 2^bits + 1, so n of them sum to at most n (2^bits + 1) <= 2^32 - 1; the
    off-diagonal moments, in [-1/2, 1/2], then stay inside int32.
    """
    return (2**32 - 1) // (2**bits + 1)


def fixed_point_bits(max_hits: int) -> int:
    """The most fraction bits (<= FIXED_POINT_BITS) whose headroom holds ``max_hits`` fragments."""
    bits = FIXED_POINT_BITS
    while bits > 0 and fixed_point_headroom(bits) < max_hits:
        bits -= 1
    return bits


def rerun_bits(max_hits: int) -> int:
    """The fraction bits for rerunning a pass in which some voxel received ``max_hits`` fragments;
    :class:`InputError` when even 8 fraction bits cannot hold them."""
    bits = fixed_point_bits(max_hits)
    if bits < 8:
        raise InputError(f"a voxel receives {max_hits} fragments, more than 32-bit fixed-point sums with 8 "
                         f"fraction bits hold ({fixed_point_headroom(8)}); use a lower raster_scale or msaa, "
                         f"interpolation other than 'sample', or fewer slices per voxel")
    return bits


@dataclass(frozen=True)
class RasterSettings:
    """How slices are rasterized and composed (see :func:`clvox.voxelize` for the meaning).

    ``axes`` is a string of distinct pass axes in submission order (``"xyz"``, ``"z"``, ...) or
    ``"dominant"``.
    """

    msaa: int = 8
    interpolation: str = "centroid"
    axes: str = "xyz"
    raster_scale: int = 1
    density: str = "coverage"

    def __post_init__(self) -> None:
        check_msaa(self.msaa)
        one_of("interpolation", self.interpolation, INTERPOLATIONS)
        one_of("density", self.density, DENSITY_MODES)
        axes = self.axes
        if not isinstance(axes, str) or not (axes == "dominant" or (
                axes and set(axes) <= set(AXIS_NAMES) and len(set(axes)) == len(axes))):
            fail("axes", "'dominant' or distinct letters of 'xyz' (e.g. 'xyz', 'z')", axes)
        object.__setattr__(self, "msaa", int(self.msaa))
        object.__setattr__(self, "raster_scale", positive_int("raster_scale", self.raster_scale,
                                                              unit="raster pixels per voxel"))

    @property
    def dominant(self) -> bool:
        return self.axes == "dominant"

    @property
    def pass_axes(self) -> tuple[int, ...]:
        """Axes of the rasterization launches, in order (all three for ``"dominant"``)."""
        return (0, 1, 2) if self.dominant else tuple(AXIS_NAMES.index(a) for a in self.axes)

    def pass_rank(self, slot: int) -> int:
        """The position of a pass in GL submission order: "dominant" is a single draw."""
        return 0 if self.dominant else slot

    @property
    def density_code(self) -> int:
        """The density mode as the kernels and shaders number it (DENSITY_LAST ... DENSITY_COVERAGE)."""
        return DENSITY_MODES.index(self.density)

    @property
    def pass_mask(self) -> int:
        """The pass axes drawn for every slice, as bits (x 1, y 2, z 4); 0 for ``"dominant"``, where a
        slice is drawn in one pass only (the coverage weight of docs/rasterization.md section 8)."""
        return 0 if self.dominant else sum(1 << a for a in self.pass_axes)

    @property
    def coverage_unit(self) -> np.float32:
        """The share of a pixel's coverage one sample stands for, relative to a voxel face:
        1 / (msaa * raster_scale^2), rounded once to float32."""
        return np.float32(1.0 / (self.msaa * self.raster_scale**2))

    @property
    def n_draws(self) -> int:
        return 1 if self.dominant else len(self.axes)

    @property
    def samples_per_fragment_slot(self) -> int:
        """Order-key slots per (slice, triangle): the sample count with per-sample fragments."""
        return self.msaa if self.interpolation == "sample" else 1

    @property
    def extrapolates(self) -> bool:
        """Whether fragments can take attributes outside their triangle (multisampled "center")."""
        return self.interpolation == "center" and self.msaa > 1

    def order_limit(self, n_slices: int) -> int:
        """One past the largest "last" order key for ``n_slices`` slices."""
        return self.n_draws * n_slices * 2 * self.samples_per_fragment_slot

    def as_meta(self) -> dict:
        return {"msaa": self.msaa, "interpolation": self.interpolation, "axes": self.axes,
                "raster_scale": self.raster_scale, "density_mode": self.density}


@dataclass(frozen=True)
class PassRaster:
    """The float32 constants both backends use for one grid: origin, 1/voxel_size and
    raster_scale/voxel_size, rounded once from float64."""

    origin: np.ndarray
    inv_h: np.float32
    inv_pix: np.float32
    hi: np.ndarray
    cull_margin: np.float32
    block_w: np.float32

    @classmethod
    def of(cls, spec, raster_scale: int) -> "PassRaster":
        h = spec.voxel_size
        return cls(np.asarray(spec.origin, dtype=np.float32), np.float32(1.0 / h), np.float32(raster_scale / h),
                   np.asarray(spec.hi, dtype=np.float32), np.float32(h), np.float32(spec.block_size * h))
