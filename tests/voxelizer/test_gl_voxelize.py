"""The GL build of the voxelizer against the OpenCL one (clvox/voxelizer/gl.py, docs/gl.md).

Both backends rasterize the same snapped quads with the same fill rule and sample pattern, so they
generate exactly the same fragments; they differ where GL interpolates world positions and texture
coordinates with its own plane equations (a fragment whose depth lies near a voxel face, or whose
texture coordinate lies near a texel edge, can land on the other side), and in "last", whose GL
result depends on the rasterizer's order.
"""
import numpy as np
import pytest

pytest.importorskip("moderngl")

import clvox  # noqa: E402
from clvox.errors import DeviceError, InputError, MemoryBudgetError  # noqa: E402
from clvox.evaluation.gl_agreement import SCENES, gl_vs_opencl, scene, slices_of  # noqa: E402

pytestmark = pytest.mark.gl

_SLICES = {}


def slices(name, runtime):
    if name not in _SLICES:
        _SLICES[name] = slices_of(scene(name), device=runtime)
    return _SLICES[name]


@pytest.fixture(scope="module")
def gl():
    from clvox.voxelizer.gl import get_voxelizer

    try:
        return get_voxelizer()
    except DeviceError as exc:
        pytest.skip(str(exc))


@pytest.mark.parametrize("density", ["max", "mean", "coverage"])
@pytest.mark.parametrize("interpolation", ["center", "centroid"])
@pytest.mark.parametrize("msaa", [1, 4])
@pytest.mark.parametrize("name", list(SCENES))
def test_gl_agrees_with_opencl(gl, runtime, name, msaa, interpolation, density):
    a, b, c = gl_vs_opencl(slices(name, runtime), msaa=msaa, interpolation=interpolation, density=density,
                           device=runtime)
    assert a.meta["fragments"] == b.meta["fragments"], "the two rasterizers generate different fragments"
    assert c.agreement >= 0.999, c.report()
    assert c.same_page_table, c.report()
    assert c.iou >= 0.95, c.report()
    assert b.meta["fragments_lost"] == 0
    if density in ("mean", "coverage"):
        # densities differ where GL's own interpolation picks another texel or voxel for a fragment, or
        # (coverage) rounds the bend weight differently: relative L1 over the shared voxels, measured up to
        # 0.10 with "mean" (the thin yarns: 23 voxels, each of a few fragments), up to 0.08 with "coverage"
        da, db = a.dense("density"), b.dense("density")
        shared = (a.dense("hits") > 0) & (b.dense("hits") > 0)
        assert np.abs(da - db)[shared].sum() <= 0.12 * da[shared].sum(), c.report()


@pytest.mark.parametrize("kw", [dict(interpolation="sample"), dict(axes="dominant"), dict(axes="zx"),
                                dict(raster_scale=2)], ids=["sample", "dominant", "zx", "scale2"])
def test_gl_agrees_in_other_settings(gl, runtime, kw):
    a, b, c = gl_vs_opencl(slices("weave", runtime), msaa=4, density="max", device=runtime, **kw)
    assert a.meta["fragments"] == b.meta["fragments"]
    # "zx" draws the warp yarns (along y) in the two passes where their slices are slivers: a few
    # fragments round to the voxel on the other side of a face in one build (7 of 6912 voxels, each a
    # single fragment one voxel away, since the slice frames follow the spline's tangent; 2 before)
    assert c.agreement >= (0.998 if kw.get("axes") == "zx" else 0.999) and c.same_page_table, c.report()


def test_exact_ties_agree_bit_for_bit(gl, runtime):
    """Axis-aligned quads with edges through pixel centres and sample rows: the fill rule decides."""
    for msaa in (1, 4):
        for interpolation in ("center", "centroid"):
            for density in ("mean", "coverage"):
                a, b, c = gl_vs_opencl(slices("axis", runtime), msaa=msaa, interpolation=interpolation,
                                       density=density, device=runtime)
                assert c.occupied_a == c.occupied_b == c.occupied_both > 0
                for f in ("hits", "density", "albedo", "moments"):
                    np.testing.assert_array_equal(a.fields[f], b.fields[f], err_msg=f)


@pytest.mark.parametrize("name", ["weave", "bend", "thick"])
def test_last_keeps_a_composed_density(gl, runtime, name):
    """GL does not order the side effects of fragments, so "last" keeps whichever fragment the
    rasterizer ran last: not comparable voxel by voxel. What holds: the same fragments (so the same
    occupancy as "max"), every density is a texel density of the profile, at most the largest
    density composed into the voxel, and equal to it where a single fragment hit the voxel."""
    sl = slices(name, runtime)
    a, b, c = gl_vs_opencl(sl, msaa=4, density="last", device=runtime)
    assert c.agreement >= 0.999 and c.same_page_table, c.report()
    gl_max = clvox.voxelize(sl, b.voxel_size, block_size=8, msaa=4, density="max", backend="gl", device=runtime)
    assert np.array_equal(gl_max.page_table, b.page_table)
    np.testing.assert_array_equal(gl_max.fields["hits"], b.fields["hits"])
    hit = b.fields["hits"] > 0
    d, dmax = b.fields["density"], gl_max.fields["density"]
    assert np.all(d[hit] > 0) and np.all(d[~hit] == 0)
    assert np.all(np.isin(d[hit], sl.profile.density))
    assert np.all(d <= dmax)
    single = b.fields["hits"] == 1
    np.testing.assert_array_equal(d[single], dmax[single])


