"""The GL rasterization rules every voxelizer backend follows (docs/rasterization.md).

Where GL leaves the rasterizer a choice (the fill rule on exact ties, the centroid of a partly
covered pixel, the sample positions and their order), each GL implementation decides for itself.
:data:`RULE_SETS` is the one table of what the implementations we measured do
(:mod:`clvox.gl.probe`, ``bench/gl_probe.py``): a named :class:`RuleSet` per implementation. The
OpenCL kernels follow one as build defines (:meth:`RuleSet.defines`), the numpy reference reads it
here, and the comparisons with a GL build pick the rule set of the live GL renderer
(:func:`rules_for_renderer`). The subpixel precision is the same in every rule set and lives in
``kernels/common.cl`` (``CLVOX_SUBPIXEL_BITS``), from where this module reads it.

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


SUBPIXEL_BITS = _define("CLVOX_SUBPIXEL_BITS")
SUBPIXEL_ONE = 1 << SUBPIXEL_BITS

# The rules the kernels implement, named as clvox.gl.probe names what it measures.
FILL_RULES = ("left-bottom", "left-top")      # the edges that own samples exactly on them (y up)
CENTROID_RULES = ("first covered sample", "mean of covered samples")
SNAPPING = f"nearest-even 1/{SUBPIXEL_ONE}"   # vertex window coordinates, round to nearest even


@dataclass(frozen=True)
class RuleSet:
    """What one GL implementation does where GL leaves it free (measured, docs/gl.md).

    ``fill_rule``: one of :data:`FILL_RULES`; ``centroid``: one of :data:`CENTROID_RULES` (where a
    partly covered pixel takes ``centroid`` attributes; a fully covered one takes its centre);
    ``snapping``: :data:`SNAPPING`; ``patterns``: per sample count the implementation offers, its
    sample positions in 1/16 pixel (x, y), GL's pixel frame, in the order of the coverage mask
    bits (``gl_SampleMaskIn``, which is ``gl_SampleID`` order) of the attachment-less framebuffer
    the GL voxelizer draws into; ``renderer``: a regular expression matching the implementation's
    ``GL_RENDERER`` strings; ``measured``: where the figures come from.
    """

    name: str
    renderer: str
    measured: str
    fill_rule: str
    centroid: str
    snapping: str
    patterns: dict

    def __post_init__(self) -> None:
        one_of("fill_rule", self.fill_rule, FILL_RULES, where=f"rule set {self.name}")
        one_of("centroid", self.centroid, CENTROID_RULES, where=f"rule set {self.name}")
        one_of("snapping", self.snapping, (SNAPPING,), where=f"rule set {self.name}")
        for count, pattern in self.patterns.items():
            if count not in MSAA_COUNTS or len(pattern) != count or len(set(pattern)) != count or not all(
                    0 <= x < 16 and 0 <= y < 16 for x, y in pattern):
                raise RuntimeError(f"rule set {self.name}: the {count}x pattern is not {count} distinct positions "
                                   f"in [0, 16)^2 sixteenths of a pixel")

    @property
    def counts(self) -> tuple[int, ...]:
        """The sample counts per pixel the rule set offers (1 = no multisampling)."""
        return tuple(c for c in MSAA_COUNTS if c in self.patterns)

    @property
    def fill_top(self) -> bool:
        """Whether horizontal edges with the interior below them (top edges, y up) own their samples."""
        return self.fill_rule == "left-top"

    @property
    def centroid_first(self) -> bool:
        return self.centroid == "first covered sample"

    def check_msaa(self, msaa) -> int:
        """``msaa`` as an int, one of :attr:`counts`."""
        msaa = check_msaa(msaa)
        if msaa not in self.counts:
            raise InputError(f"msaa {msaa}: rule set {self.name!r} ({self.measured}) offers "
                             f"{', '.join(map(str, self.counts))} samples per pixel; rule sets: "
                             + ", ".join(f"{r.name} ({', '.join(map(str, r.counts))})" for r in RULE_SETS.values()))
        return msaa

    def pattern(self, msaa: int) -> np.ndarray:
        """(msaa, 2) int64 sample positions in 1/256 pixel (x, y), GL's pixel frame, in sample order."""
        return np.asarray(self.patterns[self.check_msaa(msaa)], np.int64) * (SUBPIXEL_ONE // 16)

    def positions(self, msaa: int) -> np.ndarray:
        """(msaa, 2) float sample positions in pixels, as GL reports them (``GL_SAMPLE_POSITION``)."""
        return self.pattern(msaa) / SUBPIXEL_ONE

    def defines(self) -> dict:
        """The build defines of the rasterizing kernels (kernels/common.cl): CLVOX_FILL_TOP,
        CLVOX_CENTROID_FIRST, CLVOX_SAMPLE_XY (the patterns of :attr:`counts` one after the other,
        x, y in 1/256 pixel) and CLVOX_SAMPLE_FIRST (for each of :data:`MSAA_COUNTS`, the index of
        its first sample there; 0 for a count the set does not offer, which the host never asks
        for)."""
        xy, first, at = [], [], 0
        for count in MSAA_COUNTS:
            first.append(at if count in self.patterns else 0)
            if count in self.patterns:
                xy += [int(v) for v in self.pattern(count).reshape(-1)]
                at += count
        return {"CLVOX_FILL_TOP": int(self.fill_top), "CLVOX_CENTROID_FIRST": int(self.centroid_first),
                "CLVOX_SAMPLE_XY": ",".join(map(str, xy)), "CLVOX_SAMPLE_FIRST": ",".join(map(str, first))}


MSAA_COUNTS = (1, 2, 4, 8, 16)  # every count some rule set offers
_CENTRE = ((8, 8),)
_QUAD = ((6, 2), (14, 6), (2, 10), (10, 14))  # 4x of llvmpipe and NVIDIA (D3D's standard 4x pattern)

RULE_SETS = {r.name: r for r in (
    RuleSet("mesa", r"llvmpipe", "Mesa llvmpipe 22.3 (LLVM 15), tests/gl/test_gl_probe.py",
            fill_rule="left-bottom", centroid="first covered sample", snapping=SNAPPING,
            patterns={1: _CENTRE, 4: _QUAD}),
    # NVIDIA, driver 580 on an H200 and an H100 (docs/gl-probe-nvidia-h200.json): 2x, 4x and 8x are
    # D3D's standard patterns in D3D's order; 16x is D3D's 16 positions (one per row and column of
    # the 1/16 lattice, two on the pixel's left and bottom borders) in the order the attachment-less
    # framebuffer reports, which is neither D3D's nor that of a framebuffer with attachments.
    RuleSet("nvidia", r"NVIDIA", "NVIDIA's GL, driver 580 (H200, H100), bench/gl_probe.py",
            fill_rule="left-bottom", centroid="first covered sample", snapping=SNAPPING,
            patterns={1: _CENTRE, 2: ((12, 12), (4, 4)), 4: _QUAD,
                      8: ((9, 5), (7, 11), (13, 9), (5, 3), (3, 13), (1, 7), (11, 15), (15, 1)),
                      16: ((4, 2), (10, 13), (8, 1), (13, 11), (3, 6), (14, 15), (2, 12), (12, 7), (15, 4),
                           (5, 10), (7, 5), (0, 8), (6, 14), (11, 3), (1, 0), (9, 9))}),
)}
# The default of clvox.voxelize: the rules of the GPUs whose GL pipeline the kernels replace (the
# paper's hardware), and the set that offers every count; at 1x and 4x it equals "mesa".
DEFAULT_RULES = "nvidia"


def rule_set(name) -> RuleSet:
    """The :class:`RuleSet` named ``name`` (None: :data:`DEFAULT_RULES`)."""
    return RULE_SETS[one_of("rules", DEFAULT_RULES if name is None else name, tuple(RULE_SETS))]


def rules_for_renderer(renderer: str) -> RuleSet:
    """The rule set of the GL implementation whose ``GL_RENDERER`` string is ``renderer``."""
    for r in RULE_SETS.values():
        if re.search(r.renderer, renderer):
            return r
    raise InputError(f"no rule set matches the GL renderer {renderer!r} (rule sets: "
                     + ", ".join(f"{r.name} for /{r.renderer}/" for r in RULE_SETS.values())
                     + "); measure it with bench/gl_probe.py and add it to clvox.types.raster.RULE_SETS")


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
    ``"dominant"``; ``rules`` the name of the :class:`RuleSet` the rasterizer follows (None:
    :data:`DEFAULT_RULES`), which must offer ``msaa``.
    """

    msaa: int = 8
    interpolation: str = "centroid"
    axes: str = "xyz"
    raster_scale: int = 1
    density: str = "coverage"
    rules: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "rules", rule_set(self.rules).name)
        self.rule_set.check_msaa(self.msaa)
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
    def rule_set(self) -> RuleSet:
        return RULE_SETS[self.rules]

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
                "raster_scale": self.raster_scale, "density_mode": self.density, "rules": self.rules}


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
