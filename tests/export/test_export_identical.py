"""The vectorized, streaming, threaded export writes the same bytes as the straightforward writers
it replaced (tests/export_reference.py), for the same grid and boxes: every .vol of every layout
(dense, bricks, merged, the cost-model boxes), the compact format and the Mitsuba 0.6 files."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import clvox
from clvox.export import layout
from clvox.export.volumes import fill_empty, normalized_sggx
from clvox.types.grid import GridSpec, SparseGrid

sys.path.insert(0, str(Path(__file__).parent))
import export_reference as ref  # noqa: E402


def random_grid(seed: int, shape=(29, 22, 13), b=8, hits=True) -> SparseGrid:
    """Random blobs of density with albedo, moments (means of a few random unit w w^T, some
    rank one, some scaled off the unit trace) and hits; some blocks allocated but empty."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape[::-1]
    dens = (rng.random((nz, ny, nx)) < 0.15) * rng.random((nz, ny, nx))
    dens[:, :, nx // 2:] *= rng.random() < 0.5  # sometimes a whole half empty
    occ = dens > 0
    w = rng.normal(size=(3, nz, ny, nx, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    k = rng.integers(1, 4, (nz, ny, nx))
    mom = np.zeros((nz, ny, nx, 6))
    for j in range(3):
        u = w[j] * (j < k)[..., None]
        mom += np.stack([u[..., 0] ** 2, u[..., 1] ** 2, u[..., 2] ** 2, u[..., 0] * u[..., 1], u[..., 0] * u[..., 2],
                         u[..., 1] * u[..., 2]], -1)
    mom /= k[..., None]
    mom *= np.where(rng.random((nz, ny, nx)) < 0.1, 1.3, 1.0)[..., None]
    fields = {"density": dens.astype(np.float32), "albedo": rng.random((nz, ny, nx, 3)).astype(np.float32) * occ[..., None],
              "moments": (mom * occ[..., None]).astype(np.float32)}
    if hits:
        fields["hits"] = (occ * k).astype(np.uint32)
    keep = occ | (rng.random((nz, ny, nx)) < 0.002)
    return SparseGrid.from_dense(GridSpec((-1.3, 0.2, 0.05), 0.07, shape, b), fields, keep=keep)


def tube_grid() -> SparseGrid:
    from test_export import tube_grid as tubes

    return tubes()


@pytest.fixture(scope="module")
def woven_grid(runtime):
    """A voxelized 4x4 plain weave with twisted plies (the voxelizer's fixed-point moments)."""
    scene = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.3, twist=5.0, profile=clvox.SliceProfile.plies(3),
                                       warp_color=(0.9, 0.3, 0.2), weft_color=(0.2, 0.4, 0.9))
    return clvox.voxelize(scene, 0.07, block_size=8, device=runtime)


def export_and_compare(grid: SparseGrid, out: Path, **kw) -> clvox.export.ExportResult:
    r = clvox.export.mitsuba(grid, out, **kw)
    man = json.loads((out / "export.json").read_text())
    boxes = [(np.array(b["lo"]), np.array(b["hi"])) for b in man["boxes"]]
    apron = 0 if r.layout == "dense" else 1
    want = ref.mitsuba3_volumes(grid, boxes, apron, kw.get("sggx_sigma", 0.5))
    got = {str(p.relative_to(out)): p.read_bytes() for p in (out / "volumes").iterdir()}
    assert sorted(got) == sorted(want)
    assert [k for k in want if got[k] != want[k]] == []
    return r


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kw", [dict(layout="dense"), dict(layout="bricks", merge=True, brick_size=8),
                                dict(layout="bricks", merge=False, brick_size=4),
                                dict(layout="bricks", merge=True, brick_size=5, sggx_sigma=1.6),
                                dict(layout="auto")])
