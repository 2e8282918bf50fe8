"""Chunked voxelization (grids larger than a device) and several devices: bit-identical to one run."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import clvox
from clvox import GridSpec, InputError, MemoryBudgetError, Slices, SparseGrid, voxelize, voxelize_chunks
from clvox.types.grid import copy_blocks, iter_parts, load_parts
from clvox.types.raster import RasterSettings
from clvox.voxelizer import memory_estimate, opencl as vox_opencl
from clvox.voxelizer.chunks import bin_slices, run_parallel, split_blocks
from clvox.voxelizer.common import FOOTPRINT_BYTES
from clvox.voxelizer.numpy import occupancy as np_occupancy
from clvox.voxelizer.opencl import OpenCLEngine
from clvox.voxelizer.pages import aligned_zeros

from test_voxelize import LOOSE, gradient_profile, random_slices

SAME = ("fragments_composed", "fragments_lost", "blocks_allocated", "blocks_kept", "slices_rasterized",
        "fixed_point_bits", "max_hits")


@pytest.fixture(scope="module")
def weave():
    scene = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.25, twist=6.0, profile=gradient_profile(32))
    return clvox.make_slices(scene, samples_per_segment=6, backend="numpy")


def budget_for(grid, slices, fraction):
    """A memory budget that holds about ``fraction`` of ``grid``'s allocated blocks per chunk."""
    s = RasterSettings(grid.meta["msaa"], grid.meta["interpolation"], grid.meta["axes"], grid.meta["raster_scale"],
                       grid.meta["density_mode"])
    est = lambda n: memory_estimate(grid.spec, n, len(slices), s, slices.profile.shape,  # noqa: E731
                                            len(slices.yarn_color)).total
    n = max(1, int(grid.meta["blocks_allocated"] * fraction))
    return est(n) + len(slices) * len(s.pass_axes) * FOOTPRINT_BYTES


def assert_identical(chunked, whole):
    assert chunked.spec == whole.spec
    np.testing.assert_array_equal(chunked.page_table, whole.page_table)
    assert list(chunked.fields) == list(whole.fields)
    for name in whole.fields:
        assert chunked.fields[name].dtype == whole.fields[name].dtype
        assert chunked.fields[name].tobytes() == whole.fields[name].tobytes(), name
    for key in SAME:
        assert chunked.meta[key] == whole.meta[key], key
    assert chunked.meta["fragments_lost"] == 0
    assert chunked.meta["pixels_unchunked"] == whole.meta["pixels"]
    if chunked.meta["marking_pass"]:  # exact footprints: only slices with fragments in a chunk are rasterized
        assert chunked.meta["blocks_marked"] == whole.meta["blocks_kept"]
    else:
        assert chunked.meta["pixels"] >= whole.meta["pixels"] and chunked.meta["fragments"] >= whole.meta["fragments"]


@pytest.mark.parametrize("kw", [
    dict(density="last"),
    dict(density="coverage", msaa=8, interpolation="centroid"),
    dict(density="max", msaa=16, interpolation="sample"),
    dict(density="mean", msaa=4, interpolation="centroid", raster_scale=2),
    dict(density="last", axes="dominant", msaa=1),
])
def test_chunked_equals_one_run(weave, runtime, kw):
    kw = dict(voxel_size=0.05, block_size=8, device=runtime, **LOOSE, **kw)
    whole = voxelize(weave, **kw)
    chunked = voxelize(weave, memory_budget=budget_for(whole, weave, 0.2), **kw)
    assert chunked.meta["chunks"] >= 5 and "chunks" not in whole.meta
    assert chunked.meta["chunk_slices"] > len(weave)  # slices across chunk boundaries are rasterized twice
    assert_identical(chunked, whole)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["last", "max", "mean", "coverage"]), st.floats(0.05, 0.6))
def test_random_slices_chunked_equal_one_run(runtime, seed, density, fraction):
    sl = random_slices(np.random.default_rng(seed), n=30, rmin=0.02, rmax=0.3)
    kw = dict(voxel_size=0.04, block_size=4, msaa=8, density=density, device=runtime, **LOOSE)
    whole = voxelize(sl, **kw)
    assert_identical(voxelize(sl, memory_budget=budget_for(whole, sl, fraction), **kw), whole)


