"""The swept-volume reference (clvox/evaluation/swept.py) against closed forms and a brute-force search."""
import numpy as np
import pytest

import clvox
from clvox import GridSpec, InputError, Scene, SliceProfile
from clvox.evaluation.swept import swept_volume
from clvox.evaluation.swept import CLEARANCE_REACH, _chords, _evaluate, _offset, _score, _support_extent


def lattice(spec, k):
    """World points (nz*k, ny*k, nx*k, 3) of the k^3 lattice of a grid."""
    axes = [spec.origin[a] + (np.arange(spec.shape[a] * k) + 0.5) * spec.voxel_size / k for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x, y, z], axis=-1)


def per_voxel(values, spec, k):
    nx, ny, nz = spec.shape
    return values.reshape(nz, k, ny, k, nx, k, *values.shape[3:]).mean(axis=(1, 3, 5))


def gradient_profile(res=16):
    u = (np.arange(res) + 0.5) / res
    d = np.sqrt(np.add.outer(u - 0.5, u - 0.5) ** 2 + 0.1)
    d = np.clip(d, 0, 1) * (np.add.outer((u - 0.5) ** 2, (u - 0.5) ** 2) <= 0.25)
    return SliceProfile(d, np.ones((res, res, 3)) * 0.5)


def straight(direction, twist=0.0, radius=2.5, length=20.0, origin=(2.1, 10.3, 10.45), profile=None):
    return clvox.generate.single_yarn(direction, length=length, n_points=4, radius=radius, twist=twist,
                                      profile=profile or SliceProfile.disc(16), origin=origin)


def closed_form(scene, spec, k):
    """Density, coverage and density-weighted moments of a straight yarn from its analytic frames."""
    fine = clvox.make_slices(scene, spacing=0.25, backend="numpy")
    f0 = fine.frames[0].astype(np.float64)
    p0 = scene.yarn(0)[0]
    d = scene.yarn(0)[-1] - p0
    length = np.linalg.norm(d)
    fwd = d / length
    r, tau = float(scene.radius[0]), float(scene.twist[0])
    p = lattice(spec, k) - p0
    s = p @ fwd
    x0, y0 = p @ f0[0], p @ f0[1]
    a = tau * s  # the frame turns by twist x arc length
    x, y = x0 * np.cos(a) + y0 * np.sin(a), y0 * np.cos(a) - x0 * np.sin(a)
    inside = (s >= 0) & (s <= length) & (np.abs(x) <= r) & (np.abs(y) <= r)
    prof = scene.profile
    th, tw = prof.shape
    col = np.clip(np.floor((x / (2 * r) + 0.5) * tw), 0, tw - 1).astype(int)
    row = np.clip(np.floor((y / (2 * r) + 0.5) * th), 0, th - 1).astype(int)
    dens = np.where(inside, prof.density[row, col], 0.0)
    side = np.cos(a)[..., None] * f0[0] + np.sin(a)[..., None] * f0[1]
    up = np.cos(a)[..., None] * f0[1] - np.sin(a)[..., None] * f0[0]
    wl = np.stack([-tau * y, tau * x, np.ones_like(x)], -1)
    wl /= np.linalg.norm(wl, axis=-1, keepdims=True)
    w = side * wl[..., :1] + up * wl[..., 1:2] + fwd * wl[..., 2:]
    prods = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    m = np.stack([dens * w[..., i] * w[..., j] for i, j in prods], -1)
    wsum = per_voxel(dens, spec, k)
    with np.errstate(invalid="ignore"):
        moments = np.where(wsum[..., None] > 0, per_voxel(m, spec, k) / wsum[..., None], 0)
    return per_voxel(dens, spec, k), per_voxel(inside.astype(float), spec, k), moments


@pytest.mark.parametrize("direction, twist", [((1, 0, 0), 0.0), ((1, 0, 0), 0.3), ((0.8, -0.35, 0.45), 0.2),
                                              ((1, 1, 1), 0.0)])
def test_straight_yarn_matches_closed_form(direction, twist):
    scene = straight(direction, twist, profile=gradient_profile())
    lo, hi = clvox.make_slices(scene, spacing=0.5, backend="numpy").bounds()
    spec = GridSpec.from_bounds(lo, hi, 1.0, 8, 2)
    ref = swept_volume(scene, spec, supersample=2, step=0.25)  # the closed form's frames
    dens, cov, mom = closed_form(scene, spec, 2)
    # a lattice point within rounding of a texel or square edge may fall either way: allow a few
    assert np.abs(ref.coverage - cov).sum() * 8 <= 4
    assert np.abs(ref.density - dens).sum() * 8 <= 4
    both = (ref.support > 0) & (dens > 0)
    np.testing.assert_allclose(ref.moments[both], mom[both], atol=2e-3)
    assert np.allclose(ref.density_max[ref.support == 0], 0)


