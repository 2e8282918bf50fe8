"""The viewer's web server (aiohttp): the page, a stateless frame endpoint and a websocket per tab.

Routes:

``GET /``, ``/viewer.js``, ``/viewer.css``
    The page (package data in ``clvox/viewer/static``).
``GET /scene.json``
    The scene's bounds, counts, default camera, light, slice spacing range, modes, overlays and
    whether the prep button works (``prep``).
``GET /frame.png?eye=x,y,z&target=x,y,z&up=x,y,z&fov=DEG&size=WxH[&shadows=0|1][&mode=slices|voxels]``
    The PNG that ``clvox.write_png`` makes of ``clvox.preview`` for that camera (the default
    slicing and the server's light; missing values are the default camera's). Bad parameters:
    HTTP 400 with ``{"error": ..., "param": ...}``; a device failure: HTTP 500 with ``error``.
``GET /ws``
    The page's socket. The page sends JSON ``view`` messages: ``seq``, ``quality`` ("moving" or
    "still"), ``scale`` (of the size, for moving frames), ``camera`` {eye, target, up, fov},
    ``size`` [W, H] and ``look`` {mode, spacing, shadows, light, exposure, background,
    overlays}; and ``prep`` messages (the same fields) for the prep button. The server answers
    each frame with one binary message: a 4-byte big-endian length, a JSON header (``seq``,
    ``quality``, ``format``, ``width``, ``height``, ``mode``, ``slices``, ``visible``,
    ``render_ms``, ``encode_ms``) and the PNG or JPEG; and JSON text messages: ``state`` (on
    connecting), ``progress`` and ``job`` (the voxelization and the prep, to every tab) and
    ``error`` (``seq``, ``error``, ``param`` for a bad request, ``kind`` "request" or "device").

Stale frames are dropped, never queued: each tab has one slot for the newest camera request
and one for the newest rendered frame. The device renders the newest request of a tab when its
turn comes (one device job at a time, :class:`~clvox.viewer.render.DeviceWorker`); frames are
encoded and sent while the device renders the next, and a frame that a newer one overtook before
it was sent is dropped. A tab closed mid-frame only loses its frame; a failing frame is reported
to its tab and the server goes on. Socket connections from another site's page (an ``Origin``
that is not this server) are refused, so a web page elsewhere cannot drive the device or write
prep output.
"""
from __future__ import annotations

import asyncio
import collections
import importlib.resources
import json
import logging
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

import clvox

from .params import camera_json, frame_query, FrameRequest, MAX_SIDE, MODES, OVERLAYS, ParamError, view_message
from .render import DeviceWorker, Encoder, Frame, Renderer

log = logging.getLogger("clvox.viewer")

STATIC = {"/": ("index.html", "text/html"), "/viewer.js": ("viewer.js", "text/javascript"),
          "/viewer.css": ("viewer.css", "text/css")}
ENCODE_THREADS = 2
PROGRESS_TICK_S = 0.5
SHUTDOWN_WAIT_S = 5.0
MAX_MESSAGE_BYTES = 1 << 16


