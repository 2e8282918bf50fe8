import numpy as np
import pytest

import clvox
from clvox import Image, InputError, write_exr, write_png
from clvox.types.image import read_exr, srgb_encode, to_png_array, write_image


def sample_image(h=5, w=7, aovs=True):
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, (h, w, 1))
    rgba = np.concatenate([rng.uniform(0, 1, (h, w, 3)) * a, a], axis=-1)  # premultiplied
    depth = rng.uniform(1, 100, (h, w))
    depth[0, 0] = np.inf
    extra = {"albedo": rng.uniform(0, 1, (h, w, 3)), "shadow": rng.uniform(0, 1, (h, w))} if aovs else {}
    return Image(rgba, depth, a[..., 0], aovs=extra)


@pytest.mark.parametrize("half", [True, False])
def test_exr_round_trip(tmp_path, half):
    im = sample_image()
    path = write_exr(tmp_path / "x.exr", im, half=half)
    ch = read_exr(path)
    assert set(ch) == {"R", "G", "B", "A", "Z", "coverage", "albedo.R", "albedo.G", "albedo.B", "shadow"}
    tol = 1e-3 if half else 0
    for i, c in enumerate("RGBA"):
        assert ch[c].dtype == (np.float16 if half else np.float32)
        np.testing.assert_allclose(ch[c], im.rgba[..., i], atol=tol)
    assert ch["Z"].dtype == np.float32
    np.testing.assert_array_equal(ch["Z"], im.depth)
    np.testing.assert_allclose(ch["albedo.G"], im.aovs["albedo"][..., 1], atol=tol)
    np.testing.assert_allclose(ch["shadow"], im.aovs["shadow"], atol=tol)


def test_exr_of_non_contiguous_layers(tmp_path):
    """Layers that are views (a transpose, a channel slice) must still land in the right pixels."""
    base = sample_image(6, 6, aovs=False)
    rgba = np.transpose(base.rgba, (1, 0, 2))  # a view with strides
    im = Image.__new__(Image)
    im.rgba, im.depth, im.coverage, im.aovs, im.timings = rgba, base.depth.T, base.coverage.T, {}, {}
    ch = read_exr(write_exr(tmp_path / "t.exr", im, half=False))
    np.testing.assert_array_equal(ch["R"], rgba[..., 0])
    np.testing.assert_array_equal(ch["Z"], base.depth.T)


def test_png_straight_alpha_and_opaque(tmp_path):
    from PIL import Image as PILImage

    im = sample_image(aovs=False)
    path = write_png(tmp_path / "a.png", im)
    arr = np.asarray(PILImage.open(path))
    assert arr.shape == (5, 7, 4)
    np.testing.assert_array_equal(arr, to_png_array(im))
    s = im.straight_rgba()
    np.testing.assert_allclose(arr[..., :3] / 255, srgb_encode(s[..., :3]), atol=0.6 / 255)
    np.testing.assert_allclose(arr[..., 3] / 255, im.rgba[..., 3], atol=0.6 / 255)
    opaque = np.asarray(PILImage.open(write_png(tmp_path / "b.png", im, background=(1, 1, 1), srgb=False)))
    assert opaque.shape == (5, 7, 3)
    np.testing.assert_allclose(opaque / 255, np.clip(im.over((1, 1, 1)), 0, 1), atol=0.6 / 255)


def test_writes_are_atomic(tmp_path, monkeypatch):
    im = sample_image()
    path = tmp_path / "keep.exr"
    write_exr(path, im)
    before = path.read_bytes()
    bad = Image(im.rgba, im.depth, im.coverage, aovs={"bad.name": im.coverage})
    with pytest.raises(InputError, match="AOV name"):
        write_exr(path, bad)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.exr"]  # no temporary left behind

    import PIL.Image

    def broken_save(self, *a, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(PIL.Image.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_png(tmp_path / "p.png", im)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.exr"]


def test_image_validation_and_names(tmp_path):
    with pytest.raises(InputError, match="rgba"):
        Image(np.zeros((4, 4, 3)), np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(InputError, match="depth"):
        Image(np.zeros((4, 4, 4)), np.zeros((4, 5)), np.zeros((4, 4)))
    with pytest.raises(InputError, match=r"\.exr"):
        write_exr(tmp_path / "x.png", sample_image())
    with pytest.raises(InputError, match="unknown image type"):
        write_image(tmp_path / "x.tiff", sample_image())
    assert clvox.write_exr is write_exr


def test_preview_to_exr_round_trip(tmp_path, runtime):
    scene = clvox.generate.plain_weave(3, 3, radius=0.3, twist=2.0)
    slices = clvox.make_slices(scene, samples_per_segment=6, device=runtime)
    cam = clvox.Camera.framing(*slices.bounds(), width=40, height=30)
    im = clvox.preview(slices, cam, shadow_size=32, sort="numpy", device=runtime)
    ch = read_exr(write_exr(tmp_path / "p.exr", im, half=False))
    np.testing.assert_array_equal(np.stack([ch[c] for c in "RGBA"], -1), im.rgba)
    np.testing.assert_array_equal(ch["coverage"], im.coverage)