def test_axis_aligned_volume_is_exact():
    """The square x length of an axis-aligned yarn whose square edges miss the lattice: exactly 4 r^2 L."""
    scene = straight((1, 0, 0), radius=2.5, length=20.0)
    spec = GridSpec((0, 6, 6), 1.0, (24, 9, 9), 8)
    ref = swept_volume(scene, spec, supersample=4)
    assert ref.coverage.sum() == pytest.approx(4 * 2.5**2 * 20, abs=1e-6)
    assert ref.coverage.max() == 1 and ref.support.max() == 1
    assert set(np.unique(ref.density_max)) <= {0.0, 1.0}
    centre = ref.spec.voxel_of([12.0, 10.3, 10.45])
    o = ref.orientation()[centre[2], centre[1], centre[0]]
    assert abs(o[0]) == pytest.approx(1.0)


def test_twisted_fibers_wind_at_atan_tau_rho():
    tau, rho = 0.4, 2.0
    scene = straight((1, 0, 0), twist=tau, radius=3.0, length=20.0, origin=(2.0, 10.375, 10.375))
    spec = GridSpec((0, 0, 0), 0.25, (96, 84, 84), 16)
    ref = swept_volume(scene, spec, supersample=2)
    ijk = spec.voxel_of([12.125, 10.375 + rho, 10.375])  # a voxel centre at radius rho
    o = ref.orientation()[ijk[2], ijk[1], ijk[0]]
    assert np.degrees(np.arccos(abs(o[0]))) == pytest.approx(np.degrees(np.arctan(tau * rho)), abs=1.0)
    assert abs(o[2]) > abs(o[1])  # at +y from the axis the fibers lean along z


def brute_force(scene, spec, k, step):
    """Every lattice point against every chord of the fine polyline: the closest chord per yarn."""
    fine = clvox.make_slices(scene, spacing=step, backend="numpy")
    seg = _chords(fine, scene)
    pts = lattice(spec, k).reshape(-1, 3)
    best = np.zeros(len(pts))
    inside_any = np.zeros(len(pts), bool)
    for y in range(scene.n_yarns):
        sel = np.flatnonzero(seg["yarn"] == y)
        s = {key: v[sel] for key, v in seg.items()}
        n = len(sel)
        rows = np.tile(np.arange(n), len(pts))
        p = np.repeat(pts, n, axis=0)
        e, a, t = _offset(s, rows, p)
        d2 = _score(e, a, s["length"][rows]).reshape(len(pts), n)
        win = np.argmin(d2, axis=1) + np.arange(len(pts)) * n
        dens, inside, _ = _evaluate(s, rows[win], e[win], a[win], t[win], scene.radius[y], scene.twist[y],
                                    scene.profile)
        best = np.maximum(best, dens)
        inside_any |= inside
    shape = (spec.shape[2] * k, spec.shape[1] * k, spec.shape[0] * k)
    return per_voxel(best.reshape(shape), spec, k), per_voxel(inside_any.reshape(shape).astype(float), spec, k)


@pytest.mark.slow
def test_bends_match_brute_force():
    """A hairpin (curvature radius about the yarn radius), a right-angle corner and a crossing yarn:
    the slab enumeration finds every point's closest chord."""
    hairpin = [(1.0, 3.0, 4.0), (7.0, 3.0, 4.0), (8.5, 4.5, 4.0), (7.0, 6.0, 4.0), (1.0, 6.0, 4.0)]
    corner = [(2.0, 8.5, 2.0), (8.0, 8.5, 2.5), (8.5, 8.5, 8.0)]
    cross = [(4.5, 0.5, 7.0), (4.5, 10.0, 5.0)]
    scene = Scene([hairpin, corner, cross], radius=[1.1, 0.9, 0.7], twist=[0.5, 0.0, -0.8],
                  profile=gradient_profile(12))
    spec = GridSpec((0, 0, 0), 0.5, (22, 22, 20), 8)
    ref = swept_volume(scene, spec, supersample=2, step=0.25)
    dens, cov = brute_force(scene, spec, 2, 0.25)
    np.testing.assert_allclose(ref.density, dens, atol=1e-6)
    np.testing.assert_allclose(ref.coverage, cov, atol=1e-6)
    assert ref.coverage.max() <= 1.0


def test_closed_loop_volume():
    a = np.linspace(0, 2 * np.pi, 13)[:-1]
    R, r = 6.0, 1.0
    ring = np.stack([10 + R * np.cos(a), 10 + R * np.sin(a), np.full_like(a, 5.0)], 1)
    scene = Scene([ring], radius=r, closed=True, profile=SliceProfile.disc(16))
    spec = GridSpec((0, 0, 2), 0.5, (40, 40, 12), 8)
    ref = swept_volume(scene, spec, supersample=2)
    arc = np.linalg.norm(np.diff(clvox.make_slices(scene, spacing=0.01, backend="numpy").centers, axis=0), axis=1).sum()
    assert ref.coverage.sum() * 0.5**3 == pytest.approx(4 * r * r * arc, rel=0.02)
    assert ref.meta["chords"] > 0 and (ref.coverage > 0).sum() > 0