def test_fixed_point_bits_agree_across_chunks(runtime):
    """One chunk has a voxel of more than 65535 fragments and needs fewer fraction bits; the chunks
    that did not are rerun with its bits, as one run uses them for the whole grid."""
    n = 120
    f = np.broadcast_to(np.eye(3, dtype=np.float32), (n + 1, 3, 3))
    centers = np.concatenate([np.full((n, 3), 0.525), [[1.7, 1.7, 1.7]]])
    radius = np.concatenate([np.full(n, 0.024), [0.3]])
    sl = Slices.from_arrays(centers, f, radius=radius, spacing=0.05, profile=gradient_profile(4))
    kw = dict(voxel_size=0.05, block_size=4, msaa=16, interpolation="sample", raster_scale=8, density="mean",
              device=runtime, **LOOSE)
    whole = voxelize(sl, **kw)
    assert whole.meta["fixed_point_bits"] < 16
    chunked = voxelize(sl, memory_budget=budget_for(whole, sl, 0.3), **kw)
    assert chunked.meta["chunks_rerun"] >= 1
    assert_identical(chunked, whole)
    parts = list(voxelize_chunks(sl, memory_budget=budget_for(whole, sl, 0.3), **kw))
    assert len({c.grid.meta["fixed_point_bits"] for c in parts}) == 2  # streamed parts keep their own bits


def test_chunks_are_the_boxes_of_the_grid(weave, runtime, tmp_path):
    kw = dict(voxel_size=0.05, block_size=8, msaa=8, density="max", device=runtime, **LOOSE)
    whole = voxelize(weave, **kw)
    run = voxelize_chunks(weave, memory_budget=budget_for(whole, weave, 0.25), **kw)
    assert run.spec == whole.spec and len(run) == run.meta["chunks"] >= 4
    chunks = list(run)
    assert sorted(c.box.index for c in chunks) == list(range(len(run)))
    dense = whole.dense("density")
    b = whole.block_size
    for box, part in chunks:
        lo, spec = np.asarray(box.lo) * b, box.spec
        assert np.allclose(spec.lo, whole.spec.lo + lo * whole.voxel_size) and spec.voxel_size == whole.voxel_size
        region = dense[lo[2]:lo[2] + spec.shape[2], lo[1]:lo[1] + spec.shape[1], lo[0]:lo[0] + spec.shape[0]]
        assert part.dense("density").tobytes() == region.tobytes()
        assert part.meta["chunk"] == box.index and part.meta["fragments_lost"] == 0
    joined = SparseGrid.from_parts(whole.spec, [(c.box.lo, c.grid) for c in chunks])
    assert joined.n_blocks == whole.n_blocks
    for name in whole.fields:
        assert joined.dense(name).tobytes() == whole.dense(name).tobytes(), name
    manifest = run.save(tmp_path / "parts")
    assert manifest["blocks"] == whole.n_blocks and len(manifest["parts"]) == len(run)
    spec, parts = iter_parts(tmp_path / "parts")
    assert spec == whole.spec and sum(part.n_blocks for _, part in parts) == whole.n_blocks
    loaded = load_parts(tmp_path / "parts")
    np.testing.assert_array_equal(loaded.page_table, joined.page_table)
    for name in whole.fields:
        assert loaded.fields[name].tobytes() == joined.fields[name].tobytes(), name


def test_incomplete_parts_directory_is_refused(tmp_path):
    (tmp_path / "part-00000.npz").write_bytes(b"")
    with pytest.raises(InputError, match="no grid.json"):
        load_parts(tmp_path)


def test_compact_archive_is_lossless(tmp_path, rng):
    spec = GridSpec((0, 0, 0), 0.5, (9, 8, 7), 4)
    dens = np.where(rng.random((7, 8, 9)) < 0.2, rng.random((7, 8, 9)), 0).astype(np.float32)
    dens[0, 0, 0] = -0.0  # a non-zero bit pattern
    mom = np.zeros((7, 8, 9, 6), np.float32)
    mom[1, 2, 3] = [0.5, 0, 0, -0.0, 1e-40, 0]
    g = SparseGrid.from_dense(spec, {"density": dens, "moments": mom}, keep=np.ones((7, 8, 9), bool))
    g.save(tmp_path / "c.npz", compact=True)
    g.save(tmp_path / "f.npz")
    h = SparseGrid.load(tmp_path / "c.npz")
    for name in g.fields:
        assert h.fields[name].tobytes() == g.fields[name].tobytes() and h.fields[name].dtype == g.fields[name].dtype
    assert (tmp_path / "c.npz").stat().st_size < (tmp_path / "f.npz").stat().st_size


