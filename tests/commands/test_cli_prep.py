"""clvox prep: end to end on a tiny scene, --plan-only, no lost work, one-line errors, sequences."""
import json
import subprocess
import sys

import numpy as np
import pytest

import clvox
from clvox.commands import build_parser, main
from clvox.commands.prep import parse_bytes

SMALL = ["--size", "48x36", "--quiet"]


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "weave.npz"
    clvox.save_scene(clvox.generate.plain_weave(3, 3, radius=0.3, twist=3.0), path)
    return path


@pytest.fixture(scope="module")
def prepped(scene_file, tmp_path_factory):
    """One prep run shared by the tests that only read its output."""
    out = tmp_path_factory.mktemp("prep") / "out"
    assert main(["prep", str(scene_file), "-o", str(out), *SMALL]) == 0
    return out


def leftovers(folder):
    """Hidden staging directories or temporary files left beside an output."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_prep_writes_export_preview_and_manifest(prepped, scene_file):
    names = {p.name for p in prepped.iterdir()}
    assert {"scene.xml", "volumes", "export.json", "preview.png", "camera.json", "prep.json"} <= names
    assert not leftovers(prepped.parent) and not leftovers(prepped)
    manifest = json.loads((prepped / "prep.json").read_text())
    frame = manifest["frames"][0]
    assert frame["status"] == "ok" and frame["plan"]["voxel_size"] == frame["grid"]["voxel_size"]
    assert frame["export"]["media"] >= 1 and set(manifest["seconds"]) >= {"load", "plan", "voxelize", "export"}
    cam = clvox.Camera.from_json(prepped / "camera.json")
    assert (cam.width, cam.height) == (48, 36)
    from PIL import Image

    with Image.open(prepped / "preview.png") as im:
        assert im.size == (48, 36) and np.asarray(im)[..., 3].max() > 0


@pytest.mark.mitsuba
def test_prepped_scene_renders(prepped, tmp_path):
    pytest.importorskip("mitsuba")
    out = tmp_path / "r.exr"
    assert main(["render", str(prepped / "scene.xml"), "--spp", "2", "--variant", "scalar_rgb", "-o", str(out),
                 "--quiet"]) == 0
    from clvox.types.image import read_exr

    rgb = np.stack([read_exr(out)[c] for c in "RGB"], axis=-1)
    assert rgb.shape == (36, 48, 3) and rgb.max() > 0


def test_prep_makes_slices_once_reuses_the_occupancy_and_copies_no_slice(scene_file, tmp_path, monkeypatch,
                                                                         no_slice_downloads):
    """Planning's slices and occupancy are what prep voxelizes and previews: the slices are made
    once, stage 1 runs only for the grids planning counted, and no slice reaches the host."""
    import clvox.resampling
    from clvox.voxelizer.occupancy import OccupancyStage

    calls = {"make_slices": 0, "occupancy": 0, "counted": 0}

    def counting(name, fn):
        def wrapper(*a, **kw):
            calls[name] += 1
            return fn(*a, **kw)
        return wrapper

    monkeypatch.setattr(clvox.resampling, "make_slices_opencl",
                        counting("make_slices", clvox.resampling.make_slices_opencl))
    monkeypatch.setattr(OccupancyStage, "occupancy", counting("occupancy", OccupancyStage.occupancy))
    monkeypatch.setattr(OccupancyStage, "count_blocks", counting("counted", OccupancyStage.count_blocks))
    out = tmp_path / "o"
    assert main(["prep", str(scene_file), "-o", str(out), *SMALL]) == 0
    assert calls["make_slices"] == 1 and calls["counted"] >= 1 and calls["occupancy"] == calls["counted"]
    assert no_slice_downloads == [] and (out / "preview.png").is_file()


def test_summary_table_on_stdout(scene_file, tmp_path, capsys):
    assert main(["prep", str(scene_file), "-o", str(tmp_path / "o"), "--no-preview", *SMALL]) == 0
    text = capsys.readouterr().out
    for label in ("scene", "plan", "slices", "grid", "export", "time", "next: clvox render"):
        assert label in text
    assert not (tmp_path / "o" / "preview.png").exists()


def test_plan_only_prints_the_plan_and_writes_nothing(scene_file, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["prep", str(scene_file), "--plan-only", "-o", str(out), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "voxel size" in text and "memory" in text and "slices" in text and "why:" in text
    assert list(tmp_path.iterdir()) == []


def test_non_empty_output_needs_force(scene_file, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["prep", str(scene_file), "-o", str(out), *SMALL]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--force" in err
    assert (out / "keep.txt").read_text() == "mine"
    assert main(["prep", str(scene_file), "-o", str(out), "--force", "--no-preview", *SMALL]) == 0
    assert not (out / "keep.txt").exists() and (out / "scene.xml").exists()


@pytest.mark.parametrize("stage", ["export", "preview"])
def test_interrupted_run_keeps_the_previous_output(scene_file, tmp_path, monkeypatch, stage):
    out = tmp_path / "out"
    assert main(["prep", str(scene_file), "-o", str(out), "--no-preview", *SMALL]) == 0
    before = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    import clvox.commands.prep as prep
    real = clvox.export.mitsuba

    def export_then_stop(grid, out_dir, **kw):
        result = real(grid, out_dir, **kw)
        if stage == "export":
            raise KeyboardInterrupt
        return result

    def stop(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(clvox.export, "mitsuba", export_then_stop)
    monkeypatch.setattr(clvox, "preview", stop)
    assert prep.EXIT_FRAMES_FAILED == 3
    assert main(["prep", str(scene_file), "-o", str(out), "--force", *SMALL]) == 130
    after = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    assert after == before
    assert not leftovers(tmp_path)


@pytest.mark.parametrize("argv, needle", [
    (["missing.wif"], "no such scene file"),
    (["{tmp}/scene.xyz"], "unknown scene file type"),
    (["{scene}", "--units", "cm"], "do not apply to .npz"),
    (["{scene}", "--target", "1", "1", "0"], "--target needs --eye"),
    (["{scene}", "--eye", "0", "0", "5", "--target", "0", "1", "10"], "sees none of the cloth"),
    (["{scene}", "--profile", "nonsense"], "--profile"),
    (["{scene}", "--camera", "{tmp}/nocam.json"], "no such camera file"),
    (["{scene}", "--common-grid"], "--common-grid applies to a numbered sequence"),
    (["{tmp}/frames_%04d.bcc"], "no files match"),
])
def test_bad_input_is_one_line_and_writes_nothing(scene_file, tmp_path, capsys, argv, needle):
    (tmp_path / "scene.xyz").write_text("hello")
    argv = [a.format(tmp=tmp_path, scene=scene_file) for a in argv]
    out = tmp_path / "out"
    assert main(["prep", *argv, "-o", str(out), *SMALL]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("clvox prep: ") and needle in err
    assert not out.exists()


def test_missing_output_is_an_error(scene_file, capsys):
    assert main(["prep", str(scene_file), *SMALL]) == 2
    assert "-o OUT_DIR" in capsys.readouterr().err


def test_memory_sizes():
    assert parse_bytes("2G") == 2 * 2**30 and parse_bytes("512M") == 512 * 2**20
    assert parse_bytes("1.5GiB") == int(1.5 * 2**30) and parse_bytes("64k") == 65536
    assert parse_bytes("1000") == 1000 and parse_bytes("3 GB") == 3 * 2**30
    for bad in ("", "2X", "-1G", "0", "G"):
        with pytest.raises(ValueError):
            parse_bytes(bad)


def test_memory_budget_flag_reaches_the_plan(scene_file, tmp_path, capsys):
    assert main(["prep", str(scene_file), "--plan-only", "--memory-budget", "3M", "--quality", "final",
                 "--size", "200x150"]) == 0
    text = capsys.readouterr().out
    assert "budget 3.00 MiB" in text and "coarsened" in text


def test_help_is_enough_for_a_new_user():
    top = build_parser().format_help()
    assert "prep" in top
    text = subprocess.run([sys.executable, "-m", "clvox", "prep", "--help"], capture_output=True, text=True,
                          check=True).stdout
    for needle in (".wif", ".bcc", ".obj", ".npz", "%04d", "--plan-only", "--memory-budget", "--common-grid",
                   "--radius", "--profile", "--layout", "exit status", "clvox render"):
        assert needle in text


# -- sequences ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def frames(waving_frames):
    return waving_frames


def test_sequence_skips_and_reports_a_bad_frame(frames, tmp_path, capsys):
    out = tmp_path / "anim"
    rc = main(["prep", str(frames / "frame_%04d.bcc"), "--radius", "0.3", "-o", str(out), "--no-preview", *SMALL])
    assert rc == 3
    cap = capsys.readouterr()
    assert "frame 3" in cap.err and "promises" in cap.err
    assert "FAILED" in cap.out and "3 of 4 frames" in cap.out
    assert sorted(p.name for p in out.iterdir()) == ["camera.json", "frame_0001", "frame_0002", "frame_0004",
                                                      "prep.json"]
    for f in ("frame_0001", "frame_0002", "frame_0004"):
        assert (out / f / "scene.xml").exists()
    manifest = json.loads((out / "prep.json").read_text())
    assert manifest["missing_frames"] == []
    status = {e["frame"]: e["status"] for e in manifest["frames"]}
    assert status == {1: "ok", 2: "ok", 3: "failed", 4: "ok"}
    assert "frame_0003.bcc" in next(e["error"] for e in manifest["frames"] if e["frame"] == 3)


def test_common_grid_gives_every_frame_the_same_grid_and_layout(frames, tmp_path):
    out = tmp_path / "anim"
    assert main(["prep", str(frames / "frame_%04d.bcc"), "--radius", "0.3", "--common-grid", "-o", str(out),
                 "--no-preview", *SMALL]) == 3
    manifest = json.loads((out / "prep.json").read_text())
    ok = [e for e in manifest["frames"] if e["status"] == "ok"]
    grids = {json.dumps({k: e["grid"][k] for k in ("origin", "voxel_size", "shape", "block_size")}) for e in ok}
    assert len(grids) == 1
    xml = {(out / e["dir"] / "scene.xml").read_text() for e in ok}
    assert len(xml) == 1  # the same boxes and media; only the volumes differ
    vols = [(out / e["dir"] / "volumes" / "b00000.density.vol").read_bytes() for e in ok]
    assert vols[0] != vols[1]
    # without it, each frame gets its own plan
    assert main(["prep", str(frames / "frame_%04d.bcc"), "--radius", "0.3", "-o", str(tmp_path / "b"),
                 "--no-preview", *SMALL]) == 3
    alone = json.loads((tmp_path / "b" / "prep.json").read_text())
    assert len({json.dumps(e["grid"]["shape"]) for e in alone["frames"] if e["status"] == "ok"}) > 1