def test_crossing_yarns_union():
    """Two square prisms crossing at right angles: the union counts their shared cube once."""
    r = 1.25
    x = [(0.5, 5.3, 5.3), (10.5, 5.3, 5.3)]
    y = [(5.3, 0.5, 5.3), (5.3, 10.5, 5.3)]
    spec = GridSpec((0, 0, 2), 1.0, (11, 11, 7), 8)
    both = swept_volume(Scene([x, y], radius=r), spec, supersample=4)
    one = [swept_volume(Scene([p], radius=r), spec, supersample=4) for p in (x, y)]
    overlap = (2 * r) ** 3
    assert both.coverage.sum() == pytest.approx(one[0].coverage.sum() + one[1].coverage.sum() - overlap, abs=1e-6)
    assert both.coverage.max() <= 1.0


def test_clearance_is_the_distance_to_the_support_tube():
    scene = straight((1, 0, 0), radius=2.0, length=12.0, origin=(4.0, 10.0, 10.0))
    spec = GridSpec((0, 0, 0), 1.0, (20, 20, 20), 8)
    ref = swept_volume(scene, spec, supersample=1)
    rs = 2.0 * _support_extent(scene.profile)
    assert ref.support_radius[0] == pytest.approx(rs)
    c = lattice(spec, 1)
    radial = np.hypot(c[..., 1] - 10, c[..., 2] - 10)
    beyond = np.maximum(4.0 - c[..., 0], 0) + np.maximum(c[..., 0] - 16.0, 0)
    exact = np.hypot(np.maximum(radial - rs, 0), beyond)
    near = exact <= rs * 0 + CLEARANCE_REACH * 1.0
    np.testing.assert_allclose(ref.clearance[near], exact[near], atol=1e-4)
    assert np.all(ref.clearance[exact > CLEARANCE_REACH + 0.5] > CLEARANCE_REACH)
    assert np.all(ref.clearance[ref.support > 0] < np.sqrt(3) / 2)


def test_crop_equals_part_of_the_whole():
    """A reference on a sub-box (yarns far from it skipped) equals that part of the full one."""
    scene = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.25, twist=3.0,
                                       profile=SliceProfile.plies(3, 8, res=16, seed=2))
    lo, hi = scene.bounds()
    full = GridSpec.from_bounds(lo, hi, 0.125, 8, 2)
    whole = swept_volume(scene, full, supersample=2)
    crop = GridSpec(tuple(np.asarray(full.origin) + np.array([8, 12, 3]) * 0.125), 0.125, (10, 9, 8), 8)
    part = swept_volume(scene, crop, supersample=2)
    assert len(part.meta["yarns"]) < scene.n_yarns
    sl = np.s_[3:11, 12:21, 8:18]
    for name in ("density", "support", "coverage", "density_min", "density_max", "moments"):
        np.testing.assert_allclose(getattr(part, name), getattr(whole, name)[sl], atol=1e-6, err_msg=name)


def test_to_grid_holds_the_reference():
    scene = straight((0.8, -0.35, 0.45), twist=0.2, radius=1.5, length=8.0, origin=(3, 6, 3))
    spec = GridSpec((0, 0, 0), 0.5, (24, 24, 24), 8)
    ref = swept_volume(scene, spec, supersample=2)
    g = ref.to_grid()
    np.testing.assert_array_equal(g.dense("density"), ref.density)
    assert g.n_blocks == int(np.any((ref.support > 0).reshape(3, 8, 3, 8, 3, 8), axis=(1, 3, 5)).sum())
    np.testing.assert_array_equal(g.dense("hits") > 0, ref.support > 0)


def test_inputs():
    scene = straight((1, 0, 0))
    spec = GridSpec((0, 0, 0), 1.0, (4, 4, 4), 4)
    with pytest.raises(InputError, match="supersample"):
        swept_volume(scene, spec, supersample=0)
    with pytest.raises(InputError, match="GridSpec"):
        swept_volume(scene, (0, 0, 0))
    with pytest.raises(InputError, match="Scene"):
        swept_volume(clvox.make_slices(scene, backend="numpy"), spec)
    with pytest.raises(InputError, match="step"):
        swept_volume(scene, spec, step=-1.0)
    empty = swept_volume(scene, GridSpec((100, 100, 100), 1.0, (4, 4, 4), 4))
    assert empty.density.sum() == 0 and np.all(np.isinf(empty.clearance)) and empty.meta["yarns"] == []


def test_step_follows_curvature_and_orientation_converges():
    """The default chord length is a quarter of the smallest curvature radius (at most a voxel), and
    the reference's fiber directions at a tight bend then agree with a much finer polyline's."""
    from clvox.evaluation.accuracy import matrix_scene, matrix_spec

    scene = matrix_scene("hairpin")
    spec = GridSpec((20, 16, 24), 1.0, (28, 32, 16), 8)  # the bend
    auto = swept_volume(scene, spec, supersample=2)
    fine = swept_volume(scene, spec, supersample=2, step=0.1)
    assert 0.125 <= auto.meta["step"] < 0.5
    assert swept_volume(straight((1, 0, 0)), spec, supersample=1).meta["step"] == 1.0
    m = auto.support > 0
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(auto.orientation() * fine.orientation(), -1)), 0, 1)))[m]
    assert np.percentile(ang, 95) < 2.0
    assert np.abs(auto.coverage - fine.coverage).sum() < 0.01 * fine.coverage.sum()
