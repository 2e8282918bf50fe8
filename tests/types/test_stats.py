"""VoxelizeStats: one record for what a voxelization did, read as the meta mapping it replaces."""
from collections.abc import Mapping

import numpy as np

import clvox
from clvox.types.grid import SparseGrid
from clvox.types.raster import RasterSettings, fixed_point_headroom
from clvox.types.stats import VoxelizeStats


def test_fields_times_settings_and_extra_read_as_meta_keys():
    spec = clvox.GridSpec((0, 0, 0), 0.5, (8, 8, 8), 4)
    s = VoxelizeStats.of("numpy", "host", spec, 12, RasterSettings(msaa=4, density="max"), fragments=7,
                         fixed_point_bits=12, time_rasterize=0.25, layout="buffer")
    assert isinstance(s, Mapping)
    assert s["fragments"] == s.fragments == 7 and s["voxel_size"] == 0.5 and s["slices"] == 12
    assert s["msaa"] == 4 and s["density_mode"] == "max" and s["axes"] == "xyz"
    assert s["fixed_point_headroom"] == fixed_point_headroom(12)
    assert s["time_rasterize"] == s.times["rasterize"] == 0.25 and s["layout"] == s.extra["layout"] == "buffer"
    assert "correctly_rounded_division" not in s and "slices_rasterized" not in s  # None: not this build's
    assert s.get("time_mark", 0) == 0 and dict(s)["backend"] == "numpy" and len(s) == len(list(s))


def test_a_voxelization_records_its_stats_and_they_survive_save(tmp_path):
    scene = clvox.generate.single_yarn((1, 0.2, 0.1), length=2.0, n_points=3, radius=0.2)
    g = clvox.voxelize(scene, 0.1, block_size=8, backend="numpy")
    assert isinstance(g.meta, VoxelizeStats) and g.meta["blocks_kept"] == g.n_blocks > 0
    assert g.meta["fragments_composed"] == int(g.fields["hits"].sum())
    g.save(tmp_path / "g.npz")
    back = SparseGrid.load(tmp_path / "g.npz").meta
    assert set(back) == set(g.meta)
    assert all(np.asarray(back[k]).tolist() == np.asarray(v).tolist() for k, v in g.meta.items())
