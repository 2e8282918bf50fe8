import sys
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import clvox
from clvox import Camera, InputError, Light, MemoryBudgetError, SliceProfile, Slices
from clvox.cl import StageTimes
from clvox.compositor import preview
from clvox.compositor.common import Shading, chord_table, slab_box, slab_planes
from clvox.compositor.numpy import _Slab, chords, slab_ok
from clvox.compositor.opencl import OpenCLPreview
from clvox.resampling import device_arrays, slice_stats
from clvox.types.camera import camera_vectors, pixel_rays
from clvox.types.grid import GridSpec, SparseGrid
from clvox.types.image import psnr


@pytest.fixture(scope="module")
def weave():
    scene = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.3, twist=6.0,
                                       profile=SliceProfile.plies(3, 20, res=16),
                                       warp_color=(0.8, 0.3, 0.2), weft_color=(0.2, 0.4, 0.8))
    return clvox.make_slices(scene, samples_per_segment=8, backend="numpy")


def oblique_camera(weave, w=64, h=48, projection="perspective"):
    lo, hi = weave.bounds()
    if projection == "perspective":
        return Camera.framing(lo, hi, width=w, height=h)
    return Camera.orthographic((8, -6, 6), (1.5, 1.5, 0), (0, 0, 1), 5.0, w, h)


def assert_close(a, b, *, max_bad=0.002, tol=2e-3, min_psnr=50.0):
    """Images agree but for a few pixels on slice or texel edges (float32 vs float64)."""
    d = np.abs(a - b).max(axis=-1) if a.ndim == 3 else np.abs(a - b)
    assert (d > tol).mean() <= max_bad, f"{(d > tol).mean():.4f} of pixels differ by > {tol}"
    assert psnr(a, b) >= min_psnr


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("shadows", [False, True])
def test_opencl_matches_numpy_reference(weave, runtime, projection, shadows):
    cam = oblique_camera(weave, projection=projection)
    kw = dict(shadows=shadows, shadow_size=48, sort="numpy", device=runtime, aovs=True)
    a = preview(weave, cam, Light(), **kw)
    b = preview(weave, cam, Light(), backend="numpy", **kw)
    assert a.coverage.mean() > 0.05
    assert_close(a.rgba, b.rgba)
    assert_close(a.aovs["shadow"], b.aovs["shadow"])
    finite = np.isfinite(a.depth) & np.isfinite(b.depth)
    assert (np.isfinite(a.depth) != np.isfinite(b.depth)).mean() < 0.002
    assert np.percentile(np.abs(a.depth[finite] - b.depth[finite]), 99) < 1e-3
    if shadows:
        assert a.aovs["shadow"][a.coverage > 0.5].min() < 0.9  # the cloth shadows itself


def test_premultiplied_rgba_coverage_and_background(weave, runtime):
    cam = oblique_camera(weave, 48, 32)
    clear = preview(weave, cam, shadows=False, sort="numpy", device=runtime)
    np.testing.assert_allclose(clear.rgba[..., 3], clear.coverage, atol=1e-6)
    assert np.all(clear.rgba[..., :3] <= clear.rgba[..., 3:4] * 2 + 1e-6)  # premultiplied: colour scales with alpha
    bg = (0.2, 0.5, 0.9)
    opaque = preview(weave, cam, shadows=False, sort="numpy", device=runtime, background=bg)
    np.testing.assert_allclose(opaque.rgba[..., 3], 1.0, atol=1e-6)
    expect = clear.rgba[..., :3] + (1 - clear.coverage[..., None]) * np.array(bg)
    np.testing.assert_allclose(opaque.rgba[..., :3], expect, atol=2e-5)
    empty = clear.coverage == 0
    assert empty.any() and np.all(np.isinf(clear.depth[empty]))