def test_copy_blocks_writes_only_non_zero_pages():
    src = np.zeros((3, 16, 16, 16), np.uint32)  # 16 KiB blocks: 4 pages each
    src[0, 0, 0, 0] = 1
    src[2, 15, 15, 15] = 7
    dst = aligned_zeros((5, 16, 16, 16), np.uint32, 4096, huge=False)
    copy_blocks(dst, [4, 0, 2], src)
    np.testing.assert_array_equal(dst[[4, 0, 2]], src)
    assert not dst[[1, 3]].any()


def test_footprints_match_reference(runtime):
    sl = random_slices(np.random.default_rng(11), n=25)
    for st_ in (RasterSettings(msaa=8), RasterSettings(msaa=4, interpolation="centroid", axes="dominant")):
        lo, hi = sl.bounds()
        spec = GridSpec.from_bounds(lo, hi, 0.03, 4, 1)
        eng = OpenCLEngine(sl, st_, runtime)
        occ = eng.occupancy(spec, footprint=True)
        foot = eng.lz.read(occ["footprint"], np.int32, len(st_.pass_axes) * len(sl) * 6).reshape(-1, len(sl), 6)
        ref = np_occupancy(sl, spec, st_, footprint=True)[3]
        empty = ref[..., 0] > ref[..., 3]
        assert not empty.all()
        np.testing.assert_array_equal(foot[~empty], ref[~empty])
        assert np.all(foot[empty][:, 0] > foot[empty][:, 3])


def test_tiny_budget_names_what_one_block_needs(weave, runtime):
    whole = voxelize(weave, 0.05, block_size=8, device=runtime, **LOOSE)
    fixed = budget_for(whole, weave, 0.0) - (budget_for(whole, weave, 2 / whole.meta["blocks_allocated"])
                                             - budget_for(whole, weave, 0.0)) // 2
    with pytest.raises(MemoryBudgetError, match="in chunks needs .* for one block"):
        voxelize(weave, 0.05, block_size=8, memory_budget=fixed, device=runtime, **LOOSE)
    with pytest.raises(MemoryBudgetError, match="needs .* for 0 blocks"):  # not even the slices fit
        voxelize(weave, 0.05, block_size=8, memory_budget=10_000, device=runtime, **LOOSE)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 5), st.integers(1, 5), st.integers(1, 5), st.integers(0, 2**32 - 1), st.integers(1, 12),
       st.integers(1, 4))
