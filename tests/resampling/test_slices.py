import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

import clvox
from clvox import InputError, Scene
from clvox.resampling import device_arrays
from clvox.resampling import Segments, common
from clvox.resampling.common import arc_tables, catmull_rom, catmull_rom_weights, segment_quads


def random_scene(rng, n_yarns=3, closed=False, twist=1.0):
    yarns = [np.cumsum(rng.normal(size=(rng.integers(3, 7), 3)), axis=0) for _ in range(n_yarns)]
    return Scene(yarns, radius=0.2, twist=twist, closed=closed)


def test_curve_passes_through_knots_with_catmull_rom_tangent(rng):
    s = random_scene(rng)
    quads, _ = segment_quads(s)
    # at t = 0 the curve is the knot P[i] and its derivative is (P[i+1] - P[i-1]) / 2
    np.testing.assert_allclose(catmull_rom(quads, np.zeros(len(quads))), quads[:, 1], atol=1e-12)
    np.testing.assert_allclose(catmull_rom(quads, np.ones(len(quads))), quads[:, 2], atol=1e-12)
    eps = 1e-6
    deriv = (catmull_rom(quads, np.full(len(quads), eps)) - catmull_rom(quads, np.zeros(len(quads)))) / eps
    np.testing.assert_allclose(deriv, (quads[:, 2] - quads[:, 0]) / 2, atol=1e-4)
    # the quadruples are the yarn's own neighbours, with reflected phantoms at open ends
    y0 = s.yarn(0)
    np.testing.assert_allclose(quads[0, 0], 2 * y0[0] - y0[1])
    np.testing.assert_allclose(quads[1], y0[0:4] if len(y0) >= 4 else quads[1])


def test_segments_weights_and_arc_lengths(rng, monkeypatch):
    s = random_scene(rng, n_yarns=4)
    quads, _ = segment_quads(s)
    t = np.linspace(0, 1, 11)
    np.testing.assert_allclose(catmull_rom_weights(t) @ quads, catmull_rom(quads, np.broadcast_to(t, (len(quads), 11))),
                               rtol=0, atol=1e-12)
    monkeypatch.setattr(common, "ARC_CHUNK", 3)  # several chunks: the same values
    np.testing.assert_array_equal(common.arc_lengths(quads), arc_tables(quads)[:, -1])
    seg = Segments.of(s)
    a = clvox.make_slices(s, spacing=0.2, backend="numpy", segments=seg)
    b = clvox.make_slices(s, spacing=0.2, backend="numpy")
    compare(a, b, atol=0)
    with pytest.raises(InputError, match="Segments.of"):
        clvox.make_slices(random_scene(rng, n_yarns=1), spacing=0.2, segments=seg)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_samples_hit_every_knot(backend, rng, runtime):
    s = random_scene(rng)
    m = 6
    sl = clvox.make_slices(s, samples_per_segment=m, backend=backend, device=runtime)
    start = 0
    for i in range(s.n_yarns):
        knots = s.yarn(i)
        n_samples = (len(knots) - 1) * m + 1
        np.testing.assert_allclose(sl.centers[start:start + n_samples:m], knots, atol=1e-5)
        start += n_samples
    assert start == len(sl)


def compare(a, b, atol=2e-5):
    for name in ("centers", "frames", "radius", "alpha", "spacing"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)
    np.testing.assert_array_equal(a.yarn, b.yarn)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), closed=st.booleans(), twist=st.floats(-20, 20),
       mode=st.sampled_from(["m", "spacing"]))
def test_opencl_matches_numpy_reference(runtime, seed, closed, twist, mode):
    rng = np.random.default_rng(seed)
    s = random_scene(rng, n_yarns=int(rng.integers(1, 5)), closed=closed, twist=twist)
    kw = {"samples_per_segment": int(rng.integers(1, 9))} if mode == "m" else {"spacing": float(rng.uniform(0.1, 0.6))}
    a = clvox.make_slices(s, backend="numpy", **kw)
    b = clvox.make_slices(s, backend="opencl", device=runtime, **kw)
    assert len(a) == len(b)
    compare(a, b, atol=1e-4)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), closed=st.booleans())