@pytest.mark.parametrize("bounds", [((0.3, 0.2, -0.5), (1.7, 1.3, 0.5)), ((10, 10, 10), (11, 11, 11))],
                         ids=["focus", "empty"])
def test_bounds(gl, runtime, bounds):
    """A focus box (slices cross its border: vertices outside the raster) and a box with nothing."""
    a, b, c = gl_vs_opencl(slices("weave", runtime), msaa=4, density="mean", bounds=bounds, device=runtime)
    assert a.meta["fragments"] == b.meta["fragments"] and a.n_blocks == b.n_blocks
    assert c.agreement >= 0.999 and c.same_page_table, c.report()
    assert b.meta["slices_rasterized"] == a.meta["slices_rasterized"]


def test_tiled_raster_gives_the_same_fragments(gl, runtime):
    """Rasters wider than a tile are drawn tile by tile: the same fragments (coverage is exact), the
    same grid up to interpolation (GL evaluates varyings relative to the window origin, so their
    rounding changes with the tile's)."""
    from clvox.evaluation.compare import compare
    from clvox.voxelizer.gl import GLEngine
    from clvox.types.grid import GridSpec
    from clvox.types.raster import RasterSettings

    sl = slices("weave", runtime)
    lo, hi = sl.bounds()
    spec = GridSpec.from_bounds(lo, hi, 0.125, 8)
    settings = RasterSettings(4, "center", "xyz", 1, "mean")
    whole = GLEngine(sl, settings, runtime).run(spec, None)
    tiled = GLEngine(sl, settings, runtime, tile=8).run(spec, None)
    assert tiled.meta["tiles"] > 3 * 4 and whole.meta["tiles"] == 3
    assert tiled.meta["fragments"] == whole.meta["fragments"]
    c = compare(whole, tiled)
    assert c.agreement >= 0.999 and c.same_page_table, c.report()


def test_meta_and_repeatability(gl, runtime):
    sl = slices("random", runtime)
    g1 = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density="mean", backend="gl", device=runtime)
    g2 = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density="mean", backend="gl", device=runtime)
    assert g1.meta["backend"] == "gl" and g1.meta["device"] == gl.renderer
    assert g1.meta["layout"] == ("bindless" if gl.bindless else "buffer")
    assert g1.meta["fragments_composed"] == int(g1.fields["hits"].sum()) > 0
    for f in g1.fields:  # "mean" and "max" use atomics only: the same grid every run
        np.testing.assert_array_equal(g1.fields[f], g2.fields[f])


def test_bindless_layout_equals_buffer_layout(gl, runtime):
    if not gl.bindless:
        pytest.skip(f"{gl.renderer} has no GL_ARB_bindless_texture (Mesa llvmpipe has none): the paper's "
                    f"bindless layout runs on the GPU only")
    sl = slices("weave", runtime)
    for density in ("max", "mean"):
        a = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-buffer", device=runtime)
        b = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-bindless", device=runtime)
        assert b.meta["layout"] == "bindless"
        for f in a.fields:
            np.testing.assert_array_equal(a.fields[f], b.fields[f], err_msg=f)


def test_unavailable_bindless_layout_is_refused(gl, runtime):
    if gl.bindless:
        pytest.skip(f"{gl.renderer} has bindless textures")
    with pytest.raises(DeviceError, match="bindless"):
        clvox.voxelize(slices("weave", runtime), 0.125, block_size=8, msaa=4, backend="gl-bindless", device=runtime)


def test_bad_layout(gl):
    with pytest.raises(InputError, match="layout"):
        gl.layout("texture")


def test_pool_in_chunks_gives_the_same_grid(gl, runtime, monkeypatch):
    """A pool over GL_MAX_SHADER_STORAGE_BLOCK_SIZE per channel is composed chunk by chunk."""
    sl = slices("weave", runtime)
    whole = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density="mean", backend="gl-buffer", device=runtime)
    monkeypatch.setattr(gl, "max_ssbo_bytes", 5 * 4 * 8**3)
    chunked = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density="mean", backend="gl-buffer", device=runtime)
    assert whole.meta["pool_chunks"] == 1 and chunked.meta["pool_chunks"] == -(-whole.meta["blocks_allocated"] // 5)
    assert chunked.meta["fragments"] == whole.meta["fragments"]
    np.testing.assert_array_equal(whole.page_table, chunked.page_table)
    for f in whole.fields:
        np.testing.assert_array_equal(whole.fields[f], chunked.fields[f], err_msg=f)


def test_block_over_the_buffer_limit_raises(gl, runtime, monkeypatch):
    monkeypatch.setattr(gl, "max_ssbo_bytes", 1024)
    with pytest.raises(MemoryBudgetError, match="GL_MAX_SHADER_STORAGE_BLOCK_SIZE"):
        clvox.voxelize(slices("weave", runtime), 0.125, block_size=8, msaa=4, backend="gl-buffer", device=runtime)
