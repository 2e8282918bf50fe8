"""Export formats without Mitsuba: .vol bytes, brick layouts, aprons, compact and Mitsuba 0.6 files, atomic output."""
import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import clvox
from clvox import InputError
from clvox.export import layout, mitsuba3, outdir
from clvox.export.compact import read_compact
from clvox.export.mitsuba06 import read_hgrid, read_mitsuba06
from clvox.export.vol import (ENC_QDIR, ENC_UINT8, dequantize_directions, quantize_directions, read_vol, write_vol,
                              write_vol_rows)
from clvox.export.volumes import normalized_sggx
from clvox.types.grid import GridSpec, SparseGrid, moments_matrix, principal_direction


def tube_grid(shape=(24, 20, 12), b=8, origin=(-0.6, -0.5, -0.3), h=0.05, with_moments=True):
    """Two crossing tubes (along x and along y) with albedo and fiber moments along each tube."""
    spec = GridSpec(origin, h, shape, b)
    x, y, z = (a.transpose(2, 1, 0) for a in np.meshgrid(*spec.voxel_centers(), indexing="ij"))
    dens = np.zeros(z.shape, np.float32)
    alb = np.zeros(z.shape + (3,), np.float32)
    mom = np.zeros(z.shape + (6,), np.float32)
    along_x = np.hypot(y - 0.1, z - 0.05) < 0.15
    along_y = np.hypot(x + 0.1, z + 0.05) < 0.12
    dens[along_x], alb[along_x], mom[along_x] = 0.9, (0.8, 0.2, 0.1), (1, 0, 0, 0, 0, 0)
    dens[along_y], alb[along_y], mom[along_y] = 0.6, (0.1, 0.3, 0.9), (0, 1, 0, 0, 0, 0)
    fields = {"density": dens, "albedo": alb}
    if with_moments:
        fields.update(moments=mom, hits=(dens > 0).astype(np.uint32))
    return SparseGrid.from_dense(spec, fields)


# -- .vol files ---------------------------------------------------------------------------------

def test_vol_header_is_48_bytes_and_data_is_zyxc(tmp_path):
    data = np.arange(2 * 3 * 4 * 3, dtype=np.float32).reshape(2, 3, 4, 3)
    assert write_vol(tmp_path / "a.vol", data, ((0, 1, 2), (3, 4, 5))) == 48 + data.nbytes
    blob = (tmp_path / "a.vol").read_bytes()
    assert blob[:4] == b"VOL\x03" and len(blob) == 48 + data.nbytes
    assert np.frombuffer(blob[4:24], "<i4").tolist() == [1, 4, 3, 2, 3]  # encoding, x, y, z, channels
    assert np.frombuffer(blob[24:48], "<f4").tolist() == [0, 1, 2, 3, 4, 5]
    assert np.array_equal(np.frombuffer(blob[48:], "<f4"), data.ravel())
    back, box, enc = read_vol(tmp_path / "a.vol")
    assert enc == 1 and np.array_equal(back, data) and box.tolist() == [[0, 1, 2], [3, 4, 5]]


def test_vol_parts_in_any_order_make_the_whole_file(tmp_path):
    data = np.random.default_rng(5).random((3, 5, 4, 3)).astype(np.float32)
    box = ((0, 1, 2), (3, 4, 5))
    write_vol(tmp_path / "whole.vol", data, box)
    for z, y, rows in [(2, 0, data[2:]), (1, 3, data[1, 3:][None]), (0, 0, data[:1]), (1, 0, data[1, :3][None])]:
        write_vol_rows(tmp_path / "parts.vol", data.shape[:3], box, rows, (z, y))
    assert (tmp_path / "parts.vol").read_bytes() == (tmp_path / "whole.vol").read_bytes()
    with pytest.raises(InputError, match="whole rows"):
        write_vol_rows(tmp_path / "x.vol", data.shape[:3], box, data[:2, 1:], (0, 1))


