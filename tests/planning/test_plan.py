"""clvox.plan: footprint maths, frustum cropping, budget handling, and a hole-free voxelization."""
import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import clvox
from clvox.errors import InputError, MemoryBudgetError
from clvox.planning import SPACING_RATIO, _Cloud, frustum_planes
from clvox.voxelizer import allocated_blocks
from clvox.resampling.common import catmull_rom, segment_quads


def straight_yarn(x0=-1.0, x1=1.0, radius=0.05, z=0.0):
    return clvox.Scene([np.array([[x0, 0.0, z], [x1, 0.0, z]])], radius=radius)


def weave():
    return clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=4.0)


def top_camera(height=5.0, w=128, h=96, fov=40.0):
    return clvox.Camera.look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov, w, h)


# -- footprint --------------------------------------------------------------------------------


def test_voxel_size_is_the_pixel_footprint_at_the_nearest_cloth(runtime):
    scene, cam = straight_yarn(), top_camera()
    p = clvox.plan(scene, cam, device=runtime)
    expect = p.nearest * 2 * math.tan(math.radians(40.0) / 2) / 96
    assert p.footprint == pytest.approx(expect, rel=1e-12)
    # the nearest cloth: the yarn at depth 5, less its slices' reach (sqrt(2) r + the sample gap)
    assert 5.0 - 0.2 < p.nearest <= 5.0 - math.sqrt(2) * 0.05
    assert p.voxel_size == pytest.approx(p.footprint)
    assert p.spacing == pytest.approx(SPACING_RATIO * p.voxel_size)
    final = clvox.plan(scene, cam, quality="final", device=runtime)
    assert final.voxel_size == pytest.approx(p.footprint / 2)
    far = clvox.plan(scene, top_camera(height=10.0), device=runtime)
    assert far.footprint / p.footprint == pytest.approx((10.0 - 5.0 + p.nearest) / p.nearest, rel=1e-9)


def test_orthographic_footprint_and_radius_cap(runtime):
    cam = clvox.Camera.orthographic((0, 0, 5), (0, 0, 0), (0, 1, 0), ortho_height=2.4, width=64, height=48)
    p = clvox.plan(straight_yarn(), cam, device=runtime)
    assert p.nearest is None and p.footprint == pytest.approx(2.4 / 48)
    assert p.voxel_size == pytest.approx(0.05)  # 2.4 / 48 = 0.05 = the radius: not capped yet
    thin = clvox.plan(straight_yarn(radius=0.01), cam, device=runtime)
    assert thin.voxel_size == pytest.approx(0.01)
    assert any("capped at the smallest yarn radius" in n for n in thin.notes)


def test_camera_that_sees_no_cloth_is_an_input_error(runtime):
    away = clvox.Camera.look_at((0, 0, 5), (0, 0, 10), (0, 1, 0))
    with pytest.raises(InputError, match="sees none of the cloth"):
        clvox.plan(straight_yarn(), away, device=runtime)


def test_default_camera_frames_the_cloth(runtime):
    p = clvox.plan(weave(), None, device=runtime)
    lo, hi = weave().bounds()
    assert np.all(np.asarray(p.bounds[0]) <= lo) and np.all(np.asarray(p.bounds[1]) >= hi)
    assert "whole cloth is in view" in p.table()


# -- frustum ----------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(eye=st.tuples(*[st.floats(-5, 5)] * 3), target=st.tuples(*[st.floats(-1, 1)] * 3),
       fov=st.floats(10, 120), w=st.integers(8, 64), h=st.integers(8, 64), ortho=st.booleans(),
       seed=st.integers(0, 2**16))
def test_frustum_planes_agree_with_projection(eye, target, fov, w, h, ortho, seed):
    if np.linalg.norm(np.subtract(target, eye)) < 0.5:
        return
    kw = dict(width=w, height=h, near=0.1, far=20.0)
    up = (0.0, 0.0, 1.0) if abs(np.subtract(target, eye)[2]) < 0.9 * np.linalg.norm(np.subtract(target, eye)) \
        else (0.0, 1.0, 0.0)
    cam = (clvox.Camera.orthographic(eye, target, up, ortho_height=3.0, **kw) if ortho
           else clvox.Camera.look_at(eye, target, up, fov, **kw))
    pts = np.random.default_rng(seed).uniform(-8, 8, (400, 3))
    normals, offsets = frustum_planes(cam)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    d = pts @ normals.T - offsets
    px, z = cam.project(pts)
    with np.errstate(invalid="ignore"):
        inside = (z >= cam.near) & (z <= cam.far) & (px[:, 0] >= 0) & (px[:, 0] <= w) & (px[:, 1] >= 0) \
            & (px[:, 1] <= h)
    clear = np.min(np.abs(d), axis=1) > 1e-6
    assert np.array_equal(np.all(d >= 0, axis=1)[clear], inside[clear])


