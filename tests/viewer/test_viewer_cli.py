"""``clvox view`` as a command: errors, the host warning, Ctrl-C with a tab open."""
import asyncio
import json
import socket
import urllib.request

import aiohttp

from clvox.commands import main

from .support import TWILL, Server, until, view_message


def test_bad_scene_is_one_line_error(capsys, tmp_path):
    assert main(["view", str(tmp_path / "missing.wif"), "--no-browser"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("clvox view: ") and "missing.wif" in err[0]


def test_busy_port_names_the_option(capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["view", str(TWILL), "--no-browser", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"--port {port}" in err and "Traceback" not in err


def test_other_hosts_are_warned_about(capsys, tmp_path):
    # 192.0.2.1 (TEST-NET-1) is not this machine's: the warning comes, then binding fails; nothing is sent
    assert main(["view", str(TWILL), "--no-browser", "--host", "192.0.2.1", "--prep-out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "warning: --host 192.0.2.1 is not a loopback address" in err and str(tmp_path) in err
    assert "--host 192.0.2.1" in err.splitlines()[-1]


def test_ctrl_c_stops_cleanly_with_a_tab_open():
    server = Server("--size", "120x80")
    try:
        with urllib.request.urlopen(server.url + "scene.json", timeout=30) as r:
            scene = json.load(r)
        assert scene["camera"]["size"] == [120, 80]

        async def tab():
            async with aiohttp.ClientSession() as session:
                async with session.ws_connect(server.url + "ws") as ws:
                    await ws.send_json(view_message(1))
                    frame = (await until(ws, "frame"))[1]
                    server.interrupt()
                    closing = await ws.receive(timeout=30)
                    return frame, closing

        frame, closing = asyncio.run(tab())
        status, err = server.stop(timeout=30)
    except BaseException:
        server.proc.kill()
        raise
    assert frame["seq"] == 1
    assert closing.type == aiohttp.WSMsgType.CLOSE and closing.data == 1001 and closing.extra == "server stopped"
    assert status == 0, err
    assert "clvox view: stopped" in err and "Traceback" not in err


def test_ctrl_c_during_a_prep_leaves_nothing_half_written(tmp_path):
    out = tmp_path / "looks"
    server = Server("--prep-out", str(out))
    try:
        async def tab():
            async with aiohttp.ClientSession() as session:
                async with session.ws_connect(server.url + "ws") as ws:
                    await ws.send_json({**view_message(1, size=(1280, 720)), "type": "prep"})
                    while True:  # into the voxelization, whose staging folder exists by then
                        kind, msg = await until(ws, "progress", timeout=120)
                        if msg["job"] == "prep" and msg["stage"] in ("slices", "voxelize"):
                            break
                    staged = [p.name for p in out.iterdir()]
                    server.interrupt()
                    return staged, await ws.receive(timeout=60)

        staged, closing = asyncio.run(tab())
        status, err = server.stop(timeout=60)
    except BaseException:
        server.proc.kill()
        raise
    assert closing.type == aiohttp.WSMsgType.CLOSE
    assert status == 0, err
    assert len(staged) == 1 and staged[0].startswith(".view-0001.tmp-")
    assert list(out.iterdir()) == []
