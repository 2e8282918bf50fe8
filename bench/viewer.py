"""Frames per second of ``clvox view`` through its websocket (issue 18's target on the GPU: at
least 30 frames/s at 1280x720 for far-high, 17.6M slices, end to end).

    python bench/viewer.py [--device SPEC] [--configs twill far-high] [--size 1280x720] [--seconds 20]
    python bench/viewer.py --quick          # the twill at 320x180 for a few seconds, to check the script

Per scene, ``clvox view SCENE --no-browser --port 0`` runs as its own process (far-high: the
weave of bench/preview.py, saved to a temporary .npz and sliced with --samples-per-segment 25),
and a websocket client here orbits the camera 2 degrees a frame, keeping the server's request
slot full (a new request whenever a frame arrives, two outstanding), as a page does while the
user drags. It counts the frames that arrive in ``--seconds`` (at most ``--frames``), first
moving frames (JPEG, at full size: scale 1), then still frames (PNG), with shadows. Reported:
frames/s, the server's render and encode milliseconds per frame (medians), bytes per frame, and
the server's start-up time (load, slicing, kernel builds). Accuracy of the same run: PSNR of a
moving frame (JPEG) against the still frame (PNG) of the same camera, and for the twill the
largest difference between ``GET /frame.png`` and ``clvox.write_png`` of ``clvox.preview``
rendered here for that camera (0: the same image).
"""
from __future__ import annotations

import asyncio
import io
import json
import math
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, device_tag, parser, write_results
from preview import CONFIGS, size_arg, weave

import clvox
from clvox.cl import get_runtime

TWILL = ROOT / "examples" / "scenes" / "twill.wif"
ORBIT_DEG = 2.0
BACKGROUND = [0.03, 0.03, 0.03]
START_TIMEOUT_S = 1800


def start_server(scene: Path, device, extra=()) -> tuple[subprocess.Popen, str, float]:
    cmd = [sys.executable, "-m", "clvox", "view", str(scene), "--no-browser", "--port", "0", *extra]
    if device:
        cmd += ["--device", device]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    line = proc.stdout.readline()
    if " at http://" not in line:
        proc.kill()
        raise SystemExit(f"clvox view did not start: {line!r}")
    return proc, line.split(" at ")[1].split()[0], time.perf_counter() - t0


def orbit_camera(scene_json: dict, step: int) -> dict:
    lo, hi = (np.asarray(b) for b in scene_json["bounds"])
    cam = clvox.Camera.framing(lo, hi, direction=(0.6, -1.0, 1.4))  # bench/preview.py's far view
    a = math.radians(ORBIT_DEG * step)
    off = np.subtract(cam.eye, cam.target)
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    return {"eye": list(np.asarray(cam.target) + rot @ off), "target": list(cam.target), "up": [0, 0, 1],
            "fov": cam.fov_deg}


def message(scene_json, seq: int, size, quality: str) -> dict:
    return {"type": "view", "seq": seq, "quality": quality, "scale": 1.0, "camera": orbit_camera(scene_json, seq),
            "size": list(size), "look": {"background": BACKGROUND, "shadows": True}}


async def next_frame(ws, timeout: float):
    from aiohttp import WSMsgType

    while True:
        msg = await ws.receive(timeout=timeout)
        if msg.type == WSMsgType.BINARY:
            (n,) = struct.unpack(">I", msg.data[:4])
            return json.loads(msg.data[4:4 + n]), msg.data[4 + n:]
        if msg.type != WSMsgType.TEXT:
            raise SystemExit(f"the socket closed: {msg!r}")
        data = json.loads(msg.data)
        if data["type"] == "error":
            raise SystemExit(f"the server said: {data}")


async def stream(ws, scene_json, size, quality: str, seconds: float, max_frames: int, first_seq: int) -> dict:
    """Frames of ``quality`` for ``seconds``, the request slot kept full; their figures."""
    seq = first_seq
    for _ in range(2):
        await ws.send_json(message(scene_json, seq, size, quality))
        seq += 1
    header, _ = await next_frame(ws, START_TIMEOUT_S)  # the first frame: not counted
    await ws.send_json(message(scene_json, seq, size, quality))
    seq += 1
    t0 = time.perf_counter()
    headers, sizes = [], []
    while len(headers) < max_frames and time.perf_counter() - t0 < seconds:
        header, data = await next_frame(ws, START_TIMEOUT_S)
        headers.append(header)
        sizes.append(len(data))
        await ws.send_json(message(scene_json, seq, size, quality))
        seq += 1
    elapsed = time.perf_counter() - t0
    while True:  # the frames still outstanding
        header, _ = await next_frame(ws, START_TIMEOUT_S)
        if header["seq"] == seq - 1:
            break
    return {"quality": quality, "format": headers[-1]["format"], "frames": len(headers), "seconds": elapsed,
            "fps": len(headers) / elapsed, "render_ms": float(np.median([h["render_ms"] for h in headers])),
            "encode_ms": float(np.median([h["encode_ms"] for h in headers])),
            "bytes_per_frame": float(np.mean(sizes)), "slices": headers[-1]["slices"],
            "visible_slices": headers[-1]["visible"], "next_seq": seq}


def decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.float64)


def psnr_8bit(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


async def measure(url: str, size, seconds: float, max_frames: int) -> tuple[dict, dict, dict]:
    import aiohttp

    async with aiohttp.ClientSession() as session:
        async with session.get(url + "scene.json") as r:
            scene_json = await r.json()
        async with session.ws_connect(url + "ws", max_msg_size=0) as ws:
            moving = await stream(ws, scene_json, size, "moving", seconds, max_frames, 1)
            still = await stream(ws, scene_json, size, "still", seconds, max_frames, moving["next_seq"])
            seq = still["next_seq"]
            frames = {}
            for quality in ("still", "moving"):  # the same camera both ways
                m = message(scene_json, seq, size, quality)
                m["camera"] = orbit_camera(scene_json, 0)
                await ws.send_json(m)
                frames[quality] = decode((await next_frame(ws, START_TIMEOUT_S))[1])
                seq += 1
    return scene_json, {"moving": moving, "still": still}, {
        "psnr_moving_vs_still_db": psnr_8bit(frames["moving"], frames["still"])}


async def frame_png(url: str, cam: dict, size) -> np.ndarray:
    import aiohttp

    q = (f"eye={','.join(map(str, cam['eye']))}&target={','.join(map(str, cam['target']))}&up=0,0,1"
         f"&fov={cam['fov']}&size={size[0]}x{size[1]}")
    async with aiohttp.ClientSession() as session:
        async with session.get(url + "frame.png?" + q) as r:
            return decode(await r.read())


def exactness(url: str, scene_json: dict, size, device) -> float:
    """Largest 8-bit difference between /frame.png and write_png(clvox.preview) here."""
    cam = orbit_camera(scene_json, 0)
    got = asyncio.run(frame_png(url, cam, size))
    scene = clvox.load_scene(TWILL)
    camera = clvox.Camera.look_at(cam["eye"], cam["target"], cam["up"], cam["fov"], *size)
    image = clvox.preview(clvox.make_slices(scene, device=device), camera,
                          clvox.Light(direction=scene_json["light"]), device=device)
    with tempfile.TemporaryDirectory() as tmp:
        want = decode(clvox.write_png(Path(tmp) / "want.png", image).read_bytes())
    return float(np.abs(got - want).max())


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", choices=["twill", "far-high", "far-low"], default=["twill", "far-high"])
    p.add_argument("--size", type=size_arg, default=(1280, 720))
    p.add_argument("--seconds", type=float, default=20.0, help="time spent counting each kind of frame")
    p.add_argument("--frames", type=int, default=300, help="at most this many frames of each kind")
    p.add_argument("--quick", action="store_true", help="the twill at 320x180 for 3 s")
    args = p.parse_args()
    if args.quick:
        args.configs, args.size, args.seconds = ["twill"], (320, 180), 3.0
    rt = get_runtime(args.device)
    load = os.getloadavg()[0]  # the machine may be shared: other work slows the frames
    print(f"load average {load:.2f} on {os.cpu_count()} cores; device: {rt.name}; {args.size[0]}x{args.size[1]}, {args.seconds:g} s per kind of frame")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            extra = []
            if name == "twill":
                scene_path = TWILL
            else:
                n_target, m, _, _ = CONFIGS[name]
                scene_path = Path(tmp) / f"{name}.npz"
                clvox.save_scene(weave(n_target, m), scene_path)
                extra = ["--samples-per-segment", str(m)]
            proc, url, startup = start_server(scene_path, args.device, extra)
            try:
                scene_json, kinds, accuracy = asyncio.run(measure(url, args.size, args.seconds, args.frames))
                if name == "twill":
                    accuracy["frame_png_max_diff_vs_preview"] = exactness(url, scene_json, args.size, rt)
            finally:
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=120)
            row = {"config": name, "slices": scene_json["slices"], "size": f"{args.size[0]}x{args.size[1]}",
                   "server_startup_s": startup, **{k: {x: v for x, v in d.items() if x != "next_seq"}
                                                   for k, d in kinds.items()}, "accuracy": accuracy}
            rows.append(row)
            print(f"{name}: {scene_json['slices']:,} slices, server up in {startup:.1f} s")
            for k in ("moving", "still"):
                d = row[k]
                print(f"  {k:6s} ({d['format']}): {d['fps']:6.2f} fps over {d['frames']} frames, render "
                      f"{d['render_ms']:.1f} ms, encode {d['encode_ms']:.1f} ms, {d['bytes_per_frame'] / 1e3:.0f} kB")
            print(f"  accuracy: {accuracy}")
    write_results("viewer", rt, {"rows": rows, "load_average_1min_at_start": load, "target": "far-high at 1280x720: >= 30 fps through the socket "
                                                          "on the GPU (issue 18)",
                                 "device_tag": device_tag(rt)}, args.out)


if __name__ == "__main__":
    main()
