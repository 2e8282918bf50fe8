"""The viewer's HTTP side in-process: the frame endpoint against clvox.preview, its 400s, the page."""
import numpy as np
import pytest

import clvox

from .support import LIGHT, decode, png_of, serve

EYE, TARGET, UP = (9.0, -6.0, 7.0), (3.5, 3.5, 0.0), (0.0, 0.0, 1.0)
QUERY = "eye=9,-6,7&target=3.5,3.5,0&up=0,0,1&fov=30&size=96x64"


@pytest.mark.parametrize("shadows", ["1", "0"])
def test_frame_png_is_what_write_png_makes_of_preview(viewer, renderer, tmp_path, shadows):
    async def test(client):
        r = await client.get(f"/frame.png?{QUERY}&shadows={shadows}")
        assert r.status == 200 and r.content_type == "image/png"
        return await r.read()

    got = decode(serve(viewer, test))
    camera = clvox.Camera.look_at(EYE, TARGET, UP, 30, 96, 64)
    expected = png_of(clvox.preview(renderer.slices(None), camera, clvox.Light(direction=LIGHT),
                                    shadows=shadows == "1", device=renderer.device), tmp_path)
    assert got.shape == (64, 96, 4)
    np.testing.assert_array_equal(got, expected)
    assert (got[..., 3] > 0).mean() > 0.05  # the cloth is in the picture


def test_frame_png_defaults_to_the_default_camera(viewer, renderer, tmp_path):
    async def test(client):
        r = await client.get("/frame.png")
        assert r.status == 200
        assert int(r.headers["X-Clvox-Slices"]) == renderer.default_count
        return await r.read()

    got = decode(serve(viewer, test))
    c = renderer.default_camera
    expected = png_of(clvox.preview(renderer.slices(None), clvox.Camera.look_at(c.eye, c.target, c.up, c.fov_deg,
                                                                                c.width, c.height),
                                    clvox.Light(direction=LIGHT), device=renderer.device), tmp_path)
    np.testing.assert_array_equal(got, expected)


def test_voxels_mode_is_the_ray_cast_grid(viewer, renderer, tmp_path):
    async def test(client):
        r = await client.get(f"/frame.png?{QUERY}&mode=voxels")
        assert r.status == 200
        return await r.read()

    got = decode(serve(viewer, test))
    assert renderer.grid is not None and renderer.grid.voxel_size == pytest.approx(0.1)
    camera = clvox.Camera.look_at(EYE, TARGET, UP, 30, 96, 64)
    expected = clvox.raycast(renderer.grid, camera, density_scale=0.1 / renderer.grid.voxel_size,
                             device=renderer.device)
    np.testing.assert_array_equal(got, png_of(expected, tmp_path))


@pytest.mark.parametrize("query, param", [
    ("eye=nan,0,0", "eye"), ("eye=1,2", "eye"), ("target=1,inf,0", "target"), ("up=a,b,c", "up"),
    ("fov=180", "fov"), ("fov=-5", "fov"), ("size=5000x100", "size"), ("size=100x4097", "size"),
    ("size=0x10", "size"), ("size=big", "size"), ("shadows=2", "shadows"), ("mode=wireframe", "mode"),
    ("path=/etc/passwd", "path"), ("size=10x10&size=20x20", "size"), ("eye=3.5,3.5,0&target=3.5,3.5,0", "target"),
    ("eye=0,0,5&target=0,0,0&up=0,0,1", "up"),
])
def test_bad_parameters_get_400_naming_the_parameter(viewer, query, param):
    async def test(client):
        r = await client.get(f"/frame.png?{query}")
        return r.status, await r.json()

    status, body = serve(viewer, test)
    assert status == 400
    assert body["param"] == param and body["error"]


def test_device_error_is_a_500_and_the_server_goes_on(viewer, monkeypatch):
    real = clvox.preview

    def failing(*args, **kw):
        raise clvox.DeviceError("the device fell over")

    async def test(client):
        monkeypatch.setattr(clvox, "preview", failing)
        r = await client.get(f"/frame.png?{QUERY}")
        first = r.status, await r.json()
        monkeypatch.setattr(clvox, "preview", real)
        r = await client.get(f"/frame.png?{QUERY}")
        return first, r.status

    (status, body), after = serve(viewer, test)
    assert status == 500 and "the device fell over" in body["error"]
    assert after == 200


def test_scene_json(viewer, renderer):
    async def test(client):
        r = await client.get("/scene.json")
        return r.status, await r.json()

    status, s = serve(viewer, test)
    lo, hi = renderer.scene.bounds()
    assert status == 200
    np.testing.assert_allclose(s["bounds"], [lo, hi])
    assert s["yarns"] == renderer.scene.n_yarns == 16
    assert s["slices"] == len(renderer.slices(None))
    np.testing.assert_allclose(s["camera"]["eye"], renderer.default_camera.eye)
    assert s["camera"]["size"] == [160, 90]
    assert s["spacing"]["min"] < s["spacing"]["default"] < s["spacing"]["max"]
    assert s["modes"] == ["slices", "voxels"] and s["prep"] is False


def test_the_page_and_nothing_else_is_served(viewer):
    async def test(client):
        out = {}
        for path in ("/", "/viewer.js", "/viewer.css", "/static/../../setup.cfg", "/setup.cfg"):
            r = await client.get(path)
            out[path] = (r.status, r.content_type, await r.text())
        return out

    out = serve(viewer, test)
    assert out["/"][:2] == (200, "text/html") and '<canvas id="canvas"' in out["/"][2]
    assert out["/viewer.js"][:2] == (200, "text/javascript") and "WebSocket" in out["/viewer.js"][2]
    assert out["/viewer.css"][:2] == (200, "text/css")
    assert out["/static/../../setup.cfg"][0] == 404 and out["/setup.cfg"][0] == 404
