"""clvox.voxelize: OpenCL against the numpy reference, sparse against dense, budgets, bounds, errors."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import clvox
from clvox import DeviceError, GridSpec, InputError, MemoryBudgetError, SliceProfile, Slices, voxelize
from clvox.types.grid import compaction_order
from clvox.types.raster import RasterSettings
from clvox.voxelizer import HOLE_FREE_RATIO, SPACING_RATIO, memory_estimate, opencl as vox_opencl
from clvox.voxelizer.auto import BLOCK_SIZES
from clvox.voxelizer.numpy import occupancy as np_occupancy
from clvox.voxelizer.opencl import OpenCLEngine

DENSITIES = ("coverage", "last", "max", "mean")
#: These tests check the rasterization rules on synthetic or coarse slices, not the hole-free spacing
#: (test_*spacing* below do): they accept slices this far apart.
LOOSE = dict(spacing=1.0)
COUNTS = ("fragments", "fragments_composed", "fragments_lost", "blocks_allocated", "blocks_kept", "pixels",
          "slices_rasterized", "fixed_point_bits", "max_hits")


def gradient_profile(res=16):
    """Density rising along u (so different texels give different densities), albedo varying too."""
    u = (np.arange(res) + 0.5) / res
    dens = np.broadcast_to(u[None, :], (res, res)).copy()
    dens[:, 0] = 0.0  # a column of empty texels: fragments there are discarded
    alb = np.stack([np.broadcast_to(u[None, :], (res, res)), np.broadcast_to(u[:, None], (res, res)),
                    np.full((res, res), 0.5)], -1)
    return SliceProfile(dens, alb)


def random_frames(rng, n):
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    f = np.transpose(q, (0, 2, 1)).copy()
    flip = np.linalg.det(f) < 0
    f[flip, 0] *= -1
    return f


def random_slices(rng, n=40, box=1.0, rmin=0.03, rmax=0.25, profile=None):
    return Slices.from_arrays(rng.uniform(0, box, (n, 3)), random_frames(rng, n), yarn=np.arange(n) % 3,
                              radius=rng.uniform(rmin, rmax, n), alpha=rng.uniform(-0.5, 0.5, n),
                              spacing=rng.uniform(0.01, 0.1, n), profile=profile or gradient_profile(),
                              yarn_color=[[1, 0.5, 0.25], [0.2, 0.9, 1], [1, 1, 1]])


@pytest.fixture(scope="module")
def weave():
    scene = clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=6.0, profile=gradient_profile(32),
                                       warp_color=(0.9, 0.2, 0.2))
    return clvox.make_slices(scene, samples_per_segment=6, backend="numpy")


@pytest.fixture(scope="module")
def scattered():
    return random_slices(np.random.default_rng(7))


def assert_same(g, r):
    """OpenCL and numpy grids agree: bit for bit, moments within one fixed-point step."""
    assert g.spec == r.spec
    np.testing.assert_array_equal(g.page_table, r.page_table)
    for name in ("density", "albedo", "hits"):
        np.testing.assert_array_equal(g.fields[name], r.fields[name], err_msg=name)
        assert g.fields[name].dtype == r.fields[name].dtype
    step = 2.0 ** -g.meta["fixed_point_bits"]
    np.testing.assert_allclose(g.fields["moments"], r.fields["moments"], rtol=0, atol=step + 1e-6)
    for k in COUNTS:
        assert g.meta[k] == r.meta[k], k
    assert g.meta["fragments_lost"] == 0


@pytest.mark.parametrize("msaa", [1, 2, 4, 8, 16])
@pytest.mark.parametrize("interpolation", ["center", "centroid", "sample"])
def test_matches_reference(weave, runtime, msaa, interpolation):
    kw = dict(block_size=8, msaa=msaa, interpolation=interpolation, **LOOSE)
    g = voxelize(weave, 0.06, device=runtime, **kw)
    r = voxelize(weave, 0.06, backend="numpy", **kw)
    assert g.n_blocks > 0 and g.meta["fragments_composed"] > 0 and g.meta["rules"] == "nvidia"
    assert_same(g, r)


def test_rule_sets_change_the_grid_only_through_their_rules(weave, runtime):
    """At 4x the two rule sets hold the same rules (different kernel builds), so the same grid."""
    kw = dict(block_size=8, msaa=4, interpolation="centroid", device=runtime, **LOOSE)
    a, b = voxelize(weave, 0.06, rules="mesa", **kw), voxelize(weave, 0.06, rules="nvidia", **kw)
    assert (a.meta["rules"], b.meta["rules"]) == ("mesa", "nvidia")
    assert_same(a, b)


@pytest.mark.parametrize("density", DENSITIES)
@pytest.mark.parametrize("axes", ["xyz", "dominant", "zx"])
def test_matches_reference_modes(scattered, runtime, density, axes):
    kw = dict(block_size=4, voxel_size=0.04, msaa=4, density=density, axes=axes, **LOOSE)
    assert_same(voxelize(scattered, device=runtime, **kw), voxelize(scattered, backend="numpy", **kw))


def test_matches_reference_raster_scale(scattered, runtime):
    for density in ("mean", "coverage"):
        kw = dict(block_size=8, voxel_size=0.05, msaa=4, raster_scale=3, interpolation="centroid", density=density,
                  **LOOSE)
        assert_same(voxelize(scattered, device=runtime, **kw), voxelize(scattered, backend="numpy", **kw))


@pytest.mark.parametrize("interpolation", ["center", "centroid", "sample"])
def test_coverage_matches_reference_on_bent_yarns(runtime, interpolation):
    """density="coverage" on a closed, bending yarn (curvature from the neighbouring slices, the
    wrap of the loop one-sided) and on a subset of its slices with gaps: bit for bit the reference."""
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    scene = clvox.Scene([np.stack([0.3 * np.cos(t), 0.3 * np.sin(t), 0.1 * np.sin(2 * t)], 1)], radius=0.06,
                        closed=True, profile=gradient_profile())
    sl = clvox.make_slices(scene, spacing=0.012, device=runtime)
    gappy = sl.select(np.arange(len(sl)) % 7 != 3)
    for slices in (sl, gappy):
        kw = dict(voxel_size=0.03, block_size=8, msaa=8, interpolation=interpolation, **LOOSE)
        assert_same(voxelize(slices, device=runtime, **kw), voxelize(slices, backend="numpy", **kw))


def test_matches_reference_raster_scale_samples(scattered, runtime):
    """Per-sample fragments at raster scale 3: each carries one sample of a pixel of a ninth of a voxel face."""
    kw = dict(block_size=8, voxel_size=0.05, msaa=4, raster_scale=3, interpolation="sample", density="coverage",
              **LOOSE)
    assert_same(voxelize(scattered, device=runtime, **kw), voxelize(scattered, backend="numpy", **kw))


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 4, 16]), st.sampled_from(["center", "sample"]),
       st.sampled_from(["max", "coverage"]))
def test_random_slices_match_and_lose_nothing(runtime, seed, msaa, interpolation, density):
    """Random sizes (sub-voxel to several voxels) and orientations, random placement in the grid."""
    rng = np.random.default_rng(seed)
    sl = random_slices(rng, n=12, rmin=0.01, rmax=0.4)
    kw = dict(voxel_size=0.05, block_size=4, msaa=msaa, interpolation=interpolation, density=density, **LOOSE)
    g = voxelize(sl, device=runtime, **kw)
    assert_same(g, voxelize(sl, backend="numpy", **kw))


def test_occupancy_flags_match_reference(scattered, runtime):
    st_ = RasterSettings(msaa=8)
    lo, hi = scattered.bounds()
    spec = GridSpec.from_bounds(lo, hi, 0.03, 4, 1)
    eng = OpenCLEngine(scattered, st_, runtime)
    occ = eng.occupancy(spec)
    flags = eng.lz.read(occ["flags"], np.uint32, occ["cells"])
    ref_flags, ref_counts, live = np_occupancy(scattered, spec, st_)
    np.testing.assert_array_equal(flags.reshape(ref_flags.shape).astype(bool), ref_flags)
    counts = eng.pixel_counts()
    for p in range(3):
        np.testing.assert_array_equal(counts[p], ref_counts[p])
    assert occ["live"] == live.sum() and occ["n_blocks"] == ref_flags.sum()


@pytest.mark.parametrize("density", DENSITIES)
def test_page_table_equals_dense_single_block(weave, runtime, density):
    kw = dict(voxel_size=0.06, msaa=8, density=density, device=runtime, **LOOSE)
    sparse = voxelize(weave, block_size=4, **kw)
    dense = voxelize(weave, block_size=64, **kw)
    assert dense.page_table.size == 1 and sparse.page_table.size > 100
    assert sparse.n_blocks < sparse.page_table.size and sparse.meta["fragments_lost"] == 0
    for name in ("density", "albedo", "moments", "hits"):
        a, b = sparse.dense(name), dense.dense(name)
        assert a.tobytes() == b.tobytes(), name
    assert sparse.meta["fragments_composed"] == dense.meta["fragments_composed"]


@pytest.mark.parametrize("density", DENSITIES)
def test_runs_are_bit_identical(scattered, runtime, density):
    kw = dict(voxel_size=0.03, block_size=8, msaa=16, interpolation="sample", density=density, device=runtime,
              **LOOSE)
    a, b = voxelize(scattered, **kw), voxelize(scattered, **kw)
    for name in a.fields:
        assert a.fields[name].tobytes() == b.fields[name].tobytes(), name


def test_copy_back_path_equals_shared_memory_path(weave, runtime, monkeypatch):
    # multisampled "center" over-allocates (extrapolation), so compaction has blocks to drop
    kw = dict(voxel_size=0.06, block_size=8, msaa=4, interpolation="center", device=runtime, **LOOSE)
    shared = voxelize(weave, **kw)
    monkeypatch.setattr(vox_opencl, "host_shares_memory", lambda rt: False)
    copied = voxelize(weave, **kw)
    assert shared.n_blocks < shared.meta["blocks_allocated"]  # some blocks were compacted away
    np.testing.assert_array_equal(shared.page_table, copied.page_table)
    for name in shared.fields:
        assert shared.fields[name].tobytes() == copied.fields[name].tobytes(), name


def test_last_takes_the_latest_slice(runtime):
    """Two coincident slices, the second turned by 180 degrees: where both hit, "last" keeps the
    second's densities and "max" the larger of each pair."""
    f = np.array([[[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]], np.float32)
    both = Slices.from_arrays([[0.5, 0.5, 0.5]] * 2, f, radius=0.3, spacing=0.05, profile=gradient_profile())
    kw = dict(voxel_size=0.05, block_size=8, msaa=4, axes="z", device=runtime, **LOOSE)
    second = both.select([1])
    g_last = voxelize(both, density="last", **kw)
    g_max = voxelize(both, density="max", **kw)
    inset = (g_last.spec.lo + 0.025, g_last.spec.hi - 0.025)
    g_second = voxelize(second, density="last", bounds=inset, **kw)
    assert g_second.spec == g_last.spec
    hit2 = g_second.dense("hits") > 0
    np.testing.assert_array_equal(g_last.dense("density")[hit2], g_second.dense("density")[hit2])
    assert (g_max.dense("density")[hit2] >= g_last.dense("density")[hit2]).all()
    assert (g_max.dense("density")[hit2] > g_last.dense("density")[hit2]).any()


def test_edge_on_slice_gives_nothing_in_that_pass(runtime):
    # normal along x: the square lies in the plane x = 0.5, a line in the y and z passes
    frame = np.array([[[0, 1, 0], [0, 0, 1], [1, 0, 0]]], np.float32)
    sl = Slices.from_arrays([[0.5, 0.5, 0.5]], frame, radius=0.3, spacing=0.05, profile=SliceProfile.disc(16))
    box = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    for axes, some in (("x", True), ("y", False), ("z", False), ("yz", False)):
        for backend in ("opencl", "numpy"):
            g = voxelize(sl, 0.05, block_size=8, msaa=8, axes=axes, bounds=box, backend=backend, device=runtime,
                         **LOOSE)
            assert (g.meta["fragments"] > 0) == some, (axes, backend)
            assert (g.n_blocks > 0) == some


def test_straight_yarn_orientation(runtime):
    scene = clvox.generate.single_yarn((1, 0, 0), length=2.0, n_points=3, radius=0.2)
    g = voxelize(scene, 0.05, block_size=16, device=runtime)
    hit = g.dense("hits") > 0
    m = g.dense("moments")[hit]
    np.testing.assert_allclose(m[:, 0], 1.0, atol=1e-4)
    np.testing.assert_allclose(np.abs(g.dense("orientation")[hit][:, 0]), 1.0, atol=1e-4)
    assert g.meta["msaa"] == 8 and g.meta["interpolation"] == "centroid" and g.meta["axes"] == "xyz"


def test_fixed_point_bits_drop_when_a_voxel_overflows(runtime):
    """Many coincident tiny slices at raster_scale 8 with per-sample fragments: more than the 65535
    fragments a voxel holds with 16 fraction bits, so the sums are redone with fewer."""
    n = 120
    f = np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3))
    sl = Slices.from_arrays(np.full((n, 3), 0.525), f, radius=0.024, spacing=0.05, profile=gradient_profile(4))
    for density in ("mean", "coverage"):
        kw = dict(voxel_size=0.05, block_size=4, msaa=16, interpolation="sample", raster_scale=8, density=density,
                  **LOOSE)
        g = voxelize(sl, device=runtime, **kw)
        assert g.meta["max_hits"] > 65535 and g.meta["fixed_point_bits"] < 16
        assert_same(g, voxelize(sl, backend="numpy", **kw))