def test_frames_are_orthonormal_and_right_handed(seed, closed):
    rng = np.random.default_rng(seed)
    sl = clvox.make_slices(random_scene(rng, closed=closed, twist=float(rng.normal() * 5)),
                           samples_per_segment=5, backend="numpy")
    f = sl.frames.astype(np.float64)
    np.testing.assert_allclose(f @ np.transpose(f, (0, 2, 1)), np.broadcast_to(np.eye(3), f.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.cross(f[:, 0], f[:, 1]), f[:, 2], atol=1e-5)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_forward_is_the_spline_tangent(rng, backend, runtime):
    """forward is the Catmull-Rom curve's own unit tangent at each sample (a central difference
    of the dense curve), the spacing the distance to the next sample."""
    sc = random_scene(rng, n_yarns=1)
    m = 4
    sl = clvox.make_slices(sc, samples_per_segment=m, backend=backend, device=runtime)
    quads, _ = segment_quads(sc)
    t = np.arange(m) / m
    eps = 1e-6
    ahead, behind = (catmull_rom(quads, np.broadcast_to(t + e, (len(quads), m))).reshape(-1, 3) for e in (eps, -eps))
    d = ahead - behind
    tangent = d / np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(sl.frames[:-1, 2], tangent, atol=1e-4)
    end = catmull_rom(quads[-1:], np.array([[1.0]])) - catmull_rom(quads[-1:], np.array([[1.0 - eps]]))
    np.testing.assert_allclose(sl.frames[-1, 2], (end / np.linalg.norm(end)).ravel(), atol=1e-4)
    step = np.diff(sl.centers.astype(np.float64), axis=0)
    np.testing.assert_allclose(sl.spacing[:-1], np.linalg.norm(step, axis=1), atol=1e-5)


def test_forward_in_a_ring_follows_the_circle():
    """On a circle (dense control points), forward is the circle's tangent to well under 0.1 degree,
    where the chord to the next slice would lean by spacing / (2 R)."""
    a = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    s = Scene([9.0 * np.stack([np.cos(a), np.sin(a), 0 * a], axis=1)], radius=3.0, closed=True)
    sl = clvox.make_slices(s, spacing=0.45, backend="numpy")
    c = sl.centers.astype(np.float64)
    tangent = np.stack([-c[:, 1], c[:, 0], 0 * c[:, 0]], axis=1) / np.linalg.norm(c[:, :2], axis=1, keepdims=True)
    err = np.degrees(np.arccos(np.clip(np.sum(sl.frames[:, 2] * tangent, axis=1), -1, 1)))
    assert err.max() < 0.1 < np.degrees(0.45 / 18)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_twist_accumulates_to_twist_times_length(backend, runtime):
    length, twist = 3.0, 1.7
    s = clvox.generate.single_yarn((1, 0, 0), length=length, n_points=4, radius=0.1, twist=twist)
    sl = clvox.make_slices(s, samples_per_segment=50, backend=backend, device=runtime)
    up0, up1 = sl.frames[0, 1].astype(float), sl.frames[-1, 1].astype(float)
    fwd = sl.frames[0, 2].astype(float)
    angle = np.arctan2(np.dot(np.cross(up0, up1), fwd), np.dot(up0, up1))
    expected = (twist * length + np.pi) % (2 * np.pi) - np.pi
    assert angle == pytest.approx(expected, abs=1e-4)
    np.testing.assert_allclose(sl.alpha, twist * sl.spacing, rtol=1e-6)


def test_untwisted_planar_yarn_keeps_up_out_of_plane():
    # parallel transport along a curve in the z = 0 plane keeps up = +-z (no spurious twist)
    t = np.linspace(0, np.pi, 9)
    s = Scene([np.stack([np.cos(t), np.sin(t), 0 * t], axis=1)], radius=0.05)
    sl = clvox.make_slices(s, samples_per_segment=10, backend="numpy")
    np.testing.assert_allclose(np.abs(sl.frames[:, 1, 2]), 1.0, atol=1e-6)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_closed_yarn_wraps(backend, runtime):
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    s = Scene([np.stack([np.cos(a), np.sin(a), 0 * a], axis=1)], radius=0.05, closed=True)
    m = 5
    sl = clvox.make_slices(s, samples_per_segment=m, backend=backend, device=runtime)
    assert len(sl) == 8 * m
    c = sl.centers.astype(float)
    np.testing.assert_allclose(c[::m], s.yarn(0), atol=1e-6)
    # the last slice measures to the first one, and the loop is smooth: the closing step is like the others
    assert sl.spacing[-1] == pytest.approx(np.linalg.norm(c[0] - c[-1]), abs=1e-6)
    steps = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    assert steps.max() / steps.min() < 1.3


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_spacing_is_even_in_arc_length(backend, runtime):
    s = Scene([[[0, 0, 0], [1, 0, 0], [3, 1, 0], [3.5, 3, 0]]], radius=0.1)
    sl = clvox.make_slices(s, spacing=0.05, backend=backend, device=runtime)
    steps = sl.spacing[:-1]
    assert 0.9 * 0.05 < steps.min() and steps.max() <= 1.02 * 0.05  # even to the 16-chord estimate


def test_sampling_arguments_are_checked(rng):
    s = random_scene(rng)
    with pytest.raises(InputError, match="not both"):
        clvox.make_slices(s, samples_per_segment=3, spacing=0.1)
    with pytest.raises(InputError, match="samples_per_segment must be a positive integer"):
        clvox.make_slices(s, samples_per_segment=0)
    with pytest.raises(InputError, match="spacing must be a positive number"):
        clvox.make_slices(s, spacing=-1)
    with pytest.raises(InputError, match="backend must be"):
        clvox.make_slices(s, backend="cuda")


def test_default_spacing_is_a_quarter_radius(rng):
    s = random_scene(rng)
    sl = clvox.make_slices(s, backend="numpy")
    assert sl.spacing.max() <= 0.2 / 4 * 1.08  # random walks bend sharply: the 16-chord estimate is rough


def test_orientation_texture_follows_eq1():
    # no twist: fibers run along the yarn
    tex = clvox.orientation_texture((4, 4), radius=1.0, alpha=0.0, spacing=0.1)
    np.testing.assert_allclose(tex, np.broadcast_to([0, 0, 1], tex.shape), atol=1e-7)
    # with twist, a fiber at (X, 0) moves by (1 - cos a) X, sin a X in one step
    a, dz, x = 0.3, 0.05, 0.8
    d = clvox.fiber_direction_local(x, 0.0, a, dz)
    expected = np.array([(1 - np.cos(a)) * x, np.sin(a) * x, dz])
    np.testing.assert_allclose(d, expected / np.linalg.norm(expected))
    # and it is tangent to the helix the fiber traces: perpendicular to the radius in the slice plane
    tex = clvox.orientation_texture((8, 8), radius=1.0, alpha=0.01, spacing=0.01)
    xs = (np.arange(8) + 0.5) / 4 - 1
    gx, gy = np.meshgrid(xs, xs)
    radial = (tex[..., 0] * gx + tex[..., 1] * gy) / np.hypot(gx, gy)
    assert np.abs(radial).max() < 0.01


def test_slices_from_arrays_and_select():
    c = np.zeros((3, 3))
    c[:, 0] = [0, 1, 2]
    f = np.broadcast_to(np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float), (3, 3, 3))
    sl = clvox.Slices.from_arrays(c, f, radius=0.5)
    np.testing.assert_allclose(sl.spacing, [1, 1, 0])
    lo, hi = sl.bounds()
    np.testing.assert_allclose(lo, [0, -0.5, -0.5])
    np.testing.assert_allclose(hi, [2, 0.5, 0.5])
    assert len(sl.select(sl.centers[:, 0] > 0.5)) == 2
    np.testing.assert_allclose(sl.corners()[0], [[0, -0.5, -0.5], [0, 0.5, -0.5], [0, 0.5, 0.5], [0, -0.5, 0.5]])


def test_device_slices_download_lazily(runtime, rng):
    sl = clvox.make_slices(random_scene(rng), samples_per_segment=3, device=runtime)
    assert "download" not in sl.timings
    assert set(device_arrays(sl, runtime)) >= {"centers", "frames"}
    sl.centers
    assert sl.timings["download"] >= 0
    assert {"layout", "upload", "resample", "frames"} <= set(sl.timings)
