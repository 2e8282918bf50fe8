"""The stability matrix (issue 3, item 6): where the voxelizer's settings are accurate and where they fail.

Every case voxelizes one scene of ``clvox.evaluation.accuracy.MATRIX_SCENES`` (a yarn in a 64^3 grid of unit
voxels) on the OpenCL device and compares it with the swept-volume reference. Each asserts the
accuracy it reaches (bounds set from measurement on PoCL with a margin): ``ok(...)`` cases write no
voxel outside the yarn and leave no hole in its core; the known failures are asserted *as
failures* (``bad(what, ...)``: the figure ``what`` must be at least that bad), so this file reads as
a map of which settings are safe. docs/accuracy.md holds the measured table; to print it:

    PYTHONPATH=. python tests/evaluation/test_accuracy_matrix.py            # markdown table of every case
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import pytest

import clvox
from clvox.evaluation.accuracy import (SAFE_SPACING_RATIO, compare_to_reference, hole_free_spacing, matrix_scene, matrix_spec,
                            matrix_supersample)


@dataclass(frozen=True)
class Case:
    """A scene, a slice spacing (voxels) and voxelizer settings, with the bounds it must meet.

    ``at_least`` / ``at_most``: metric -> bound. ``fails``: the metrics that show a known failure
    (their bounds say how bad it is at least)."""

    scene: str
    spacing: float = 0.5
    msaa: int = 8
    interpolation: str = "centroid"
    axes: str = "xyz"
    density: str = "max"
    raster_scale: int = 1
    at_least: dict = field(default_factory=dict, hash=False)
    at_most: dict = field(default_factory=dict, hash=False)
    fails: tuple = ()

    @property
    def settings(self) -> tuple:
        return (self.scene, self.spacing, self.msaa, self.interpolation, self.axes, self.density, self.raster_scale)

    @property
    def label(self) -> str:
        s = f"{self.scene} sp{self.spacing:g} {self.msaa}x {self.interpolation}"
        if self.axes != "xyz":
            s += f" {self.axes}"
        if self.density != "max":
            s += f" {self.density}"
        if self.raster_scale != 1:
            s += f" raster_scale {self.raster_scale}"
        return s + (" FAILS " + ",".join(self.fails) if self.fails else "")


@lru_cache(maxsize=None)
def reference(scene: str):
    return clvox.swept_volume(matrix_scene(scene), matrix_spec(), supersample=matrix_supersample(scene))


@lru_cache(maxsize=None)
def slices(scene: str, spacing: float):
    return clvox.make_slices(matrix_scene(scene), spacing=spacing)


@lru_cache(maxsize=None)
def measure(scene, spacing, msaa, interpolation, axes="xyz", density="max", raster_scale=1) -> dict:
    spec = matrix_spec()
    grid = clvox.voxelize(slices(scene, spacing), spec.voxel_size, bounds=(spec.lo, spec.hi), spacing=spacing,
                          block_size=spec.block_size, msaa=msaa, interpolation=interpolation, axes=axes,
                          density=density, raster_scale=raster_scale)
    assert grid.spec == spec and grid.meta["fragments_lost"] == 0
    return compare_to_reference(grid, reference(scene))


GOOD = {"iou", "recall", "precision", "volume_iou"}  # higher is better; every other figure: lower is better
NAMES = {"p95": "orientation_p95_deg", "derr": "density_error"}


def _case(scene, spacing, msaa, interpolation, what, axes="xyz", density="max", scale=1, **bounds) -> Case:
    what = (what,) if isinstance(what, str) else tuple(what or ())
    at_least, at_most = {}, {}
    for key, value in bounds.items():
        name = NAMES.get(key, key)
        failing = any(name.startswith(w) for w in what)
        (at_least if (name in GOOD) != failing else at_most)[name] = value
    return Case(scene, spacing, msaa, interpolation, axes, density, scale, at_least, at_most, what)


def ok(scene, spacing, msaa, interpolation, *, outside=0, holes=0, **bounds) -> Case:
    """A setting that works: no voxel outside the yarns, no hole in its core, and the figures given
    (iou, recall: at least; p95 = 95th percentile orientation error in degrees, derr = density error:
    at most)."""
    return _case(scene, spacing, msaa, interpolation, None, outside=outside, holes=holes, **bounds)


def bad(what, scene, spacing, msaa, interpolation, **bounds) -> Case:
    """A known failure: the figures named ``what`` (a name or a tuple; a prefix such as "outside" or
    "orientation" covers "outside_fraction" and "orientation_mean_deg") must be at least this bad;
    the other figures given hold as in :func:`ok`. ``scale``: the raster scale."""
    return _case(scene, spacing, msaa, interpolation, what, **bounds)


# Bounds measured on PoCL (docs/accuracy.md has the figures): iou and recall 0.03 below the
# measurement, orientation errors 1.5x + 0.3 degrees above, failure counts half the measured.
CASES = [
    # --- yarn direction (radius 3, spacing 0.5 voxel) ---
    ok("axis", 0.5, 1, "center", iou=0.67, p95=2.1),
    ok("axis", 0.5, 8, "centroid", iou=0.8, p95=2.7),
    ok("axis", 0.5, 8, "sample", iou=0.94, p95=1.3),
    ok("axis+1", 0.5, 1, "center", iou=0.69, p95=2),
    ok("axis+1", 0.5, 8, "centroid", iou=0.8, p95=2.9),
    ok("axis+1", 0.5, 8, "sample", iou=0.93, p95=1.3),
    ok("xy45", 0.5, 1, "center", iou=0.7, p95=2.1),
    ok("xy45", 0.5, 8, "centroid", iou=0.82, p95=2.6),
    ok("xy45", 0.5, 8, "sample", iou=0.9, p95=1.3),
    ok("xy45+1", 0.5, 1, "center", iou=0.72, p95=2),
    ok("xy45+1", 0.5, 8, "centroid", iou=0.84, p95=2.6),
    ok("xy45+1", 0.5, 8, "sample", iou=0.91, p95=1.3),
    ok("diag", 0.5, 1, "center", iou=0.73, p95=1.7),
    ok("diag", 0.5, 8, "centroid", iou=0.85, p95=2.3),
    ok("diag", 0.5, 8, "sample", iou=0.92, p95=1.3),
    ok("random", 0.5, 1, "center", iou=0.73, p95=2.2),
    ok("random", 0.5, 8, "centroid", iou=0.84, p95=2.3),
    ok("random", 0.5, 8, "sample", iou=0.91, p95=1.4),
    # multisampled "center" on slices that are exactly edge-on or generic: few or no voxels outside
    ok("axis", 0.5, 8, "center", iou=0.76),
    ok("xy45", 0.5, 8, "center", iou=0.76),
    ok("diag", 0.5, 8, "center", iou=0.77),
    ok("random", 0.5, 8, "center", iou=0.75, outside=6),
    # FAILS (paper Fig. 7): slices 1 degree off edge-on, multisampled "center" extrapolates far off the yarn
    bad("outside", "axis+1", 0.5, 4, "center", outside=12, outside_fraction=0.0091, holes=0),
    bad("outside", "axis+1", 0.5, 8, "center", outside=28, outside_fraction=0.0206, holes=0),
    bad("outside", "axis+1", 0.5, 16, "center", outside=39, outside_fraction=0.0276, holes=0),
    bad("outside", "xy45+1", 0.5, 4, "center", outside=5, outside_fraction=0.0039, holes=0),
    bad("outside", "xy45+1", 0.5, 8, "center", outside=9, outside_fraction=0.0066, holes=0),
    bad("outside", "xy45+1", 0.5, 16, "center", outside=15, outside_fraction=0.0105, holes=0),
    # --- yarn radius (voxels); sub-voxel yarns at spacing 0.25 ---
    bad("recall", "r0.3", 0.25, 1, "center", outside=0, holes=0, recall=0.37),
    bad("precision", "r0.3", 0.25, 8, "center", precision=0.83, outside=3),
    ok("r0.3", 0.25, 4, "centroid", iou=0.78, recall=0.8, p95=5.6),
    ok("r0.3", 0.25, 8, "centroid", iou=0.86, recall=0.91, p95=3.3),
    ok("r0.3", 0.25, 16, "centroid", iou=0.82, recall=0.93, p95=3.2),
    ok("r0.3", 0.25, 4, "sample", iou=0.78, recall=0.8, p95=5.6),
    ok("r0.3", 0.25, 8, "sample", iou=0.86, recall=0.91, p95=3.3),
    ok("r0.3", 0.25, 16, "sample", iou=0.81, recall=0.93, p95=2.9),
    bad("recall", "r0.6", 0.25, 1, "center", outside=0, holes=0, recall=0.49),
    bad("precision", "r0.6", 0.25, 8, "center", precision=0.79, outside=3),
    ok("r0.6", 0.25, 4, "centroid", iou=0.78, recall=0.78, p95=4.3),
    ok("r0.6", 0.25, 8, "centroid", iou=0.86, recall=0.9, p95=3.4),
    ok("r0.6", 0.25, 16, "centroid", iou=0.89, recall=0.94, p95=6.3),
    ok("r0.6", 0.25, 4, "sample", iou=0.78, recall=0.78, p95=3.2),
    ok("r0.6", 0.25, 8, "sample", iou=0.86, recall=0.9, p95=2.6),
    ok("r0.6", 0.25, 16, "sample", iou=0.9, recall=0.96, p95=2.6),
    ok("r1", 0.5, 1, "center", iou=0.5, p95=6.2),
    ok("r1", 0.5, 8, "centroid", iou=0.84, p95=6.3),
    ok("r1", 0.5, 8, "sample", iou=0.89, p95=4.1),
    ok("r8", 0.5, 1, "center", iou=0.87, p95=1.2),
    ok("r8", 0.5, 8, "centroid", iou=0.9, p95=1.2),
    ok("r8", 0.5, 8, "sample", iou=0.93, p95=0.8),
    ok("r20", 0.5, 1, "center", iou=0.91, p95=1.2),
    ok("r20", 0.5, 8, "centroid", iou=0.92, p95=1.2),
    ok("r20", 0.5, 8, "sample", iou=0.92, p95=0.7),
    bad("outside", "r20", 0.5, 8, "center", outside=242, holes=0),
    # --- slice spacing (voxels): no holes up to max_i |d_i| (clvox.evaluation.accuracy.hole_free_spacing), 1/sqrt(3)
    # in the worst direction; see test_hole_free_spacing ---
    ok("axis", 0.1, 8, "centroid", iou=0.83, p95=2.6),
    ok("axis", 0.25, 8, "centroid", iou=0.82, p95=2.6),
    ok("axis", 0.55, 8, "centroid", iou=0.8, p95=2.7),
    ok("axis", 0.55, 1, "center", iou=0.67, p95=2.1),
    ok("random", 0.1, 8, "centroid", iou=0.9, p95=1.7),
    ok("random", 0.25, 8, "centroid", iou=0.87, p95=1.9),
    ok("random", 0.55, 8, "centroid", iou=0.84, p95=2.4),
    ok("random", 0.55, 1, "center", iou=0.72, p95=2.3),
    ok("diag", 0.1, 8, "centroid", iou=0.89, p95=1.9),
    ok("diag", 0.25, 8, "centroid", iou=0.87, p95=1.9),
    ok("diag", 0.55, 8, "centroid", iou=0.84, p95=2.4),
    ok("diag", 0.55, 1, "center", iou=0.74, p95=1.7),
    ok("axis", 1, 8, "centroid", iou=0.78, p95=3.1),
    ok("random", 0.75, 8, "centroid", iou=0.81, p95=2.7),
    ok("random", 0.75, 1, "center", iou=0.71, p95=2.6),
    # FAILS: holes once the spacing exceeds the voxel size along the best pass axis
    bad("holes", "diag", 0.6, 1, "center", holes=1, outside=0),
    bad("holes", "diag", 0.75, 1, "center", holes=32, outside=0),
    bad("holes", "diag", 0.75, 8, "centroid", holes=15, outside=0),
    bad("holes", "random", 1, 1, "center", holes=22, outside=0),
    bad("holes", "random", 1, 8, "centroid", holes=13, outside=0),
    bad("holes", "axis", 1.25, 1, "center", holes=36, outside=0),
    bad("holes", "axis", 1.25, 8, "centroid", holes=36, outside=0),
    bad("holes", "axis", 1.25, 8, "sample", holes=36, outside=0),
    bad("holes", "axis", 2, 8, "centroid", holes=81, outside=0),
    bad("holes", "random", 2, 8, "sample", holes=32, outside=0),
    bad("holes", "diag", 1.5, 8, "sample", holes=15, outside=0),
    # per-sample fragments fill oblique yarns further (their samples spread the depth), not axis-aligned ones
    ok("random", 1.5, 8, "sample", iou=0.83, p95=3.5),
    ok("diag", 1, 8, "sample", iou=0.87, p95=1.9),
    # --- sharp bends: slices fan out on the outer side ---
    ok("hairpin", 0.25, 1, "center", iou=0.69, p95=5.3),
    ok("hairpin", 0.25, 8, "centroid", iou=0.83, p95=6),
    ok("hairpin", 0.25, 8, "sample", iou=0.93, p95=4.4),
    ok("hairpin", 0.5, 1, "center", iou=0.69, p95=9),
    ok("hairpin", 0.5, 8, "centroid", iou=0.81, p95=9.1),
    ok("hairpin", 0.5, 8, "sample", iou=0.92, p95=10.1),
    ok("corner", 0.25, 1, "center", iou=0.73, p95=2.5),
    ok("corner", 0.25, 8, "centroid", iou=0.86, p95=3.1),
    ok("corner", 0.25, 8, "sample", iou=0.93, p95=2.3),
    ok("corner", 0.5, 1, "center", iou=0.71, p95=3.8),
    ok("corner", 0.5, 8, "centroid", iou=0.82, p95=4.3),
    ok("corner", 0.5, 8, "sample", iou=0.92, p95=3.8),
    ok("circle", 0.25, 1, "center", iou=0.77, p95=2.3),
    ok("circle", 0.25, 8, "centroid", iou=0.87, p95=2.8),
    ok("circle", 0.25, 8, "sample", iou=0.92, p95=1.9),
    ok("circle", 0.5, 1, "center", iou=0.74, p95=3.7),
    ok("circle", 0.5, 8, "centroid", iou=0.84, p95=4),
    ok("circle", 0.5, 8, "sample", iou=0.91, p95=3.2),
    # FAILS: spacing 0.75 leaves holes on the outer side of tight bends (not on straight yarns, above)
    bad("holes", "hairpin", 0.75, 1, "center", holes=3, outside=0),
    bad("holes", "hairpin", 0.75, 8, "centroid", holes=2, outside=0),
    bad("holes", "circle", 0.75, 1, "center", holes=1, outside=0),
    # since slices are normal to the spline's own tangent (not to the chord ahead), 8x centroid fills the circle
    ok("circle", 0.75, 8, "centroid", iou=0.82, p95=3.5),
    # FAILS (Fig. 7): multisampled "center" at bends, where slices sweep through edge-on
    bad("outside", "corner", 0.25, 8, "center", outside=106, holes=0),
    bad("outside", "corner", 0.5, 8, "center", outside=50, holes=0),
    bad("outside", "circle", 0.25, 8, "center", outside=74, holes=0),
    bad("outside", "circle", 0.5, 8, "center", outside=35, holes=0),
    bad("outside", "hairpin", 0.25, 8, "center", outside=14, holes=0),
    bad("outside", "hairpin", 0.5, 8, "center", outside=7, holes=0),
    # --- msaa x interpolation on a sub-voxel yarn is above; "center" with msaa > 1 also on profiles empty at the
    # square"s edge (plies): extrapolated fragments read the edge texel, density 0, and are dropped ---
    # --- axes: "dominant" (one pass per slice) against "xyz" (see test_dominant_axis_loses_voxels) ---
    ok("axis", 0.5, 1, "center", axes="dominant", iou=0.67, p95=2.1),
    ok("axis", 0.5, 8, "centroid", axes="dominant", iou=0.8, p95=2.7),
    ok("xy45", 0.5, 1, "center", axes="dominant", iou=0.67, p95=2.7),
    ok("xy45", 0.5, 8, "centroid", axes="dominant", iou=0.77, p95=3.2),
    ok("diag", 0.5, 1, "center", axes="dominant", iou=0.67, p95=3.1),
    ok("diag", 0.5, 8, "centroid", axes="dominant", iou=0.77, p95=3.8),
    ok("random", 0.5, 1, "center", axes="dominant", iou=0.7, p95=2),
    ok("random", 0.5, 8, "centroid", axes="dominant", iou=0.79, p95=2.7),
    ok("r0.6-xy45", 0.25, 1, "center", axes="dominant", iou=0.39, p95=5.3),
    # (yarns exactly at 45 degrees or along the diagonal tie two or three axes: float32 rounding of
    # forward picks each slice's pass, so these move with the frames by a few points of IoU)
    ok("r0.6-xy45", 0.25, 8, "centroid", axes="dominant", iou=0.77, p95=5.2),
    ok("r0.6-diag", 0.25, 1, "center", axes="dominant", iou=0.33, p95=7.5),
    ok("r0.6-diag", 0.25, 8, "centroid", axes="dominant", iou=0.9, p95=6),  # 0.93 or 0.91: one slice of 164 changes pass
    ok("r0.6-xy45", 0.25, 1, "center", iou=0.44, p95=4.6),
    ok("r0.6-xy45", 0.25, 8, "centroid", iou=0.86, p95=4.1),
    ok("r0.6-diag", 0.25, 1, "center", iou=0.51, p95=5.1),
    ok("r0.6-diag", 0.25, 8, "centroid", iou=0.97, p95=4),
    # --- raster_scale: more pixels per voxel reach the voxels of sub-voxel yarns ---
    ok("r0.3", 0.25, 1, "center", scale=2, iou=0.7, p95=3.4),
    ok("r0.3", 0.25, 1, "center", scale=4, iou=0.9, recall=0.94, p95=2.1),
    ok("r0.3", 0.25, 4, "centroid", scale=2, iou=0.87, recall=0.95, p95=2.6),
    ok("r0.3", 0.25, 8, "centroid", scale=2, iou=0.85, recall=0.97, p95=2.5),
    ok("r0.6", 0.25, 1, "center", scale=4, iou=0.92, recall=0.95, p95=2),
    ok("r0.6", 0.25, 4, "centroid", scale=2, iou=0.9, recall=0.95, p95=3.6),
    ok("random", 0.5, 8, "centroid", scale=2, iou=0.91, p95=1.8),
    # FAILS: a twisted yarn thinner than a voxel holds fibers of many directions per voxel; the few
    # fragments sample a few of them (the paper's three-ply weave at its finest resolution is such a case)
    bad(("recall", "orientation"), "r0.6-twisted", 0.25, 1, "center", recall=0.46, orientation_mean_deg=7,
        orientation_moments_deg=6.5),
    bad(("recall", "orientation"), "r0.6-twisted", 0.25, 8, "center", recall=0.46, orientation_mean_deg=7),
    bad("orientation", "r0.6-twisted", 0.25, 8, "centroid", iou=0.8, orientation_mean_deg=4.5,
        orientation_moments_deg=4),
    bad("orientation", "r0.6-twisted", 0.25, 1, "center", scale=4, iou=0.89, recall=0.95, orientation_mean_deg=2.7),
    # --- density composition, on a three-ply profile (fibers and gaps) of radius 4 ---
    ok("plies", 0.5, 1, "center", density="last", iou=0.65, p95=2.1, derr=0.01),
    ok("plies", 0.5, 8, "center", density="last", iou=0.65, p95=2.2, derr=0.01),
    ok("plies", 0.5, 8, "centroid", density="last", iou=0.7, p95=2.1, derr=0.02),
    ok("plies", 0.5, 8, "sample", density="last", iou=0.9, p95=1.3, derr=0.04),
    ok("plies", 0.5, 1, "center", iou=0.65, p95=2.1, derr=0.01),
    ok("plies", 0.5, 8, "center", iou=0.65, p95=2.2, derr=0.01),
    ok("plies", 0.5, 8, "centroid", iou=0.7, p95=2.1, derr=0.02),
    ok("plies", 0.5, 8, "sample", iou=0.9, p95=1.3, derr=0.04),
    ok("plies", 0.5, 1, "center", density="mean", iou=0.65, p95=2.1, derr=0.29),
    ok("plies", 0.5, 8, "center", density="mean", iou=0.65, p95=2.2, derr=0.3),
    ok("plies", 0.5, 8, "centroid", density="mean", iou=0.7, p95=2.1, derr=0.28),
    ok("plies", 0.5, 8, "sample", density="mean", iou=0.9, p95=1.3, derr=0.11),
    # "coverage" (the default) estimates the volume fraction, the reference's voxel mean: its density error
    # (derr) is the density RMSE over the true voxels; the other modes' RMSE is 0.27-0.60 here
    ok("plies", 0.5, 1, "center", density="coverage", iou=0.65, p95=2.1, derr=0.27, density_rmse=0.24),
    ok("plies", 0.5, 8, "centroid", density="coverage", iou=0.7, p95=2.1, derr=0.26, density_rmse=0.23),
    ok("plies", 0.5, 8, "sample", density="coverage", iou=0.9, p95=1.3, derr=0.085, density_rmse=0.08),
    # and on the disc profile, from sub-voxel to thick yarns and bends ("max": RMSE 0.25-0.76)
    ok("r0.6", 0.25, 8, "centroid", density="coverage", iou=0.86, p95=3.4, density_rmse=0.092),
    ok("r1", 0.5, 8, "centroid", density="coverage", iou=0.84, p95=6.3, density_rmse=0.18),
    ok("random", 0.5, 8, "centroid", density="coverage", iou=0.84, p95=2.3, density_rmse=0.22),
    ok("random", 0.5, 8, "sample", density="coverage", iou=0.91, p95=1.4, density_rmse=0.1),
    ok("r8", 0.5, 8, "centroid", density="coverage", iou=0.9, p95=1.2, density_rmse=0.23),
    ok("circle", 0.5, 8, "centroid", density="coverage", iou=0.84, p95=4, density_rmse=0.23),
    ok("hairpin", 0.5, 8, "centroid", density="coverage", iou=0.81, p95=9.1, density_rmse=0.24),
]


@pytest.mark.parametrize("case", CASES, ids=[c.label for c in CASES])
def test_case(case: Case):
    m = measure(*case.settings)
    why = "the known failure got milder: update docs/accuracy.md" if case.fails else "accuracy lost"
    for name, lo in case.at_least.items():
        assert m[name] >= lo, f"{name} {m[name]:.4g} < {lo}: {why}"
    for name, hi in case.at_most.items():
        assert m[name] <= hi, f"{name} {m[name]:.4g} > {hi}: {why}"


@pytest.mark.parametrize("scene, direction", [("axis", (1, 0, 0)), ("random", (0.83, -0.35, 0.44)),
                                              ("diag", (1, 1, 1))])
def test_hole_free_spacing(scene, direction):
    """No holes a little below the limit of clvox.evaluation.accuracy.hole_free_spacing, holes a little above it
    (one sample per pixel: the rule is about passes, not samples), and the safe ratio is below it."""
    limit = hole_free_spacing(1.0, direction)
    assert SAFE_SPACING_RATIO <= hole_free_spacing(1.0) <= limit
    assert measure(scene, round(0.95 * limit, 3), 1, "center", "xyz", "max")["holes"] == 0
    assert measure(scene, round(1.2 * limit, 3), 1, "center", "xyz", "max")["holes"] > 0


# scene, spacing, the most "coverage"'s density RMSE may be of the better of "max" and "last" (measured
# 0.50, 0.23, 0.09, 0.77, 0.52, 0.59, 0.59: thick yarns gain least, their cores are full voxels in "max")
COVERAGE = [("random", 0.5, 0.6), ("r1", 0.5, 0.3), ("r0.6", 0.25, 0.15), ("r8", 0.5, 0.9), ("circle", 0.5, 0.6),
            ("hairpin", 0.5, 0.7), ("plies", 0.5, 0.7)]


@pytest.mark.parametrize("scene, spacing, ratio", COVERAGE, ids=[s for s, _, _ in COVERAGE])
def test_coverage_carries_the_volume_fraction(scene, spacing, ratio):
    """density="coverage": the same voxels as "max" (occupancy, orientation), the volume fraction
    without bias (the yarn's mass) and a lower density RMSE than "max" and "last"."""
    cov = measure(scene, spacing, 8, "centroid", "xyz", "coverage")
    others = [measure(scene, spacing, 8, "centroid", "xyz", mode) for mode in ("max", "last")]
    for other in others:
        assert cov["iou"] == other["iou"] and cov["orientation_mean_deg"] == other["orientation_mean_deg"]
    assert cov["density_rmse"] <= ratio * min(o["density_rmse"] for o in others)
    assert abs(cov["density_bias"]) <= 0.02


DOMINANT = [("xy45", 0.5), ("diag", 0.5), ("random", 0.5), ("r0.6-xy45", 0.25), ("r0.6-diag", 0.25)]


@pytest.mark.parametrize("msaa, interpolation", [(1, "center"), (8, "centroid")])
@pytest.mark.parametrize("scene, spacing", DOMINANT, ids=[s for s, _ in DOMINANT])
def test_dominant_axis_loses_voxels(scene, spacing, msaa, interpolation):
    """FAILS: one pass per slice (Crassin-Green) reaches fewer of the yarn's voxels than three
    passes wherever a slice is oblique to every axis; along an axis the two are the same."""
    xyz = measure(scene, spacing, msaa, interpolation, "xyz", "max")
    dom = measure(scene, spacing, msaa, interpolation, "dominant", "max")
    assert dom["recall"] <= xyz["recall"] - 0.025
    assert dom["outside"] == 0 and dom["holes"] == 0
    axis = [measure("axis", 0.5, msaa, interpolation, axes, "max") for axes in ("xyz", "dominant")]
    assert axis[0] == axis[1]


COLUMNS = ("iou", "volume_iou", "recall", "density_rmse", "density_error", "orientation_mean_deg",
           "orientation_p95_deg", "orientation_moments_deg", "outside", "outside_fraction", "holes", "core_voxels")


def table(cases=CASES) -> str:
    head = ["case"] + list(COLUMNS)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        m = measure(*c.settings)
        cells = [c.label] + [f"{m[k]:.3g}" if isinstance(m[k], float) else str(m[k]) for k in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
