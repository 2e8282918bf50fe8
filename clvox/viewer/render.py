"""The viewer's device side: one scene on one OpenCL device, its slices and grid, its frames.

:class:`Renderer` holds the scene, its slices (:func:`clvox.make_slices`, cached per slice
spacing: a camera move only composites again) and, once asked for, the voxel grid of the voxels
mode and the overlays (:func:`clvox.plan` for the default view at :data:`GRID_ROWS` rows unless
a voxel size is given, then :func:`clvox.voxelize`). Frames are :func:`clvox.preview` (the
OpenCL compositor) or :func:`clvox.raycast` of the grid's density, translucent (a voxel of
density 1 stops :data:`VOXEL_OPACITY` of the light, so the cloth's thickness shows; at the
ray cast's default of 1 - 1/e a woven cloth is one flat silhouette). Its methods run on the
device thread.

:class:`DeviceWorker` is that thread: every device job (a frame, the voxelization) runs on it
in turn, so one job at a time reaches the device and kernel objects are never launched from two
threads at once. A job whose caller has gone away before it started is skipped.

:class:`Encoder` turns frames into image files. ``GET /frame.png`` is the file
:func:`clvox.write_png` itself writes. The page's frames are opaque: the compositor lays the
look's background under the cloth, the exposure scales the whole frame (background included, as
a camera's would), and the 8-bit sRGB values come from a :data:`LUT_SIZE`-entry table that
``write_png`` made of a ramp (one sRGB definition; within one 8-bit level of ``write_png``'s own
rounding: 0.02 % of the values of a twill frame differ, by one), looked up with scalar
arithmetic on the whole RGBA array. Still frames are PNG (lossless) at compression level
:data:`PNG_LEVEL`, moving frames JPEG at quality :data:`JPEG_QUALITY`. Measured on a 1280x720
twill frame on two shared CPU cores: ``write_png``'s path 620 ms and 368 kB, the table's PNG
125 ms and 312 kB, its JPEG 45 ms and 77 kB (what JPEG loses is not seen while the view moves).
"""
from __future__ import annotations

import asyncio
import io
import os
import queue
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import clvox

from .params import FrameRequest, Look, ParamError

GRID_ROWS = 240
VOXEL_OPACITY = 0.1
SLICE_CACHE = 2
SPACING_RANGE = (0.25, 8.0)
MOVING_SHADOW_SIZE = 512
MIN_SHADOW_SIZE = 64
JPEG_QUALITY = 85
PNG_LEVEL = 1
LUT_SIZE = 1 << 16
WARM_UP_SIZE = 16


@dataclass
class Frame:
    """A rendered frame: its request, the image, the slices composited (all and visible; 0 in
    the voxels mode) and the seconds the device took."""

    request: FrameRequest
    image: clvox.Image
    slices: int
    visible: int
    render_s: float


class Renderer:
    """A scene on one device (see the module docstring). ``slice_options``: the
    :func:`clvox.make_slices` options of the default slicing (e.g. ``samples_per_segment``);
    ``voxel_size``: the grid's, scene units (default: planned)."""

    def __init__(self, scene: clvox.Scene, default_camera: clvox.Camera, *, device=None,
                 slice_options: dict | None = None, voxel_size: float | None = None) -> None:
        if scene.n_yarns == 0:
            raise clvox.InputError("the scene has no yarns")
        self.scene = scene
        self.default_camera = default_camera
        self.device = device
        self.slice_options = dict(slice_options or {})
        self.voxel_size = voxel_size
        self.grid = None
        self._slices: OrderedDict = OrderedDict()
        base = self.slices(None)
        steps = base.spacing[base.spacing > 0]
        self.default_spacing = float(steps.mean()) if len(steps) else float(scene.radius.min()) / 4
        self.default_count = len(base)

    def spacing_range(self) -> tuple[float, float]:
        """The slice spacings the viewer accepts, scene units (a range around the default's)."""
        return self.default_spacing * SPACING_RANGE[0], self.default_spacing * SPACING_RANGE[1]

    def slices(self, spacing: float | None) -> clvox.Slices:
        """The slices at ``spacing`` (None: the default slicing), made once and kept (LRU)."""
        if spacing in self._slices:
            self._slices.move_to_end(spacing)
            return self._slices[spacing]
        if spacing is None:
            sl = clvox.make_slices(self.scene, **self.slice_options, device=self.device)
        else:
            lo, hi = self.spacing_range()
            if not lo <= spacing <= hi:
                raise ParamError("look.spacing", f"must lie in [{lo:.4g}, {hi:.4g}] scene units, got {spacing:g}")
            sl = clvox.make_slices(self.scene, spacing=spacing, device=self.device)
        self._slices[spacing] = sl
        while len(self._slices) > SLICE_CACHE:
            self._slices.popitem(last=False)
        return sl

    def render(self, request: FrameRequest) -> Frame:
        """The frame of ``request`` (the grid must be there for the voxels mode and overlays)."""
        look = request.look
        if look.needs_grid and self.grid is None:
            raise clvox.InputError("the voxel grid is not made yet")
        cam = request.render_camera()
        background = (0.0, 0.0, 0.0, 0.0) if look.background is None else (*look.background, 1.0)
        t0 = time.perf_counter()
        if look.mode == "voxels":
            image = clvox.raycast(self.grid, cam, density_scale=VOXEL_OPACITY / self.grid.voxel_size,
                                  background=background, device=self.device)
            n = visible = 0
        else:
            sl = self.slices(look.spacing)
            kw = {}
            if look.overlays:
                kw.update(grid=self.grid, overlay=look.overlays)
            if request.scale < 1.0:
                kw["shadow_size"] = max(MIN_SHADOW_SIZE, round(MOVING_SHADOW_SIZE * request.scale))
            image = clvox.preview(sl, cam, clvox.Light(direction=look.light), shadows=look.shadows,
                                  background=background, device=self.device, **kw)
            n, visible = len(sl), int(image.timings.get("visible_slices", len(sl)))
        return Frame(request, image, n, visible, time.perf_counter() - t0)

    def grid_camera(self) -> clvox.Camera:
        """The camera the grid is planned for: the default view at GRID_ROWS rows."""
        c = self.default_camera
        return replace(c, width=max(1, round(c.width * GRID_ROWS / c.height)), height=GRID_ROWS)

    def voxelize(self, report) -> dict:
        """Plan, resample and voxelize the scene into ``self.grid``; ``report(stage, done, total)``."""
        report("plan", 0, 3)
        plan = clvox.plan(self.scene, self.grid_camera(), voxel_size=self.voxel_size, device=self.device)
        report("slices", 1, 3)
        sl = plan.make_slices(self.scene, device=self.device)
        report("voxelize", 2, 3)
        grid = clvox.voxelize(sl, **plan.voxelize_args(), device=self.device)
        self.grid = grid
        report("done", 3, 3)
        return {"voxel_size": grid.voxel_size, "shape": list(grid.shape), "blocks": grid.n_blocks,
                "bytes": grid.memory_bytes, "slices": len(sl)}

    def warm_up(self) -> None:
        """A tiny frame, so the compositor's kernels are built before the first page asks."""
        c = self.default_camera
        self.render(FrameRequest(replace(c, width=WARM_UP_SIZE, height=WARM_UP_SIZE), Look()))


