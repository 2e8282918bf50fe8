import json

import numpy as np
import pytest

from clvox import InputError
from clvox.types.camera import Camera, Light


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_target_projects_to_image_centre_and_rays_agree(projection):
    kw = dict(fov_deg=50.0) if projection == "perspective" else dict(ortho_height=3.0)
    cam = Camera((4, -3, 2), (0, 0, 0.5), (0, 0, 1), width=64, height=48, projection=projection, **kw)
    px, depth = cam.project(np.array([[0, 0, 0.5]]))
    np.testing.assert_allclose(px[0], [32, 24], atol=1e-9)
    assert depth[0] == pytest.approx(np.linalg.norm(np.subtract((4, -3, 2), (0, 0, 0.5))))
    o, d = cam.rays()
    p = o[10, 20] + 5.0 * d[10, 20]
    px, _ = cam.project(p[None])
    np.testing.assert_allclose(px[0], [20.5, 10.5], atol=1e-9)


def test_image_axes_follow_right_and_up():
    cam = Camera.look_at((0, -10, 0), (0, 0, 0), (0, 0, 1), 40.0, 100, 100)
    right, up, fwd = cam.basis()
    np.testing.assert_allclose(right, [1, 0, 0], atol=1e-12)
    px, _ = cam.project(np.array([[1.0, 0, 0], [0, 0, 1.0]]))
    assert px[0, 0] > 50 and px[1, 1] < 50  # +x is to the right, +z (up) is toward row 0


def test_view_projection_matrices_match_project():
    cam = Camera.look_at((3, 2, 5), (0, 0, 0), (0, 0, 1), 60.0, 80, 40, near=0.1, far=100)
    pts = np.array([[0.5, -0.2, 0.1], [1, 1, 1]])
    clip = (cam.projection_matrix() @ cam.view_matrix() @ np.c_[pts, np.ones(2)].T).T
    ndc = clip[:, :2] / clip[:, 3:4]
    px, _ = cam.project(pts)
    np.testing.assert_allclose((ndc[:, 0] + 1) / 2 * 80, px[:, 0])
    np.testing.assert_allclose((1 - ndc[:, 1]) / 2 * 40, px[:, 1])


def test_camera_validation_and_json(tmp_path):
    with pytest.raises(InputError, match="coincide"):
        Camera.look_at((0, 0, 0), (0, 0, 0))
    with pytest.raises(InputError, match="parallel"):
        Camera.look_at((0, 0, 5), (0, 0, 0), (0, 0, 1))
    with pytest.raises(InputError, match="fov_deg"):
        Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), fov_deg=0)
    cam = Camera.look_at((1, 2, 3), (0, 0, 0), width=10, height=5)
    (tmp_path / "c.json").write_text(json.dumps(cam.to_dict()))
    assert Camera.from_json(tmp_path / "c.json") == cam
    (tmp_path / "bad.json").write_text(json.dumps({"eye": [0, 0, 1], "target": [0, 0, 0], "zoom": 2}))
    with pytest.raises(InputError, match="unknown camera keys"):
        Camera.from_json(tmp_path / "bad.json")


def test_framing_sees_the_whole_box():
    lo, hi = np.array([-1, -2, 0]), np.array([3, 2, 0.5])
    cam = Camera.framing(lo, hi, width=64, height=48)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    px, depth = cam.project(corners)
    assert np.all(depth > cam.near) and np.all(px >= 0) and np.all(px[:, 0] <= 64) and np.all(px[:, 1] <= 48)


def test_light_direction_convention():
    light = Light(direction=(0, 0, -2))
    np.testing.assert_allclose(light.direction, [0, 0, -1])
    np.testing.assert_allclose(light.to_light, [0, 0, 1])
    with pytest.raises(InputError):
        Light(direction=(0, 0, 0))
