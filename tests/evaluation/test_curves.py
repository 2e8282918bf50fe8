"""Mitsuba 3 as the judge (clvox.evaluation.curves): the curves it renders are the scene's, its
alpha is coverage, and clvox's exported weave covers what the curves cover."""
import numpy as np
import pytest

import clvox
from clvox.evaluation import curves
from clvox.resampling.common import catmull_rom, segment_quads

B_BASIS = lambda t: np.stack([(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], -1) / 6  # noqa: E731


@pytest.mark.parametrize("closed", [False, True])
def test_bspline_segments_are_the_catmull_rom_curve(rng, closed):
    pts = np.cumsum(rng.normal(size=(6, 3)), axis=0)
    scene = clvox.Scene([pts], radius=0.1, closed=closed)
    b = curves.bspline_segments(pts, closed)
    quads, _ = segment_quads(scene)
    t = np.linspace(0, 1, 9)
    want = catmull_rom(quads, np.broadcast_to(t, (len(quads), len(t))))
    got = np.einsum("tk,skd->std", B_BASIS(t), b)
    assert b.shape == (len(quads), 4, 3)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_curve_file_has_one_curve_per_segment(tmp_path):
    scene = clvox.generate.plain_weave(2, 3, spacing=1.0, radius=0.25)
    curves.write_curves(scene, tmp_path / "c.txt")
    blocks = [b for b in (tmp_path / "c.txt").read_text().split("\n\n") if b.strip()]
    assert len(blocks) == int(scene.n_segments().sum())
    assert all(len(b.strip().splitlines()) == 4 for b in blocks)
    assert {line.split()[3] for b in blocks for line in b.strip().splitlines()} == {"0.25"}


mitsuba = pytest.mark.mitsuba


@pytest.fixture(scope="module")
def mi():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    return mi


@mitsuba
def test_volpath_alpha_is_one_minus_transmittance(mi, tmp_path):
    """A slab of homogeneous medium (extinction sigma, thickness L) seen straight on: the mean alpha
    of volpath at depth 2 is 1 - exp(-sigma L), the coverage the judge reads."""
    sigma, thick = 1.5, 0.6
    xml = tmp_path / "slab.xml"
    xml.write_text(f"""<scene version="3.0.0">
  <default name="spp" value="64"/><default name="max_depth" value="2"/>
  <integrator type="volpath"><integer name="max_depth" value="$max_depth"/><boolean name="hide_emitters" value="true"/>
  </integrator>
  <sensor type="orthographic"><transform name="to_world"><scale x="0.5" y="0.5" z="1"/>
    <lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
      <string name="pixel_format" value="rgba"/><rfilter type="box"/></film></sensor>
  <medium type="homogeneous" id="m"><float name="sigma_t" value="{sigma}"/><float name="albedo" value="0"/></medium>
  <shape type="cube"><transform name="to_world"><scale x="2" y="2" z="{thick / 2}"/></transform>
    <bsdf type="null"/><ref name="interior" id="m"/></shape>
</scene>""")
    alpha = curves.render_alpha(xml, 64)
    want = 1 - np.exp(-sigma * thick)
    assert alpha.mean() == pytest.approx(want, abs=4 * np.sqrt(want * (1 - want) / alpha.size / 64))


@mitsuba
@pytest.mark.slow
def test_weave_volume_covers_what_the_curves_cover(mi, tmp_path):
    """clvox.voxelize's defaults, exported, against Mitsuba's own curves of the same centrelines,
    at a half and a third of a pixel's footprint: coverage IoU >= 0.97 and the silhouettes within
    0.2 pixel on average (docs/accuracy.md)."""
    figs = curves.weave_figures(spp=32, out_dir=tmp_path)
    assert [f["voxels_per_footprint"] for f in figs] == list(curves.VOXELS_PER_FOOTPRINT)
    for f in figs:
        assert f["density_mode"] == "coverage" and f["radius_px"] > 5
        assert f["iou"] >= 0.97, f
        assert abs(f["edge_offset_px"]) <= 0.2, f
        assert f["gap_ratio"] >= 0.9, f
    assert figs[1]["edge_offset_px"] < figs[0]["edge_offset_px"]  # finer voxels, closer silhouettes