@settings(max_examples=30, deadline=None)
@given(eye=st.tuples(*[st.floats(-6, 6)] * 3), fov=st.floats(5, 120), ortho=st.booleans(), seed=st.integers(0, 2**31))
def test_near_frustum_tests_segments_as_their_samples(eye, fov, ortho, seed):
    """The per-segment balls only decide what the sample-by-sample test would."""
    rng = np.random.default_rng(seed)
    scene = clvox.Scene([np.cumsum(rng.normal(size=(6, 3)), axis=0) for _ in range(4)], radius=0.1)
    target = rng.normal(size=3)
    view = np.asarray(eye) - target
    assume(np.linalg.norm(np.cross(view, (0, 0, 1))) > 1e-3 * max(1.0, np.linalg.norm(view)))
    cam = (clvox.Camera.orthographic(eye, target, (0, 0, 1), 2.0, 64, 48) if ortho else
           clvox.Camera.look_at(eye, target, (0, 0, 1), fov, 64, 48))
    cloud = _Cloud(scene)
    normals, offsets = frustum_planes(cam)
    brute = np.all(cloud.points @ normals.T - offsets >= -cloud.reach[:, None], axis=1)
    np.testing.assert_array_equal(cloud.near_frustum((normals, offsets)), brute)


def test_bounds_cropped_to_the_view_keep_everything_visible(runtime):
    scene = clvox.Scene([np.array([[-50.0, 0.0, 0.0], [-20.0, 0.5, 0.1], [0.0, 0.0, 0.0], [20.0, -0.5, -0.1],
                                   [50.0, 0.0, 0.0]])], radius=0.2)
    cam = clvox.Camera.look_at((0.0, -3.0, 2.0), (0.0, 0.0, 0.0), (0, 0, 1), 30, 80, 60)
    p = clvox.plan(scene, cam, device=runtime)
    lo, hi = (np.asarray(b) for b in p.bounds)
    assert hi[0] - lo[0] < 20  # of the yarn's 100 units
    assert "cropped" in p.table()
    # every point of the tube that the camera sees lies inside the bounds
    quads, _ = segment_quads(scene)
    t = np.linspace(0, 1, 400)
    line = catmull_rom(quads, np.broadcast_to(t, (len(quads), len(t)))).reshape(-1, 3)
    rng = np.random.default_rng(0)
    offs = rng.normal(size=(len(line), 8, 3))
    offs *= 0.2 * rng.uniform(0, 1, (len(line), 8, 1)) / np.linalg.norm(offs, axis=2, keepdims=True)
    surface = (line[:, None, :] + offs).reshape(-1, 3)
    px, z = cam.project(surface)
    seen = (z > cam.near) & (px[:, 0] >= 0) & (px[:, 0] <= 80) & (px[:, 1] >= 0) & (px[:, 1] <= 60)
    assert seen.sum() > 100
    assert np.all((surface[seen] >= lo) & (surface[seen] <= hi))


# -- budget -----------------------------------------------------------------------------------


def test_plan_memory_is_what_the_voxelizer_allocates(runtime):
    scene = weave()
    cam = clvox.Camera.framing(*scene.bounds(), width=96, height=72)
    p = clvox.plan(scene, cam, device=runtime)
    grid = clvox.voxelize(scene, **p.voxelize_args(), device=runtime)
    assert grid.spec == p.spec() and grid.shape == p.shape
    assert grid.meta["blocks_allocated"] == p.blocks
    assert grid.n_blocks <= p.blocks


