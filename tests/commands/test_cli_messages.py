"""What a new user sees when an input is wrong: one line that names the option or field and its
bound, no Python warnings, no Python advice; memory refused before it is allocated; the shared
loading options of prep and preview."""
import re

import numpy as np
import pytest

import clvox
from clvox.commands import build_parser, main

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
TWILL = str(ROOT / "examples" / "scenes" / "twill.wif")
WARN_WIF = str(ROOT / "tests" / "data" / "wif" / "warn_wif" / "default warp color too big.wif")
SMALL = ["--size", "48x36", "--quiet"]
VIEW = ["--size", "48x36"]


def one_line(capsys, command="prep") -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Warning" not in err and "make_slices(" not in err and "Traceback" not in err
    return err


@pytest.mark.parametrize("fov", ["0", "nan", "180", "-5", "inf", "abc"])
@pytest.mark.parametrize("command", ["prep", "preview"])
def test_fov_outside_its_range_is_one_line_naming_it(tmp_path, capsys, command, fov):
    with pytest.raises(SystemExit) as exc:
        main([command, TWILL, "--fov", fov, "-o", str(tmp_path / "out.png"), *SMALL[:2]])
    assert exc.value.code == 2
    err = one_line(capsys)
    assert err.startswith(f"clvox {command}: error: argument --fov: ") and "0 < fov < 180" in err


def wif_with(tmp_path, key: str, value: str):
    text = open(TWILL).read()
    assert re.search(rf"^{key}=", text, re.M)
    path = tmp_path / f"{key}.wif"
    path.write_text(re.sub(rf"^{key}=.*$", f"{key}={value}", text, count=1, flags=re.M))
    return str(path)


@pytest.mark.parametrize("argv, needles", [
    (["--radius", "1e6"], ["--radius 1e+06:", "at most 2"]),
    (["--bend", "1e9"], ["--bend 1e+09:", "below 1.25"]),
    (["--bend", "1"], ["--bend 1:", "more than once around"]),
    (["--crimp", "1e9"], ["--crimp 1e+09:", "crimp at most 5"]),
    (["--crimp", "-1"], ["--crimp -1:", ">= 0"]),
    (["--warp-spacing", "1e-300"], ["--warp-spacing 1e-300:", "0.0001..10000 scene units"]),
    (["--repeats", "2", "--weft-spacing", "1e300"], ["--weft-spacing 1e+300:", "0.0001..10000"]),
    (["--profile", "plies:300"], ["--profile plies:300:", "at most 97 plies"]),
])
def test_absurd_options_name_the_option_and_the_bound(tmp_path, capsys, argv, needles):
    out = tmp_path / "out"
    assert main(["prep", TWILL, *argv, "-o", str(out), *SMALL]) == 2
    err = one_line(capsys)
    assert err.startswith("clvox prep: ") and all(n in err for n in needles), err
    assert not out.exists()


@pytest.mark.parametrize("value", ["1e300", "1e-300"])
def test_absurd_wif_spacing_names_the_field_and_line(tmp_path, capsys, value):
    path = wif_with(tmp_path, "Spacing", value)
    assert main(["preview", path, "-o", str(tmp_path / "p.png"), *VIEW]) == 2
    err = one_line(capsys)
    assert re.search(r"\[WARP\] line \d+: Spacing=1e[+-]300 is 1e[+-]\d+ mm", err) and "0.0001..10000 mm" in err


def test_far_obj_coordinates_name_the_point_and_the_bound(tmp_path, capsys):
    path = tmp_path / "far.obj"
    path.write_text("v 0 0 0\nv 1e30 0 0\nv 2e30 1 0\nl 1 2 3\n")
    assert main(["preview", str(path), "-o", str(tmp_path / "p.png"), *VIEW]) == 2
    assert "yarn 0, point 1: coordinate 1e+30 is beyond +-1e+15" in one_line(capsys, "preview")


@pytest.mark.parametrize("command", ["prep", "preview"])
def test_a_directory_as_input_says_so(tmp_path, capsys, command):
    assert main([command, str(tmp_path), "-o", str(tmp_path / "out.png"), *(SMALL if command == "prep" else VIEW)]) == 2
    assert f"{tmp_path}: is a directory" in one_line(capsys, command)


def test_reader_warnings_are_one_line_each_without_source(capsys):
    assert main(["prep", WARN_WIF, "--plan-only", *SMALL]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("clvox: warning: ") for line in err), err
    assert any(f"{WARN_WIF}: [WARP] line 82: Threads=12, but ends 5..12 are on no shaft" in line
               and "left out (8 ends; 4 kept)" in line for line in err)
    assert not any("r.warn(" in line or "ReaderWarning" in line for line in err)


def test_preview_takes_the_loading_options_of_prep(tmp_path, capsys):
    def loading(command):
        sub = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
        group = next(g for g in sub._action_groups if g.title.startswith("loading"))
        return sorted(o for a in group._group_actions for o in a.option_strings)

    assert loading("preview") == loading("prep") and "--repeats" in loading("preview")
    assert main(["preview", TWILL, "-o", str(tmp_path / "one.png"), *VIEW]) == 0
    assert main(["preview", TWILL, "--repeats", "2", "--profile", "plies", "--twist", "3", "-o",
                 str(tmp_path / "four.png"), *VIEW]) == 0
    one, four = (int(re.search(r"(\d+) slices", line).group(1)) for line in capsys.readouterr().out.splitlines())
    assert four > 3 * one


@pytest.fixture
def little_memory(monkeypatch):
    """This machine, as if only 64 MiB of memory were available."""
    monkeypatch.setattr(clvox.cl, "host_memory_available", lambda: 64 << 20)


def test_preview_size_beyond_memory_is_refused_before_rendering(tmp_path, capsys, little_memory, monkeypatch):
    ran, real = [], clvox.preview
    monkeypatch.setattr(clvox, "preview", lambda *a, **k: ran.append(1) or real(*a, **k))
    out = tmp_path / "big.png"
    assert main(["preview", TWILL, "--size", "4000x3000", "-o", str(out), "--no-shadows"]) == 2
    err = one_line(capsys, "preview")
    assert err.startswith("clvox preview: --size 4000x3000: needs about ") and "the 64.00 MiB of memory" in err
    assert "smaller --size" in err and not out.exists() and not ran
    assert main(["preview", TWILL, "--size", "64x48", "-o", str(tmp_path / "small.png")]) == 0 and ran


def test_prep_size_beyond_memory_is_refused_before_voxelizing(tmp_path, capsys, little_memory, monkeypatch):
    import importlib

    monkeypatch.setattr(importlib.import_module("clvox.voxelizer"), "voxelize",
                        lambda *a, **k: pytest.fail("the voxelizer ran"))
    out = tmp_path / "out"
    assert main(["prep", TWILL, "--size", "4000x3000", "-o", str(out), "--quiet"]) == 2
    err = one_line(capsys)
    assert err.startswith("clvox prep: --size 4000x3000: needs about ") and "voxelization" in err
    assert "--memory-budget" in err and not out.exists()


def test_preview_memory_estimate_grows_with_the_pixels():
    from clvox.compositor import memory_estimate

    scene = clvox.load_scene(TWILL)
    slices = clvox.make_slices(scene)
    small, big = (memory_estimate(clvox.Camera.framing(*slices.bounds(), width=w, height=h), slices,
                                  image_file=".png") for w, h in ((100, 100), (1000, 1000)))
    assert big.parts["image"] == 100 * small.parts["image"] == 24 * 10**6
    assert big.host == (24 + 8) * 10**6  # downloaded layers, the PNG writer's arrays
    assert big.parts["tile entries"] > 10 * small.parts["tile entries"] > 0


def test_prep_default_size_and_stage_lines_without_a_terminal(tmp_path, capsys):
    args = build_parser().parse_args(["prep", TWILL, "-o", "x"])
    assert tuple(args.size) == (320, 240)
    assert main(["prep", TWILL, "--size", "48x36", "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err  # captured: no terminal, so a line per stage with its seconds
    for stage in ("load", "plan", "slices", "voxelize", "export", "preview"):
        assert re.search(rf"^{stage}  \d+\.\d\d s$", err, re.M), err


def test_steeply_crimped_yarns_are_resampled_within_the_planned_spacing():
    """Sharply bent yarns (radius twice the spacing): the arc table underestimates their length, so
    the plan resamples them until the slices are close enough for the voxelizer."""
    from clvox.voxelizer.common import SPACING_TOLERANCE

    scene = clvox.load_scene(TWILL, radius=2.0)
    plan = clvox.plan(scene, clvox.Camera.framing(*scene.bounds(), width=1280, height=720))
    plain = clvox.make_slices(scene, spacing=plan.spacing)
    assert float(plain.spacing.max()) > SPACING_TOLERANCE * plan.spacing  # what the plan corrects
    slices = plan.make_slices(scene)
    assert float(slices.spacing.max()) <= SPACING_TOLERANCE * plan.spacing
    assert np.all(slices.spacing[slices.spacing > 0] > 0)