class Viewer:
    """The server's state: the renderer and its device thread, the encoder, the tabs, the
    voxelization and the prep job. ``prep``: an object with ``run(camera, light, report) ->
    str`` (writes ``clvox prep`` output for the camera, returns where) and ``stop()``, or None
    (no prep button); ``prep_label``: where the prep output goes, as the page shows it."""

    def __init__(self, renderer: Renderer, light, *, prep=None, prep_label: str | None = None,
                 name: str = "scene") -> None:
        self.renderer = renderer
        self.light = tuple(clvox.Light(direction=light).direction)
        self.prep = prep
        self.prep_label = prep_label
        self.name = name
        self.worker = DeviceWorker()
        self.encoder = Encoder()
        self.encode_pool = ThreadPoolExecutor(ENCODE_THREADS, thread_name_prefix="clvox-view-encode")
        self.clients: set[Client] = set()
        self._grid_task: asyncio.Task | None = None
        self._prep_task: asyncio.Task | None = None
        self._jobs: dict[str, dict] = {}

    # -- jobs ---------------------------------------------------------------------------------
    async def ensure_grid(self) -> None:
        """Voxelize the scene unless done; every tab sees the progress. Raises what it raised."""
        if self.renderer.grid is not None:
            return
        if self._grid_task is None:
            self._grid_task = asyncio.create_task(self._voxelize())
        await asyncio.shield(self._grid_task)

    async def _voxelize(self) -> None:
        try:
            info = await self._job("voxelize", lambda report: self.worker.run(self.renderer.voxelize, report))
        except Exception:
            self._grid_task = None
            raise
        log.info("voxelized: %s", info)

    def start_prep(self, request: FrameRequest) -> None:
        if self.prep is None:
            raise ParamError("prep", "this server has no prep folder: start clvox view with --prep-out DIR")
        if self._prep_task is not None and not self._prep_task.done():
            raise ParamError("prep", "a prep is running; wait for it to finish")
        self._prep_task = asyncio.create_task(self._prep(request.camera, clvox.Light(direction=request.look.light)))

    async def _prep(self, camera, light) -> None:
        loop = asyncio.get_running_loop()
        try:
            await self._job("prep", lambda report: loop.run_in_executor(None, self.prep.run, camera, light, report))
        except Exception:  # every tab has been told
            pass

    async def _job(self, name: str, start):
        """Run a job (``start(report)`` -> awaitable) and tell every tab how it goes."""
        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        state = self._jobs[name] = {"type": "progress", "job": name, "stage": "start", "done": 0, "total": 0,
                                    "elapsed": 0.0}

        def report(stage: str, done: int, total: int) -> None:  # from the job's thread
            try:
                loop.call_soon_threadsafe(update, stage, done, total)
            except RuntimeError:  # the server has stopped: nobody to tell
                pass

        def update(stage, done, total):
            state.update(stage=stage, done=done, total=total, elapsed=time.perf_counter() - t0)
            self.broadcast(dict(state))

        self.broadcast(dict(state))
        task = asyncio.ensure_future(start(report))
        try:
            while not task.done():
                await asyncio.wait([task], timeout=PROGRESS_TICK_S)
                state["elapsed"] = time.perf_counter() - t0
                if not task.done():
                    self.broadcast(dict(state))
            result = task.result()
        except Exception as exc:
            if not isinstance(exc, clvox.ClvoxError):
                log.exception("%s failed", name)
            self.broadcast({"type": "job", "job": name, "state": "failed", "error": str(exc),
                            "seconds": time.perf_counter() - t0})
            raise
        finally:
            self._jobs.pop(name, None)
        done = {"type": "job", "job": name, "state": "done", "seconds": time.perf_counter() - t0}
        done.update({"dir": result} if name == "prep" else {"grid": result})
        self.broadcast(done)
        return result

    def broadcast(self, message: dict) -> None:
        for c in list(self.clients):
            c.post(message)

    def state(self) -> dict:
        grid = "ready" if self.renderer.grid is not None else "running" if self._grid_task else "none"
        return {"type": "state", "grid": grid, "jobs": list(self._jobs.values())}

    # -- frames -------------------------------------------------------------------------------
    def encode(self, frame: Frame) -> tuple[bytes, str]:
        """(file bytes, format) of a frame: PNG when still, JPEG when moving (an encode thread)."""
        fmt = "png" if frame.request.quality == "still" else "jpeg"
        return self.encoder.frame(frame.image, frame.request.look.exposure, fmt), fmt

    def scene_json(self) -> dict:
        r = self.renderer
        lo, hi = r.scene.bounds()
        s_lo, s_hi = r.spacing_range()
        return {"name": self.name, "bounds": [list(map(float, lo)), list(map(float, hi))],
                "yarns": r.scene.n_yarns, "control_points": len(r.scene.points), "slices": r.default_count,
                "spacing": {"default": r.default_spacing, "min": s_lo, "max": s_hi},
                "camera": camera_json(r.default_camera), "light": list(self.light),
                "modes": list(MODES), "overlays": list(OVERLAYS), "max_side": MAX_SIDE,
                "prep": self.prep is not None, "prep_dir": self.prep_label,
                "grid": "ready" if r.grid is not None else "none"}

    async def close(self) -> None:
        """Close every tab, stop the prep, let the device thread go."""
        for c in list(self.clients):
            await c.ws.close(code=1001, message=b"server stopped")
        if self.prep is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.prep.stop)
        if not self.worker.close(SHUTDOWN_WAIT_S):
            log.warning("the device is still busy; stopping without waiting for it")
        self.encode_pool.shutdown(wait=False, cancel_futures=True)
        self.encoder.close()


