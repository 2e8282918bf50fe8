"""What the GL implementation does (clvox/gl/probe.py) equals what the OpenCL kernels assume
(kernels/common.cl: sample table, CLVOX_FILL_TOP, CLVOX_CENTROID_FIRST)."""
import json
from pathlib import Path

import numpy as np
import pytest

from clvox.types.raster import CENTROID_FIRST, FILL_TOP, MSAA_COUNTS, sample_positions as cl_sample_positions

ROOT = Path(__file__).resolve().parents[2]


def test_cl_table_equals_the_positions_recorded_on_nvidia():
    """docs/gl-probe-nvidia-h100.json: what NVIDIA's GL reported on an H100 (driver 580). Its 4x
    and 8x patterns are the standard ones; its 16x is not D3D's, and the OpenCL table has NVIDIA's."""
    rec = json.loads((ROOT / "docs" / "gl-probe-nvidia-h100.json").read_text())["gl_positions"]
    for msaa in MSAA_COUNTS:
        np.testing.assert_array_equal(cl_sample_positions(msaa), np.asarray(rec[str(msaa)]), err_msg=f"{msaa}x")


@pytest.fixture(scope="module")
def ctx():
    pytest.importorskip("moderngl")
    from clvox.gl.context import create_context

    return create_context(430)


@pytest.mark.gl
@pytest.mark.parametrize("msaa", MSAA_COUNTS)
def test_cl_sample_table_equals_what_gl_reports(ctx, msaa):
    from clvox.gl.context import renderer, sample_positions, supported_sample_counts

    offered = supported_sample_counts(ctx)
    if msaa not in offered:
        pytest.skip(f"{renderer(ctx)} offers no {msaa}x multisampling (it offers {offered}): the {msaa}x table "
                    f"is checked against the positions recorded on NVIDIA instead")
    np.testing.assert_array_equal(cl_sample_positions(msaa), sample_positions(ctx, msaa))


@pytest.mark.gl
def test_fill_rule_is_the_cl_rule(ctx):
    from clvox.gl.context import supported_sample_counts
    from clvox.gl.probe import fill_rule

    expect = "left-top" if FILL_TOP else "left-bottom"
    for s in supported_sample_counts(ctx):
        if s > 16:
            continue
        got = fill_rule(ctx, s, n_triangles=60)
        assert got["pixels_where_rules_differ"] > 0
        assert got["rule"] == expect, got


@pytest.mark.gl
def test_centroid_rule_is_the_cl_rule(ctx):
    from clvox.gl.context import supported_sample_counts
    from clvox.gl.probe import centroid_rule

    expect = "first covered sample" if CENTROID_FIRST else "mean of covered samples"
    counts = [s for s in supported_sample_counts(ctx) if 1 < s <= 16]
    if not counts:
        pytest.skip("no multisampling: centroid equals centre")
    for s in counts:
        got = centroid_rule(ctx, s, n_triangles=60)
        assert got["partial_pixels"] > 50 and got["full_pixels_at_centre"]
        assert got["rule"] == expect, got


@pytest.mark.gl
def test_snapping_is_the_cl_snapping(ctx):
    """kernels/voxelizer/slice_raster.cl snaps window coordinates to 1/256 pixel, rounding to nearest even."""
    from clvox.gl.context import supported_sample_counts
    from clvox.gl.probe import RULES, snapping

    rule = RULES["left-top" if FILL_TOP else "left-bottom"]
    for s in supported_sample_counts(ctx):
        if s <= 16:
            got = snapping(ctx, s, rule, n_triangles=80)
            assert "nearest-even 1/256" in got["consistent"], got
            assert got["mismatches"]["nearest-even 1/16"] > 0


@pytest.mark.gl
def test_plain_varyings_are_taken_at_the_pixel_centre(ctx):
    from clvox.gl.context import supported_sample_counts
    from clvox.gl.probe import center_extrapolates

    for s in supported_sample_counts(ctx):
        if 1 < s <= 16:
            got = center_extrapolates(ctx, s, n_triangles=30)
            assert got["at_centre"] and got["centre_outside"] > 0, got


def test_model_coverage_rules_differ_only_on_ties():
    from clvox.gl.probe import RULES, model_coverage

    pos = np.array([[0.5, 0.5]])
    square = np.array([(0.5, 0.5), (2.5, 0.5), (2.5, 2.5)])  # edges through pixel centres
    masks = {name: model_coverage(square, pos, *rule) for name, rule in RULES.items()}
    assert masks["left-bottom"][1, 2] == 0 and masks["right-bottom"][1, 2] == 1  # vertical edge x = 2.5
    assert masks["left-bottom"][0, 1] == 1 and masks["left-top"][0, 1] == 0      # horizontal edge y = 0.5
    off = np.array([(0.3, 0.2), (2.7, 0.3), (2.6, 2.7)])
    assert len({model_coverage(off, pos, *r).tobytes() for r in RULES.values()}) == 1
