"""The viewer's websocket in-process: round trips, stale frames dropped, errors, tabs, jobs."""
import asyncio
import json
import logging
import time

import numpy as np
import pytest

import clvox
from clvox.commands import build_parser
from clvox.commands.view import PrepRunner
from clvox.viewer import Viewer

from .support import LIGHT, TWILL, decode, png_of, receive, serve, until, view_message

BG = (0.05, 0.05, 0.05)


def test_still_and_moving_frames_round_trip(viewer, renderer, tmp_path):
    async def test(client):
        async with client.ws_connect("/ws") as ws:
            kind, state = await receive(ws)
            await ws.send_json(view_message(1))
            still = await until(ws, "frame")
            await ws.send_json(view_message(2, quality="moving", scale=0.5))
            moving = await until(ws, "frame")
            return state, still, moving

    state, (_, h1, png), (_, h2, jpeg) = serve(viewer, test)
    assert state["type"] == "state" and state["grid"] in ("none", "ready")
    assert (h1["seq"], h1["quality"], h1["format"], h1["width"], h1["height"]) == (1, "still", "png", 96, 64)
    assert h1["slices"] == renderer.default_count and 0 < h1["visible"] <= h1["slices"]
    assert h1["render_ms"] > 0 and h1["encode_ms"] > 0
    camera = clvox.Camera.look_at((9, -6, 7), (3.5, 3.5, 0), (0, 0, 1), 30, 96, 64)
    expected = png_of(clvox.preview(renderer.slices(None), camera, clvox.Light(direction=LIGHT),
                                    background=(*BG, 1.0), device=renderer.device), tmp_path)
    got = decode(png)
    assert got.shape == (64, 96, 3)
    assert np.abs(got.astype(int) - expected[..., :3]).max() <= 1  # the encoder's table: within one level
    assert (h2["seq"], h2["quality"], h2["format"], h2["width"], h2["height"]) == (2, "moving", "jpeg", 48, 32)
    assert decode(jpeg).shape == (32, 48, 3)


def test_exposure_scales_the_frame(viewer):
    async def test(client):
        async with client.ws_connect("/ws") as ws:
            out = []
            for seq, ev in enumerate((0.0, 1.0), 1):
                await ws.send_json(view_message(seq, exposure=ev))
                out.append(decode((await until(ws, "frame"))[2]).astype(float))
            return out

    plain, brighter = serve(viewer, test)
    assert brighter.mean() > plain.mean() + 10


def test_stale_requests_are_dropped(viewer):
    async def test(client):
        async with client.ws_connect("/ws") as ws:
            for seq in range(1, 21):
                await ws.send_json(view_message(seq, quality="moving", scale=0.5))
            seqs = []
            while not seqs or seqs[-1] != 20:
                seqs.append((await until(ws, "frame"))[1]["seq"])
            return seqs

    seqs = serve(viewer, test)
    assert seqs == sorted(seqs) and seqs[-1] == 20
    assert len(seqs) < 10  # the newest request is rendered, not every one sent


@pytest.mark.parametrize("message, param", [
    ("not json", "message"), ("[1, 2]", "message"), ({"type": "dance"}, "type"),
    (dict(view_message(1), size=[5000, 10]), "size"), (dict(view_message(1), extra=1), "extra"),
    (view_message(1, glow=True), "look.glow"), (view_message(1, exposure=float("nan")), "look.exposure"),
    (view_message(1, mode="wireframe"), "look.mode"), (view_message(1, overlays=["grid"]), "look.overlays"),
    (view_message(1, spacing=1e-6), "look.spacing"), (view_message(1, light=[0, 0, 0]), "look.light"),
    (dict(view_message(1), camera={"eye": [1, 1, 1], "target": [1, 1, 1], "up": [0, 0, 1], "fov": 30}),
     "target"),
    ({"type": "prep", **{k: v for k, v in view_message(1).items() if k != "type"}}, "prep"),
])
def test_bad_messages_are_answered_and_the_socket_goes_on(viewer, message, param):
    async def test(client):
        async with client.ws_connect("/ws") as ws:
            if isinstance(message, str):
                await ws.send_str(message)
            else:
                await ws.send_str(json.dumps(message, allow_nan=True))
            _, error = await until(ws, "error")
            await ws.send_json(view_message(7))
            return error, (await until(ws, "frame"))[1]

    error, after = serve(viewer, test)
    assert error["param"] == param and error["error"] and error["kind"] == "request"
    assert after["seq"] == 7