def single_slice(alpha=0.0, spacing=0.1, radius=1.0, profile=None, center=(0.0, 0.0, 0.0), frame=None):
    return Slices.from_arrays(centers=[center], frames=[np.eye(3) if frame is None else frame], radius=radius,
                              alpha=alpha, spacing=[spacing], profile=profile or SliceProfile.disc(32))


def test_one_slab_facing_the_camera_is_a_disc(runtime):
    """A lone slice's slab, seen along its axis: a disc of opacity 1 - exp(-kappa rho l) with the
    chord l = its spacing, whose depth layer is where the transmittance reaches 1/2 inside it."""
    sl = single_slice(spacing=0.1)  # normal +z, side +x, up +y, radius 1: the slab spans z in [-0.05, 0.05]
    cam = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 2.0, 32, 32)
    opacity = 20.0  # optical depth 20 across a diameter of 2: 1 across the slab's 0.1
    im = preview(sl, cam, shading="flat", shadows=False, sort="numpy", device=runtime, opacity=opacity)
    o, _ = pixel_rays(cam)
    r = np.hypot(o[:, 0], o[:, 1]).reshape(32, 32)
    tau = opacity / 2 * 0.1
    # texel centres within the unit disc are dense: compare away from the rim
    np.testing.assert_allclose(im.coverage[r < 0.9], 1 - np.exp(-tau), rtol=1e-5)
    assert np.all(im.coverage[r > 1.0] == 0.0)
    np.testing.assert_allclose(im.straight_rgba()[r < 0.9, :3], 0.8, atol=1e-5)  # the disc's albedo, flat
    np.testing.assert_allclose(im.depth[r < 0.9], 5.0 - 0.05 + 0.1 * np.log(2) / tau, atol=1e-5)


def test_image_orientation_and_texture_frame(runtime):
    """Texture row 0 is the slice's bottom (Y = -r), column 0 its left (X = -r); image row 0 is the top."""
    dens = np.zeros((4, 4))
    dens[1, 1] = 1.0  # the texel left of and below the centre, inside the unit disc
    prof = SliceProfile(dens, np.ones((4, 4, 3)))
    sl = single_slice(profile=prof)
    cam = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 2.0, 8, 8)
    im = preview(sl, cam, shading="flat", shadows=False, sort="numpy", device=runtime)
    covered = np.argwhere(im.coverage > 0)
    assert len(covered)
    assert covered[:, 0].min() >= 4 and covered[:, 1].max() <= 3  # bottom rows, left columns


def test_kajiya_kay_terms_and_sign_conventions(runtime):
    """An untwisted slice: T = its normal, +z. The eye sees it from E = (0, -1, 1)/sqrt 2, so
    T.E = cos 45. L (toward the light) = -Light.direction."""
    sl = single_slice()
    cam = Camera.orthographic((0, -5, 5), (0, 0, 0), (0, 0, 1), 3.0, 16, 16)
    kw = dict(shadows=False, sort="numpy", device=runtime)

    def centre(light, **shade):
        im = preview(sl, cam, light, **shade, **kw)
        return im.rgba[8, 8, :3] / im.rgba[8, 8, 3]

    # diffuse = sin(T, L): 1 for L normal to T, 0 for L along T
    np.testing.assert_allclose(centre(Light(direction=(0, -1, 0), ambient=0.0), specular=0.0), 0.8, atol=1e-5)
    assert centre(Light(direction=(0, 0, -1), ambient=0.0), specular=0.0).max() < 1e-3
    # specular = max(0, sin(T,L) sin(T,E) - (T.L)(T.E))^p
    spec = dict(specular=1.0, exponent=4.0, diffuse=0.0)
    np.testing.assert_allclose(centre(Light(direction=(0, -1, 0), ambient=0.0), **spec), np.sqrt(0.5) ** 4, atol=1e-4)
    mirror = Light(direction=-np.array([0.0, 1.0, -1.0]), ambient=0.0)  # T.L = -T.E: E on the mirror cone
    np.testing.assert_allclose(centre(mirror, **spec), 1.0, atol=1e-4)
    same_side = Light(direction=-np.array([0.0, -1.0, 1.0]), ambient=0.0)  # L = E: the cone misses the eye
    assert centre(same_side, **spec).max() < 1e-4
    # ambient is albedo * ambient, unlit
    np.testing.assert_allclose(centre(Light(direction=(0, 0, -1), ambient=0.5), specular=0.0), 0.4, atol=1e-4)


