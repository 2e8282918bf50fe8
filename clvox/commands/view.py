"""``clvox view``: an interactive preview of a scene in the browser (the server is clvox/viewer).

The scene is read with the loading options of ``clvox prep`` and seen first by the camera of
the camera options (default: framing the whole cloth). The page's prep button runs ``clvox
prep``'s own ``run`` on ``clvox prep``'s own options, the scene's loading options and the
page's camera and light, into a new numbered folder ``--prep-out DIR/view-0001``, ... It runs
in a child process, so that stopping the server (Ctrl-C) stops it cleanly: the child ignores the
terminal's SIGINT and the server ends it with SIGTERM, which ``clvox prep`` sees as an interrupt
(its staging directory is removed; nothing half-written is left).
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import logging
import multiprocessing
import re
import signal
import sys
import threading
import time
import webbrowser
from pathlib import Path

from ..checks import positive
from ..errors import ClvoxError, InputError
from ._progress import Progress
from .camera_args import add_camera_arguments, camera_from_args
from .load_args import OPTIONS, add_loading_arguments, load, load_options

PREP_STOP_WAIT_S = 10.0
PROGRESS_EVERY_S = 0.1

EPILOG = """\
examples:
  clvox view examples/scenes/twill.wif
  clvox view examples/scenes/twill.wif --repeats 2 --profile plies --twist 3 --prep-out looks
  clvox view cloth.bcc --radius 0.12 --device nvidia --port 9000 --no-browser

The page: drag to orbit, right-drag or shift-drag to pan, the wheel to zoom, double-click to frame
the cloth. Frames are rendered here, on the OpenCL device, and streamed to the page: coarse JPEG
frames while the camera moves, a full-size PNG frame when it stops. The voxels mode and the
overlays voxelize the scene once, on demand (a grid planned for the initial view at 240 rows,
or --voxel-size). The prep button writes `clvox prep` output for the page's camera into
--prep-out DIR (DIR/view-0001, DIR/view-0002, ...).

For scripts: GET /frame.png?eye=x,y,z&target=x,y,z&up=x,y,z&fov=DEG&size=WxH[&shadows=0|1]
[&mode=slices|voxels] returns the PNG clvox.preview gives for that camera; GET /scene.json
the scene's bounds, counts and default camera.

