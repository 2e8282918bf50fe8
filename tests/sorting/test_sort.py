"""Radix and bitonic sorts and the slice order against numpy's stable argsort."""
import dataclasses
import os

import numpy as np
import pyopencl as cl
import pyopencl.array as cla
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import clvox
from clvox import DeviceError, InputError, sort
from clvox.cl import get_runtime
from clvox.sorting import opencl as sort_opencl

SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SORTS = {"radix": sort.radix_sort, "bitonic": sort.bitonic_sort}
# The GPU build runs on any device (on PoCL too), the CPU build on CPU devices (it is refused
# elsewhere: test_cpu_build_runs_on_cpu_devices_only); "cpu-small" is the CPU build with small
# blocks and tiles and 11-bit digits at any size, so that a few thousand keys already span many
# blocks of both digit widths.
BUILDS = ["cpu", "gpu", "cpu-small"]


def _is_cpu(runtime) -> bool:
    return bool(runtime.device.type & cl.device_type.CPU)


def pytest_generate_tests(metafunc):
    if "build" in metafunc.fixturenames:
        on_cpu = _is_cpu(get_runtime(os.environ.get("CLVOX_DEVICE")))
        metafunc.parametrize("build", BUILDS if on_cpu else ["gpu"], indirect=True)

SPECIAL_FLOATS = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 1e-45, -1e-45, 1e-40, -1e-40,
                           np.finfo(np.float32).max, -np.finfo(np.float32).max, np.finfo(np.float32).tiny, 1.0, -1.0],
                          dtype=np.float32)
ODD_NAN = np.array([0x7FC00001, 0xFFFFFFFF, 0x7F800001], dtype=np.uint32).view(np.float32)


@pytest.fixture
def build(request, runtime, monkeypatch):
    """Run the sorts with the tunables of each build (the parameters: pytest_generate_tests)."""
    real = sort_opencl.tuning
    if request.param == "cpu-small":
        small = dataclasses.replace(real(runtime, "cpu"), cpu_min_block=256, cpu_blocks_per_unit=16, bitonic_tile=256,
                                    cpu_narrow_below=0)
        monkeypatch.setattr(sort_opencl, "tuning", lambda rt, build=None: small)
    else:
        monkeypatch.setattr(sort_opencl, "tuning", lambda rt, build=None: real(rt, build or request.param))
    return request.param


def reference(keys, values):
    order = np.argsort(keys, kind="stable")
    return keys[order], values[order]


def check(fn, keys, runtime, key_bits=None):
    values = np.arange(len(keys), dtype=np.uint32)
    kw = {"key_bits": key_bits} if key_bits is not None else {}
    sk, sv = fn(keys, values, device=runtime.device, **kw)
    if key_bits is not None:
        order = np.argsort(keys & np.uint32((1 << key_bits) - 1), kind="stable")
        rk, rv = keys[order], values[order]
    else:
        rk, rv = reference(keys, values)
    assert sk.dtype == keys.dtype and sv.dtype == values.dtype
    np.testing.assert_array_equal(sv, rv)  # the values carry the permutation: stability
    np.testing.assert_array_equal(sk.view(np.uint32), rk.view(np.uint32))  # bit patterns (-0, NaN)


def sizes():
    near = [0, 1, 2, 3] + [n for k in (4, 8, 11, 12, 13) for n in (2**k - 1, 2**k, 2**k + 1)]
    return st.one_of(st.sampled_from(near), st.integers(0, 20000))