def test_memory_budget_error_names_the_bytes(weave, runtime):
    g = voxelize(weave, 0.06, block_size=8, device=runtime, **LOOSE)
    est = memory_estimate(g.spec, g.meta["blocks_allocated"], len(weave), RasterSettings(),
                                  weave.profile.shape, len(weave.yarn_color))
    with pytest.raises(MemoryBudgetError) as err:
        voxelize(weave, 0.06, block_size=8, memory_budget=est.total - 1, device=runtime, chunked=False, **LOOSE)
    text = str(err.value)
    assert f"needs {est.total} bytes" in text and f"memory_budget is {est.total - 1} bytes" in text
    assert "block pool" in text
    ok = voxelize(weave, 0.06, block_size=8, memory_budget=est.total, device=runtime, **LOOSE)
    assert ok.fields["density"].tobytes() == g.fields["density"].tobytes() and "chunks" not in ok.meta
    chunked = voxelize(weave, 0.06, block_size=8, memory_budget=est.total - 1, device=runtime, **LOOSE)  # in chunks
    assert chunked.meta["chunks"] >= 1 and chunked.fields["density"].tobytes() == g.fields["density"].tobytes()


def test_device_limits_raise_instead_of_crashing(weave, runtime, monkeypatch):
    real = OpenCLEngine.__init__

    def small_device(self, *a, **k):
        real(self, *a, **k)
        self.limits = (self.limits[0], self.limits[1], 4096)

    monkeypatch.setattr(OpenCLEngine, "__init__", small_device)
    with pytest.raises(MemoryBudgetError, match="allocates at most 4096 bytes"):
        voxelize(weave, 0.06, block_size=8, device=runtime, **LOOSE)