def test_shading_modes_and_tangent_of_twisted_fibers(runtime):
    """The tangent mode shows |T|, T = n + omega (X u - Y s): the fibers of a profile turning at
    omega = alpha / spacing per unit length (paper eq. 1 for thin slabs), seen along the axis."""
    alpha, spacing = 0.4, 0.2
    sl = single_slice(alpha=alpha, spacing=spacing, profile=SliceProfile(np.ones((8, 8)), np.ones((8, 8, 3))))
    cam = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 2.0, 8, 8)
    im = preview(sl, cam, shading="tangent", shadows=False, sort="numpy", device=runtime)
    o, _ = pixel_rays(cam)
    omega = alpha / spacing
    t = np.stack([-omega * o[:, 1], omega * o[:, 0], np.ones(len(o))], axis=1)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    inside = (np.hypot(o[:, 0], o[:, 1]) < 0.95).reshape(8, 8)
    np.testing.assert_allclose(im.straight_rgba()[inside, :3], np.abs(t.reshape(8, 8, 3)[inside]), atol=1e-5)
    small = clvox.fiber_direction_local(o[:, 0], o[:, 1], 1e-4, 1e-4 / omega)  # eq. 1's limit
    np.testing.assert_allclose(small, t, atol=1e-4)


FAINT = 0.05


def test_project_rects_hold_every_covered_pixel(runtime):
    """Property: the binning rect of a slab contains every pixel centre whose ray crosses it and,
    widened by half a pixel (the eye's rects), every pixel whose footprint (the anti-aliased
    silhouette's pixel across the cylinder) reaches it -- in perspective, where the footprint is
    linearised at the pixel's centre, but for a faint fringe (opacity <= FAINT) -- for lone slices of random frames and
    spacings and for the slices of random bent yarns (tilted near planes, yarn ends)."""
    prev = OpenCLPreview(runtime)

    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.integers(0, 2**31 - 1), st.sampled_from(["perspective", "orthographic"]), st.booleans())
    def check(seed, projection, yarns):
        rng = np.random.default_rng(seed)
        if yarns:
            scene = clvox.Scene([rng.normal(size=(5, 3)) * 1.5 for _ in range(2)], radius=rng.uniform(0.05, 0.6, 2),
                                twist=3.0)
            sl = clvox.make_slices(scene, samples_per_segment=int(rng.integers(2, 6)), backend="numpy")
        else:
            n = 40
            frames = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
            frames[:, 2] = np.cross(frames[:, 0], frames[:, 1])
            radius = rng.uniform(0.01, 1.5, n).astype(np.float32)
            spacing = rng.uniform(0.0, 1.0, n).astype(np.float32)
            sl = Slices.from_arrays(rng.normal(size=(n, 3)) * 2, frames, radius=radius, spacing=spacing)
        n = len(sl)
        eye, target, up = rng.normal(size=(3, 3)) * [[3], [1], [1]]
        w, h = 72, 60  # perspective: 0.8 degrees a pixel
        if projection == "perspective":
            cam = Camera.look_at(eye, target, up, 60, w, h, near=0.05)
        else:
            cam = Camera.orthographic(eye, target, up, 6.0, w, h, near=0.05)
        dev = device_arrays(sl, runtime)
        ends = prev.yarn_ends(dev, n, len(sl.yarn_color))
        o, d = pixel_rays(cam)
        cols, rows = np.arange(o.shape[0]) % w, np.arange(o.shape[0]) // w
        faint = FAINT if projection == "perspective" else 0.0
        for footprint, margin in ((False, 0.0), (True, 0.5)):
            rects = prev.project(dev, n, ends, prev.lz.constant(camera_vectors(cam)), margin=margin)[0]
            rects = rects.get()[:4 * n].reshape(n, 4)
            ch = chords(_Slab(sl, np.arange(n)), o, d, cam, chord_table(sl.profile), 5.0, footprint=footprint)
            opacity = ch["cover"] * -np.expm1(-ch["tau"])
            for i in np.flatnonzero(slab_ok(sl)):
                pix = np.flatnonzero(ch["hit"][:, i])
                x0, y0, x1, y1 = rects[i]
                inside = (cols[pix] >= x0) & (cols[pix] <= x1) & (rows[pix] >= y0) & (rows[pix] <= y1)
                limit = faint if footprint else 0.0
                assert np.all(opacity[pix[~inside], i] <= limit), (i, rects[i], footprint, opacity[pix[~inside], i].max())

    check()