The server listens on 127.0.0.1 unless --host says otherwise; any other address lets whoever
reaches it see the scene, use the device and write into --prep-out. Ctrl-C stops it."""


def register(sub) -> None:
    p = sub.add_parser("view", help="interactive preview of a scene in the browser",
                       description="Serve an interactive preview of a cloth scene to the browser: orbit, pan and "
                                   "zoom with the mouse, frames rendered by the OpenCL compositor on the device.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene file (any format clvox.load_scene reads)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    p.add_argument("--device", help="OpenCL device spec (see `clvox info`; default $CLVOX_DEVICE or the first)")
    p.add_argument("--no-browser", action="store_true", help="print the address but do not open a browser")
    p.add_argument("--prep-out", metavar="DIR", help="folder the page's prep button writes into (DIR/view-0001, ...)")
    add_loading_arguments(p)
    add_camera_arguments(p, "initial camera and light (default: framing the whole cloth; --size: the default "
                            "frame size of /frame.png)")
    sl = p.add_argument_group("slices and grid")
    sl.add_argument("--samples-per-segment", type=int, help="default slicing: slices per pair of control points")
    sl.add_argument("--spacing", type=float, help="default slicing: distance between slices (scene units; "
                                                  "default radius / 4)")
    sl.add_argument("--voxel-size", type=float, help="voxel edge of the grid of the voxels mode and overlays "
                                                     "(scene units; default: planned for the initial view at 240 "
                                                     "rows)")
    p.set_defaults(run=run)


def run(args) -> int:
    try:
        from ..viewer import Renderer, Viewer
    except ImportError as exc:
        raise ClvoxError(f"clvox view needs the viewer extra ({exc}); install it with pip install 'clvox[viewer]'") \
            from None
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must lie in [0, 65535], got {args.port}")
    if args.voxel_size is not None:
        positive("--voxel-size", args.voxel_size, unit="scene units")
    if args.prep_out and Path(args.prep_out).exists() and not Path(args.prep_out).is_dir():
        raise InputError(f"--prep-out {args.prep_out}: exists and is not a directory")
    log = logging.getLogger("clvox.viewer")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("clvox view: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    if not _is_loopback(args.host):
        print(f"clvox view: warning: --host {args.host} is not a loopback address: whoever can reach it can see the "
              f"scene, use the device" + (f" and write into {args.prep_out}" if args.prep_out else ""),
              file=sys.stderr)
    scene = load(args.scene, load_options(args))
    camera = camera_from_args(args, scene.bounds())
    slicing = {k: v for k, v in (("samples_per_segment", args.samples_per_segment), ("spacing", args.spacing))
               if v is not None}
    renderer = Renderer(scene, camera, device=args.device, slice_options=slicing, voxel_size=args.voxel_size)
    renderer.warm_up()
    prep = PrepRunner(args) if args.prep_out else None
    viewer = Viewer(renderer, args.light_dir, prep=prep, prep_label=args.prep_out, name=Path(args.scene).name)
    asyncio.run(_serve(viewer, args, f"{scene.n_yarns} yarns, {renderer.default_count} slices"))
    return 0


async def _serve(viewer, args, counts: str) -> None:
    from ..viewer import serve

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def ready(url: str) -> None:
        print(f"clvox view: {viewer.name} ({counts}) at {url}  (Ctrl-C stops)", flush=True)
        if not args.no_browser and not webbrowser.open(url):
            print("clvox view: no browser found here; open the address yourself", file=sys.stderr)

    await serve(viewer, args.host, args.port, ready, stop)
    print("clvox view: stopped", file=sys.stderr)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ----------------------------------------------------------------------------------------------
# The prep button


class PrepRunner:
    """``clvox prep`` for the page's camera into ``--prep-out DIR/view-NNNN`` (the module docstring)."""

    def __init__(self, args) -> None:
        self.args = args
        self.out = Path(args.prep_out)
        self._lock = threading.Lock()
        self._process = None
        self._stopping = False

    def next_dir(self) -> Path:
        taken = [int(m.group(1)) for p in (self.out.iterdir() if self.out.is_dir() else ())
                 if (m := re.fullmatch(r"\.?view-(\d+)(?:\.tmp-.*)?", p.name))]
        return self.out / f"view-{max(taken, default=0) + 1:04d}"

    def namespace(self, camera, light, out_dir: Path) -> argparse.Namespace:
        """``clvox prep SCENE -o OUT_DIR --quiet`` with this server's loading options and device,
        ``camera`` (eye, target, up, fov, size) and ``light``."""
        from . import prep

        parser = argparse.ArgumentParser(prog="clvox")
        prep.register(parser.add_subparsers(dest="command"))
        ns = parser.parse_args(["prep", self.args.scene, "-o", str(out_dir), "--quiet"])
        for dest in OPTIONS:
            setattr(ns, dest, getattr(self.args, dest))
        ns.device = self.args.device
        ns.camera = None
        ns.eye, ns.target, ns.up = list(camera.eye), list(camera.target), list(camera.up)
        ns.fov, ns.size, ns.light_dir = camera.fov_deg, (camera.width, camera.height), list(light.direction)
        return ns

    def run(self, camera, light, report) -> str:
        """Prepare; ``report(stage, done, total)`` as it goes. Returns the folder written."""
        ctx = multiprocessing.get_context("spawn")
        with self._lock:
            if self._stopping:
                raise ClvoxError("the server is stopping")
            out_dir = self.next_dir()
            receive, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_prep_child, args=(self.namespace(camera, light, out_dir), send),
                               name="clvox-view-prep", daemon=True)
            proc.start()
            self._process = proc
        send.close()
        outcome = None
        with receive:
            while True:
                try:
                    msg = receive.recv()
                except EOFError:
                    break
                if msg[0] == "stage":
                    report(*msg[1:])
                else:
                    outcome = msg
        proc.join()
        if outcome is None:
            raise ClvoxError(f"clvox prep ended with exit status {proc.exitcode} before saying why")
        kind, text = outcome
        if kind == "done":
            return str(out_dir)
        raise (InputError if kind == "input" else ClvoxError)(text)

    def stop(self) -> None:
        """End a running prep (its staging directory is removed) and refuse new ones."""
        with self._lock:
            self._stopping = True
            proc = self._process
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(PREP_STOP_WAIT_S)
            if proc.is_alive():
                proc.kill()
                proc.join()


class _PipeProgress(Progress):
    """``clvox prep``'s progress, sent to the server as ("stage", label, done, total)."""

    def __init__(self, conn) -> None:
        super().__init__("off")
        self.conn = conn
        self._sent = 0.0

    @contextlib.contextmanager
    def stage(self, name: str, label: str | None = None, unit: str = ""):
        label = label or name
        self.conn.send(("stage", label, 0, 0))
        with super().stage(name, label, unit) as update:
            def both(done: int, total: int) -> None:
                update(done, total)
                now = time.perf_counter()
                if done >= total or now - self._sent >= PROGRESS_EVERY_S:
                    self._sent = now
                    self.conn.send(("stage", label, done, total))

            yield both


def _prep_child(ns: argparse.Namespace, conn) -> None:
    """The prep process: ``clvox prep``'s run; the outcome goes back through ``conn``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _interrupt)
    from . import prep

    try:
        code = prep.run(ns, progress=_PipeProgress(conn))
        conn.send(("done", code))
    except InputError as exc:
        conn.send(("input", str(exc)))
    except KeyboardInterrupt:
        conn.send(("failed", "stopped before it finished; nothing was written"))
    except Exception as exc:  # a device failure: said to the page, the server goes on
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _interrupt(signum, frame):
    raise KeyboardInterrupt