def test_split_blocks_covers_each_flagged_cell_once(nx, ny, nz, seed, capacity, min_chunks):
    rng = np.random.default_rng(seed)
    flags = rng.random((nz, ny, nx)) < rng.random()
    boxes = split_blocks(flags, capacity, min_chunks)
    cover = np.zeros(flags.shape, int)
    for lo, hi in boxes:
        sub = flags[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        assert 0 < sub.sum() <= capacity
        cover[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] += 1
    assert np.all(cover <= 1) and np.all(cover[flags] == 1)
    assert len(boxes) >= min(min_chunks, int(flags.sum()))


def test_split_blocks_is_near_the_fewest_chunks():
    boxes = split_blocks(np.ones((1, 64, 64), bool), 125)
    assert 33 <= len(boxes) <= 37  # 4096 / 125 -> at least 33


def test_bin_slices_by_footprint():
    foot = np.array([[0, 0, 0, 1, 1, 0], [2, 0, 0, 2, 0, 0], [5, 5, 5, -1, -1, -1]])
    a, b = bin_slices(foot, [((0, 0, 0), (2, 2, 1)), ((1, 0, 0), (3, 1, 1))])
    assert a.tolist() == [0] and b.tolist() == [0, 1]


def test_run_parallel_takes_every_index_and_raises_errors():
    out = sorted(run_parallel(["a", "b", "c"], range(20), lambda w, i: (w, i * i)))
    assert [i for i, _ in out] == list(range(20)) and all(r[1] == i * i for i, r in out)

    def job(w, i):
        if i == 7:
            raise ValueError("chunk 7")
        return i

    with pytest.raises(ValueError, match="chunk 7"):
        list(run_parallel(["a", "b"], range(20), job))
    it = run_parallel(["a", "b"], range(100), lambda w, i: i)
    next(it)
    it.close()  # stops the workers


def _sub_devices(runtime, n):
    """The test device split in ``n`` (PoCL's CPU device can be; NVIDIA's GPUs cannot: skipped)."""
    try:
        return clvox.cl.sub_devices(runtime.device, n)
    except clvox.DeviceError as exc:
        pytest.skip(f"sub-devices do not exist on this device: {exc}")


@pytest.mark.parametrize("density", ["last", "coverage"])
def test_sub_devices_give_one_device_s_result(weave, runtime, density):
    """The test device split in two: chunks spread over both, the same grid as the whole device."""
    kw = dict(voxel_size=0.05, block_size=8, msaa=8, density=density, **LOOSE)
    subs = _sub_devices(runtime, 2)
    whole = voxelize(weave, device=runtime, **kw)
    both = voxelize(weave, devices=subs, **kw)
    assert both.meta["chunks"] >= 2 and len(both.meta["devices"]) == 2
    assert_identical(both, whole)
    small = voxelize(weave, devices=subs, memory_budget=budget_for(whole, weave, 0.2), **kw)
    assert small.meta["chunks"] >= 5
    assert_identical(small, whole)


def test_one_device_twice_gets_two_runtimes(weave, runtime):
    kw = dict(voxel_size=0.05, block_size=8, msaa=4, density="max", **LOOSE)
    whole = voxelize(weave, device=runtime, **kw)
    twice = voxelize(weave, devices=[runtime.device, runtime.device], **kw)
    assert_identical(twice, whole)


def test_device_arguments(weave, runtime):
    with pytest.raises(InputError, match="devices= needs backend='opencl'"):
        voxelize(weave, 0.1, backend="numpy", devices="all", **LOOSE)
    with pytest.raises(InputError, match="device= or devices="):
        voxelize(weave, 0.1, device=runtime, devices="all", **LOOSE)
    with pytest.raises(InputError, match="chunked=False needs one device"):
        voxelize(weave, 0.1, devices=[runtime.device, runtime.device], chunked=False, **LOOSE)
    with pytest.raises(clvox.DeviceError, match="matches no OpenCL device"):
        voxelize(weave, 0.1, devices="no such device", **LOOSE)
    g = voxelize(weave, 0.1, devices="all", **LOOSE)
    assert g.n_blocks > 0


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6))
def test_bin_slices_equals_box_tests(seed, capacity):
    rng = np.random.default_rng(seed)
    flags = rng.random((4, 5, 6)) < 0.5
    boxes = split_blocks(flags, capacity)
    lo = rng.integers(0, 6, (50, 3))
    foot = np.concatenate([lo, lo + rng.choice([-1, 0, 0, 1, 1, 3], (50, 3))], axis=1)
    foot[:, 3:] = np.minimum(foot[:, 3:], [5, 4, 3])
    got = bin_slices(foot, boxes)
    for k, (blo, bhi) in enumerate(boxes):
        want = [i for i in range(50) if all(foot[i, a] <= foot[i, 3 + a] and foot[i, a] < bhi[a]
                                            and foot[i, 3 + a] >= blo[a] for a in range(3))]
        assert got[k].tolist() == want


def test_chunks_copied_back_as_from_a_gpu(weave, runtime, monkeypatch):
    """The path of devices that do not share host memory: each chunk's kept blocks are downloaded."""
    kw = dict(voxel_size=0.05, block_size=8, msaa=8, device=runtime, **LOOSE)
    whole = voxelize(weave, **kw)
    monkeypatch.setattr(vox_opencl, "host_shares_memory", lambda rt: False)
    assert_identical(voxelize(weave, memory_budget=budget_for(whole, weave, 0.2), **kw), whole)


def test_a_scene_on_several_devices_is_resampled_at_the_voxel_size(runtime):
    """devices= with a Scene: the slices are made at SPACING_RATIO voxel, as on one device."""
    scene = clvox.generate.plain_weave(2, 2, spacing=1.0, radius=0.25)
    one = voxelize(scene, 0.05, block_size=8, device=runtime)
    both = voxelize(scene, 0.05, block_size=8, devices=_sub_devices(runtime, 2))
    assert both.meta["slices"] == one.meta["slices"] == len(clvox.make_slices(scene, spacing=0.0225))
    assert_identical(both, one)