def test_camera_inside_the_cloth_and_slices_crossing_the_near_plane(weave, runtime):
    """Slices behind the camera, crossing near and in front: clipped per pixel, same as the reference."""
    lo, hi = weave.bounds()
    mid = (lo + hi) / 2
    cam = Camera.look_at(mid + [0.1, 0.05, 0.02], mid + [3, 2, -0.2], (0, 0, 1), 80, 40, 30, near=0.05)
    kw = dict(shadows=False, sort="numpy", device=runtime)
    a = preview(weave, cam, **kw)
    b = preview(weave, cam, backend="numpy", **kw)
    assert a.coverage.mean() > 0.05
    assert_close(a.rgba, b.rgba, max_bad=0.01)


def test_slabs_behind_the_camera_or_without_volume_are_invisible_edge_on_ones_are_not(runtime):
    sl = single_slice(center=(0, 0, 2.0))
    cam = Camera.look_at((0, 0, 0), (0, 0, -1), (0, 1, 0), 60, 16, 16)  # the slab is behind the camera
    assert preview(sl, cam, shadows=False, sort="numpy", device=runtime).coverage.max() == 0
    flat = single_slice(spacing=0.0)  # no spacing: the slab holds no volume
    top = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 3.0, 16, 16)
    assert preview(flat, top, shadows=False, sort="numpy", device=runtime).coverage.max() == 0
    # seen edge-on, the slab of a lone slice (z in [-0.05, 0.05], radius 1) is a band whose
    # centre row has a chord 2 across the cylinder: optical depth opacity (the default 5)
    edge = Camera.orthographic((5, 0, 0), (0, 0, 0), (0, 0, 1), 3.0, 15, 15)
    im = preview(single_slice(spacing=0.1), edge, shading="flat", shadows=False, sort="numpy", device=runtime)
    assert im.coverage[7, 7] == pytest.approx(1 - np.exp(-5.0), rel=1e-4)
    assert np.all(im.coverage[:6] == 0) and np.all(im.coverage[9:] == 0)


def test_empty_scene_and_one_by_one_image(weave, runtime):
    empty = Slices.from_arrays(np.zeros((0, 3)), np.zeros((0, 3, 3)))
    cam = Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), 40, 8, 6)
    im = preview(empty, cam, background=(0.1, 0.2, 0.3), sort="numpy", device=runtime)
    np.testing.assert_allclose(im.rgba, np.broadcast_to([0.1, 0.2, 0.3, 1.0], (6, 8, 4)), atol=1e-7)
    assert im.coverage.max() == 0 and np.all(np.isinf(im.depth))
    lo, hi = weave.bounds()
    tiny = Camera.framing(lo, hi, width=1, height=1)
    a = preview(weave, tiny, shadow_size=16, sort="numpy", device=runtime)
    b = preview(weave, tiny, shadow_size=16, sort="numpy", backend="numpy")
    assert a.rgba.shape == (1, 1, 4)
    np.testing.assert_allclose(a.rgba, b.rgba, atol=2e-3)