@pytest.mark.parametrize("budget_share", [None, 6], ids=["fits", "coarsened"])
def test_kept_slices_and_occupancy_are_voxelized_alike(runtime, budget_share):
    """plan(keep=True): its slices are handed over once, their occupancy of the planned grid is
    taken by voxelize (no stage 1 again), and the grid is the one of a plan that kept nothing."""
    scene = weave()
    cam = clvox.Camera.framing(*scene.bounds(), width=96, height=72)
    budget = None if budget_share is None else clvox.plan(scene, cam, device=runtime).memory // budget_share
    kept = clvox.plan(scene, cam, memory_budget=budget, device=runtime, keep=True)
    plain = clvox.plan(scene, cam, memory_budget=budget, device=runtime)
    assert kept == plain and kept.to_dict() == plain.to_dict()
    assert (kept.coarsened > 1.05) == (budget_share is not None)
    assert kept.make_slices(weave(), device=runtime).memo == {}  # another scene: new slices
    slices = kept.make_slices(scene, device=runtime)
    assert len(slices) == kept.n_slices and len(slices.memo) == 1  # the chosen block size's occupancy alone
    assert kept.make_slices(scene, device=runtime) is not slices  # handed over once
    grid = clvox.voxelize(slices, **kept.voxelize_args(), device=runtime)
    assert grid.meta["occupancy_kept"] and slices.memo == {}
    ref = clvox.voxelize(plain.make_slices(scene, device=runtime), **plain.voxelize_args(), device=runtime)
    assert not ref.meta["occupancy_kept"] and ref.meta["blocks_allocated"] == grid.meta["blocks_allocated"]
    np.testing.assert_array_equal(grid.page_table, ref.page_table)
    for name in ref.fields:
        assert grid.fields[name].tobytes() == ref.fields[name].tobytes(), name


def test_kept_occupancy_of_another_grid_is_not_taken(runtime):
    scene = weave()
    p = clvox.plan(scene, None, device=runtime, keep=True)
    slices = p.make_slices(scene, device=runtime)
    grid = clvox.voxelize(slices, **{**p.voxelize_args(), "voxel_size": p.voxel_size * 1.5}, device=runtime)
    assert not grid.meta["occupancy_kept"] and len(slices.memo) == 1
    clvox.voxelizer.release_kept(slices)
    assert slices.memo == {}


@pytest.mark.slow
def test_small_budget_coarsens_and_fits(runtime):
    scene = weave()
    cam = clvox.Camera.framing(*scene.bounds(), width=320, height=240)
    free = clvox.plan(scene, cam, quality="final", device=runtime)
    budget = free.memory // 6
    p = clvox.plan(scene, cam, quality="final", memory_budget=budget, device=runtime)
    assert p.coarsened > 1.2 and p.voxel_size == pytest.approx(free.voxel_size * p.coarsened)
    assert p.memory <= budget and p.memory_budget == budget
    assert any("coarsened" in n for n in p.notes) and "coarsened" in p.table()
    grid = clvox.voxelize(scene, **p.voxelize_args(), device=runtime)  # raises if over the budget
    assert grid.meta["blocks_allocated"] == p.blocks
    with pytest.raises(MemoryBudgetError, match="more than the memory budget"):
        clvox.plan(scene, cam, voxel_size=free.voxel_size, memory_budget=budget, device=runtime)
    with pytest.raises(MemoryBudgetError, match="no voxel size fits"):
        clvox.plan(scene, cam, memory_budget=1000, device=runtime)
    with pytest.raises(InputError, match="memory_budget"):
        clvox.plan(scene, cam, memory_budget=-5, device=runtime)


def test_given_voxel_size_is_kept(runtime):
    p = clvox.plan(weave(), None, voxel_size=0.07, device=runtime)
    assert p.voxel_size == 0.07 and p.voxel_size_given and p.coarsened == 1.0
    assert p.table().startswith("quality          voxel size given")
    with pytest.raises(InputError, match="voxel_size"):
        clvox.plan(weave(), None, voxel_size=0.0, device=runtime)


def test_table_and_dict(runtime):
    p = clvox.plan(weave(), None, device=runtime)
    text = str(p)
    for label in ("voxel size", "voxels", "blocks", "memory", "slices", "slice spacing", "bounds", "why:"):
        assert label in text
    d = json.loads(json.dumps(p.to_dict()))
    assert d["voxel_size"] == p.voxel_size and d["n_slices"] == p.n_slices


def test_plan_of_frames_is_one_grid_for_all(runtime):
    a = straight_yarn(-1, 1)
    b = straight_yarn(-0.5, 1.5, z=0.5)
    cam = top_camera(height=6.0)
    pa, pb = clvox.plan(a, cam, device=runtime), clvox.plan(b, cam, device=runtime)
    both = clvox.plan([a, b], cam, device=runtime)
    assert both.frames == 2 and both.voxel_size == pytest.approx(min(pa.voxel_size, pb.voxel_size))
    assert np.allclose(both.bounds[0], np.minimum(pa.bounds[0], pb.bounds[0]))
    assert np.allclose(both.bounds[1], np.maximum(pa.bounds[1], pb.bounds[1]))
    assert both.n_slices >= max(pa.n_slices, pb.n_slices) * 0.99