@pytest.mark.parametrize("block_size", [16, None])
def test_automatic_sizing_fits_the_budget(weave, runtime, block_size):
    budget = 24 * 2**20
    g = voxelize(weave, None, block_size=block_size, memory_budget=budget, device=runtime, **LOOSE)
    s = RasterSettings()

    def need(spec):
        n = int(np_occupancy(weave, spec, s)[0].sum())
        return memory_estimate(spec, n, len(weave), s, weave.profile.shape, len(weave.yarn_color)).total

    assert need(g.spec) <= budget and g.n_blocks > 0
    lo, hi = weave.bounds()
    finer = GridSpec.from_bounds(lo, hi, g.voxel_size / 1.03, g.block_size, 1)
    assert need(finer) > budget
    if block_size is None:
        assert g.block_size in BLOCK_SIZES


def test_automatic_sizing_needs_a_budget(weave):
    with pytest.raises(InputError, match="voxel_size=None .* needs a memory_budget"):
        voxelize(weave, None)


def test_bounds_cull_slices(runtime):
    rng = np.random.default_rng(3)
    a = random_slices(rng, n=20, box=0.5, profile=gradient_profile())
    far = Slices.from_arrays(a.centers + np.float32(5.0), a.frames, radius=a.radius, alpha=a.alpha,
                             spacing=a.spacing, profile=a.profile)
    both = Slices.from_arrays(np.concatenate([a.centers, far.centers]), np.concatenate([a.frames, far.frames]),
                              radius=np.concatenate([a.radius, a.radius]), alpha=np.concatenate([a.alpha, a.alpha]),
                              spacing=np.concatenate([a.spacing, a.spacing]), yarn=np.concatenate([a.yarn, a.yarn]),
                              profile=a.profile, yarn_color=a.yarn_color)
    box = ((-0.5, -0.5, -0.5), (1.0, 1.0, 1.0))
    for msaa, interp in ((8, "center"), (4, "centroid")):
        kw = dict(voxel_size=0.04, block_size=8, msaa=msaa, interpolation=interp, density="max", bounds=box,
                  device=runtime, **LOOSE)
        g = voxelize(both, **kw)
        only = voxelize(a, **kw)
        assert g.meta["slices"] == 40 and g.meta["slices_rasterized"] == only.meta["slices_rasterized"] <= 20
        assert g.meta["pixels"] == only.meta["pixels"]
        for name in g.fields:
            assert g.fields[name].tobytes() == only.fields[name].tobytes()
        assert np.all(g.spec.lo <= box[0]) and np.all(g.spec.lo > np.asarray(box[0]) - 0.04)  # snapped to h