def test_tile_with_tens_of_thousands_of_slices(runtime):
    """30000 slabs stacked along one straight yarn seen along it, in one tile: every one is
    blended (no early termination), and their chords add up to the yarn's length."""
    n = 30000
    z = np.linspace(-1, 1, n)
    prof = SliceProfile(np.full((4, 4), 1e-4), np.ones((4, 4, 3)))
    sl = Slices.from_arrays(np.stack([np.zeros(n), np.zeros(n), z], 1), np.broadcast_to(np.eye(3), (n, 3, 3)),
                            radius=0.5, profile=prof)
    cam = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 2.0, 16, 16)
    opacity = 0.25  # per diameter 1 of the profile's mean density: the yarn's length 2 holds 2 opacity
    im = preview(sl, cam, shading="flat", shadows=False, sort="numpy", device=runtime, opacity=opacity)
    assert im.coverage[8, 8] == pytest.approx(1 - np.exp(-2 * opacity / (2 * 0.5) * 1.0), rel=2e-3)
    assert im.coverage[0, 0] == 0.0


def test_large_image_few_slices(runtime):
    sl = single_slice(radius=0.3)
    cam = Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), 2.0, 4096, 4096)
    im = preview(sl, cam, shading="flat", shadows=False, sort="numpy", device=runtime)
    assert im.rgba.shape == (4096, 4096, 4)
    assert (im.coverage > 0).mean() == pytest.approx(np.pi * 0.3 ** 2 / 4.0, rel=0.01)
    assert im.coverage.max() == pytest.approx(1 - np.exp(-5.0 / 2 * 0.1 / 0.3), rel=1e-4)