class Client:
    """One tab's socket: the newest request, the newest frame, and queued text messages."""

    def __init__(self, viewer: Viewer, ws: web.WebSocketResponse) -> None:
        self.viewer = viewer
        self.ws = ws
        self.closed = False
        self._lock = threading.Lock()
        self._pending: FrameRequest | None = None
        self._requested = asyncio.Event()
        self._frame: Frame | None = None
        self._messages: collections.deque = collections.deque()
        self._outgoing = asyncio.Event()

    def request(self, req: FrameRequest) -> None:
        with self._lock:
            self._pending = req
        self._requested.set()

    def take(self) -> FrameRequest | None:
        with self._lock:
            req, self._pending = self._pending, None
        return req

    def put_back(self, req: FrameRequest) -> None:
        with self._lock:
            if self._pending is None:
                self._pending = req

    def post(self, message: dict) -> None:
        self._messages.append(message)
        self._outgoing.set()

    def post_error(self, exc: Exception, seq: int | None = None) -> None:
        msg = {"type": "error", "seq": seq, "error": str(exc),
               "kind": "request" if isinstance(exc, clvox.InputError) else "device"}
        if isinstance(exc, ParamError):
            msg.update(error=exc.reason, param=exc.param)
        self.post(msg)

    _NEEDS_GRID = object()

    def _render_newest(self):
        """On the device thread: the tab's newest request and its frame (or the exception)."""
        req = self.take()
        if req is None or self.closed:
            return None
        if req.look.needs_grid and self.viewer.renderer.grid is None:
            self.put_back(req)
            return self._NEEDS_GRID
        try:
            return req, self.viewer.renderer.render(req)
        except Exception as exc:
            return req, exc

    async def render_loop(self) -> None:
        while True:
            await self._requested.wait()
            self._requested.clear()
            while self._pending is not None:
                result = await self.viewer.worker.run(self._render_newest)
                if result is None:
                    continue
                if result is self._NEEDS_GRID:
                    try:
                        await self.viewer.ensure_grid()
                    except Exception as exc:
                        req = self.take()
                        self.post_error(exc, req.seq if req else None)
                    continue
                req, out = result
                if isinstance(out, Exception):
                    if not isinstance(out, clvox.InputError):
                        log.error("frame %d failed: %s: %s", req.seq, type(out).__name__, out)
                    self.post_error(out, req.seq)
                    continue
                self._frame = out
                self._outgoing.set()

    async def send_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._outgoing.wait()
            self._outgoing.clear()
            while self._messages:
                await self.ws.send_str(json.dumps(self._messages.popleft()))
            frame, self._frame = self._frame, None
            if frame is None:
                continue
            t0 = time.perf_counter()
            data, fmt = await loop.run_in_executor(self.viewer.encode_pool, self.viewer.encode, frame)
            req, cam = frame.request, frame.request.render_camera()
            header = json.dumps({"type": "frame", "seq": req.seq, "quality": req.quality, "format": fmt,
                                 "width": cam.width, "height": cam.height, "mode": req.look.mode,
                                 "slices": frame.slices, "visible": frame.visible,
                                 "render_ms": frame.render_s * 1e3,
                                 "encode_ms": (time.perf_counter() - t0) * 1e3}).encode()
            await self.ws.send_bytes(struct.pack(">I", len(header)) + header + data)

    def handle(self, text: str) -> None:
        """A text message from the page."""
        try:
            msg = json.loads(text)
        except ValueError:
            raise ParamError("message", "not JSON") from None
        if not isinstance(msg, dict):
            raise ParamError("message", "must be a JSON object")
        kind = msg.get("type")
        if kind == "view":
            self.request(view_message(msg))
        elif kind == "prep":
            self.viewer.start_prep(view_message(msg))
        else:
            raise ParamError("type", f"must be view or prep, got {kind!r}")


