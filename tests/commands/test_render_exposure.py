"""clvox render on the example: progress through the first pass, and a well-exposed PNG beside an
unscaled EXR (the exposure rule: the covered pixels' log-average luminance to mid grey)."""
import re

import numpy as np
import pytest
from PIL import Image as PILImage

import clvox
from clvox.commands import main
from clvox.types.image import read_exr
from clvox.rendering import EXPOSURE_KEY, LUMINANCE, auto_exposure, to_srgb8

pytestmark = pytest.mark.mitsuba
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    out = tmp_path_factory.mktemp("example") / "out"
    assert main(["prep", str(ROOT / "examples" / "scenes" / "twill.wif"), "--size", "64x48", "-o", str(out),
                 "--quiet", "--no-preview"]) == 0
    return out


def log_average(lum):
    covered = lum[lum > 0]
    return float(np.exp(np.mean(np.log(covered))))


def test_png_is_exposed_by_the_rule_and_the_exr_is_not_scaled(example, capsys):
    assert main(["render", str(example / "scene.xml"), "--spp", "4", "--png"]) == 0
    err = capsys.readouterr().err
    stops = float(re.search(r"PNG exposure ([+-]\d+\.\d\d) stops", err).group(1))
    assert re.search(r"^render \(load, compile, passes\)  \d+\.\d\d s$", err, re.M)  # a line: no terminal here
    exr = read_exr(example / "render.exr")
    linear = np.stack([exr[c] for c in "RGB"], axis=-1).astype(np.float64)
    assert abs(auto_exposure(linear) - stops) < 0.006
    lum = linear @ np.asarray(LUMINANCE)
    assert abs(log_average(lum * 2.0 ** auto_exposure(linear)) - EXPOSURE_KEY) < 1e-6
    png = np.asarray(PILImage.open(example / "render.png"))
    assert np.array_equal(png, to_srgb8(linear, auto_exposure(linear)))
    covered = lum > 0
    grey = png[covered].astype(np.float64) @ np.asarray(LUMINANCE)
    dark = to_srgb8(linear, 0.0)[covered].astype(np.float64) @ np.asarray(LUMINANCE)
    assert 90 < grey.mean() < 170 and dark.mean() < grey.mean() - 30  # mid grey is about 118 in sRGB


def test_render_reports_the_load_then_every_pass(example):
    calls = []
    clvox.render(example / "scene.xml", spp=4, passes=4, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(0, 4), (1, 4), (2, 4), (3, 4), (4, 4)]


def test_exposure_option(example, capsys):
    assert main(["render", str(example / "scene.xml"), "--spp", "1", "-o", str(example / "flat.exr"), "--png",
                 "--exposure", "0", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    with pytest.raises(SystemExit):
        main(["render", str(example / "scene.xml"), "--exposure", "nan"])
    assert "--exposure: must be 'auto' or a finite number" in capsys.readouterr().err