def test_bands_split_when_entries_exceed_the_budget(weave, runtime):
    cam = oblique_camera(weave, 96, 96)
    full = preview(weave, cam, shadows=False, sort="numpy", device=runtime)
    banded = preview(weave, cam, shadows=False, sort="numpy", device=runtime,
                     max_entries=full.timings["entries"] // 2 + 1)
    assert banded.timings["entries"] == full.timings["entries"]
    np.testing.assert_array_equal(full.rgba, banded.rgba)
    with pytest.raises(MemoryBudgetError, match="max_entries"):
        preview(weave, cam, shadows=False, sort="numpy", device=runtime, max_entries=3)


def test_early_termination_is_within_t_min(weave, runtime):
    cam = oblique_camera(weave, 48, 32)
    a = preview(weave, cam, shadows=False, sort="numpy", device=runtime, t_min=0.0)
    b = preview(weave, cam, shadows=False, sort="numpy", device=runtime, t_min=1e-2)
    assert np.abs(a.rgba - b.rgba).max() <= 1.1e-2


def _standin_sort_module(calls):
    """A stand-in of clvox.sorting with the documented API, on the host (checks our calls, not a sort)."""
    import pyopencl.array as cla

    def radix_sort(keys, values=None, *, key_bits=None, device=None):
        calls.append((keys.dtype, None if values is None else values.dtype, key_bits, len(keys)))
        k, v = keys.get(), values.get()
        sk = k & np.uint32((1 << key_bits) - 1) if key_bits is not None else k
        order = np.argsort(sk, kind="stable")
        return cla.to_device(keys.queue, k[order]), cla.to_device(keys.queue, v[order])

    mod = types.ModuleType("clvox.sorting")
    mod.radix_sort = radix_sort
    return mod


def test_radix_path_calls_the_sort_api(weave, runtime, monkeypatch):
    calls = []
    monkeypatch.setitem(sys.modules, "clvox.sorting", _standin_sort_module(calls))
    cam = oblique_camera(weave, 48, 32)
    a = preview(weave, cam, shadow_size=32, sort="radix", device=runtime)
    b = preview(weave, cam, shadow_size=32, sort="numpy", device=runtime)
    np.testing.assert_array_equal(a.rgba, b.rgba)
    depth_sorts = [c for c in calls if c[0] == np.float32]
    tile_sorts = [c for c in calls if c[0] == np.uint32]
    assert depth_sorts and all(c[2] is None for c in depth_sorts)
    assert tile_sorts and all(c[2] is not None and c[2] <= 16 for c in tile_sorts)


def test_radix_sort_matches_numpy_sort(weave, runtime):
    pytest.importorskip("clvox.sorting", reason="clvox.sorting not available")
    cam = oblique_camera(weave, 64, 48)
    a = preview(weave, cam, shadow_size=48, sort="radix", device=runtime)
    b = preview(weave, cam, shadow_size=48, sort="numpy", device=runtime)
    np.testing.assert_array_equal(a.rgba, b.rgba)


def test_radix_without_the_sort_module_is_a_clear_error(weave, runtime, monkeypatch):
    monkeypatch.setitem(sys.modules, "clvox.sorting", None)
    with pytest.raises(InputError, match="sort='numpy'"):
        preview(weave, oblique_camera(weave, 8, 8), shadows=False, sort="radix", device=runtime)


def moment_grid(weave, direction=(1.0, 0.0, 0.0), block=4):
    lo, hi = weave.bounds()
    spec = GridSpec.from_bounds(lo, hi, 0.25, block_size=block)
    nx, ny, nz = spec.shape
    w = np.asarray(direction, float)
    w /= np.linalg.norm(w)
    m = np.zeros((nz, ny, nx, 6), np.float32)
    m[..., :3] = w * w
    m[..., 3:] = [w[0] * w[1], w[0] * w[2], w[1] * w[2]]
    keep = np.zeros((nz, ny, nx), bool)
    keep[:, ny // 2:] = True  # half the cloth (large y) has data
    m[~keep] = 0
    return SparseGrid.from_dense(spec, {"moments": m, "hits": keep.astype(np.uint32)}, keep=keep)


def test_orientation_overlay_colours_slices_by_the_grid(weave, runtime):
    grid = moment_grid(weave, direction=(0.0, 0.0, 1.0))
    cam = oblique_camera(weave, 96, 64)
    kw = dict(shading="flat", shadows=False, sort="numpy", grid=grid, overlay=("orientation",))
    a = preview(weave, cam, device=runtime, **kw)
    b = preview(weave, cam, backend="numpy", **kw)
    assert_close(a.rgba, b.rgba)
    solid = a.coverage > 0.5
    rgb = a.straight_rgba()[solid, :3]
    plain = preview(weave, cam, shading="flat", shadows=False, sort="numpy", device=runtime).straight_rgba()
    blue = np.all(np.isclose(rgb, [0, 0, 1], atol=1e-4), axis=1)
    dim = np.all(np.isclose(rgb, plain[solid, :3] * 0.25, atol=1e-4), axis=1)
    assert blue.mean() > 0.2 and dim.mean() > 0.2  # |w| = z where the grid has data
    assert (blue | dim).mean() > 0.8  # mixtures only where both meet


def test_block_outline_overlay(weave, runtime):
    grid = moment_grid(weave, block=4)
    cam = oblique_camera(weave, 96, 64)
    kw = dict(shadows=False, sort="numpy", grid=grid, overlay=("blocks",))
    a = preview(weave, cam, device=runtime, **kw)
    b = preview(weave, cam, backend="numpy", **kw)
    red = lambda im: np.all(np.isclose(im.rgba, [1, 0, 0, 1], atol=1e-6), axis=-1)  # noqa: E731
    assert red(a).sum() > 100
    assert (red(a) != red(b)).mean() < 0.01
    plain = preview(weave, cam, shadows=False, sort="numpy", device=runtime)
    assert not red(plain).any()


def test_input_errors(weave, runtime):
    cam = oblique_camera(weave, 8, 8)
    with pytest.raises(InputError, match="shading"):
        preview(weave, cam, shading="phong")
    with pytest.raises(InputError, match="sort"):
        preview(weave, cam, sort="quick")
    with pytest.raises(InputError, match="needs a grid"):
        preview(weave, cam, overlay="blocks")
    with pytest.raises(InputError, match="overlay"):
        preview(weave, cam, overlay="voxels", grid=moment_grid(weave))
    with pytest.raises(InputError, match="background"):
        preview(weave, cam, background=(2, 0, 0))
    with pytest.raises(InputError, match="Scene or clvox.Slices"):
        preview("weave.npz", cam)
    with pytest.raises(InputError, match="16384"):
        preview(weave, Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), 40, 20000, 10))
    with pytest.raises(InputError, match="max_entries"):
        preview(weave, cam, max_entries=0, sort="numpy", device=runtime)


