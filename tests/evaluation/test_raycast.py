import numpy as np
import pytest

from clvox import Camera, InputError, raycast
from clvox.evaluation.colormaps import apply_colormap, colormap_table
from clvox.types.grid import GridSpec, SparseGrid
from clvox.types.image import psnr


@pytest.fixture(scope="module")
def grid():
    """A blob and a box in a 40x36x28 grid of 8^3 blocks, most blocks empty."""
    spec = GridSpec((0.0, 0.0, 0.0), 0.1, (40, 36, 28), block_size=8)
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for n in (28, 36, 40)), indexing="ij")
    d = np.exp(-(((x - 20) / 8) ** 2 + ((y - 18) / 6) ** 2 + ((z - 14) / 5) ** 2))
    d[d < 0.3] = 0
    d[:, :, :6] = 0
    d[2:6, 2:10, 30:38] = 0.9
    return SparseGrid.from_dense(spec, {"density": d.astype(np.float32)})


CAMERAS = {
    "perspective": Camera.look_at((6, -4, 5), (2, 1.8, 1.4), (0, 0, 1), 40, 48, 36),
    "orthographic": Camera.orthographic((6, -4, 5), (2, 1.8, 1.4), (0, 0, 1), 5.0, 48, 36),
    "inside": Camera.look_at((2.0, 1.8, 1.4), (4, 3, 2), (0, 0, 1), 90, 32, 24),
    # rays along -z, off the voxel boundary planes (on them, float32 and float64 pick different voxels)
    "axis": Camera.orthographic((2.013, 1.817, 9), (2.013, 1.817, 0), (0, 1, 0), 4.0, 40, 36),
}


@pytest.mark.parametrize("camera", list(CAMERAS))
@pytest.mark.parametrize("mode", ["absorption", "mip"])
def test_opencl_raycast_matches_dense_numpy_marching(grid, runtime, camera, mode):
    cam = CAMERAS[camera]
    a = raycast(grid, cam, mode=mode, device=runtime)
    b = raycast(grid, cam, mode=mode, backend="numpy")
    assert a.coverage.max() > 0.3
    d = np.abs(a.rgba - b.rgba).max(axis=-1)
    assert (d > 1e-3).mean() < 0.003 and psnr(a.rgba, b.rgba) > 60
    both = np.isfinite(a.depth) & np.isfinite(b.depth)
    assert np.mean(np.isfinite(a.depth) != np.isfinite(b.depth)) < 0.003
    assert np.abs(a.depth[both] - b.depth[both]).max() < 0.1


def test_empty_blocks_are_skipped_without_changing_the_image(grid, runtime):
    """The same volume stored densely (one block) and sparsely renders the same."""
    dense = SparseGrid.from_dense(GridSpec(grid.spec.origin, grid.voxel_size, grid.shape, block_size=64),
                                  {"density": grid.dense("density")})
    assert grid.occupancy < 0.5 and dense.n_blocks == 1
    cam = CAMERAS["perspective"]
    a = raycast(grid, cam, device=runtime)
    b = raycast(dense, cam, device=runtime)
    assert np.abs(a.rgba - b.rgba).max() < 1e-5


def test_mip_shows_the_maximum_through_the_colour_map(runtime):
    spec = GridSpec((0, 0, 0), 1.0, (4, 4, 4), block_size=4)
    d = np.zeros((4, 4, 4), np.float32)
    d[1, 2, 1] = 0.25
    d[3, 2, 1] = 0.75  # the same (x, y) column, further along z
    g = SparseGrid.from_dense(spec, {"density": d})
    cam = Camera.orthographic((2, 2, 10), (2, 2, 0), (0, 1, 0), 4.0, 4, 4)
    im = raycast(g, cam, colormap="gray", mode="mip", device=runtime)
    # image column i covers x in [i, i + 1); row 0 is the top, so row 1 covers y in [2, 3)
    np.testing.assert_allclose(im.rgba[1, 1], [0.75, 0.75, 0.75, 1.0], atol=1e-6)
    assert im.depth[1, 1] == pytest.approx(10 - 3.5, abs=0.5)
    assert im.coverage.sum() == 1.0


def test_colormaps():
    v = colormap_table("viridis")
    np.testing.assert_allclose(apply_colormap(v, [0.0, 1.0]), v[[0, -1]], atol=1e-7)
    g = colormap_table("gray")
    np.testing.assert_allclose(apply_colormap(g, [0.25, 2.0, -1.0]), [[0.25] * 3, [1.0] * 3, [0.0] * 3])
    custom = colormap_table([[1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(apply_colormap(custom, 0.5), [0.5, 0, 0.5])
    with pytest.raises(InputError, match="colour map"):
        colormap_table("no-such-map")
    with pytest.raises(InputError, match="shape"):
        colormap_table([[1, 0, 0]])


def test_raycast_input_errors(grid):
    cam = CAMERAS["perspective"]
    with pytest.raises(InputError, match="field"):
        raycast(grid, cam, field="albedo")
    with pytest.raises(InputError, match="mode"):
        raycast(grid, cam, mode="xray")
    with pytest.raises(InputError, match="step"):
        raycast(grid, cam, step=0)
    with pytest.raises(InputError, match="SparseGrid"):
        raycast(np.zeros((4, 4, 4)), cam)