def float_keys(draw, n):
    style = draw(st.sampled_from(["normal", "special", "few", "sorted", "reversed", "equal", "denormal"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if style == "normal":
        k = rng.normal(size=n).astype(np.float32)
    elif style == "special":
        k = rng.choice(np.concatenate([SPECIAL_FLOATS, ODD_NAN]), n)
    elif style == "few":
        k = rng.integers(-3, 3, n).astype(np.float32) * np.float32(0.5)
    elif style == "denormal":
        k = rng.integers(-200, 200, n).astype(np.int32).view(np.float32)
    elif style == "equal":
        k = np.full(n, rng.normal(), np.float32)
    else:
        k = np.sort(rng.normal(size=n).astype(np.float32))
        k = k[::-1].copy() if style == "reversed" else k
    return k


def int_keys(draw, n, dtype):
    info = np.iinfo(dtype)
    style = draw(st.sampled_from(["full", "few", "extreme", "sorted", "reversed", "equal"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if style == "full":
        k = rng.integers(info.min, info.max, n, dtype=dtype, endpoint=True)
    elif style == "few":
        k = rng.integers(0, 4, n).astype(dtype)
    elif style == "extreme":
        k = rng.choice(np.array([info.min, info.min + 1, -1 if info.min else 1, 0, info.max - 1, info.max], dtype), n)
    elif style == "equal":
        k = np.full(n, rng.integers(info.min, info.max, dtype=dtype), dtype)
    else:
        k = np.sort(rng.integers(info.min, info.max, n, dtype=dtype))
        k = k[::-1].copy() if style == "reversed" else k
    return k


@st.composite
def keys_strategy(draw):
    n = draw(sizes())
    dtype = draw(st.sampled_from([np.float32, np.int32, np.uint32]))
    return float_keys(draw, n) if dtype == np.float32 else int_keys(draw, n, dtype)


@pytest.mark.parametrize("method", SORTS)
@SETTINGS
@given(keys=keys_strategy())
def test_sort_matches_stable_argsort(method, build, keys, runtime):
    check(SORTS[method], keys, runtime)


@SETTINGS
@given(data=st.data(), key_bits=st.integers(0, 32))
def test_radix_key_bits_sorts_by_low_bits(build, data, key_bits, runtime):
    keys = int_keys(data.draw, data.draw(sizes()), np.uint32)
    check(sort.radix_sort, keys, runtime, key_bits=key_bits)


@pytest.mark.parametrize("method", SORTS)
def test_special_floats_every_pattern(method, build, runtime, rng):
    keys = rng.choice(np.concatenate([SPECIAL_FLOATS, ODD_NAN]), 3000)
    check(SORTS[method], keys, runtime)
    # without odd patterns the radix sort takes its direct path (key_unmap restores every key)
    plain = rng.choice(SPECIAL_FLOATS[(SPECIAL_FLOATS.view(np.uint32) != 0x80000000)
                                      & (~np.isnan(SPECIAL_FLOATS) | (SPECIAL_FLOATS.view(np.uint32) == 0x7FC00000))], 3000)
    check(SORTS[method], plain, runtime)


@pytest.mark.parametrize("method", SORTS)
@pytest.mark.parametrize("dtype", [np.uint32, np.int32, np.float32])
def test_device_arrays_stay_on_device(method, build, dtype, runtime, rng):
    q = runtime.queue
    keys = rng.integers(-50, 50, 5000).astype(dtype)
    values = rng.normal(size=5000).astype(np.float32)
    dk, dv = cla.to_device(q, keys), cla.to_device(q, values)
    sk, sv = SORTS[method](dk, dv)
    assert isinstance(sk, cla.Array) and isinstance(sv, cla.Array)
    assert sk.dtype == dtype and sv.dtype == np.float32 and sk.queue is q
    rk, rv = reference(keys, values)
    np.testing.assert_array_equal(sk.get(), rk)
    np.testing.assert_array_equal(sv.get(), rv)
    # keys alone, and an array with an offset (a slice of a larger one)
    sk2, none = SORTS[method](cla.to_device(q, keys)[1000:])
    assert none is None
    np.testing.assert_array_equal(sk2.get(), np.sort(keys[1000:], kind="stable"))


@pytest.mark.parametrize("method", SORTS)
def test_empty_and_single(method, runtime):
    for n in (0, 1):
        keys = np.arange(n, dtype=np.float32) - np.float32(0.0)
        sk, sv = SORTS[method](keys, np.arange(n, dtype=np.int32), device=runtime.device)
        assert sk.shape == (n,) and sv.shape == (n,) and sv.dtype == np.int32
        sk, sv = SORTS[method](cla.to_device(runtime.queue, keys))
        assert sv is None and sk.shape == (n,) and isinstance(sk, cla.Array)
    sk, _ = SORTS[method](np.array([-0.0], np.float32), device=runtime.device)
    assert sk.view(np.uint32)[0] == 0x80000000


def test_cpu_build_runs_on_cpu_devices_only(runtime):
    if _is_cpu(runtime):
        assert sort_opencl.tuning(runtime, "cpu").serial
    else:
        with pytest.raises(DeviceError, match="CPU build of the sorts runs on CPU devices only"):
            sort_opencl.tuning(runtime, "cpu")
    assert not sort_opencl.tuning(runtime, "gpu").serial


@pytest.mark.parametrize("method", SORTS)
def test_gpu_build_on_a_million_keys(method, runtime, monkeypatch):
    real = sort_opencl.tuning
    monkeypatch.setattr(sort_opencl, "tuning", lambda rt, build=None: real(rt, "gpu"))
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 2**20, 1_000_003 if method == "radix" else 300_001).astype(np.uint32)
    check(SORTS[method], keys, runtime)


@pytest.mark.parametrize("method", SORTS)
def test_millions_of_keys(method, runtime):
    rng = np.random.default_rng(7)
    n = 3_000_000 if method == "radix" else 1_100_000
    keys = (rng.random(n, dtype=np.float32) * 100).astype(np.float32)  # many repeats at float32
    check(SORTS[method], keys, runtime)


def test_bad_inputs_name_the_problem(runtime):
    with pytest.raises(InputError, match="keys must be uint32, int32 or float32, got float64"):
        sort.radix_sort(np.zeros(4))
    with pytest.raises(InputError, match="values must be uint32, int32 or float32, got int64"):
        sort.bitonic_sort(np.zeros(4, np.float32), np.zeros(4, np.int64))
    with pytest.raises(InputError, match="values have shape"):
        sort.radix_sort(np.zeros(4, np.float32), np.zeros(5, np.uint32))
    with pytest.raises(InputError, match="key_bits applies to uint32 keys only"):
        sort.radix_sort(np.zeros(4, np.float32), key_bits=8)
    with pytest.raises(InputError, match="key_bits must be an integer in 0..32"):
        sort.radix_sort(np.zeros(4, np.uint32), key_bits=33)
    with pytest.raises(InputError, match="both be numpy arrays or both pyopencl arrays"):
        sort.radix_sort(cla.to_device(runtime.queue, np.zeros(4, np.uint32)), np.zeros(4, np.uint32))
    with pytest.raises(InputError, match="one-dimensional"):
        sort.radix_sort(np.zeros((2, 2), np.uint32))


# --------------------------------------------------------------------------------------------
# Slices, back to front


def random_slices(rng, n):
    centers = rng.integers(-4, 5, (n, 3)).astype(np.float32) * np.float32(0.5)  # many equal distances
    frames = rng.normal(size=(n, 3, 3)).astype(np.float32)
    yarn = rng.integers(0, 3, n).astype(np.int32)
    sl = clvox.Slices.from_arrays(centers, frames, yarn=yarn, radius=rng.random(n) + 0.1, alpha=0.3)
    sl._host["alpha"] = rng.normal(size=n).astype(np.float32)
    sl._host["spacing"] = rng.random(n).astype(np.float32)
    return sl


@pytest.mark.parametrize("method", ["radix", "bitonic", "numpy"])
@pytest.mark.parametrize("n", [0, 1, 2, 777, 5000])
def test_sort_slices_back_to_front(method, n, runtime, rng):
    sl = random_slices(rng, n)
    eye = np.array([0.25, -1.0, 0.75])  # exact in float32: distances exact, many ties
    out, perm = clvox.sort_slices(sl, eye, method=method, device=runtime.device)
    perm = perm.get() if isinstance(perm, cla.Array) else perm
    d2 = ((sl.centers.astype(np.float64) - eye) ** 2).sum(axis=1)
    expected = np.argsort(-d2, kind="stable")  # back to front; ties in slice order
    np.testing.assert_array_equal(perm, expected)
    for name in ("centers", "frames", "yarn", "radius", "alpha", "spacing"):
        np.testing.assert_array_equal(out.field(name), sl.field(name)[expected])
    assert len(out) == n


def test_sort_slices_keys_match_numpy_keys(runtime, rng):
    sl = random_slices(rng, 4000)
    sl._host["centers"] = rng.normal(size=(4000, 3)).astype(np.float32)
    eye = (0.1, 0.2, 0.3)
    keys = sort.slice_keys_numpy(sl.centers, eye)
    _, perm = clvox.sort_slices(sl, eye, device=runtime.device)
    np.testing.assert_array_equal(perm.get(), np.argsort(keys, kind="stable"))


def test_sort_slices_on_device_slices(runtime):
    scene = clvox.generate.plain_weave(3, 3)
    sl = clvox.make_slices(scene, samples_per_segment=8, device=runtime.device)
    out, perm = clvox.sort_slices(sl, (0.0, 0.0, 10.0))
    assert isinstance(perm, cla.Array)
    ref, ref_perm = clvox.sort_slices(sl, (0.0, 0.0, 10.0), method="numpy")
    np.testing.assert_array_equal(perm.get(), ref_perm)
    np.testing.assert_array_equal(out.frames, ref.frames)


def test_sort_slices_bad_inputs():
    with pytest.raises(InputError, match="eye must be 3 finite numbers"):
        clvox.sort_slices(random_slices(np.random.default_rng(0), 3), (0, 0))
    with pytest.raises(InputError, match="method must be"):
        clvox.sort_slices(random_slices(np.random.default_rng(0), 3), (0, 0, 0), method="quick")


def test_arrays_of_a_foreign_context(runtime, rng):
    import pyopencl as cl

    ctx = cl.Context([runtime.device])
    q = cl.CommandQueue(ctx)
    keys = rng.integers(-9, 9, 3000).astype(np.int32)
    sk, sv = sort.radix_sort(cla.to_device(q, keys), cla.to_device(q, np.arange(3000, dtype=np.uint32)))
    assert sk.context == ctx
    np.testing.assert_array_equal(sv.get(), np.argsort(keys, kind="stable"))
    sort.free_memory()
