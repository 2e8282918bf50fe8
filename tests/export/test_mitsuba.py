"""Mitsuba 3 reads what the export writes, renders it, and frames it as clvox.types.camera says."""
import os
import subprocess
import sys

import numpy as np
import pytest

import clvox
from clvox.types.camera import Camera, Light
from clvox.export import mitsuba3
from clvox.export.vol import read_vol
from clvox.types.grid import GridSpec, SparseGrid

from test_export import tube_grid

mi = pytest.importorskip("mitsuba")
pytestmark = pytest.mark.mitsuba


@pytest.fixture(scope="module", autouse=True)
def scalar_variant():
    mi.set_variant("scalar_rgb")


def small_camera(g, w=64, h=48):
    return Camera.framing(g.spec.lo, g.spec.hi, direction=(0.8, -1.2, 1.4), fov_deg=30, width=w, height=h)


def render(path, spp, seed):
    return np.array(mi.render(mi.load_file(str(path)), spp=spp, seed=seed), dtype=np.float64)


def test_volume_grids_read_by_mitsuba_equal_the_grid(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", layout="bricks", merge=False, brick_size=8)
    dens, alb, sggx = g.dense("density"), g.dense("albedo"), g.dense("sggx", sggx_sigma=0.5)
    for n in range(r.n_media):
        vols = {k: mi.VolumeGrid(str(tmp_path / "out" / f"volumes/b{n:05d}.{k}.vol")) for k in ("density", "albedo", "sggx")}
        res = np.array(vols["density"].size())  # (x, y, z), apron included
        d = np.array(vols["density"]).reshape(tuple(res[::-1]))
        assert vols["density"].channel_count() == 1 and vols["sggx"].channel_count() == 6
        _, bbox, _ = read_vol(tmp_path / "out" / f"volumes/b{n:05d}.density.vol")  # Mitsuba ignores it
        lo = np.rint((bbox[0] - g.origin) / g.voxel_size).astype(int) + 1
        hi = lo + res - 2
        sl = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        assert np.array_equal(d[1:-1, 1:-1, 1:-1], dens[sl])
        a = np.array(vols["albedo"])[1:-1, 1:-1, 1:-1]
        occ = dens[sl] > 0
        assert np.array_equal(a[occ], alb[sl][occ])
        np.testing.assert_allclose(np.array(vols["sggx"])[1:-1, 1:-1, 1:-1], sggx[sl], atol=1e-6)
    assert r.n_media > 1


def test_dense_volume_grid_and_scene_load(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", layout="dense")
    d = np.array(mi.VolumeGrid(str(tmp_path / "out" / "volumes/b00000.density.vol")))
    assert np.array_equal(d, g.dense("density"))
    scene = mi.load_file(str(r.scene_xml))
    assert len(scene.shapes()) == 1 and scene.integrator().class_name() == "VolumetricPathIntegrator"
    r = clvox.export.mitsuba(g, tmp_path / "b", layout="bricks", merge=False, brick_size=4)
    assert len(mi.load_file(str(r.scene_xml)).shapes()) == r.n_media


def test_tiny_scene_renders_non_black(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", camera=small_camera(g, 32, 24), spp=8)
    img = render(r.scene_xml, 8, 0)
    assert img.shape == (24, 32, 3) and np.isfinite(img).all()
    assert img.max() > 0.05 and (img.sum(-1) > 0).mean() > 0.1


@pytest.mark.slow
def test_bricks_and_dense_render_the_same_image_within_noise(tmp_path, monkeypatch):
    """The seam test: shared brick faces must neither leave seams nor lose bricks."""
    g = tube_grid()
    cam = small_camera(g)
    kw = dict(camera=cam, light=Light(direction=(-0.3, 0.5, -1.0), ambient=0.3), brick_size=4, spp=64)
    dense = clvox.export.mitsuba(g, tmp_path / "dense", layout="dense", **kw)
    bricks = clvox.export.mitsuba(g, tmp_path / "bricks", layout="bricks", merge=False, **kw)
    merged = clvox.export.mitsuba(g, tmp_path / "merged", layout="bricks", merge=True, **kw)
    assert bricks.n_media > 20 and 1 < merged.n_media < bricks.n_media
    ref = render(dense.scene_xml, 64, 1)
    noise = np.sqrt(np.mean((render(dense.scene_xml, 64, 2) - ref) ** 2))

    def check(path):
        img = render(path, 64, 2)
        rmse = np.sqrt(np.mean((img - ref) ** 2))
        return rmse / noise, abs(img.mean() - ref.mean()) / ref.mean()

    for path in (bricks.scene_xml, merged.scene_xml):
        ratio, bias = check(path)
        assert ratio < 1.25 and bias < 0.01, (path, ratio, bias)
    monkeypatch.setattr(mitsuba3, "GAP_FACTOR", 0.0)  # exactly shared faces: the test must see the seams
    seamed = clvox.export.mitsuba(g, tmp_path / "seamed", layout="bricks", merge=False, **kw)
    ratio, bias = check(seamed.scene_xml)
    assert ratio > 1.5 or bias > 0.02


@pytest.mark.slow
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_a_blob_appears_where_camera_project_puts_it(tmp_path, projection):
    spec = GridSpec((0.0, 0.0, 0.0), 0.05, (40, 32, 24), 8)
    p0 = np.array([1.3, 0.55, 0.4])
    x, y, z = np.meshgrid(*spec.voxel_centers(), indexing="ij")
    r = np.sqrt((x - p0[0]) ** 2 + (y - p0[1]) ** 2 + (z - p0[2]) ** 2).transpose(2, 1, 0)
    g = SparseGrid.from_dense(spec, {"density": (r < 0.08).astype(np.float32)})
    eye, target, up = (3.0, -2.5, 1.8), (1.0, 0.8, 0.6), (0.1, 0.2, 1.0)
    if projection == "perspective":
        cam = Camera(eye, target, up, fov_deg=30, width=80, height=50)
    else:
        cam = Camera.orthographic(eye, target, up, ortho_height=1.5, width=80, height=50)
    light = Light(direction=cam.basis()[2], ambient=0.0)  # lit from the camera: a symmetric image
    out = clvox.export.mitsuba(g, tmp_path / "out", layout="dense", camera=cam, light=light, density_scale=200)
    img = render(out.scene_xml, 16, 0).sum(-1)
    rows, cols = np.mgrid[:img.shape[0], :img.shape[1]] + 0.5
    w = img / img.sum()
    centroid = np.array([(w * cols).sum(), (w * rows).sum()])
    px, _ = cam.project(p0)
    assert np.abs(centroid - px).max() < 0.35, (centroid, px)


@pytest.mark.slow
def test_clvox_render_in_a_child_process_and_the_command_line(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", camera=small_camera(g, 32, 24), spp=4)
    info = {}
    img = clvox.render(r.scene_xml, spp=4, variant="scalar_rgb", info=info)
    assert img.shape == (24, 32, 3) and img.dtype == np.float32 and img.max() > 0
    assert info["variant"] == "scalar_rgb" and info["spp"] == 4
    exr = tmp_path / "img.exr"
    cmd = [sys.executable, "-m", "clvox", "render", str(r.scene_xml), "--spp", "4", "--variant", "scalar_rgb",
           "-o", str(exr), "--png"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "variant scalar_rgb" in p.stderr and exr.is_file() and exr.with_suffix(".png").is_file()
    import OpenEXR

    with OpenEXR.File(str(exr)) as f:
        back = np.asarray(f.channels()["RGB"].pixels)
    assert back.shape == (24, 32, 3) and back.max() > 0
    bad = subprocess.run([sys.executable, "-m", "clvox", "render", str(tmp_path / "missing.xml")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("clvox render:")
    (tmp_path / "broken.xml").write_text("<scene version='3.0.0'><shape type='nope'/></scene>")
    bad = subprocess.run([sys.executable, "-m", "clvox", "render", str(tmp_path / "broken.xml"), "--variant",
                          "scalar_rgb"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "nope" in bad.stderr.strip().splitlines()[-1]


def test_automatic_variant_is_llvm_when_it_works_else_scalar(tmp_path):
    g = tube_grid()
    r = clvox.export.mitsuba(g, tmp_path / "out", camera=small_camera(g, 16, 12), spp=2)
    info = {}
    img = clvox.render(r.scene_xml, info=info)
    lib, ok, why = clvox.rendering.probe_llvm()
    assert info["variant"] == ("llvm_ad_rgb" if ok else "scalar_rgb")
    assert info["notes"] and why in info["notes"][0]
    assert img.shape == (12, 16, 3) and np.isfinite(img).all()


@pytest.mark.parametrize("lib, why", [("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", "killed by SIGABRT"),
                                      ("/nonexistent/libLLVM.so", "could not be found")])
def test_a_broken_llvm_falls_back_to_scalar(tmp_path, monkeypatch, lib, why):
    if lib.startswith("/usr") and not os.path.exists(lib):
        pytest.skip("LLVM 15 is not installed here")
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", lib)
    clvox.rendering.probe_llvm.cache_clear()
    try:
        g = tube_grid()
        r = clvox.export.mitsuba(g, tmp_path / "out", camera=small_camera(g, 8, 6), spp=1)
        said = []
        variant, _ = clvox.rendering.choose_variant(r.scene_xml, log=said.append)
        assert variant == "scalar_rgb" and "fallback" in said[0] and why in said[0]
    finally:
        clvox.rendering.probe_llvm.cache_clear()