def test_nothing_to_voxelize_gives_an_empty_grid(runtime):
    empty = Slices.from_arrays(np.zeros((0, 3)), np.zeros((0, 3, 3)))
    for backend in ("opencl", "numpy"):
        g = voxelize(empty, 0.1, backend=backend, device=runtime)  # no slices: no spacing to check
        assert g.n_blocks == 0 and g.meta["fragments"] == 0 and g.meta["slices"] == 0
        assert g.dense("density").sum() == 0 and g.meta["notes"] == ["the grid is empty: no fragment landed in it"]
    sl = random_slices(np.random.default_rng(0), n=5)
    g = voxelize(sl, 0.05, bounds=((10, 10, 10), (11, 11, 11)), device=runtime, **LOOSE)
    assert g.n_blocks == 0 and g.meta["slices_rasterized"] == 0 and g.meta["pixels"] == 0


def test_scene_input_and_save_load(tmp_path, runtime):
    scene = clvox.generate.plain_weave(2, 2, spacing=1.0, radius=0.25)
    g = voxelize(scene, 0.1, block_size=8, device=runtime)
    assert g.meta["slices"] == len(clvox.make_slices(scene, spacing=0.045)) and g.n_blocks > 0
    g.save(tmp_path / "g.npz")
    h = clvox.SparseGrid.load(tmp_path / "g.npz")
    assert h.meta["density_mode"] == "coverage" and h.meta["fragments"] == g.meta["fragments"]
    np.testing.assert_array_equal(h.dense("density"), g.dense("density"))


