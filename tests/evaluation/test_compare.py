"""The agreement harness clvox.compare on synthetic grids (no device needed)."""
import numpy as np
import pytest

import clvox
from clvox.types.grid import GridSpec, SparseGrid


def grid(density, block_size=4, moments=None):
    nz, ny, nx = density.shape
    spec = GridSpec((0.0, 0.0, 0.0), 0.5, (nx, ny, nz), block_size)
    hits = (density > 0).astype(np.uint32)
    if moments is None:
        moments = np.zeros(density.shape + (6,), np.float32)
        moments[..., 0] = hits  # fibers along x
    albedo = np.repeat(density[..., None], 3, axis=-1)
    return SparseGrid.from_dense(spec, {"density": density, "hits": hits, "albedo": albedo, "moments": moments},
                                 keep=hits > 0)


@pytest.fixture
def dense():
    d = np.zeros((8, 8, 12), np.float32)
    d[2:6, 2:6, 1:10] = 0.5
    return d


def test_identical_grids_agree(dense):
    c = clvox.compare(grid(dense), grid(dense))
    assert c.agreement == 1.0 and c.iou == 1.0 and c.same_page_table
    assert c.density_max_diff == 0 and c.density_identical == 1.0 and c.hits_identical == 1.0
    assert c.angle_max_deg == 0 and c.differing == {}
    assert "IoU 100.000%" in c.report() and "page tables identical" in str(c)


def test_one_voxel_more_and_one_value_differ(dense):
    b = dense.copy()
    b[6, 2, 1] = 0.25      # one more voxel: on the surface
    b[3, 3, 3] = 0.75      # one value differs
    c = clvox.compare(grid(dense), grid(b), names=("cl", "gl"))
    n = int((dense > 0).sum())
    assert (c.occupied_a, c.occupied_b, c.occupied_both) == (n, n + 1, n)
    assert (c.only_a, c.only_b) == (0, 1)
    assert c.agreement == pytest.approx(1 - 1 / dense.size) and c.iou == pytest.approx(n / (n + 1))
    assert c.density_max_diff == pytest.approx(0.25) and c.density_identical == pytest.approx(1 - 1 / n)
    assert c.differing == {"surface": 1}
    assert "1 only in gl" in c.report()


def test_orientation_angle_is_sign_free(dense):
    m = np.zeros(dense.shape + (6,), np.float32)
    m[..., 0] = dense > 0
    t = np.radians(10.0)
    m2 = np.zeros_like(m)  # w = (cos t, -sin t, 0): the same line as (-cos t, sin t, 0)
    m2[..., 0], m2[..., 1], m2[..., 3] = np.cos(t) ** 2, np.sin(t) ** 2, -np.cos(t) * np.sin(t)
    m2 *= (dense > 0)[..., None]
    c = clvox.compare(grid(dense, moments=m), grid(dense, moments=m2))
    assert c.angle_mean_deg == pytest.approx(10.0, abs=1e-3) and c.angle_max_deg == pytest.approx(10.0, abs=1e-3)


def test_different_block_sizes_compare_voxel_by_voxel(dense):
    c = clvox.compare(grid(dense, 4), grid(dense, 8))
    assert c.iou == 1.0 and not c.same_page_table


def test_interior_difference_is_classified(dense):
    b = dense.copy()
    b[3, 3, 4] = 0.0
    c = clvox.compare(grid(dense), grid(b))
    assert c.differing == {"interior": 1}


def test_slices_classify_differences():
    sl = clvox.Slices.from_arrays(centers=[[1.0, 1.0, 1.0]], frames=[np.eye(3)], radius=0.5)
    d = np.zeros((4, 4, 4), np.float32)
    d[2, 1:3, 1:3] = 1.0   # the slice: z = 1, x, y in [0.5, 1.5]
    b = d.copy()
    b[2, 1, 1] = 0.0       # a corner of the quad
    b[0, 0, 0] = 1.0       # far from it
    c = clvox.compare(grid(d), grid(b), slices=sl)
    assert c.differing == {"quad edge": 1, "no slice": 1}


def test_grids_of_different_geometry_are_refused(dense):
    other = grid(dense)
    other.spec = GridSpec((0.5, 0.0, 0.0), 0.5, other.spec.shape, 4)
    with pytest.raises(clvox.InputError, match="same origin"):
        clvox.compare(grid(dense), other)
