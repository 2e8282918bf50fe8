"""The reductions over slices (kernels/resampling/slice_stats.cl) against their numpy reference,
and the slices made on the device staying there."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import clvox
from clvox.resampling import slice_stats
from clvox.resampling.numpy import slice_stats_numpy
from clvox.resampling.opencl import STATS_ITEMS, slice_stats_opencl
from clvox.types.slices import Slices


def random_slices(rng, n: int, n_yarns: int, scale: float = 10.0, sorted_yarns: bool = True) -> Slices:
    """``n`` host slices of random frames (not orthonormal: any float32 the kernel may see) over
    ``n_yarns`` yarns, some of them without slices."""
    centers = rng.normal(size=(n, 3)) * scale
    frames = rng.normal(size=(n, 3, 3))
    yarn = rng.integers(0, n_yarns, n) if n_yarns else np.zeros(n, int)
    if sorted_yarns:
        yarn = np.sort(yarn)
    sl = Slices.from_arrays(centers, frames, yarn=yarn, radius=rng.uniform(0.01, 2.0, n),
                            spacing=rng.uniform(0.0, 1.0, n), yarn_color=np.ones((n_yarns, 3)))
    return sl


def assert_same(a, b):
    np.testing.assert_array_equal(a.lo, b.lo)
    np.testing.assert_array_equal(a.hi, b.hi)
    assert a.max_radius == b.max_radius and a.max_spacing == b.max_spacing
    np.testing.assert_array_equal(a.yarn_spacing, b.yarn_spacing)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), n=st.integers(0, 3000), n_yarns=st.integers(1, 40), sorted_yarns=st.booleans())
def test_device_reduction_matches_numpy_bit_for_bit(runtime, seed, n, n_yarns, sorted_yarns):
    sl = random_slices(np.random.default_rng(seed), n, n_yarns, sorted_yarns=sorted_yarns)
    ref = slice_stats_numpy(sl)
    assert_same(slice_stats_opencl(sl, runtime), ref)
    lo, hi = Slices.from_arrays(sl.centers, sl.frames, sl.yarn, sl.radius, sl.alpha, sl.spacing).bounds()
    np.testing.assert_array_equal(lo, ref.lo)
    np.testing.assert_array_equal(hi, ref.hi)
    if n:
        ext = (np.abs(sl.frames[:, 0]) + np.abs(sl.frames[:, 1])) * sl.radius[:, None]
        np.testing.assert_array_equal(ref.lo, (sl.centers - ext).min(axis=0))
        per_yarn = [sl.spacing[sl.yarn == y].max(initial=0.0) for y in range(n_yarns)]
        np.testing.assert_array_equal(ref.yarn_spacing, per_yarn)


def test_empty_yarns_one_slice_and_no_slices(runtime, rng):
    one = Slices.from_arrays([[1.0, 2.0, 3.0]], np.eye(3), yarn=[2], radius=0.5, spacing=[0.25],
                             yarn_color=np.ones((4, 3)))
    for stats in (slice_stats_opencl(one, runtime), slice_stats_numpy(one)):
        np.testing.assert_array_equal(stats.lo, [0.5, 1.5, 3.0])
        np.testing.assert_array_equal(stats.hi, [1.5, 2.5, 3.0])
        assert stats.max_radius == 0.5 and stats.max_spacing == 0.25
        np.testing.assert_array_equal(stats.yarn_spacing, [0, 0, 0.25, 0])
        assert stats.widest_yarn() == 2
    none = Slices.from_arrays(np.zeros((0, 3)), np.zeros((0, 3, 3)), yarn_color=np.ones((3, 3)))
    assert_same(slice_stats_opencl(none, runtime), slice_stats_numpy(none))
    assert slice_stats_numpy(none).yarn_spacing.tolist() == [0, 0, 0]


def test_huge_coordinates_reduce_alike(runtime, rng):
    """Finite inputs whose squares reach past float32's range (inf bounds, no NaN)."""
    sl = random_slices(rng, 500, 3, scale=1e37)
    sl = Slices.from_arrays(sl.centers, sl.frames, sl.yarn, np.float32(3e38), spacing=sl.spacing * 1e30,
                            yarn_color=np.ones((3, 3)))
    ref = slice_stats_numpy(sl)
    assert np.isinf(ref.lo).all() and np.isinf(ref.hi).all() and not np.isnan(ref.lo).any()
    assert_same(slice_stats_opencl(sl, runtime), ref)
    big = Slices.from_arrays(random_slices(rng, 500, 1).centers * 1e30, np.broadcast_to(np.eye(3), (500, 3, 3)),
                             radius=1e29, spacing=np.ones(500))
    ref = slice_stats_numpy(big)
    assert np.isfinite(ref.lo).all() and ref.hi[0] > 1e30
    assert_same(slice_stats_opencl(big, runtime), ref)


def test_many_work_groups_and_yarn_boundaries(runtime):
    scene = clvox.generate.plain_weave(48, 48, spacing=1.0, radius=0.25, twist=4.0)
    sl = clvox.make_slices(scene, samples_per_segment=40, device=runtime)
    assert len(sl) > 4 * 256 * STATS_ITEMS  # several work-groups, each over many yarns' boundaries
    dev = slice_stats_opencl(sl, runtime)
    assert sl.host_fields == ()
    assert_same(dev, slice_stats_numpy(sl))
    assert dev.yarn_spacing.min() > 0


def test_slices_made_on_the_device_reduce_there(runtime, rng):
    scene = clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=4.0)
    sl = clvox.make_slices(scene, spacing=0.05, device=runtime)
    stats = slice_stats(sl)
    assert sl.stats is stats and slice_stats(sl) is stats  # computed once
    lo, hi = sl.bounds()  # from the stats: no copy
    assert sl.host_fields == () and "download" not in sl.timings
    ref = slice_stats_numpy(sl)
    assert {"centers", "frames", "radius", "spacing", "yarn"} == set(sl.host_fields)  # the reference copies
    np.testing.assert_array_equal(lo, ref.lo)
    np.testing.assert_array_equal(hi, ref.hi)
    # the sorted slices (a permutation) keep them
    sorted_slices, _ = clvox.sort_slices(sl, (5.0, 5.0, 5.0), device=runtime)
    assert sorted_slices.stats is stats
    # host slices without a runtime reduce on the host
    host = clvox.make_slices(scene, spacing=0.05, backend="numpy")
    assert slice_stats(host).max_spacing == pytest.approx(0.05, rel=0.03)
    assert host.runtime is None


def test_bounds_of_device_slices_copy_nothing(runtime, no_slice_downloads):
    scene = clvox.generate.plain_weave(2, 2, spacing=1.0, radius=0.25, twist=4.0)
    sl = clvox.make_slices(scene, spacing=0.05, device=runtime)
    lo, hi = sl.bounds()
    assert sl.stats is not None and sl.timings["stats"] >= 0 and no_slice_downloads == []
    np.testing.assert_array_equal(lo, sl.stats.lo)
    lo_s, hi_s = scene.bounds()
    assert np.all(lo <= lo_s) and np.all(hi >= hi_s)
