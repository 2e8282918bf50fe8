import warnings

import numpy as np
import pytest

import clvox
from clvox import InputError, Scene, SliceProfile
from clvox.types.scene import DuplicatePointWarning


def line(n=4):
    return np.stack([np.arange(n), np.zeros(n), np.zeros(n)], axis=1).astype(float)


def test_scene_stores_yarns_concatenated():
    s = Scene([line(3), line(5) + 1], radius=[0.1, 0.2], twist=1.5)
    assert s.n_yarns == 2
    assert s.offsets.tolist() == [0, 3, 8]
    np.testing.assert_array_equal(s.yarn(1), line(5) + 1)
    assert s.radius.tolist() == [0.1, 0.2] and s.twist.tolist() == [1.5, 1.5]
    assert s.n_segments().tolist() == [2, 4]


@pytest.mark.parametrize("bad, message", [
    ([line(), np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0]])], "yarn 1, point 2"),
    ([line(), np.array([[0, 0, 0], [1, np.inf, 0]])], "yarn 1, point 1"),
    ([np.array([[0.0, 0, 0]])], "yarn 0: needs at least 2"),
    ([np.zeros((3, 2))], "yarn 0: control points must have shape (n, 3)"),
])
def test_bad_points_are_named(bad, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Scene(bad)


def test_consecutive_duplicates_removed_with_warning():
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    with pytest.warns(DuplicatePointWarning, match="yarn 0: removed 1 consecutive duplicate"):
        s = Scene([pts])
    assert len(s.yarn(0)) == 3


def test_only_duplicates_is_an_error():
    pts = np.array([[0, 0, 0], [0, 0, 0]], float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DuplicatePointWarning)
        with pytest.raises(InputError, match="yarn 0: needs at least 2 distinct"):
            Scene([pts])


def test_closed_yarn_drops_repeated_first_point():
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0]], float)
    with pytest.warns(DuplicatePointWarning):
        s = Scene([pts], closed=True)
    assert len(s.yarn(0)) == 3 and s.n_segments().tolist() == [3]


@pytest.mark.parametrize("radius, message", [(0.0, "yarn 0: radius"), (-1, "yarn 0: radius"),
                                             ([0.1, np.nan], "yarn 1: radius"), ([0.1], "one per yarn")])
def test_bad_radius(radius, message):
    with pytest.raises(InputError, match=message):
        Scene([line(), line()], radius=radius)


def test_bad_color_and_twist():
    with pytest.raises(InputError, match="yarn 1: color"):
        Scene([line(), line()], color=[[1, 1, 1], [2, 0, 0]])
    with pytest.raises(InputError, match="yarn 0: twist"):
        Scene([line()], twist=np.inf)