class DeviceWorker:
    """The device thread (see the module docstring). A daemon: stopping the server does not wait
    for a long job (a voxelization) to end."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="clvox-view-device", daemon=True)
        self._thread.start()

    async def run(self, fn, *args):
        """Run ``fn(*args)`` on the device thread; its result or exception."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._jobs.put((fn, args, loop, future))
        return await future

    def close(self, timeout: float) -> bool:
        """Stop after the current job; whether the thread ended within ``timeout`` seconds."""
        self._jobs.put(None)
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args, loop, future = job
            if future.cancelled():
                continue
            try:
                result, error = fn(*args), None
            except Exception as exc:  # handed to the caller, which reports it
                result, error = None, exc
            try:
                loop.call_soon_threadsafe(_settle, future, result, error)
            except RuntimeError:  # the event loop has closed: nobody waits any more
                return


def _settle(future, result, error) -> None:
    if future.cancelled():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class Encoder:
    """Image files of frames (see the module docstring); thread-safe. ``directory`` holds the
    short-lived files of :meth:`png` (default: a new temporary directory)."""

    def __init__(self, directory: str | os.PathLike | None = None) -> None:
        self._tmp = None
        if directory is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="clvox-view-")
            directory = self._tmp.name
        self.directory = Path(directory)
        ramp = np.ones((1, LUT_SIZE, 4), np.float32)
        ramp[..., :3] = np.linspace(0.0, 1.0, LUT_SIZE, dtype=np.float32)[None, :, None]
        ramp_image = clvox.Image(ramp, np.zeros((1, LUT_SIZE)), np.ones((1, LUT_SIZE)))
        self.lut = np.ascontiguousarray(_decode(self.png(ramp_image))[0, :, 0])

    def png(self, image: clvox.Image) -> bytes:
        """The file ``clvox.write_png`` writes of the image (RGBA, straight alpha)."""
        fd, name = tempfile.mkstemp(suffix=".png", dir=self.directory)
        os.close(fd)
        path = Path(name)
        try:
            clvox.write_png(path, image)
            return path.read_bytes()
        finally:
            path.unlink(missing_ok=True)

    def frame(self, image: clvox.Image, exposure: float, fmt: str) -> bytes:
        """An opaque page frame, ``fmt`` "png" or "jpeg": the colour times 2^exposure over black
        (the compositor has already laid the look's background under the cloth)."""
        from PIL import Image as PILImage

        top = LUT_SIZE - 1
        x = np.multiply(image.rgba, np.float32(2.0 ** exposure * top))  # alpha too: it is dropped below
        x += np.float32(0.5)
        np.clip(x, 0, top, out=x)
        rgbx = np.take(self.lut, x.astype(np.uint16))
        pil = PILImage.frombuffer("RGBX", (image.width, image.height), rgbx, "raw", "RGBX", 0, 1).convert("RGB")
        out = io.BytesIO()
        if fmt == "png":
            pil.save(out, format="PNG", compress_level=PNG_LEVEL)
        else:
            pil.save(out, format="JPEG", quality=JPEG_QUALITY)
        return out.getvalue()

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


def _decode(data: bytes) -> np.ndarray:
    from PIL import Image as PILImage

    return np.asarray(PILImage.open(io.BytesIO(data)))