def test_vol_reader_rejects_truncated_files(tmp_path):
    write_vol(tmp_path / "t.vol", np.zeros((2, 2, 2)), ((0, 0, 0), (1, 1, 1)))
    (tmp_path / "t.vol").write_bytes((tmp_path / "t.vol").read_bytes()[:-1])
    with pytest.raises(InputError, match="does not match"):
        read_vol(tmp_path / "t.vol")


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_quantized_directions_round_trip_as_lines(v):
    w = np.asarray(v) / np.linalg.norm(v)
    back = dequantize_directions(quantize_directions(w[None]))[0]
    assert back[2] >= -1e-12  # stored in the upper hemisphere
    # half a code in theta (pi/510) and in phi (pi/255, times sin of the decoded theta, itself
    # within half a code of theta) bound the angle
    theta = np.arccos(abs(w[2]))
    bound = np.hypot(np.pi / 510, np.pi / 255 * np.sin(min(np.pi / 2, theta + np.pi / 510))) + 1e-9
    assert np.arccos(min(1.0, abs(back @ w))) <= bound


def test_quantization_matches_mitsuba06_tables():
    q = np.array([[0, 0], [255, 7], [128, 255], [100, 64]], np.uint8)
    d = dequantize_directions(q)
    np.testing.assert_allclose(d[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(d[1], [0, 0, -1], atol=1e-12)  # theta code 255 is pi
    t = 128 * np.pi / 255
    np.testing.assert_allclose(d[2], [np.sin(t), 0, np.cos(t)], atol=1e-12)  # phi code 255 is 0
    t, p = 100 * np.pi / 255, 64 * 2 * np.pi / 255
    np.testing.assert_allclose(d[3], [np.cos(p) * np.sin(t), np.sin(p) * np.sin(t), np.cos(t)], atol=1e-12)


# -- layouts ------------------------------------------------------------------------------------

def _dilated_nonzero(dens):
    m = dens > 0
    out = m.copy()
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out |= np.roll(np.pad(m, 1), (dz, dy, dx), axis=(0, 1, 2))[1:-1, 1:-1, 1:-1]
    return out


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2 ** 31), st.sampled_from([2, 3, 4, 8]), st.sampled_from([4, 8]))
def test_bricks_cover_interpolated_density_and_merge_is_exact(seed, brick, b):
    rng = np.random.default_rng(seed)
    shape = (13, 10, 7)
    dens = (rng.random(shape[::-1]) < 0.03).astype(np.float32)
    g = SparseGrid.from_dense(GridSpec((0, 0, 0), 1.0, shape, b), {"density": dens})
    occ = layout.occupied_bricks(g, brick)
    need = _dilated_nonzero(dens)
    nb = occ.shape
    expect = np.zeros(nb, bool)
    kz, ky, kx = np.nonzero(need)
    expect[kz // brick, ky // brick, kx // brick] = True
    assert np.array_equal(occ, expect)
    cover = np.zeros(shape[::-1], np.int32)
    for lo, hi in layout.merge_boxes(occ, brick, shape):
        cover[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] += 1
    bricks = np.zeros(shape[::-1], np.int32)
    for lo, hi in layout.brick_boxes(occ, brick, shape):
        bricks[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] += 1
    assert cover.max() <= 1 and np.array_equal(cover, bricks)  # exact: no overlap, no empty brick added


def test_merge_reduces_a_full_slab_to_one_box():
    occ = np.zeros((3, 4, 5), bool)
    occ[1] = True
    boxes = layout.merge_boxes(occ, 8, (40, 32, 24))
    assert len(boxes) == 1 and boxes[0][0].tolist() == [0, 0, 8] and boxes[0][1].tolist() == [40, 32, 16]


def test_gather_with_apron_equals_the_clamped_dense_grid():
    g = tube_grid()
    dense = g.dense("albedo")
    lo, hi = np.array([16, 8, 0]), np.array([24, 16, 8])
    got = layout.take(g, "albedo", layout.pool_index(g, lo, hi - lo, apron=1))[0]
    nx, ny, nz = g.shape
    iz = np.clip(np.arange(-1, 9), 0, nz - 1)
    iy = np.clip(np.arange(7, 17), 0, ny - 1)
    ix = np.clip(np.arange(15, 25), 0, nx - 1)
    assert np.array_equal(got, dense[np.ix_(iz, iy, ix)])


def test_sggx_is_identity_where_empty_and_bounded_by_one():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(50, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    m = np.stack([w[:, 0] ** 2, w[:, 1] ** 2, w[:, 2] ** 2, w[:, 0] * w[:, 1], w[:, 0] * w[:, 2], w[:, 1] * w[:, 2]], 1)
    m[:5] *= 1.3  # fixed-point noise can push the moments past a unit trace
    hit = np.ones(50, bool)
    hit[-3:] = False
    for sigma in (0.3, 1.5):
        s = normalized_sggx(m, hit, sigma)
        lam = np.linalg.eigvalsh(moments_matrix(s))
        assert lam[:, -1].max() <= 1 + 1e-6 and lam.min() > 0
        np.testing.assert_array_equal(s[-3:], np.tile([1, 1, 1, 0, 0, 0], (3, 1)))
    s = normalized_sggx(m[5:6], hit[5:6], 0.3)  # one fiber: sigma^2 along it, 1 across
    np.testing.assert_allclose(np.linalg.eigvalsh(moments_matrix(s))[0], [0.09, 1, 1], atol=1e-6)


# -- the Mitsuba 3 files, read back without Mitsuba -----------------------------------------------

@pytest.mark.parametrize("lay", ["dense", "bricks"])
def test_exported_volumes_hold_the_grid(tmp_path, lay):
    g = tube_grid()
    calls = []
    r = clvox.export.mitsuba(g, tmp_path / "out", layout=lay, merge=False, brick_size=8,
                             progress=lambda done, total: calls.append((done, total)))
    done, total = np.array(calls).T  # bytes of voxel data: rising to the total, one call per medium
    assert len(calls) == r.n_media and np.all(np.diff(done) > 0) and np.all(total == total[-1])
    assert done[-1] == total[-1] >= r.volume_bytes * 0.9
    man = json.loads((tmp_path / "out" / "export.json").read_text())
    assert man["layout"] == lay and man["media"] == r.n_media
    dens, alb = g.dense("density"), g.dense("albedo")
    sggx = g.dense("sggx", sggx_sigma=0.5)
    apron = 1 if lay == "bricks" else 0
    seen = np.zeros(dens.shape, bool)
    for n in range(r.n_media):
        d, box, _ = read_vol(tmp_path / "out" / f"volumes/b{n:05d}.density.vol")
        lo = np.rint((box[0] - g.origin) / g.voxel_size).astype(int) + apron
        hi = np.rint((box[1] - g.origin) / g.voxel_size).astype(int) - apron
        sl = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        inner = (slice(apron, d.shape[0] - apron), slice(apron, d.shape[1] - apron), slice(apron, d.shape[2] - apron))
        assert np.array_equal(d[inner][..., 0], dens[sl])
        a, _, _ = read_vol(tmp_path / "out" / f"volumes/b{n:05d}.albedo.vol")
        occ = dens[sl] > 0
        assert np.array_equal(a[inner][occ], alb[sl][occ])
        s, _, _ = read_vol(tmp_path / "out" / f"volumes/b{n:05d}.sggx.vol")
        np.testing.assert_allclose(s[inner], sggx[sl], atol=1e-6)
        seen[sl] = True
    assert seen[dens > 0].all()


def test_empty_albedo_takes_the_neighbours_mean(tmp_path):
    g = tube_grid()
    clvox.export.mitsuba(g, tmp_path / "out", layout="dense")
    a, _, _ = read_vol(tmp_path / "out" / "volumes/b00000.albedo.vol")
    dens = g.dense("density")
    edge = (dens == 0) & _dilated_nonzero(dens)
    edge[[0, -1]], edge[:, [0, -1]], edge[:, :, [0, -1]] = False, False, False
    k, j, i = np.argwhere(edge)[0]
    nb = dens[k - 1:k + 2, j - 1:j + 2, i - 1:i + 2] > 0
    expect = g.dense("albedo")[k - 1:k + 2, j - 1:j + 2, i - 1:i + 2][nb].mean(axis=0)
    np.testing.assert_allclose(a[k, j, i], expect, rtol=1e-6)


def test_cubes_are_shrunk_by_the_gap_and_volumes_carry_the_apron(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", layout="bricks", merge=False, brick_size=8)
    reach = np.abs(np.concatenate([g.spec.lo, g.spec.hi])).max()
    assert r.gap == pytest.approx(mitsuba3.GAP_FACTOR * (1 + reach))
    import xml.etree.ElementTree as ET

    root = ET.parse(tmp_path / "out" / "scene.xml").getroot()
    shape = root.find("shape")
    sc = shape.find("transform/scale").attrib
    half = np.array([float(sc[k]) for k in "xyz"])
    np.testing.assert_allclose(half, (8 * g.voxel_size - r.gap) / 2)
    vol = root.find("medium/volume/transform/scale").attrib
    np.testing.assert_allclose([float(vol[k]) for k in "xyz"], 10 * g.voxel_size)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31), st.sampled_from([0.0, 50.0, 1e3, 1e9]), st.integers(1, 12))
def test_cost_model_boxes_are_disjoint_and_cover_every_occupied_brick(seed, k, max_media):
    rng = np.random.default_rng(seed)
    occ = rng.random((5, 7, 9)) < rng.choice([0.05, 0.3])
    occ[rng.integers(5), rng.integers(7), rng.integers(9)] = True
    shape = (9 * 4 - 2, 7 * 4, 5 * 4 - 1)  # the last bricks cropped in x and z
    boxes = layout.split_boxes(occ, 4, shape, medium_voxels=k, max_media=max_media)
    assert 1 <= len(boxes) <= max_media
    cover = np.zeros(shape[::-1], np.int32)
    for lo, hi in boxes:
        assert np.all(lo % 4 == 0) and np.all(hi <= shape) and np.all(lo < hi)
        cover[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] += 1
    assert cover.max() == 1  # disjoint
    kz, ky, kx = np.nonzero(occ)
    assert np.all(cover[kz * 4, ky * 4, kx * 4] == 1)  # every occupied brick inside a box
    if k == 1e9 or max_media == 1:
        lo = np.array([kx.min(), ky.min(), kz.min()]) * 4
        assert len(boxes) == 1 and np.array_equal(boxes[0][0], lo)  # one box: the occupied bricks' bounds
    if k == 0 and max_media == 12:
        one = layout.split_boxes(occ, 4, shape, medium_voxels=0, max_media=1)
        assert sum(np.prod(hi - lo + 2) for lo, hi in boxes) <= np.prod(one[0][1] - one[0][0] + 2)


def test_auto_layout_fills_each_medium_with_cubes_over_its_occupied_bricks(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", medium_voxels=500, max_media=3)
    man = json.loads((tmp_path / "out" / "export.json").read_text())
    assert r.layout == "boxes" and 1 < r.n_media <= 3 and man["cubes"] == r.n_cubes >= r.n_media
    occ = layout.occupied_bricks(g, mitsuba3.AUTO_BRICK)
    cover = np.zeros(occ.shape, np.int32)
    for box in man["boxes"]:
        for lo, hi in box["cubes"]:
            assert np.all(np.asarray(lo) >= box["lo"]) and np.all(np.asarray(hi) <= box["hi"])
            c0, c1 = np.asarray(lo) // 8, -(-np.asarray(hi) // 8)
            cover[c0[2]:c1[2], c0[1]:c1[1], c0[0]:c1[0]] += 1
    assert np.array_equal(cover, occ.astype(np.int32))  # exactly the occupied bricks, each once
    import xml.etree.ElementTree as ET

    root = ET.parse(tmp_path / "out" / "scene.xml").getroot()
    refs = [s.find("ref").get("id") for s in root.findall("shape")]
    assert len(refs) == r.n_cubes and sorted(set(refs)) == [m.get("id") for m in root.findall("medium")]


def test_auto_layout_and_variant_notes(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "a", layout="auto", brick_size=4)
    assert r.layout == "boxes" and any("layout auto" in n for n in r.notes)
    assert r.n_media <= mitsuba3.MAX_MEDIA
    r = clvox.export.mitsuba(g, tmp_path / "k", layout="auto", brick_size=4, medium_voxels=0, max_media=5)
    assert r.layout == "boxes" and 1 < r.n_media <= 5
    r = clvox.export.mitsuba(g, tmp_path / "d", layout="auto", brick_size=4, medium_voxels=1e12)
    assert r.n_media == 1 and r.n_cubes > 1
    assert r.variant == "llvm_ad_rgb"
    r = clvox.export.mitsuba(g, tmp_path / "b", layout="bricks", merge=False, brick_size=2)
    assert r.n_media > mitsuba3.LLVM_MAX_MEDIA and r.variant == "scalar_rgb"
    assert any("compiles for minutes" in n for n in r.notes)
    assert "media" in r.summary()


def test_export_rejects_bad_options(tmp_path):
    g = tube_grid()
    with pytest.raises(InputError, match="layout"):
        clvox.export.mitsuba(g, tmp_path / "x", layout="sparse")
    with pytest.raises(InputError, match="density_scale"):
        clvox.export.mitsuba(g, tmp_path / "x", density_scale=-1)
    empty = SparseGrid.from_dense(GridSpec((0, 0, 0), 1.0, (4, 4, 4), 4), {"density": np.zeros((4, 4, 4))},
                                  keep=np.ones((4, 4, 4), bool))
    with pytest.raises(InputError, match="non-zero density"):
        clvox.export.mitsuba(empty, tmp_path / "x")
    assert not (tmp_path / "x").exists()


# -- the compact format and Mitsuba 0.6 ------------------------------------------------------------

def test_compact_format_round_trip(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", compact=True)
    path = tmp_path / "out" / "compact.clvc"
    cx, cy, cz = g.spec.coarse_shape
    assert r.files["compact.clvc"] == path.stat().st_size == 60 + 4 * cx * cy * cz + 3 * g.n_blocks * 8 ** 3
    h = read_compact(path)
    assert h.spec == g.spec and np.array_equal(h.page_table, g.page_table)
    np.testing.assert_allclose(h.fields["density"], g.fields["density"], atol=0.5 / 255 + 1e-7)
    hit = g.fields["hits"] > 0
    w0 = principal_direction(g.fields["moments"])[hit]
    w1 = principal_direction(h.fields["moments"])[hit]
    assert np.degrees(np.arccos(np.clip(np.abs((w0 * w1).sum(-1)), 0, 1))).max() < 0.8


def test_mitsuba06_dictionary_and_blocks_round_trip(tmp_path):
    g = tube_grid()
    clvox.export.mitsuba(g, tmp_path / "out", mitsuba06=True, brick_size=8)
    d06 = tmp_path / "out" / "mitsuba06"
    box, res, cells = read_hgrid(d06 / "density.hgrid")
    assert res.tolist() == list(g.spec.coarse_shape)
    np.testing.assert_allclose(box[0], g.origin)
    np.testing.assert_allclose(box[1], g.origin + res * 8 * g.voxel_size, rtol=1e-6)
    assert np.array_equal(cells, np.stack(np.nonzero(layout.occupied_bricks(g, 8))[::-1], 1))
    dens, alb = g.dense("density"), g.dense("albedo")
    w_grid = g.dense("orientation")
    h = g.voxel_size
    blocks = read_mitsuba06(d06, "density")
    albs = read_mitsuba06(d06, "albedo")
    oris = read_mitsuba06(d06, "orientation")
    for c, (data, bbox) in blocks.items():
        lo = np.array(c) * 8
        hi = np.minimum(lo + 8, g.shape)
        np.testing.assert_allclose(bbox[0], g.origin + (lo - 0.5) * h, rtol=1e-6, atol=1e-6)  # vertex-centred
        np.testing.assert_allclose(bbox[1], g.origin + (hi + 0.5) * h, rtol=1e-6, atol=1e-6)
        assert data.shape[:3] == tuple((hi - lo + 2)[::-1]) and data.dtype == np.uint8
        sl = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        assert np.abs(data[1:-1, 1:-1, 1:-1, 0] / 255.0 - dens[sl]).max() <= 0.5 / 255 + 1e-7
        occ = dens[sl] > 0
        a = albs[c][0][1:-1, 1:-1, 1:-1] / 255.0
        assert np.all(np.abs(a[occ] - alb[sl][occ]) <= 0.5 / 255 + 1e-7)
        w = dequantize_directions(oris[c][0][1:-1, 1:-1, 1:-1])[occ]
        assert np.all(np.abs((w * w_grid[sl][occ]).sum(-1)) > np.cos(np.radians(0.8)))
    xml = (d06 / "scene.xml").read_text()
    assert 'type="hgridvolume"' in xml and 'type="microflake"' in xml and 'version="0.6.0"' in xml


# -- no lost work ---------------------------------------------------------------------------------

def test_output_directory_is_refused_unless_forced_and_replaced_whole(tmp_path):
    g = tube_grid()
    out = tmp_path / "out"
    clvox.export.mitsuba(g, out, layout="bricks", merge=False)
    before = sorted(os.listdir(out / "volumes"))
    (out / "mine.txt").write_text("keep me")
    with pytest.raises(InputError, match="not empty"):
        clvox.export.mitsuba(g, out, layout="dense")
    assert (out / "mine.txt").read_text() == "keep me" and sorted(os.listdir(out / "volumes")) == before
    clvox.export.mitsuba(g, out, layout="dense", force=True)
    assert not (out / "mine.txt").exists() and os.listdir(out / "volumes") == sorted(
        f"b00000.{k}.vol" for k in ("albedo", "density", "sggx"))
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging or old directories left


def test_a_failed_export_leaves_the_previous_output_and_no_partial_files(tmp_path, monkeypatch):
    g = tube_grid()
    out = tmp_path / "out"
    clvox.export.mitsuba(g, out, layout="dense")
    snapshot = {p.name: p.read_bytes() for p in (out / "volumes").iterdir()}
    calls = []

    def failing_write(path, shape, bbox, rows, at, encoding=1):
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C half way
        return write_vol_rows(path, shape, bbox, rows, at, encoding)

    monkeypatch.setattr(mitsuba3, "write_vol_rows", failing_write)
    with pytest.raises(KeyboardInterrupt):
        clvox.export.mitsuba(g, out, layout="bricks", merge=False, force=True)
    assert {p.name: p.read_bytes() for p in (out / "volumes").iterdir()} == snapshot
    assert json.loads((out / "export.json").read_text())["layout"] == "dense"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_staged_dir_refuses_a_file_and_accepts_an_empty_directory(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="not a directory"):
        with outdir.staged_dir(tmp_path / "f"):
            pass
    (tmp_path / "empty").mkdir()
    with outdir.staged_dir(tmp_path / "empty") as stage:
        (stage / "a").write_text("1")
    assert (tmp_path / "empty" / "a").read_text() == "1"
