"""Helpers of the viewer's tests: the twill, the server in-process, PNG decoding."""
import asyncio
import io
from pathlib import Path

import numpy as np
from aiohttp.test_utils import TestClient, TestServer

import clvox
from clvox.viewer import make_app

ROOT = Path(__file__).resolve().parents[2]
TWILL = ROOT / "examples" / "scenes" / "twill.wif"
LIGHT = (-0.3, 0.4, -1.0)
GRID_VOXEL = 0.1  # a coarse grid: the voxels mode and overlays in a second or two on two cores


def serve(viewer, test):
    """Run ``await test(client)`` against the viewer's app in-process (aiohttp's test client)."""

    async def main():
        async with TestClient(TestServer(make_app(viewer))) as client:
            return await test(client)

    return asyncio.run(main())


def decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)))


def png_of(image: clvox.Image, tmp_path: Path) -> np.ndarray:
    """What clvox.write_png writes of an image, read back."""
    path = clvox.write_png(tmp_path / "expected.png", image)
    return decode(path.read_bytes())


def view_message(seq: int, size=(96, 64), quality="still", scale=1.0, **look) -> dict:
    """A websocket ``view`` message for the test camera."""
    return {"type": "view", "seq": seq, "quality": quality, "scale": scale,
            "camera": {"eye": [9, -6, 7], "target": [3.5, 3.5, 0], "up": [0, 0, 1], "fov": 30},
            "size": list(size), "look": {"background": [0.05, 0.05, 0.05], **look}}


async def receive(ws, timeout: float = 60.0):
    """The next message: ("frame", header, image bytes) or (type, JSON object)."""
    import json
    import struct

    from aiohttp import WSMsgType

    msg = await ws.receive(timeout=timeout)
    if msg.type == WSMsgType.BINARY:
        (n,) = struct.unpack(">I", msg.data[:4])
        return "frame", json.loads(msg.data[4:4 + n]), msg.data[4 + n:]
    if msg.type == WSMsgType.TEXT:
        data = json.loads(msg.data)
        return data["type"], data
    raise AssertionError(f"socket message of type {msg.type!r}: {msg.data!r}")


async def until(ws, kind: str, timeout: float = 60.0, seen=None):
    """Messages until one of ``kind``; it is returned, the others appended to ``seen``."""
    while True:
        m = await receive(ws, timeout)
        if m[0] == kind:
            return m
        if seen is not None:
            seen.append(m)


class Server:
    """``clvox view SCENE --no-browser --port 0 ...`` in a child process; ``url`` once it listens."""

    def __init__(self, *args: str, scene=TWILL) -> None:
        import subprocess
        import sys

        self.proc = subprocess.Popen([sys.executable, "-m", "clvox", "view", str(scene), "--no-browser", "--port", "0",
                                      *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        line = self.proc.stdout.readline()
        if " at http://" not in line:
            self.proc.kill()
            raise AssertionError(f"clvox view did not start: {line}{self.proc.communicate()[1]}")
        self.url = line.split(" at ")[1].split()[0]
        self.interrupted = False

    def interrupt(self) -> None:
        """SIGINT, as Ctrl-C at the terminal (once)."""
        import signal

        if not self.interrupted:
            self.interrupted = True
            self.proc.send_signal(signal.SIGINT)

    def stop(self, timeout: float = 30.0) -> tuple[int, str]:
        """Interrupt and wait; (exit status, stderr)."""
        self.interrupt()
        _, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, err