def test_preview_of_a_scene_makes_its_slices(runtime):
    scene = clvox.generate.plain_weave(3, 3, radius=0.3, twist=3.0)
    cam = Camera.framing(*scene.bounds(), width=24, height=16)
    im = preview(scene, cam, samples_per_segment=6, shadow_size=16, sort="numpy", device=runtime)
    assert im.coverage.max() > 0.5
    assert {"distances", "sort", "binning", "compositing", "shadows", "total"} <= set(im.timings)


def test_gpu_and_cpu_tile_sizes_render_the_same(weave, runtime):
    """16 x 16 tiles (the GPU choice) and 8 x 8 (the CPU choice) composite the same fragments in
    the same order."""
    cam = oblique_camera(weave, 72, 40)
    sh = Shading()
    images = [OpenCLPreview(runtime, tile=t).render(weave, cam, Light(), sh, shadows=True, shadow_size=40,
                                                     shadow_delta=None, grid=None, overlay=(), aovs=False,
                                                     sort="numpy", max_entries=None) for t in (8, 16)]
    assert images[0].timings["entries"] != images[1].timings["entries"]
    np.testing.assert_array_equal(images[0].rgba, images[1].rgba)
    np.testing.assert_array_equal(images[0].depth, images[1].depth)


def test_binning_kernels_match_numpy(runtime):
    """Compaction, entry counts, (tile, slice) entries and tile ranges against numpy, for random
    pixel rects (some empty), random orders and bands."""
    prev = OpenCLPreview(runtime, tile=8)
    tiles_x, tiles_y = 7, 5
    w, h = tiles_x * 8 - 3, tiles_y * 8 - 5

    @settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.integers(0, 2**31 - 1), st.integers(1, 5000))
    def check(seed, n):
        rng = np.random.default_rng(seed)
        x0, y0 = rng.integers(0, w, n), rng.integers(0, h, n)
        x1 = np.minimum(w - 1, x0 + rng.geometric(0.2, n) - 1)
        y1 = np.minimum(h - 1, y0 + rng.geometric(0.2, n) - 1)
        rects = np.stack([x0, y0, x1, y1], 1).astype(np.int32)
        rects[rng.random(n) < 0.3] = (1, 1, 0, 0)  # culled
        keys = rng.random(n).astype(np.float32)
        d_rects, d_keys = prev.lz.upload(rects.reshape(-1)), prev.lz.upload(keys)
        ids, vkeys, n_vis = prev.compact(d_rects, d_keys, n)
        vis = np.flatnonzero(rects[:, 0] <= rects[:, 2])
        assert n_vis == len(vis)
        if n_vis == 0:
            return
        np.testing.assert_array_equal(ids.get()[:n_vis], vis)
        np.testing.assert_array_equal(vkeys.get()[:n_vis], keys[vis])
        order = rng.permutation(vis).astype(np.int32)
        band = tuple(sorted(rng.choice(np.arange(tiles_y + 1), 2, replace=False)))
        sums, total = prev.count(d_rects, prev.lz.upload(order), 1, n_vis, band)
        # numpy: entries of each ordered slice in the band, tiles row-major
        t = rects[order] >> 3
        expect_keys, expect_vals = [], []
        for (tx0, ty0, tx1, ty1), sid in zip(t, order):
            for ty in range(max(ty0, band[0]), min(ty1, band[1] - 1) + 1):
                for tx in range(tx0, tx1 + 1):
                    expect_keys.append((ty - band[0]) * tiles_x + tx)
                    expect_vals.append(sid)
        assert total == len(expect_keys)
        if total == 0:
            return
        values, ranges = prev.bin_band(d_rects, prev.lz.upload(order), n_vis, band, sums, total, tiles_x, "numpy",
                                       StageTimes())
        ek, ev = np.asarray(expect_keys), np.asarray(expect_vals)
        o = np.argsort(ek, kind="stable")
        np.testing.assert_array_equal(values.get()[:total], ev[o])
        r = ranges.get().reshape(-1, 2)
        counts = np.bincount(ek, minlength=tiles_x * (band[1] - band[0]))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        np.testing.assert_array_equal(r[:, 1] - r[:, 0], counts)
        np.testing.assert_array_equal(r[counts > 0, 0], starts[counts > 0])

    check()


