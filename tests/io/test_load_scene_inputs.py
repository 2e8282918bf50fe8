"""load_scene and the scene it builds refuse wrong types and absurd values with an InputError that
names the argument, option or field (and the bound)."""
import warnings
from pathlib import Path

import numpy as np
import pytest

import clvox
from clvox.errors import InputError, OptionError
from clvox.types.scene import MAX_COORDINATE

ROOT = Path(__file__).resolve().parents[2]
TWILL = ROOT / "examples" / "scenes" / "twill.wif"
WARN_WIF = ROOT / "tests" / "data" / "wif" / "warn_wif" / "default warp color too big.wif"


@pytest.mark.parametrize("path", [None, 42, [str(TWILL)], bytes(str(TWILL), "utf-8")])
def test_path_of_the_wrong_type(path):
    with pytest.raises(InputError, match="path must be a file path"):
        clvox.load_scene(path)


def test_a_directory(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        clvox.load_scene(tmp_path)


@pytest.mark.parametrize("options, needle", [
    ({"repeats": "x"}, "repeats='x'"), ({"repeats": (1, "a")}, "repeats="), ({"repeats": 0}, "repeats=0"),
    ({"repeats": True}, "repeats=True"), ({"twist": "a"}, "twist must be numbers"),
    ({"crimp": "a"}, "crimp='a': must be a number"), ({"bend": "a"}, "bend='a': must be a number"),
    ({"crimp": float("nan")}, "crimp=nan: must be a finite"), ({"radius": -1.0}, "radius=-1: must be a positive"),
])
def test_wrong_option_values_name_the_option(options, needle):
    with pytest.raises(InputError) as exc:
        clvox.load_scene(TWILL, **options)
    assert str(exc.value).startswith(f"{TWILL}: ") and needle in str(exc.value)


@pytest.mark.parametrize("options, option, bound", [
    ({"radius": 1e6}, "radius", "at most 2 "), ({"bend": 1e9}, "bend", "below 1.25"),
    ({"bend": 1.0}, "bend", "more than once around"), ({"crimp": 1e9}, "crimp", "crimp at most 5"),
    ({"warp_spacing": 1e300}, "warp_spacing", "0.0001..10000"), ({"weft_spacing": 1e-300}, "weft_spacing", "0.0001"),
    ({"warp_spacing": 100.0, "units": "m"}, "warp_spacing", "1e-07..10 scene units"),
])
def test_absurd_wif_options_are_option_errors_with_their_bound(options, option, bound):
    with pytest.raises(OptionError) as exc:
        clvox.load_scene(TWILL, **options)
    e = exc.value
    assert e.option == option and bound in str(e) and e.where == str(TWILL)
    cli = e.for_command_line({option: "--" + option.replace("_", "-")})
    assert cli.startswith(f"{TWILL}: --{option.replace('_', '-')} ") and bound in cli


def test_plausible_wif_options_still_load():
    for options in ({"radius": 2.0}, {"bend": 0.5}, {"crimp": 4.0}, {"warp_spacing": 1e-3, "weft_spacing": 1e-3,
                                                                          "radius": 2e-4}):
        assert clvox.load_scene(TWILL, **options).n_yarns == 16


def test_thickness_of_the_file_beyond_the_bound_names_the_field(tmp_path):
    path = tmp_path / "thick.wif"
    path.write_text(TWILL.read_text().replace("Thickness=0.08", "Thickness=0.8", 1))
    assert "Thickness=0.8" in path.read_text()
    with pytest.raises(InputError, match=r"Thickness: a yarn radius \(half the thickness\) of 4, more than 2 times"):
        clvox.load_scene(path)


def test_left_out_threads_are_counted():
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        clvox.load_scene(WARN_WIF)
    text = [str(w.message) for w in got]
    assert any("ends 5..12 are on no shaft and carry no data; left out (8 ends; 4 kept)" in t for t in text), text
    assert any("picks 7..13" in t and "left out (7 picks; 6 kept)" in t for t in text), text


def test_scene_coordinates_and_radii_within_float32_bounds():
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 1, 0]])
    with pytest.raises(InputError, match=r"yarn 0, point 2: coordinate 2e\+16 is beyond \+-1e\+15"):
        clvox.Scene([line * np.array([[1], [1], [1e16]])])
    with pytest.raises(InputError, match="yarn 0: radius 1e-20 is outside 1e-15..1e.15"):
        clvox.Scene([line], radius=1e-20)
    assert clvox.Scene([line * MAX_COORDINATE / 2]).n_yarns == 1
    with pytest.raises(InputError, match="closed must be True or False"):
        clvox.Scene([line], closed="yes")


@pytest.mark.parametrize("kw, needle", [
    ({"width": 0}, "camera: width must be a positive integer"), ({"height": 0}, "camera: height"),
    ({"width": 1.5}, "camera: width"), ({"width": "a"}, "camera: width"),
    ({"fov_deg": float("nan")}, r"fov_deg must be a number in \(0, 180\)"),
    ({"fov_deg": 0}, r"fov_deg must be a number in \(0, 180\)"),
])
@pytest.mark.parametrize("make", ["look_at", "framing"])
def test_camera_refuses_a_bad_view_at_construction(kw, needle, make):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning on the way to the error
        with pytest.raises(InputError, match=needle):
            if make == "look_at":
                clvox.Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), **kw)
            else:
                clvox.Camera.framing((0, 0, 0), (1, 1, 1), **kw)
