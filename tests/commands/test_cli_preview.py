import json

import numpy as np
import pytest

import clvox
from clvox.commands import main
from clvox.types.image import read_exr


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "weave.npz"
    clvox.save_scene(clvox.generate.plain_weave(3, 3, radius=0.3, twist=3.0), path)
    return path


def test_preview_command_writes_exr_and_png(scene_file, tmp_path, capsys):
    out = tmp_path / "w.exr"
    assert main(["preview", str(scene_file), "-o", str(out), "--size", "40x30", "--sort", "numpy",
                 "--samples-per-segment", "6", "--shadow-size", "32", "--timings"]) == 0
    ch = read_exr(out)
    assert ch["R"].shape == (30, 40) and ch["A"].max() > 0.5
    text = capsys.readouterr().out
    assert "40x30" in text and "compositing" in text
    png = tmp_path / "w.png"
    assert main(["preview", str(scene_file), "-o", str(png), "--size", "24x16", "--sort", "numpy",
                 "--eye", "1", "-4", "3", "--no-shadows", "--background", "1", "1", "1"]) == 0
    assert png.stat().st_size > 0


def test_preview_command_camera_file(scene_file, tmp_path):
    cam = clvox.Camera.look_at((1, -3, 3), (1, 1, 0), (0, 0, 1), 40, 20, 10)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_dict()))
    out = tmp_path / "c.exr"
    assert main(["preview", str(scene_file), "--camera", str(tmp_path / "cam.json"), "-o", str(out),
                 "--sort", "numpy", "--no-shadows"]) == 0
    expect = clvox.preview(clvox.make_slices(clvox.load_scene(scene_file)), cam, shadows=False, sort="numpy")
    np.testing.assert_allclose(read_exr(out)["A"], expect.rgba[..., 3], atol=1e-3)


def test_preview_command_errors(scene_file, tmp_path, capsys):
    assert main(["preview", str(tmp_path / "missing.npz"), "-o", str(tmp_path / "x.png")]) == 2
    assert "no such scene file" in capsys.readouterr().err
    assert main(["preview", str(scene_file), "-o", str(tmp_path / "x.tif"), "--size", "8x8", "--sort", "numpy",
                 "--no-shadows"]) == 2
    assert "unknown image type" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["preview", str(scene_file), "-o", "x.png", "--size", "big"])
