"""clvox.evaluation.accuracy.compare_to_reference on grids made from the reference itself (no device needed)."""
import numpy as np
import pytest

import clvox
from clvox import GridSpec, InputError, SliceProfile, SparseGrid
from clvox.evaluation.accuracy import compare_to_reference, grid_window
from clvox.evaluation.swept import swept_volume


@pytest.fixture(scope="module")
def reference():
    disc = SliceProfile.disc(16)
    x, _ = disc.texel_centers()
    profile = SliceProfile(disc.density * (0.6 + 0.4 * x), disc.albedo)  # positive inside, varying
    scene = clvox.generate.single_yarn((0.8, -0.35, 0.45), length=10.0, radius=3.0, twist=0.2, profile=profile,
                                       origin=(4, 12, 5))
    spec = GridSpec((0, 0, 0), 1.0, (16, 16, 16), 8)
    return swept_volume(scene, spec, supersample=2)


def as_grid(ref, density=None, hits=None, moments=None, meta=None):
    hits = (ref.support > 0).astype(np.uint32) if hits is None else hits
    fields = {"density": ref.density_max if density is None else density, "hits": hits,
              "moments": ref.moments if moments is None else moments}
    g = SparseGrid.from_dense(ref.spec, fields, keep=hits > 0)
    g.meta.update(meta or {"density_mode": "max"})
    return g


def test_the_reference_scores_perfectly(reference):
    m = compare_to_reference(as_grid(reference), reference)
    assert m["iou"] == 1.0 and m["recall"] == 1.0 and m["precision"] == 1.0
    assert m["outside"] == 0 and m["holes"] == 0 and m["core_voxels"] > 0
    assert m["density_error"] == 0.0 and m["orientation_mean_deg"] == pytest.approx(0.0, abs=1e-3)
    assert m["volume_iou"] < 1.0  # partly filled voxels count partly
    mean = compare_to_reference(as_grid(reference, density=reference.density / np.maximum(reference.support, 1e-9)),
                                reference, density_mode="mean")
    assert mean["density_error"] == pytest.approx(0.0, abs=1e-6)
    exact = compare_to_reference(as_grid(reference, density=reference.density), reference)
    assert exact["density_rmse"] == 0.0 and exact["density_bias"] == 0.0


def test_outside_holes_and_errors_are_counted(reference):
    hits = (reference.support > 0).astype(np.uint32)
    density = reference.density_max.copy()
    full = reference.support >= 1
    core = np.argwhere(full & np.roll(full, 1, 0) & np.roll(full, -1, 0) & np.roll(full, 1, 1) & np.roll(full, -1, 1)
                       & np.roll(full, 1, 2) & np.roll(full, -1, 2))
    k, j, i = core[0]
    hits[k, j, i] = 0                                      # a hole in the core
    far = np.argwhere(reference.clearance > 3.0)[0]
    hits[tuple(far)] = 1                                   # a voxel far outside
    near = np.argwhere((reference.support == 0) & (reference.clearance < 0.9))[0]
    hits[tuple(near)] = 1                                  # a voxel just outside: inside the band
    inside = np.argwhere((reference.support > 0) & (hits > 0) & (reference.density_max > 0.2))[0]
    density[tuple(inside)] = reference.density_max[tuple(inside)] + 0.5  # a density above any in the voxel
    moments = reference.moments.copy()
    moments[tuple(inside)] = [0, 0, 1, 0, 0, 0]            # fibers along z there
    m = compare_to_reference(as_grid(reference, density=density, hits=hits, moments=moments), reference)
    assert m["holes"] == 1 and m["holes_fraction"] == pytest.approx(1 / m["core_voxels"])
    assert m["outside"] == 1 and m["outside_fraction"] == pytest.approx(1 / m["voxels_grid"])
    assert m["extra"] == 2 and m["missed"] == 1
    assert m["density_error"] > 0 and m["orientation_p95_deg"] >= 0
    assert m["orientation_mean_deg"] > 0
    strict = compare_to_reference(as_grid(reference, density=density, hits=hits, moments=moments), reference,
                                  tolerance=0.0)
    assert strict["outside"] >= 1
    assert compare_to_reference(as_grid(reference, hits=hits), reference, tolerance=1.0)["outside"] == 1
    with pytest.raises(InputError, match="tolerance"):
        compare_to_reference(as_grid(reference, hits=hits), reference, tolerance=10.0)


def test_crop_window_and_alignment(reference):
    g = as_grid(reference)
    spec = reference.spec
    sub = GridSpec((3.0, 4.0, 5.0), 1.0, (7, 9, 20), 4)  # runs past the grid's far z face
    win = grid_window(g, sub, ("density", "hits"))
    dense = g.dense("density")
    np.testing.assert_array_equal(win["density"][:11], dense[5:16, 4:13, 3:10])
    assert np.all(win["hits"][11:] == 0)
    with pytest.raises(InputError, match="voxel boundaries"):
        grid_window(g, GridSpec((0.5, 0, 0), 1.0, (4, 4, 4), 4))
    with pytest.raises(InputError, match="voxel size"):
        grid_window(g, GridSpec((0, 0, 0), 0.5, (4, 4, 4), 4))
    with pytest.raises(InputError, match="density_mode"):
        compare_to_reference(g, reference, density_mode="median")
    with pytest.raises(InputError, match="SweptVolume"):
        compare_to_reference(g, g)
    assert spec.shape == (16, 16, 16)


def test_empty_grid_against_reference(reference):
    b = reference.spec.block_size
    cx, cy, cz = reference.spec.coarse_shape
    empty = SparseGrid(reference.spec, np.full((cz, cy, cx), -1, np.int32),
                       {"density": np.zeros((0, b, b, b), np.float32), "hits": np.zeros((0, b, b, b), np.uint32),
                        "moments": np.zeros((0, b, b, b, 6), np.float32)})
    m = compare_to_reference(empty, reference)
    assert m["iou"] == 0.0 and m["recall"] == 0.0 and m["holes"] == m["core_voxels"] and m["outside"] == 0


def test_moments_error_reads_mixtures_that_principal_directions_cannot(reference):
    """A voxel holding x and y fibers half and half: its principal direction is arbitrary, so the
    angle metric can read up to 90 degrees where the moment distance reads 0; one direction each:
    the moment distance is the angle."""
    m = np.zeros_like(reference.moments)
    m[..., 0], m[..., 1] = 0.5 - 1e-4, 0.5 + 1e-4   # nearly the same mixture in reference and grid,
    mixed = type(reference)(**{**reference.__dict__, "moments": m})
    g = as_grid(mixed, moments=m[..., [1, 0, 2, 3, 4, 5]])  # with principal directions y and x
    r = compare_to_reference(g, mixed)
    assert r["orientation_moments_deg"] < 0.1 and r["orientation_mean_deg"] > 80
    tilted = np.zeros_like(m)
    t = np.radians(20.0)
    tilted[..., 0], tilted[..., 1], tilted[..., 3] = np.cos(t) ** 2, np.sin(t) ** 2, np.cos(t) * np.sin(t)
    along = np.zeros_like(m)
    along[..., 0] = 1.0
    one = type(reference)(**{**reference.__dict__, "moments": along})
    r = compare_to_reference(as_grid(one, moments=tilted), one)
    assert r["orientation_moments_deg"] == pytest.approx(20.0, abs=0.01)
    assert r["orientation_mean_deg"] == pytest.approx(20.0, abs=0.01)