def test_mitsuba3_volumes_are_byte_identical(tmp_path, seed, kw):
    g = random_grid(seed, hits=seed != 2)
    r = export_and_compare(g, tmp_path / "out", **kw)
    if r.layout == "bricks" and kw.get("merge") is not None:
        occ = ref.occupied_bricks(g, r.brick_size)
        expect = layout.merge_boxes(occ, r.brick_size, g.shape) if kw["merge"] else layout.brick_boxes(occ, r.brick_size, g.shape)
        got = json.loads((tmp_path / "out" / "export.json").read_text())["boxes"]
        assert [(list(lo), list(hi)) for lo, hi in expect] == [(b["lo"], b["hi"]) for b in got]


def test_large_boxes_split_in_parts_are_byte_identical(tmp_path, monkeypatch):
    from clvox.export import mitsuba3

    g = random_grid(4, shape=(40, 33, 17))
    monkeypatch.setattr(mitsuba3, "TASK_VOXELS", 500)  # parts of a layer, and of several layers
    export_and_compare(g, tmp_path / "a", layout="dense", threads=3)
    monkeypatch.setattr(mitsuba3, "TASK_VOXELS", 5000)
    export_and_compare(g, tmp_path / "b", layout="bricks", brick_size=16, threads=2)


@pytest.mark.parametrize("lay", ["dense", "bricks", "auto"])
def test_woven_and_tube_grids_are_byte_identical(tmp_path, woven_grid, lay):
    export_and_compare(woven_grid, tmp_path / "w", layout=lay, merge=False, brick_size=8)
    export_and_compare(tube_grid(), tmp_path / "t", layout=lay, brick_size=4)


@pytest.mark.parametrize("seed", [0, 3])
def test_compact_and_mitsuba06_files_are_byte_identical(tmp_path, seed, woven_grid):
    for n, g in enumerate([random_grid(seed), woven_grid]):
        out = tmp_path / f"o{n}"
        clvox.export.mitsuba(g, out, layout="dense", compact=True, mitsuba06=True, brick_size=6 if seed else 8)
        assert (out / "compact.clvc").read_bytes() == ref.compact_bytes(g)
        want = ref.mitsuba06_files(g, 6 if seed else 8)
        got = {str(p.relative_to(out / "mitsuba06")): p.read_bytes() for p in (out / "mitsuba06").rglob("*")
               if p.is_file() and p.name != "scene.xml"}
        assert sorted(got) == sorted(want) and [k for k in want if got[k] != want[k]] == []


@pytest.mark.parametrize("brick", [1, 2, 3, 5, 8, 16])
def test_occupied_bricks_and_gather_equal_the_reference(brick):
    for seed in range(4):
        g = random_grid(seed, shape=(19, 11, 6), b=4)
        assert np.array_equal(layout.occupied_bricks(g, brick), ref.occupied_bricks(g, brick))
        rng = np.random.default_rng(seed + 10 * brick)
        for _ in range(4):
            lo = rng.integers(0, g.shape)
            hi = np.minimum(lo + rng.integers(1, 9, 3), g.shape)
            apron = int(rng.integers(0, 3))
            for field in ("density", "albedo", "hits"):
                assert np.array_equal(layout.take(g, field, layout.pool_index(g, lo, hi - lo, apron=apron))[0],
                                      ref.gather(g, field, lo, hi, apron=apron))


def test_sggx_and_fill_are_bit_identical_with_zero_signs():
    g = random_grid(5)
    m = g.fields["moments"].reshape(-1, 6).copy()
    m[::7, 3:] = -0.0
    hit = np.ones(len(m), bool)
    for sigma in (0.5, 1.5):
        assert normalized_sggx(m, hit, sigma).tobytes() == ref.normalized_sggx(m, hit, sigma).tobytes()
    vals = g.fields["albedo"][:6].copy()
    vals[vals == 0] = -0.0
    occ = g.fields["density"][:6] > 0
    assert fill_empty(vals.copy(), occ, batch=1).tobytes() == np.stack(
        [ref.fill_empty(v, o) for v, o in zip(vals, occ)]).tobytes()
