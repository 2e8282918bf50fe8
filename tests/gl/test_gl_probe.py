"""What the GL implementation does (clvox/gl/probe.py) equals the rule set the OpenCL kernels
follow for it (clvox.types.raster.RULE_SETS, picked by the GL renderer)."""
import json
from pathlib import Path

import numpy as np
import pytest

from clvox.types.raster import MSAA_COUNTS, RULE_SETS, rules_for_renderer

ROOT = Path(__file__).resolve().parents[2]


def test_nvidia_rule_set_holds_the_positions_recorded_on_nvidia():
    """docs/gl-probe-nvidia-h200.json (H200, driver 580): the positions NVIDIA's GL reports in the
    attachment-less framebuffer the voxelizer draws into (GL_SAMPLES 0 there at 1x), and at 16x the
    same positions in another order where the framebuffer has a colour attachment."""
    rec = json.loads((ROOT / "docs" / "gl-probe-nvidia-h200.json").read_text())
    nvidia = RULE_SETS["nvidia"]
    assert nvidia is rules_for_renderer(rec["renderer"])
    assert nvidia.counts == MSAA_COUNTS
    for msaa in nvidia.counts[1:]:
        got = rec["no_attachment_framebuffer"][str(msaa)]
        assert got["gl_samples"] == msaa
        np.testing.assert_array_equal(nvidia.positions(msaa), got["positions"], err_msg=f"{msaa}x")
    attached = np.asarray(rec["sample_positions"]["16"])
    assert not np.array_equal(attached, nvidia.positions(16))
    assert sorted(map(tuple, attached)) == sorted(map(tuple, nvidia.positions(16)))
    assert rec["fill_rule"]["8"]["rule"] == nvidia.fill_rule
    assert nvidia.snapping in rec["snapping"]["8"]["consistent"]


def test_rule_sets_agree_where_both_were_measured():
    """llvmpipe and NVIDIA do the same at 1x and 4x, the counts both offer."""
    mesa, nvidia = RULE_SETS["mesa"], RULE_SETS["nvidia"]
    assert mesa.counts == (1, 4)
    for msaa in mesa.counts:
        np.testing.assert_array_equal(mesa.pattern(msaa), nvidia.pattern(msaa))
    assert (mesa.fill_rule, mesa.centroid, mesa.snapping) == (nvidia.fill_rule, nvidia.centroid, nvidia.snapping)
    assert rules_for_renderer("llvmpipe (LLVM 15.0.6, 256 bits)") is mesa


@pytest.fixture(scope="module")
def ctx():
    pytest.importorskip("moderngl")
    from clvox.gl.context import create_context

    return create_context(430)


@pytest.fixture(scope="module")
def prober(ctx):
    from clvox.gl.probe import Prober

    return Prober(ctx)


@pytest.fixture(scope="module")
def rules(ctx):
    from clvox.gl.context import renderer

    return rules_for_renderer(renderer(ctx))


@pytest.fixture(scope="module")
def counts(ctx, rules):
    """The sample counts the GL offers up to 16: exactly those of its rule set."""
    from clvox.gl.context import supported_sample_counts

    offered = [s for s in supported_sample_counts(ctx) if s <= 16]
    assert tuple(offered) == rules.counts
    return offered


@pytest.mark.gl
def test_rule_set_patterns_are_where_gl_samples(prober, rules, counts):
    """The positions of the coverage mask bits, measured from coverage alone, in sample order."""
    for s in counts:
        np.testing.assert_array_equal(prober.coverage_positions(s), rules.positions(s), err_msg=f"{s}x")


@pytest.mark.gl
def test_fill_rule_is_the_rule_sets(ctx, prober, rules, counts):
    from clvox.gl.probe import fill_rule

    for s in counts:
        got = fill_rule(ctx, s, n_triangles=60, prober=prober)
        assert got["pixels_where_rules_differ"] > 0
        assert got["rule"] == rules.fill_rule, (s, got)


@pytest.mark.gl
def test_centroid_rule_is_the_rule_sets(ctx, prober, rules, counts):
    from clvox.gl.probe import centroid_rule

    if counts == [1]:
        pytest.skip("no multisampling: centroid equals centre")
    for s in counts[1:]:
        got = centroid_rule(ctx, s, n_triangles=60, prober=prober)
        assert got["partial_pixels"] > 50 and got["full_pixels_at_centre"], (s, got)
        assert got["rule"] == rules.centroid, (s, got)


@pytest.mark.gl
def test_snapping_is_the_rule_sets(ctx, prober, rules, counts):
    """kernels/voxelizer/slice_raster.cl snaps window coordinates to 1/256 pixel, rounding to nearest even."""
    from clvox.gl.probe import RULES, snapping

    for s in counts:
        got = snapping(ctx, s, RULES[rules.fill_rule], n_triangles=80, prober=prober)
        assert rules.snapping in got["consistent"], (s, got)
        assert got["mismatches"]["nearest-even 1/16"] > 0


@pytest.mark.gl
def test_plain_varyings_are_taken_at_the_pixel_centre(ctx, prober, counts):
    from clvox.gl.probe import center_extrapolates

    for s in counts[1:]:
        got = center_extrapolates(ctx, s, n_triangles=30, prober=prober)
        assert got["at_centre"] and got["centre_outside"] > 0, (s, got)


def test_model_coverage_rules_differ_only_on_ties():
    from clvox.gl.probe import RULES, model_coverage

    pos = np.array([[0.5, 0.5]])
    square = np.array([(0.5, 0.5), (2.5, 0.5), (2.5, 2.5)])  # edges through pixel centres
    masks = {name: model_coverage(square, pos, *rule) for name, rule in RULES.items()}
    assert masks["left-bottom"][1, 2] == 0 and masks["right-bottom"][1, 2] == 1  # vertical edge x = 2.5
    assert masks["left-bottom"][0, 1] == 1 and masks["left-top"][0, 1] == 0      # horizontal edge y = 0.5
    off = np.array([(0.3, 0.2), (2.7, 0.3), (2.6, 2.7)])
    assert len({model_coverage(off, pos, *r).tobytes() for r in RULES.values()}) == 1