# -- voxelize(spacing=) -----------------------------------------------------------------------


def test_voxelize_spacing_resamples_scenes_and_refuses_coarse_slices(runtime):
    scene = straight_yarn(radius=0.2)
    g = clvox.voxelize(scene, 0.05, spacing=0.02, device=runtime)
    assert g.meta["slices"] == len(clvox.make_slices(scene, spacing=0.02))
    coarse = clvox.make_slices(scene, spacing=0.1, device=runtime)
    with pytest.raises(InputError, match="resample"):
        clvox.voxelize(coarse, 0.05, spacing=0.02, device=runtime)


# -- no holes ---------------------------------------------------------------------------------


def core_holes(scene, grid) -> tuple[int, int]:
    """(holes, core voxels): voxels within radius - h of a centerline whose density is 0."""
    quads, seg_yarn = segment_quads(scene)
    t = np.linspace(0, 1, 64, endpoint=False)
    h = grid.voxel_size
    nx, ny, nz = grid.shape
    dist = np.full((nz, ny, nx), np.inf)
    r = float(scene.radius.min())
    reach = int(np.ceil(r / h)) + 1
    lo = grid.spec.lo
    for q in range(len(quads)):
        for p in catmull_rom(quads[q:q + 1], t[None])[0]:
            i, j, k = np.floor((p - lo) / h).astype(int)
            sl = tuple(slice(max(0, c - reach), min(n, c + reach + 1)) for c, n in ((k, nz), (j, ny), (i, nx)))
            zs, ys, xs = (lo[a] + (np.arange(s.start, s.stop) + 0.5) * h for a, s in zip((2, 1, 0), sl))
            d = np.sqrt((zs[:, None, None] - p[2]) ** 2 + (ys[None, :, None] - p[1]) ** 2
                        + (xs[None, None, :] - p[0]) ** 2)
            dist[sl] = np.minimum(dist[sl], d)
    # the open ends of the weave's yarns are not core
    x, y, _ = grid.spec.voxel_centers()
    inner = (x[None, None, :] > r + h) & (x[None, None, :] < 2 - r - h) & (y[None, :, None] > r + h) \
        & (y[None, :, None] < 2 - r - h)
    core = (dist <= r - h) & inner
    return int(np.count_nonzero(core & (grid.dense("density") <= 0))), int(np.count_nonzero(core))


def test_planned_voxelization_of_a_weave_has_no_holes(runtime):
    scene = clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=4.0, profile=clvox.SliceProfile.disc(64))
    cam = clvox.Camera.look_at((1.0, -2.0, 4.0), (1.0, 1.0, 0.0), (0, 0, 1), 40, 48, 36)
    p = clvox.plan(scene, cam, quality="final", device=runtime)
    assert 3 < 0.25 / p.voxel_size < 12  # a few voxels per radius: holes would show
    grid = clvox.voxelize(scene, **p.voxelize_args(), device=runtime)
    holes, core = core_holes(scene, grid)
    assert core > 5000 and holes == 0
    # the check can fail: slices 1.5 voxels apart leave holes
    sparse = clvox.voxelize(scene, p.voxel_size, block_size=p.block_size, bounds=p.bounds,
                            spacing=1.5 * p.voxel_size, device=runtime)
    assert core_holes(scene, sparse)[0] > 0.01 * core


def test_allocation_nests_so_larger_blocks_can_be_skipped(runtime):
    """The plan skips block sizes by this property: a larger block size allocates at least the voxels."""
    d = np.array([1.0, 1.0, 0.3]) / np.linalg.norm([1.0, 1.0, 0.3])
    scenes = [weave(), clvox.Scene([np.stack([-2 * d, 2 * d])], radius=0.2, twist=5.0)]
    for scene in scenes:
        for h in (0.05, 0.021):
            slices = clvox.make_slices(scene, spacing=SPACING_RATIO * h, device=runtime)
            lo, hi = slices.bounds()
            specs = [clvox.GridSpec.from_bounds(lo, hi, h, b, 0) for b in (8, 16, 32, 64)]
            voxels = [n * s.block_size**3 for n, s in
                      zip(allocated_blocks(slices, specs, device=runtime), specs)]
            assert voxels == sorted(voxels)
