"""The analytic-tube judge (clvox.evaluation.tubes) and what it says of clvox.voxelize's defaults:
thin tilted yarns keep their mass, no voxel far outside, no holes, fibres along the ring's tangent."""
import math

import numpy as np
import pytest

import clvox
from clvox.evaluation.tubes import Tube, judge, reference

OFFSET = np.array([0.137, 0.291, 0.419])


def tilted(radius: float, degrees: float, length: float = 30.0) -> Tube:
    t = math.radians(degrees)
    d = np.array([math.cos(t), 0.82 * math.sin(t), 0.57 * math.sin(t)])
    return Tube.segment(OFFSET, OFFSET + length * d / np.linalg.norm(d), radius)


def grid_box(tube: Tube, h: float = 1.0):
    pts, _ = tube.centreline()
    lo = pts.min(axis=0) - tube.radius - (tube.bend if tube.kind == "ring" else 0) - 2 * h
    hi = pts.max(axis=0) + tube.radius + (tube.bend if tube.kind == "ring" else 0) + 2 * h
    n = np.ceil((hi - lo) / h).astype(int)
    return lo, h, tuple(int(v) for v in n)


@pytest.mark.parametrize("tube", [tilted(2.0, 35.0, 12.0), Tube.ring(OFFSET, (0.3, 0.5, 0.81), 6.0, 2.0)],
                         ids=["segment", "ring"])
def test_reference_holds_the_closed_form_volume(tube):
    origin, h, shape = grid_box(tube)
    ref = reference(tube, origin, h, shape, k=8)
    assert ref["fill"].sum() * h**3 == pytest.approx(tube.volume, rel=3e-3)
    some = ref["fill"] > 0
    np.testing.assert_allclose(np.trace(ref["moments"][some], axis1=-2, axis2=-1), 1.0, atol=1e-9)
    pts, _ = tube.centreline()
    assert tube.field(pts)[0] == pytest.approx(np.full(len(pts), -tube.radius) if tube.kind == "ring" else
                                               [0.0, 0.0])  # a segment's ends lie on its caps


def test_the_swept_volume_agrees_with_the_analytic_tube():
    """The two references, one clvox's (swept volume of the slices' frames) and this independent one,
    see the same straight tilted yarn: the same mass and per-voxel fill to a few percent."""
    tube = tilted(3.0, 40.0, 20.0)
    pts, _ = tube.centreline()
    scene = clvox.Scene([pts], radius=tube.radius)
    origin, h, shape = grid_box(tube)
    spec = clvox.GridSpec(origin, h, shape, 8)
    swept = clvox.swept_volume(scene, spec, supersample=4)
    fill = reference(tube, origin, h, shape, k=8)["fill"]
    assert swept.density.sum() == pytest.approx(fill.sum(), rel=0.02)
    assert np.abs(swept.density - fill).mean() <= 0.02 * fill.mean()


def run(tube: Tube, runtime, **kw) -> dict:
    pts, closed = tube.centreline()
    g = clvox.voxelize(clvox.Scene([pts], radius=tube.radius, closed=closed), 1.0, device=runtime, **kw)
    return judge(tube, g.spec.origin, g.voxel_size, g.spec.shape, g.dense("density"), g.dense("hits"),
                 g.dense("moments"))


@pytest.mark.parametrize("radius", [1.5, 3.0])
@pytest.mark.parametrize("degrees", [20.0, 50.0, 80.0])
def test_thin_tilted_yarns_keep_their_mass(runtime, radius, degrees):
    """voxelize's defaults: mass within 10 % of pi r^2 L away from the ends (the paper's "last":
    1.2-1.8x), no voxel more than 1.5 voxels outside the tube, no hole in its core."""
    f = run(tilted(radius, degrees), runtime)
    assert 0.9 <= f["mass_ratio"] <= 1.1, f
    assert f["outside_max"] <= 1.5 and f["outside"] == 0, f
    assert f["holes"] == 0 < f["core"], f
    last = run(tilted(radius, degrees), runtime, density="last")
    assert last["mass_ratio"] > 1.15 and last["iou"] < f["iou"], last


def test_fibres_follow_the_bend(runtime):
    """A ring of bend radius 9 and yarn radius 3 voxels: the fibre direction within 0.5 degree of the
    tangent on average (1.9 with chord frames), the mass within 2 %."""
    f = run(Tube.ring(OFFSET, (0.3, 0.5, 0.81), 9.0, 3.0), runtime)
    assert f["direction_mean_deg"] <= 0.5, f
    assert abs(f["mass_ratio"] - 1) <= 0.02 and f["holes"] == 0 and f["outside"] == 0, f
