"""The slab rule (docs/compositor.md) against geometry computed here, not by the compositor: the
tubes' own projection (rays against finite cylinders from the centrelines and the radius),
slice spacing, anti-aliased silhouettes and the depth order where yarns cross."""
import numpy as np
import pytest

import clvox
from clvox import Camera, Light, SliceProfile
from clvox.compositor import preview
from clvox.compositor.common import DEFAULT_OPACITY
from clvox.types.camera import pixel_rays
from clvox.types.image import psnr

RADIUS = 0.2
YARNS = (((-2.0, -0.3, 0.0), (6.0, -0.3, 0.0)), ((-2.0, 0.35, 0.0), (6.0, 0.35, 0.0)))  # past the "along" eye
CAMERAS = {  # the view from above, an oblique one, and one looking along the first yarn
    "above": Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), 30, 128, 128),
    "oblique": Camera.look_at((1.5, -3, 3), (0, 0, 0), (0, 0, 1), 35, 128, 128),
    "along": Camera.look_at((4, -0.3, 0.4), (0, -0.3, 0), (0, 0, 1), 40, 128, 128),
}


def tube_mask(cam: Camera, yarns, radius: float) -> np.ndarray:
    """(H, W) bool: pixel centres whose ray meets one of the straight finite cylinders a -> b."""
    o, d = pixel_rays(cam)
    hit = np.zeros(len(o), bool)
    for a, b in yarns:
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = np.linalg.norm(b - a)
        w = (b - a) / length
        oa = o - a
        dp, op = d - (d @ w)[:, None] * w, oa - (oa @ w)[:, None] * w  # across the axis
        qa, qb, qc = np.sum(dp * dp, 1), 2 * np.sum(dp * op, 1), np.sum(op * op, 1) - radius ** 2
        disc = qb * qb - 4 * qa * qc
        root = np.sqrt(np.maximum(disc, 0))
        dw, ow = d @ w, oa @ w
        with np.errstate(divide="ignore", invalid="ignore"):
            side_lo, side_hi = (-qb - root) / (2 * qa), (-qb + root) / (2 * qa)
            cap_a, cap_b = -ow / dw, (length - ow) / dw
        lo = np.maximum.reduce([side_lo, np.minimum(cap_a, cap_b), np.full(len(o), cam.near)])
        hi = np.minimum(side_hi, np.maximum(cap_a, cap_b))
        hit |= (disc >= 0) & (qa > 1e-12) & (np.abs(dw) > 1e-12) & (hi > lo)
    return hit.reshape(cam.height, cam.width)


def two_yarns(spacing_factor=1.0):
    scene = clvox.Scene([np.linspace(a, b, 9) for a, b in YARNS], radius=RADIUS, profile=SliceProfile.disc(32))
    default = clvox.make_slices(scene, backend="numpy")
    if spacing_factor == 1.0:
        return default
    return clvox.make_slices(scene, spacing=float(default.spacing.max()) * spacing_factor, backend="numpy")


@pytest.mark.parametrize("view", list(CAMERAS))
def test_coverage_is_the_tubes_projection(runtime, view):
    """IoU of coverage > 1/2 against the tubes' projection >= 0.95 (the slice-square compositor
    had 0.58 from above), at the default spacing and at half of it."""
    cam = CAMERAS[view]
    want = tube_mask(cam, YARNS, RADIUS)
    assert want.sum() > 1000
    for factor in (1.0, 0.5):
        got = preview(two_yarns(factor), cam, Light(), sort="numpy", device=runtime, shadow_size=128).coverage > 0.5
        iou = (got & want).sum() / (got | want).sum()
        assert iou >= 0.95, f"{view}, spacing x{factor}: IoU {iou:.3f}"


@pytest.mark.parametrize("view", list(CAMERAS))
def test_halving_the_slice_spacing_changes_the_image_by_sampling_noise(runtime, view):
    """PSNR between slice spacing x1 and x0.5 >= 35 dB (premultiplied RGBA, shadows on)."""
    cam = CAMERAS[view]
    a, b = (preview(two_yarns(f), cam, Light(), sort="numpy", device=runtime, shadow_size=128) for f in (1.0, 0.5))
    assert psnr(a.rgba, b.rgba) >= 35.0


def test_silhouettes_are_anti_aliased(runtime):
    """Across a yarn's edge the coverage ramps over about a pixel: the pixels along the outline
    of the tubes' projection hold partial coverage, and the coverage summed over the image is the
    projected area (pixels whose centre is inside) times the mean opacity of a disc yarn's chords."""
    cam = Camera.look_at((0, 0, 5), (0, 0, 0), (0.3, 1, 0), 30, 128, 128)  # yarns at a slant to the rows
    want = tube_mask(cam, YARNS, RADIUS)
    cov = preview(two_yarns(), cam, Light(), shading="flat", shadows=False, sort="numpy", device=runtime).coverage
    inner = want[1:-1, 1:-1]
    edge = inner & ~(want[:-2, 1:-1] & want[2:, 1:-1] & want[1:-1, :-2] & want[1:-1, 2:])
    outside = ~inner & (want[:-2, 1:-1] | want[2:, 1:-1] | want[1:-1, :-2] | want[1:-1, 2:])
    ring = cov[1:-1, 1:-1][edge | outside]
    assert np.mean((ring > 0.02) & (ring < 0.95)) > 0.6
    q = (np.arange(10000) + 0.5) / 10000  # offset from the axis, units of r
    mean_opacity = np.mean(1 - np.exp(-DEFAULT_OPACITY * np.sqrt(1 - q * q)))  # optical depth 5 across the centre
    assert cov.sum() == pytest.approx(want.sum() * mean_opacity, rel=0.01)


@pytest.mark.parametrize("eye", [(0.2, -0.3, 5.0), (0.2, -0.3, -5.0), (3.0, -2.5, 2.5)])
def test_the_nearer_yarn_hides_the_other_where_they_cross(runtime, eye):
    """Two yarns crossing 0.5 apart (touching at radius 0.25): where the core of the nearer one
    (half its radius, where its chords are long) lies over the other, its colour shows, from
    above, from below and obliquely."""
    red, blue = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    top = np.linspace((-2, 0, 0.25), (2, 0, 0.25), 5)
    bottom = np.linspace((0, -2, -0.25), (0, 2, -0.25), 5)
    scene = clvox.Scene([top, bottom], radius=0.25, profile=SliceProfile.disc(32), color=[red, blue])
    sl = clvox.make_slices(scene, backend="numpy")
    cam = Camera.look_at(eye, (0, 0, 0), (0, 0, 1) if abs(eye[2]) < 4 else (0, 1, 0), 30, 96, 96)
    im = preview(sl, cam, shading="flat", shadows=False, sort="numpy", device=runtime)
    near_top = np.linalg.norm(np.subtract(eye, (0, 0, 0.25))) < np.linalg.norm(np.subtract(eye, (0, 0, -0.25)))
    core = 0.125  # half the radius: chords through the front yarn long enough to hide what is behind
    front_yarn, back_yarn = ((top, bottom) if near_top else (bottom, top))
    both = tube_mask(cam, [(front_yarn[0], front_yarn[-1])], core) & tube_mask(cam, [(back_yarn[0], back_yarn[-1])], 0.25)
    assert both.sum() > 100
    rgb = im.straight_rgba()[both, :3]
    front, back = (0, 2) if near_top else (2, 0)
    assert np.mean(rgb[:, front] > 0.95 * 0.8) > 0.98 and rgb[:, back].max() < 0.05
