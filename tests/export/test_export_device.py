"""The OpenCL build of the export's box volumes (clvox/export/opencl.py) equals its numpy
reference, clvox.export.volumes.boxes_volumes, bit for bit; and an export computed on the device
writes the same files as the old writers (tests/export/export_reference.py)."""
import sys
from pathlib import Path

import numpy as np
import pytest

from clvox.export.opencl import DeviceVolumes, exact_division
from clvox.export.volumes import boxes_volumes, voxel_tables
from clvox.types.grid import SparseGrid

sys.path.insert(0, str(Path(__file__).parent))
from test_export_identical import export_and_compare, random_grid, tube_grid, woven_grid  # noqa: E402,F401


@pytest.fixture(scope="module")
def exact(runtime):
    if not exact_division(runtime):
        pytest.skip("the device does not divide correctly rounded: exports compute on the host there")
    return runtime


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("encoding", ["float32", "compact"])
def test_device_box_volumes_equal_numpy(exact, seed, encoding):
    """Boxes inside the grid, across its edges (indices clamp) and wholly outside it, one or
    several of a size, block sizes 4 and 8, sigma below and above 1, grids without albedo."""
    g = random_grid(seed, b=4 if seed % 2 else 8, hits=seed != 2).encode(encoding)
    if seed == 3:
        g = SparseGrid.from_stored(g.spec, g.page_table, g.encoding,
                                   {k: v for k, v in g.stored.items() if k != "albedo"})
    sigma = 1.6 if seed == 1 else 0.5
    tables = voxel_tables(g, sggx_sigma=sigma)
    dev = DeviceVolumes(g, exact, sggx_sigma=sigma)
    rng = np.random.default_rng(seed)
    shape = np.asarray(g.shape)
    for _ in range(6):
        size = rng.integers(1, 14, 3)
        starts = rng.integers(-3, shape + 2, (int(rng.integers(1, 5)), 3))
        want = boxes_volumes(g, starts, size, sggx_sigma=sigma, tables=tables)
        got = dev(starts, size)
        assert sorted(got) == sorted(want)
        for name in want:
            assert got[name].tobytes() == want[name].tobytes(), name


@pytest.mark.parametrize("b", [1, 2, 4, 8])
def test_device_tables_equal_numpy(exact, woven_grid, b):
    """A compact grid's tables made on the device from its codes: rows, density, albedo and the
    closed-form S bit for bit voxel_tables (sigma below, at and above 1)."""
    from clvox.export.opencl import has_fp64

    if not has_fp64(exact):
        pytest.skip("no double precision: compact tables are made on the host there")
    grids = [random_grid(b, b=b).encode("compact")] + ([woven_grid] if b == 8 else [])
    for g in grids:
        for sigma in (0.5, 1.0, 1.6):
            want = voxel_tables(g, sggx_sigma=sigma)
            got = DeviceVolumes(g, exact, sggx_sigma=sigma).host_tables()
            assert got.rows.tobytes() == want.rows.tobytes()
            assert sorted(got.values) == sorted(want.values)
            for name in want.values:
                assert got.values[name].tobytes() == want.values[name].tobytes(), name


@pytest.mark.parametrize("kw", [dict(layout="dense"), dict(layout="bricks", merge=False, brick_size=4),
                                dict(layout="auto", sggx_sigma=1.6)])
def test_device_export_is_byte_identical(tmp_path, exact, woven_grid, kw):
    for n, g in enumerate([random_grid(1), random_grid(2).encode("compact"), woven_grid, tube_grid()]):
        export_and_compare(g, tmp_path / f"g{n}", device=exact, threads=2, **kw)