# ----------------------------------------------------------------------------------------------
# Handlers


def make_app(viewer: Viewer) -> web.Application:
    """The aiohttp application of a :class:`Viewer` (routes in the module docstring)."""
    app = web.Application(client_max_size=MAX_MESSAGE_BYTES)
    pages = {route: (importlib.resources.files(__package__).joinpath("static", name).read_bytes(), ctype)
             for route, (name, ctype) in STATIC.items()}

    def static(route):
        body, ctype = pages[route]

        async def handler(request):
            return web.Response(body=body, content_type=ctype, headers={"Cache-Control": "no-cache"})

        return handler

    for route in STATIC:
        app.router.add_get(route, static(route))
    async def scene_json(request):
        return web.json_response(viewer.scene_json())

    async def frame_png(request):
        return await _frame_png(viewer, request)

    async def websocket(request):
        return await _websocket(viewer, request)

    app.router.add_get("/scene.json", scene_json)
    app.router.add_get("/frame.png", frame_png)
    app.router.add_get("/ws", websocket)

    async def shutdown(app):
        await viewer.close()

    app.on_shutdown.append(shutdown)
    return app


async def _frame_png(viewer: Viewer, request: web.Request) -> web.Response:
    try:
        req = frame_query(request.query, viewer.renderer.default_camera, viewer.light)
        if req.look.needs_grid:
            await viewer.ensure_grid()
        frame = await viewer.worker.run(viewer.renderer.render, req)
    except ParamError as exc:
        return web.json_response(exc.to_json(), status=400)
    except clvox.InputError as exc:
        return web.json_response({"error": str(exc), "param": "camera"}, status=400)
    except Exception as exc:
        log.error("GET /frame.png failed: %s: %s", type(exc).__name__, exc)
        return web.json_response({"error": str(exc)}, status=500)
    loop = asyncio.get_running_loop()
    png = await loop.run_in_executor(viewer.encode_pool, viewer.encoder.png, frame.image)
    return web.Response(body=png, content_type="image/png",
                        headers={"X-Clvox-Render-Ms": f"{frame.render_s * 1e3:.2f}",
                                 "X-Clvox-Slices": str(frame.slices)})


def _same_origin(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    return origin is None or urlsplit(origin).netloc == request.host


async def _websocket(viewer: Viewer, request: web.Request) -> web.StreamResponse:
    if not _same_origin(request):
        return web.json_response({"error": f"socket from another origin ({request.headers['Origin']}) refused"},
                                 status=403)
    ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=MAX_MESSAGE_BYTES, compress=False)
    await ws.prepare(request)
    client = Client(viewer, ws)
    viewer.clients.add(client)
    client.post(viewer.state())
    tasks = [asyncio.create_task(client.render_loop()), asyncio.create_task(client.send_loop())]
    try:
        async for msg in ws:
            if msg.type == WSMsgType.TEXT:
                try:
                    client.handle(msg.data)
                except clvox.InputError as exc:
                    client.post_error(exc)
            elif msg.type == WSMsgType.ERROR:
                break
            if tasks[1].done():  # the page stopped taking messages
                break
    finally:
        client.closed = True
        viewer.clients.discard(client)
        for t in tasks:
            t.cancel()
        for t in await asyncio.gather(*tasks, return_exceptions=True):
            if isinstance(t, Exception) and not isinstance(t, (ConnectionError, asyncio.CancelledError)):
                log.error("socket task failed: %s: %s", type(t).__name__, t)
    return ws


async def serve(viewer: Viewer, host: str, port: int, ready, stop: asyncio.Event) -> None:
    """Serve until ``stop`` is set; ``ready(url)`` once listening. A busy port raises InputError."""
    runner = web.AppRunner(make_app(viewer), handle_signals=False, shutdown_timeout=SHUTDOWN_WAIT_S,
                           access_log=None)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as exc:
            raise clvox.InputError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc})") \
                from None
        bound = runner.addresses[0]
        shown = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        ready(f"http://{shown}:{bound[1]}/")
        await stop.wait()
    finally:
        await runner.cleanup()
