"""``clvox compare-gl`` on a built-in scene and on a scene file."""
import json

import pytest

pytest.importorskip("moderngl")

import clvox  # noqa: E402
from clvox.commands import main  # noqa: E402

pytestmark = pytest.mark.gl


def test_compare_gl_prints_a_report(capsys, tmp_path):
    out = tmp_path / "cmp.json"
    assert main(["compare-gl", "weave", "--msaa", "4", "--density", "mean", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "occupancy agreement" in text and "IoU" in text and "page tables identical" in text
    assert "fiber direction angle" in text
    data = json.loads(out.read_text())
    assert data["comparison"]["agreement"] >= 0.999 and data["gl"]["backend"] == "gl"


def test_compare_gl_on_a_scene_file(capsys, tmp_path):
    path = tmp_path / "yarn.npz"
    clvox.save_scene(clvox.generate.single_yarn((1, 0.3, 0.1), length=1.5, n_points=3, radius=0.15), path)
    assert main(["compare-gl", str(path), "--msaa", "1", "--density", "last"]) == 0
    text = capsys.readouterr().out
    assert "voxel size 0.075" in text and "not comparable voxel by voxel" in text


def test_compare_gl_unknown_scene(capsys):
    assert main(["compare-gl", "no-such-scene"]) == 2
    assert "nor a built-in scene" in capsys.readouterr().err