@pytest.mark.parametrize("kw, err, match", [
    (dict(voxel_size=-1.0), InputError, "voxel_size must be a positive number"),
    (dict(voxel_size="big"), InputError, "voxel_size must be a positive number"),
    (dict(block_size=12), InputError, "block_size must be a power of two"),
    (dict(msaa=3), InputError, "msaa must be one of"),
    (dict(msaa=8, rules="mesa"), InputError, "rule set .mesa. .* offers 1, 4"),
    (dict(rules="amd"), InputError, "rules must be one of mesa, nvidia"),
    (dict(interpolation="flat"), InputError, "interpolation must be one of"),
    (dict(axes="xyzx"), InputError, "axes must be"),
    (dict(density="sum"), InputError, "density must be one of"),
    (dict(raster_scale=0), InputError, "raster_scale"),
    (dict(backend="cuda"), InputError, "backend must be one of opencl, numpy"),
    (dict(memory_budget=-3), InputError, r"memory_budget must be a positive number \(bytes\)"),
    (dict(bounds=((0, 0, 0), (1, 0, 1))), InputError, "bounds must have lo < hi"),
    (dict(bounds=((0, 0), (1, 1))), InputError, "bounds must be"),
    (dict(voxel_size=1e-9), InputError, "too fine|exceeds"),
])
def test_bad_arguments(weave, kw, err, match):
    args = dict(voxel_size=0.1, **LOOSE)
    args.update(kw)
    h = args.pop("voxel_size")
    with pytest.raises(err, match=match):
        voxelize(weave, h, **args)


