"""voxelize(scene) on OpenCL keeps the slices on the device: bounds, spacing and radius checks are
device reductions, and no field is ever copied to the host."""
import numpy as np
import pytest

import clvox
from clvox import InputError, voxelize, voxelize_chunks
from clvox.resampling import device_arrays
from clvox.types.slices import FIELDS, Slices


@pytest.fixture(scope="module")
def scene():
    return clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.25, twist=4.0)


@pytest.mark.parametrize("kw", [
    dict(voxel_size=0.05),
    dict(voxel_size=0.05, block_size=None, axes="dominant", density="max"),
    dict(voxel_size=None, memory_budget=48 << 20),
    dict(voxel_size=0.05, block_size=8, memory_budget=3 << 20),  # in chunks
], ids=["defaults", "block-size-none", "auto-size", "chunked"])
def test_voxelize_scene_copies_no_slice_to_the_host(scene, runtime, no_slice_downloads, kw):
    grid = voxelize(scene, spacing=0.02, device=runtime, **kw)
    assert grid.n_blocks > 0 and grid.meta["fragments_lost"] == 0
    assert ("chunks" in grid.meta) == ("memory_budget" in kw and kw["voxel_size"] is not None)
    assert no_slice_downloads == []


def test_device_slices_stay_and_give_the_host_result(scene, runtime, no_slice_downloads):
    slices = clvox.make_slices(scene, spacing=0.02, device=runtime)
    grid = voxelize(slices, 0.05, spacing=0.02, device=runtime)
    parts = list(voxelize_chunks(slices, 0.05, block_size=8, memory_budget=3 << 20, device=runtime))
    assert len(parts) > 1
    with pytest.raises(InputError, match=r"up to .* apart \(yarn \d+\)"):
        voxelize(slices, 0.05, spacing=0.01, device=runtime)
    assert slices.host_fields == () and no_slice_downloads == []
    # the same slices from host arrays (copied here without Slices.field) voxelize alike
    dev = device_arrays(slices, runtime)
    host = Slices(slices.profile, slices.yarn_color, len(slices),
                  host={name: dev[name].get().reshape((len(slices),) + shape) for name, (_, shape) in FIELDS.items()})
    ref = voxelize(host, 0.05, spacing=0.02, device=runtime)
    np.testing.assert_array_equal(grid.page_table, ref.page_table)
    for name in ref.fields:
        assert grid.fields[name].tobytes() == ref.fields[name].tobytes(), name
