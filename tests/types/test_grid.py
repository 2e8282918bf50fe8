import numpy as np
import pytest

from clvox import InputError
from clvox.types.grid import GridSpec, SparseGrid, principal_direction, sggx_from_moments


def sparse_example(rng, shape=(20, 9, 13), b=4):
    spec = GridSpec((0.5, -1.0, 2.0), 0.25, shape, b)
    nx, ny, nz = shape
    dens = np.zeros((nz, ny, nx), np.float32)
    dens[2:5, 1:3, 3:9] = rng.random((3, 2, 6))
    dens[11, 8, 19] = 0.5
    alb = rng.random((nz, ny, nx, 3)).astype(np.float32) * (dens > 0)[..., None]
    return spec, SparseGrid.from_dense(spec, {"density": dens, "albedo": alb}), dens, alb


def test_dense_round_trip_through_page_table(rng):
    spec, g, dens, alb = sparse_example(rng)
    assert g.page_table.shape == (4, 3, 5)  # (cz, cy, cx) = ceil((13, 9, 20) / 4)
    assert 0 < g.n_blocks < g.page_table.size
    np.testing.assert_array_equal(g.dense("density"), dens)
    np.testing.assert_array_equal(g.dense("albedo"), alb)
    # voxel (19, 8, 11) is in block (4, 2, 2) at offset (3, 0, 3)
    b = g.page_table[11 // 4, 8 // 4, 19 // 4]
    assert b >= 0 and g.fields["density"][b, 11 % 4, 8 % 4, 19 % 4] == 0.5


def test_memory_counts_only_occupied_blocks(rng):
    spec, g, _, _ = sparse_example(rng)
    assert g.memory_bytes == g.page_table.nbytes + g.n_blocks * 4**3 * 4 * (1 + 3)


def test_sample_at_voxel_centres(rng):
    spec, g, dens, _ = sparse_example(rng)
    i, j, k = 19, 8, 11
    centre = np.asarray(spec.origin) + (np.array([i, j, k]) + 0.5) * spec.voxel_size
    assert g.sample(centre[None])[0] == dens[k, j, i]
    assert g.sample(np.array([[-100.0, 0, 0]]))[0] == 0


def test_save_load_round_trip(tmp_path, rng):
    spec, g, _, _ = sparse_example(rng)
    g.meta["msaa"] = 8
    g.save(tmp_path / "g.npz")
    h = SparseGrid.load(tmp_path / "g.npz")
    assert h.spec == g.spec and h.meta["msaa"] == 8
    np.testing.assert_array_equal(h.page_table, g.page_table)
    for k in g.fields:
        np.testing.assert_array_equal(h.fields[k], g.fields[k])
        assert h.fields[k].dtype == g.fields[k].dtype
    with pytest.raises(InputError, match="no such grid file"):
        SparseGrid.load(tmp_path / "none.npz")


def test_bad_specs_and_tables():
    with pytest.raises(InputError, match="power of two"):
        GridSpec((0, 0, 0), 1.0, (4, 4, 4), 3)
    with pytest.raises(InputError, match="voxel_size"):
        GridSpec((0, 0, 0), 0.0, (4, 4, 4), 4)
    spec = GridSpec((0, 0, 0), 1.0, (8, 8, 8), 4)
    with pytest.raises(InputError, match="page_table must have shape"):
        SparseGrid(spec, np.full((1, 2, 2), -1), {})
    with pytest.raises(InputError, match="each block index"):
        SparseGrid(spec, np.full((2, 2, 2), 0), {})


def test_from_bounds_snaps_origin():
    s = GridSpec.from_bounds([0.26, 0.0, -1.0], [1.0, 1.0, 1.0], 0.25, 8)
    np.testing.assert_allclose(s.origin, [0.0, -0.25, -1.25])
    assert np.all(s.hi >= [1.0, 1.0, 1.0])


def test_orientation_and_sggx_from_moments():
    w = np.array([0.6, 0.0, 0.8])
    m = np.array([w[0] ** 2, w[1] ** 2, w[2] ** 2, w[0] * w[1], w[0] * w[2], w[1] * w[2]])
    d = principal_direction(m[None])[0]
    assert abs(abs(d @ w) - 1) < 1e-9
    s = sggx_from_moments(m, 0.5)
    mat = np.array([[s[0], s[3], s[4]], [s[3], s[1], s[5]], [s[4], s[5], s[2]]])
    assert w @ mat @ w == pytest.approx(0.25)  # sigma^2 along the fiber
    perp = np.array([0.8, 0.0, -0.6])
    assert perp @ mat @ perp == pytest.approx(1.0)


def test_dense_derived_fields():
    spec = GridSpec((0, 0, 0), 1.0, (4, 4, 4), 4)
    mom = np.zeros((4, 4, 4, 6), np.float32)
    mom[1, 2, 3] = [0, 0, 1, 0, 0, 0]
    hits = np.zeros((4, 4, 4), np.uint32)
    hits[1, 2, 3] = 2
    g = SparseGrid.from_dense(spec, {"moments": mom, "hits": hits}, keep=hits > 0)
    o = g.dense("orientation")
    assert abs(o[1, 2, 3, 2]) == pytest.approx(1) and np.all(o[0] == 0)
    s = g.dense("sggx", sggx_sigma=0.1)
    np.testing.assert_allclose(s[0, 0, 0], [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(s[1, 2, 3], [1, 1, 0.01, 0, 0, 0], atol=1e-7)