def straight_core(g, radius: float, ends: float):
    """The hit counts of the voxels whose centre lies within radius - 1 voxel of the x axis line
    through (., 0.291, 0.419), at least ``ends`` from its ends (x in [0.137, 40.137])."""
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for n in g.shape[::-1]), indexing="ij")
    h, o = g.voxel_size, g.spec.origin
    wx, wy, wz = o[0] + x * h, o[1] + y * h, o[2] + z * h
    core = (np.hypot(wy - 0.291, wz - 0.419) <= radius - h) & (wx > 0.137 + ends) & (wx < 40.137 - ends)
    return g.dense("hits")[core]


def test_scene_is_resampled_at_the_voxel_size(runtime):
    """voxelize(scene, h) resamples at SPACING_RATIO h: the issue's straight yarn of radius 6 voxels
    (once a third of its core empty, in slabs) has no hole, whatever the yarn radius."""
    scene = clvox.Scene([np.array([[0.137, 0.291, 0.419], [40.137, 0.291, 0.419]])], radius=6.0)
    g = voxelize(scene, 1.0, device=runtime)
    assert g.meta["slices"] == len(clvox.make_slices(scene, spacing=SPACING_RATIO * 1.0))
    assert np.all(straight_core(g, 6.0, 2.0) > 0)
    part = next(iter(clvox.voxelize_chunks(scene, 1.0, device=runtime)))
    assert part.grid.meta["slices"] == g.meta["slices"]


def test_automatic_sizing_resamples_at_the_voxel_size_it_finds(runtime):
    """voxel_size=None with a Scene: the slices end up SPACING_RATIO of the voxel size chosen apart
    (the issue's radius-1 yarn under 16 MiB: once 64 % of its core empty), within the budget."""
    scene = clvox.Scene([np.array([[0.137, 0.291, 0.419], [40.137, 0.291, 0.419]])], radius=1.0)
    budget = 16 * 2**20
    g = voxelize(scene, None, memory_budget=budget, device=runtime)
    h = g.voxel_size
    assert g.meta["slices"] <= len(clvox.make_slices(scene, spacing=SPACING_RATIO * h / 1.1)) + 1
    assert g.meta["slices"] >= len(clvox.make_slices(scene, spacing=1.02 * SPACING_RATIO * h)) - 1
    assert np.all(straight_core(g, 1.0, 2 * h) > 0)
    sl = clvox.make_slices(scene, spacing=SPACING_RATIO * h, device=runtime)
    est = memory_estimate(g.spec, g.meta["blocks_allocated"], g.meta["slices"], RasterSettings())
    assert est.total <= budget and len(sl) > 0


