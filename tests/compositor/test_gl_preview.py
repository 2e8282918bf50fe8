"""The compositor against the paper's GL pipeline (llvmpipe in CI): PSNR >= 35 dB.

The two differ only at pixel centres lying within GL's sub-pixel vertex snapping of a slice edge,
mostly on slices seen at grazing angles; measured here 85-116 dB (slab rule, llvmpipe).
"""
import numpy as np
import pytest

pytest.importorskip("moderngl")

import clvox  # noqa: E402
from clvox import Camera, Light, SliceProfile  # noqa: E402
from clvox.types.image import Image, psnr, write_png  # noqa: E402
from clvox.compositor import preview  # noqa: E402

pytestmark = pytest.mark.gl

PSNR_MIN = 35.0


@pytest.fixture(scope="module")
def gl():
    from clvox.compositor.gl import GLPreview

    return GLPreview()


def scenes():
    plies = SliceProfile.plies(3, 20, res=16)
    weave = clvox.generate.plain_weave(4, 4, spacing=1.0, radius=0.3, twist=6.0, profile=plies,
                                       warp_color=(0.8, 0.3, 0.2), weft_color=(0.2, 0.4, 0.8))
    curved = clvox.generate.plain_weave(5, 3, spacing=1.0, radius=0.28, twist=-4.0, bend=0.3,
                                        profile=SliceProfile.disc(16, albedo=(0.9, 0.8, 0.6)))
    yarn = clvox.generate.single_yarn((1, 0.2, 0.1), length=4.0, radius=0.6, twist=3.0,
                                      profile=SliceProfile.plies(5, 30, res=32))
    return {"weave": (weave, 8), "curved": (curved, 6), "yarn": (yarn, 12)}


def cameras(lo, hi):
    """Images large enough that the few pixels where GL's sub-pixel vertex snapping moves a slice
    edge across a pixel centre (llvmpipe: 1/256 px) weigh little in the PSNR."""
    mid = (lo + hi) / 2
    return {
        "framing": Camera.framing(lo, hi, width=128, height=96),
        "close": Camera.look_at(mid + (hi - lo) * [0.3, -0.6, 0.5], mid, (0, 0, 1), 50, 128, 96),
        "ortho": Camera.orthographic(mid + [3, -4, 5], mid, (0, 0, 1), float(np.linalg.norm(hi - lo)) * 0.8, 128, 96),
    }


def compare(ours: Image, theirs: Image, tmp_path, name):
    """PSNR of the premultiplied (coverage-weighted) RGBA; writes a diff image when it fails."""
    value = psnr(ours.rgba, theirs.rgba)
    if value < PSNR_MIN:
        diff = np.abs(ours.rgba - theirs.rgba)
        diff[..., 3] = 1.0
        for label, im in (("ours", ours), ("gl", theirs), ("diff", Image(np.clip(diff * 8, 0, 1),
                                                                         ours.depth, ours.coverage))):
            write_png(tmp_path / f"{name}-{label}.png", im, background=(1, 1, 1))
    assert value >= PSNR_MIN, f"{name}: PSNR {value:.1f} dB < {PSNR_MIN}; images in {tmp_path}"
    return value


@pytest.mark.parametrize("scene_name", ["weave", "curved", "yarn"])
def test_compositor_matches_gl_build(gl, runtime, tmp_path, scene_name):
    scene, m = scenes()[scene_name]
    slices = clvox.make_slices(scene, samples_per_segment=m, device=runtime)
    lo, hi = slices.bounds()
    light = Light(direction=(0.4, 0.6, -0.7), ambient=0.1)
    for cam_name, cam in cameras(lo, hi).items():
        for shadows in (False, True):
            kw = dict(shadows=shadows, shadow_size=96)
            ours = preview(slices, cam, light, sort="numpy", device=runtime, **kw)
            theirs = gl.render(slices, cam, light, **kw)
            assert ours.coverage.mean() > 0.02
            np.testing.assert_allclose(theirs.coverage.mean(), ours.coverage.mean(), atol=0.01)
            compare(ours, theirs, tmp_path, f"{scene_name}-{cam_name}-{'shadows' if shadows else 'plain'}")


def test_gl_shading_modes_and_background(gl, runtime, tmp_path):
    scene, m = scenes()["weave"]
    slices = clvox.make_slices(scene, samples_per_segment=m, device=runtime)
    cam = Camera.framing(*slices.bounds(), width=64, height=48)
    for shading in ("flat", "tangent"):
        ours = preview(slices, cam, shading=shading, shadows=False, sort="numpy", device=runtime,
                       background=(0.3, 0.3, 0.3))
        theirs = gl.render(slices, cam, shading=shading, shadows=False, background=(0.3, 0.3, 0.3))
        compare(ours, theirs, tmp_path, f"weave-{shading}")


def test_gl_of_an_empty_scene_is_the_background(gl):
    empty = clvox.Slices.from_arrays(np.zeros((0, 3)), np.zeros((0, 3, 3)))
    im = gl.render(empty, Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), 40, 8, 8), background=(0.1, 0.2, 0.3, 1))
    np.testing.assert_allclose(im.rgba, np.broadcast_to([0.1, 0.2, 0.3, 1.0], (8, 8, 4)), atol=1e-6)


def test_a_failed_comparison_writes_the_diff(tmp_path):
    a = Image(np.zeros((4, 4, 4)), np.zeros((4, 4)), np.zeros((4, 4)))
    b = Image(np.ones((4, 4, 4)), np.zeros((4, 4)), np.ones((4, 4)))
    with pytest.raises(AssertionError, match="PSNR"):
        compare(a, b, tmp_path, "broken")
    assert {p.name for p in tmp_path.iterdir()} == {"broken-ours.png", "broken-gl.png", "broken-diff.png"}