def test_profile_validation():
    with pytest.raises(InputError, match="2-D"):
        SliceProfile(np.zeros(4), np.zeros((4, 3)))
    with pytest.raises(InputError, match=r"albedo must have shape \(H, W, 3\)"):
        SliceProfile(np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(InputError, match=r"density values must lie in \[0, 1\]"):
        SliceProfile(np.full((4, 4), 1.5), np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="non-finite value at index"):
        SliceProfile(np.full((4, 4), np.nan), np.zeros((4, 4, 3)))


def test_disc_profile_is_the_inscribed_circle():
    p = SliceProfile.disc(16)
    x, y = p.texel_centers()
    np.testing.assert_array_equal(p.density > 0, x * x + y * y <= 1)
    assert p.density[8, 8] == 1 and p.density[0, 0] == 0


def test_plies_profile_has_fibers_and_occlusion():
    p = SliceProfile.plies(3, 40, res=64, seed=3)
    assert p.shape == (64, 64)
    assert 0.15 < p.density.mean() < 0.6
    x, y = p.texel_centers()
    assert p.density[x * x + y * y > 1.05].max() == 0  # nothing outside the yarn
    # occlusion darkens the centre of the yarn relative to its rim
    fib = p.density > 0.5
    inner = fib & (x * x + y * y < 0.2)
    outer = fib & (x * x + y * y > 0.6)
    if inner.any() and outer.any():
        assert p.albedo[inner, 0].mean() < p.albedo[outer, 0].mean()
    np.testing.assert_array_equal(SliceProfile.plies(3, 40, res=64, seed=3).density, p.density)


def test_profile_from_png_and_exr(tmp_path):
    import OpenEXR
    from PIL import Image

    rgba = np.zeros((6, 5, 4), np.uint8)
    rgba[0, :, 3] = 255  # top row of the picture is opaque
    rgba[..., 0] = 128
    Image.fromarray(rgba, "RGBA").save(tmp_path / "p.png")
    p = SliceProfile.from_image(tmp_path / "p.png")
    assert p.shape == (6, 5)
    assert p.density[-1].min() == 1 and p.density[:-1].max() == 0  # flipped: picture top = +Y = last row
    np.testing.assert_allclose(p.albedo[..., 0], 128 / 255)
    img = np.random.default_rng(0).random((4, 3, 4)).astype(np.float32)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"RGBA": img}) as f:
        f.write(str(tmp_path / "p.exr"))
    q = SliceProfile.from_image(tmp_path / "p.exr")
    np.testing.assert_array_equal(q.density, img[::-1, :, 3])
    with pytest.raises(InputError, match="does not exist"):
        SliceProfile.from_image(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="bad.png is not a readable PNG"):
        SliceProfile.from_image(tmp_path / "bad.png")


def test_scene_round_trips_exactly(tmp_path, rng):
    s = Scene([rng.normal(size=(5, 3)), rng.normal(size=(7, 3))], radius=[0.3, 0.1], twist=[1.0, -2.0],
              profile=SliceProfile.plies(2, 10, res=16, seed=1), closed=[False, True], color=[[1, 0, 0], [0, 1, 0]])
    clvox.save_scene(s, tmp_path / "s.npz")
    t = clvox.load_scene(tmp_path / "s.npz")
    for name in ("points", "offsets", "radius", "twist", "closed", "color"):
        np.testing.assert_array_equal(getattr(t, name), getattr(s, name))
        assert getattr(t, name).dtype == getattr(s, name).dtype
    np.testing.assert_array_equal(t.profile.density, s.profile.density)
    np.testing.assert_array_equal(t.profile.albedo, s.profile.albedo)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_load_scene_errors(tmp_path):
    with pytest.raises(InputError, match="no such scene file"):
        clvox.load_scene(tmp_path / "x.npz")
    with pytest.raises(InputError, match="unknown scene file type"):
        clvox.load_scene(tmp_path / "x.abc")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="bad.npz: not a readable .npz"):
        clvox.load_scene(tmp_path / "bad.npz")


def test_plain_weave_interlaces():
    s = clvox.generate.plain_weave(4, 3, spacing=2.0, radius=0.4)
    assert s.n_yarns == 7
    warp0, weft0 = s.yarn(0), s.yarn(4)
    assert warp0[0, 2] == pytest.approx(0.4) and weft0[0, 2] == pytest.approx(-0.4)  # warp over at (0, 0)
    assert warp0[1, 2] == pytest.approx(-0.4)  # under at (0, 1)
    np.testing.assert_allclose(warp0[:, 1], [0, 2, 4])
    for target in (2_500_000, 17_600_000, 35_200_000):
        w = clvox.generate.plain_weave_size(target, 25)
        assert abs(2 * w * ((w - 1) * 25 + 1) - target) < 0.01 * target


def test_plain_weave_slice_count_formula():
    s = clvox.generate.plain_weave(5, 4)
    sl = clvox.make_slices(s, samples_per_segment=7, backend="numpy")
    assert len(sl) == 5 * ((4 - 1) * 7 + 1) + 4 * ((5 - 1) * 7 + 1)


def test_saved_files_get_the_usual_permissions(tmp_path):
    import os
    import stat

    s = clvox.generate.plain_weave(2, 2)
    clvox.save_scene(s, tmp_path / "s.npz")
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(tmp_path / "s.npz").st_mode) == 0o666 & ~mask