def test_slab_box_holds_every_slab(runtime):
    """The shadow map's box (the slice squares' box widened by the slabs' reach) holds the corners
    of every slab's box, for a bent weave (tilted near planes) and sharply turning random yarns."""
    rng = np.random.default_rng(3)
    bent = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.3, twist=6.0, bend=0.4)
    wild = clvox.Scene([rng.normal(size=(6, 3)) for _ in range(3)], radius=rng.uniform(0.05, 0.5, 3))
    for scene in (bent, wild):
        for m in (2, 8):
            sl = clvox.make_slices(scene, samples_per_segment=m, backend="numpy")
            lo, hi = slab_box(slice_stats(sl))
            near, z_far = slab_planes(sl)
            z_lo = -(near[:, 3] + np.hypot(near[:, 0], near[:, 1])) / near[:, 2]
            f, r = sl.frames.astype(np.float64), sl.radius[:, None].astype(np.float64)
            for z in (z_lo, z_far):
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        p = sl.centers + r * (sx * f[:, 0] + sy * f[:, 1] + z[:, None] * f[:, 2])
                        assert np.all(p >= lo) and np.all(p <= hi)


@pytest.mark.parametrize("view", ["far", "close", "behind", "ortho"])
def test_tile_entry_bound_on_the_device_matches_numpy(runtime, view, no_slice_downloads):
    """The preview's memory estimate sums its tile entries where the slices are."""
    from clvox.compositor import memory_estimate
    from clvox.compositor.numpy import tile_entry_bound_numpy
    from clvox.compositor.opencl import tile_entry_bound_opencl

    scene = clvox.generate.plain_weave(6, 6, spacing=1.0, radius=0.3, twist=6.0)
    dev = clvox.make_slices(scene, spacing=0.05, device=runtime)
    cams = {"far": clvox.Camera.framing(*scene.bounds(), width=320, height=240),
            "close": clvox.Camera.look_at((2.0, 2.0, 0.6), (3.0, 3.0, 0.0), (0, 0, 1), 60, 200, 150),
            "behind": clvox.Camera.look_at((2.0, 2.0, 0.2), (-3.0, 2.0, 0.2), (0, 0, 1), 40, 64, 48),
            "ortho": clvox.Camera.orthographic((3.0, 3.0, 5.0), (3.0, 3.0, 0.0), (0, 1, 0), 4.0, 96, 96)}
    cam = cams[view]
    got = tile_entry_bound_opencl(dev, cam)
    est = memory_estimate(cam, dev)
    assert no_slice_downloads == [] and dev.host_fields == ()
    want = tile_entry_bound_numpy(clvox.make_slices(scene, spacing=0.05, backend="numpy"), cam)
    assert got == pytest.approx(want, rel=1e-4, abs=2) and got > 0
    assert est.parts["tile entries"] == 48 * got