def test_slices_too_far_apart_are_refused(runtime):
    """Slices further apart than HOLE_FREE_RATIO voxel: an error naming their spacing and the
    largest hole-free one; spacing= accepts them; voxel_size=None picks a size they suit."""
    scene = clvox.generate.single_yarn((1, 0.3, 0.2), length=3.0, n_points=3, radius=0.2)
    sl = clvox.make_slices(scene, device=runtime)  # a quarter radius apart: 0.05
    with pytest.raises(InputError, match=r"up to 0\.05\d* apart \(yarn 0; 1 voxel at voxel_size 0\.05\).*largest hole-free "
                                         r"spacing 0\.025 \(0\.5 voxel\).*spacing=0\.0225"):
        voxelize(sl, 0.05, device=runtime)
    assert voxelize(sl, 0.05, spacing=0.05, device=runtime).n_blocks > 0
    assert voxelize(sl, 0.1, device=runtime).n_blocks > 0  # 0.5 voxel apart at 0.1
    g = voxelize(sl, None, memory_budget=64 * 2**20, device=runtime)
    assert float(sl.spacing.max()) <= 1.05 * HOLE_FREE_RATIO * g.voxel_size


def test_bad_input_type():
    with pytest.raises(InputError, match="voxelize: scene_or_slices must be a clvox.Scene or clvox.Slices"):
        voxelize(np.zeros((3, 3)), 0.1)


def test_last_needs_64_bit_atomics(weave, runtime, monkeypatch):
    real = OpenCLEngine.__init__

    class NoInt64:
        def __init__(self, dev):
            self._dev = dev

        def __getattr__(self, k):
            if k == "extensions":
                return self._dev.extensions.replace("cl_khr_int64_extended_atomics", "")
            return getattr(self._dev, k)

    def init(self, slices, settings, device, **kw):
        rt = clvox.cl.get_runtime(device)
        monkeypatch.setattr(rt, "device", NoInt64(rt.device))
        real(self, slices, settings, rt, **kw)

    monkeypatch.setattr(OpenCLEngine, "__init__", init)
    with pytest.raises(DeviceError, match="density='last' needs 64-bit atomic max"):
        voxelize(weave, 0.1, density="last", device=runtime, **LOOSE)


def test_far_slices_with_huge_window_coordinates(runtime):
    """Slices so far outside the raster that their snapped coordinates saturate int32 (with extrapolation
    nothing is culled early) add nothing."""
    rng = np.random.default_rng(5)
    a = random_slices(rng, n=10)
    far = Slices.from_arrays(np.concatenate([a.centers, a.centers + np.float32(3e5)]),
                             np.concatenate([a.frames, a.frames]), radius=np.concatenate([a.radius, a.radius]),
                             alpha=np.concatenate([a.alpha, a.alpha]), spacing=np.concatenate([a.spacing, a.spacing]),
                             yarn=np.concatenate([a.yarn, a.yarn]), profile=a.profile, yarn_color=a.yarn_color)
    box = ((0, 0, 0), (1, 1, 1))
    kw = dict(voxel_size=0.02, block_size=8, msaa=8, density="max", bounds=box, **LOOSE)
    g = voxelize(far, device=runtime, **kw)
    assert g.meta["slices_rasterized"] == voxelize(a, device=runtime, **kw).meta["slices_rasterized"]
    assert_same(g, voxelize(far, backend="numpy", **kw))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.booleans(), max_size=40))
def test_compaction_order_moves_only_into_holes(kept):
    kept = np.array(kept, dtype=bool)
    order = compaction_order(kept)
    n = int(kept.sum())
    assert sorted(order.tolist()) == np.flatnonzero(kept).tolist()
    stay = kept[:n]
    np.testing.assert_array_equal(order[stay], np.flatnonzero(stay))
    assert np.all(order[~stay] >= n)