def test_device_error_is_shown_and_the_server_goes_on(viewer, monkeypatch):
    real, calls = clvox.preview, []

    def flaky(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise clvox.DeviceError("out of device memory")
        return real(*args, **kw)

    monkeypatch.setattr(clvox, "preview", flaky)

    async def test(client):
        async with client.ws_connect("/ws") as ws:
            await ws.send_json(view_message(1))
            _, error = await until(ws, "error")
            await ws.send_json(view_message(2))
            return error, (await until(ws, "frame"))[1]

    error, frame = serve(viewer, test)
    assert error["seq"] == 1 and error["kind"] == "device" and "out of device memory" in error["error"]
    assert frame["seq"] == 2


def test_several_tabs_and_one_closed_mid_frame(viewer, monkeypatch, caplog):
    real = clvox.preview

    def slow(*args, **kw):
        time.sleep(0.3)
        return real(*args, **kw)

    monkeypatch.setattr(clvox, "preview", slow)

    async def test(client):
        gone = await client.ws_connect("/ws")
        await gone.send_json(view_message(1))
        await asyncio.sleep(0.1)  # its frame is on the device now
        await gone.close()
        a, b = await client.ws_connect("/ws"), await client.ws_connect("/ws")
        await a.send_json(view_message(10))
        await b.send_json(view_message(20, size=(64, 48)))
        fa, fb = await until(a, "frame"), await until(b, "frame")
        await a.close()
        await b.close()
        return fa[1], fb[1], len(viewer.clients)

    with caplog.at_level(logging.WARNING, logger="clvox.viewer"):
        ha, hb, left = serve(viewer, test)
    assert (ha["seq"], ha["width"]) == (10, 96) and (hb["seq"], hb["width"]) == (20, 64)
    assert left == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_voxels_mode_voxelizes_on_demand_with_progress(renderer):
    fresh = Viewer(renderer, LIGHT)
    renderer.grid = None

    async def test(client):
        async with client.ws_connect("/ws") as ws:
            await ws.send_json(view_message(1, mode="voxels"))
            seen = []
            frame = await until(ws, "frame", seen=seen)
            await ws.send_json(view_message(2, overlays=["blocks", "orientation"]))
            return seen, frame[1], (await until(ws, "frame"))[1]

    seen, voxels, overlays = serve(fresh, test)
    progress = [m for k, m in seen if k == "progress"]
    assert [m["stage"] for m in progress][-1] == "done" and progress[-1]["done"] == progress[-1]["total"] == 3
    done = [m for k, m in seen if k == "job"]
    assert done[0]["job"] == "voxelize" and done[0]["state"] == "done" and done[0]["grid"]["blocks"] > 0
    assert voxels["mode"] == "voxels" and overlays["mode"] == "slices"


def test_socket_from_another_origin_is_refused(viewer):
    async def test(client):
        r = await client.get("/ws", headers={"Origin": "http://elsewhere.example", "Connection": "Upgrade",
                                             "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                                             "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})
        return r.status

    assert serve(viewer, test) == 403


def test_prep_button_writes_clvox_prep_output(renderer, tmp_path):
    out = tmp_path / "looks"
    args = build_parser().parse_args(["view", str(TWILL), "--prep-out", str(out)])
    fresh = Viewer(renderer, LIGHT, prep=PrepRunner(args), prep_label=str(out))

    async def test(client):
        async with client.ws_connect("/ws") as ws:
            await ws.send_json({**view_message(1, size=(80, 48), light=[0.2, 0.5, -1.0]), "type": "prep"})
            seen = []
            _, done = await until(ws, "job", timeout=300, seen=seen)
            return seen, done

    seen, done = serve(fresh, test)
    assert done["state"] == "done", done
    written = out / "view-0001"
    assert done["dir"] == str(written)
    assert {"scene.xml", "preview.png", "camera.json", "prep.json"} <= {p.name for p in written.iterdir()}
    camera = json.loads((written / "camera.json").read_text())
    assert camera["eye"] == [9, -6, 7] and (camera["width"], camera["height"]) == (80, 48)
    stages = {m["stage"] for k, m in seen if k == "progress"}
    assert {"load", "plan", "voxelize", "export"} <= stages
    assert sorted(p.name for p in out.iterdir()) == ["view-0001"]  # no staging directory left
