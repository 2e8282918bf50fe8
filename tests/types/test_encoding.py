"""The compact encoding: the device encoder against its numpy reference (bit for bit), what
decoding gives back, grids kept on the device, files of both encodings and of format 1."""
from pathlib import Path

import numpy as np
import pytest

import clvox
from clvox import GridSpec, InputError, SparseGrid
from clvox.types import encoding as enc
from clvox.types.grid import moments_matrix
from clvox.voxelizer.opencl import encode_pools

DATA = Path(__file__).resolve().parents[1] / "data" / "grids"


def moments_of(w, weights=None):
    """(V, 6) mean moments of unit directions w (V, K, 3) with weights (V, K)."""
    w = np.asarray(w, np.float64)
    weights = np.ones(w.shape[:2]) if weights is None else np.asarray(weights, np.float64)
    weights = weights / weights.sum(axis=1, keepdims=True)
    m = np.einsum("vk,vki,vkj->vij", weights, w, w)
    return np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]], -1).astype(np.float32)


def angle_deg(a, b):
    """Sign-free angle between directions, degrees (atan2 of |a x b| and |a . b|: exact near 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.abs(np.sum(a * b, axis=-1))))


def unit(rng, n, k=1):
    v = rng.normal(size=(n, k, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def hard_pools(rng, b=4, n_blocks=40):
    """Pools of hits, density, albedo and moments with the cases an encoder gets wrong: axis and
    diagonal fibres, z = 0 (the hemisphere's rim), two crossing fibres (equal and unequal), the
    isotropic mean, tiny off-diagonal terms, zero moments, densities at the code boundaries."""
    n = n_blocks * b**3
    w = unit(rng, n, 3)
    weights = rng.random((n, 3)) ** 4
    m = moments_of(w, weights)
    special = [np.eye(3)[[0]], np.eye(3)[[2]], -np.eye(3)[[1]], np.array([[1, 1, 0]]) / np.sqrt(2),
               np.array([[1, -1, 0]]) / np.sqrt(2), np.array([[1, 1, 1]]) / np.sqrt(3), np.eye(3)[[0, 1]],
               np.eye(3), np.array([[1, 0, 1e-5]])]
    for k, dirs in enumerate(special):
        m[k] = moments_of(np.asarray(dirs, np.float64)[None])[0]
    m[len(special)] = 0
    m[len(special) + 1] = [1, 2**-30, 2**-31, 2**-45, -2**-45, 0]
    m[len(special) + 2] = moments_of(np.eye(3)[None, :2], [[0.7, 0.3]])[0]
    hits = (rng.random(n) < 0.4).astype(np.uint32) * rng.integers(1, 9, n).astype(np.uint32)
    hits[: len(special) + 3] = 1
    dens = rng.random(n).astype(np.float32)
    dens[:6] = [0.5 / 65535, 1.5 / 65535, 1.0, 0.0, 2.5 / 65535, np.float32(1) - np.float32(2**-24)]
    alb = rng.random((n, 3)).astype(np.float32)
    alb[:2] = [[0.5 / 255] * 3, [254.5 / 255] * 3]
    zero = hits == 0
    dens[zero], alb[zero], m[zero] = 0, 0, 0
    shape = (n_blocks, b, b, b)
    return {"hits": hits.reshape(shape), "density": dens.reshape(shape), "albedo": alb.reshape(shape + (3,)),
            "moments": m.reshape(shape + (6,))}


@pytest.mark.parametrize("b", [1, 2, 4, 8])
def test_device_encoder_equals_numpy_reference(runtime, rng, b):
    pools = hard_pools(rng, b, n_blocks=max(2, 2560 // b**3))
    ref = enc.encode_pools(pools, b)
    dev = encode_pools(pools, b, runtime)
    assert sorted(dev) == sorted(ref) == sorted(("voxel_mask",) + tuple(enc.COMPACT_DTYPES))
    for name in ref:
        assert dev[name].dtype == ref[name].dtype and dev[name].shape == ref[name].shape, name
        np.testing.assert_array_equal(dev[name], ref[name], err_msg=name)


@pytest.mark.parametrize("kw", [dict(density="last"), dict(density="mean", msaa=4, interpolation="sample"),
                                dict(density="max", block_size=2, axes="dominant")])
def test_voxelize_encodes_on_the_device_as_the_reference_does(runtime, kw):
    scene = clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=6.0, profile=clvox.SliceProfile.plies())
    sl = clvox.make_slices(scene, device=runtime)
    kw = {"block_size": 8, **kw, "device": runtime, "spacing": 1.0}  # the encoder's input, not hole-free slices
    wide = clvox.voxelize(sl, 0.06, encoding="float32", **kw)
    grid = clvox.voxelize(sl, 0.06, **kw)
    assert grid.encoding == "compact" and grid.on_device and grid.n_occupied == int((wide.fields["hits"] > 0).sum())
    np.testing.assert_array_equal(grid.page_table, wide.page_table)
    ref = wide.encode("compact")
    for name in ref.stored:
        assert grid.stored[name].tobytes() == ref.stored[name].tobytes(), name
    assert not grid.on_device and grid.meta["time_download"] > 0 and grid.meta["time_encode"] > 0


def test_decoding_errors_are_within_the_codes(rng):
    pools = hard_pools(rng, 4, 60)
    g = SparseGrid(GridSpec((0, 0, 0), 1.0, (4, 4, 4 * 60), 4), np.arange(60, dtype=np.int32).reshape(60, 1, 1),
                   pools, encoding="compact")
    occ = pools["hits"] > 0
    np.testing.assert_array_equal(g.pool("occupied"), occ)
    assert np.abs(g.pool("density") - pools["density"]).max() <= 0.5 / enc.density_steps() + 1e-7
    assert np.abs(g.pool("albedo") - pools["albedo"]).max() <= 0.5 / 255 + 1e-7
    m = pools["moments"][occ].astype(np.float64)
    evals, evecs = np.linalg.eigh(moments_matrix(m))
    d = g.pool("orientation")[occ].astype(np.float64)
    gap = evals[:, 2] - evals[:, 1] > 0.05  # a principal direction worth the name
    assert angle_deg(d, evecs[:, :, 2])[gap].max() < 0.005
    q = np.where(np.trace(moments_matrix(m), axis1=1, axis2=2) > 0, evals[:, 2] / np.maximum(evals.sum(1), 1e-30), 0)
    spread = g.stored["spread"].astype(np.float64)
    q_back = np.where(spread > 0, 1 / 3 + (spread - 1) / 381, 0)
    assert np.abs(q_back - q)[gap].max() <= 0.5 / 381 + 1e-4
    back = g.pool("moments")[occ].astype(np.float64)
    assert np.allclose(back[:, :3].sum(1), np.where(spread > 0, 1, 0), atol=1e-5)  # unit trace, 0 where M = 0
    one = gap & (q > 0.999)  # a single fibre direction: M = d d^T comes back
    np.testing.assert_allclose(back[one], m[one] / m[one, :3].sum(1, keepdims=True), atol=2e-3)


def test_readers_agree_across_encodings(rng):
    spec = GridSpec((0.5, -1.0, 2.0), 0.25, (20, 9, 13), 4)
    w = unit(rng, 13 * 9 * 20)[:, 0]
    dens = np.where(rng.random((13, 9, 20)) < 0.3, rng.random((13, 9, 20)), 0).astype(np.float32)
    occ = dens > 0
    fields = {"density": dens, "albedo": rng.random((13, 9, 20, 3)).astype(np.float32) * occ[..., None],
              "moments": moments_of(w[:, None]).reshape(13, 9, 20, 6) * occ[..., None], "hits": occ.astype(np.uint32)}
    g = SparseGrid.from_dense(spec, fields, encoding="compact")
    f = g.encode("float32")
    assert f.encoding == "float32" and sorted(f.field_names) == ["albedo", "density", "moments"]
    assert g.memory_bytes == g.page_table.nbytes + g.n_blocks * enc.mask_bytes(4) + 10 * int(occ.sum())
    pts = rng.uniform(spec.lo - 0.3, spec.hi + 0.3, (4000, 3))
    for name in ("density", "albedo", "moments", "occupied"):
        assert g.dense(name).tobytes() == f.dense(name).tobytes(), name
        assert g.sample(pts, name).tobytes() == f.sample(pts, name).tobytes(), name
    assert g.fields["moments"] is g.fields["moments"]  # decoded once, then kept
    np.testing.assert_array_equal(g.dense("occupied"), occ)
    d = g.dense("orientation")[occ]
    assert angle_deg(d, w.reshape(13, 9, 20, 3)[occ]).max() < 0.005
    np.testing.assert_allclose(g.dense("sggx"), f.dense("sggx"), atol=1e-6)
    blocks = np.array([3, 0, 3])
    np.testing.assert_array_equal(g.pool("albedo", blocks), f.pool("albedo", blocks))
    with pytest.raises(KeyError, match="no field 'hits'"):
        g.pool("hits")


def test_compact_grids_save_and_load_exactly(tmp_path, rng):
    pools = hard_pools(rng, 4, 12)
    spec = GridSpec((0, 0, 0), 0.5, (8, 8, 12), 4)
    g = SparseGrid(spec, np.arange(12, dtype=np.int32).reshape(3, 2, 2), pools, {"msaa": 8}, encoding="compact")
    g.save(tmp_path / "g.npz")
    h = SparseGrid.load(tmp_path / "g.npz")
    assert h.encoding == "compact" and h.meta["msaa"] == 8 and h.spec == spec
    np.testing.assert_array_equal(h.page_table, g.page_table)
    for name in g.stored:
        assert h.stored[name].tobytes() == g.stored[name].tobytes() and h.stored[name].dtype == g.stored[name].dtype
    bad = dict(np.load(tmp_path / "g.npz"))
    bad["stored_density"] = bad["stored_density"][:-1]
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(InputError, match="bad.npz: compact fields hold different numbers of voxels"):
        SparseGrid.load(tmp_path / "bad.npz")


def test_float32_grids_round_trip_losslessly(tmp_path, runtime):
    scene = clvox.generate.single_yarn((1, 0.2, 0.1), length=2.0, n_points=3, radius=0.2)
    g = clvox.voxelize(scene, 0.1, block_size=4, device=runtime, encoding="float32")
    g.stored["density"][0, 0, 0, 0] = -0.0  # a non-zero bit pattern
    for compact in (False, True):
        g.save(tmp_path / "g.npz", compact=compact)
        h = SparseGrid.load(tmp_path / "g.npz")
        assert h.encoding == "float32" and sorted(h.stored) == ["albedo", "density", "hits", "moments"]
        for name in g.stored:
            assert h.stored[name].tobytes() == g.stored[name].tobytes(), name
    assert g.encode("float32") is g


@pytest.mark.parametrize("name", ["format1.npz", "format1-compact.npz"])
def test_files_of_format_1_still_load(name):
    """Written by main's clvox (08cdd17) before the encodings: a numpy voxelization of
    generate.single_yarn((1, 0.2, 0.1), length=1.0, n_points=3, radius=0.15) at voxel 0.1 in blocks
    of 4, saved as it was and with compact=True."""
    g = SparseGrid.load(DATA / name)
    assert g.encoding == "float32" and g.n_blocks == 13 and g.shape == (14, 8, 7)
    assert g.meta["fragments_composed"] == int(g.fields["hits"].sum()) == 602
    assert g.n_occupied == 125
    c = g.encode("compact")
    assert c.n_occupied == 125 and np.abs(c.dense("density") - g.dense("density")).max() <= 0.5 / enc.density_steps()
    other = SparseGrid.load(DATA / ("format1-compact.npz" if name == "format1.npz" else "format1.npz"))
    for field in g.stored:
        assert g.stored[field].tobytes() == other.stored[field].tobytes(), field
