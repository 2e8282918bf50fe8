"""The viewer's requests, checked: the query of ``GET /frame.png`` and the websocket's messages.

Every check raises :class:`ParamError`, which names the parameter (``eye``, ``size``,
``look.exposure``, ...) and says what is wrong; the server answers it with HTTP 400 (or an
``error`` message on the socket) and the JSON ``{"error": ..., "param": ...}``. Nothing a
request holds is used as a path. Units: positions in scene units, ``fov`` the vertical field of
view in degrees, sizes in pixels (at most :data:`MAX_SIDE` a side), light directions the
direction the light travels (world), exposure in stops, background colours linear RGB in [0, 1].
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np

import clvox

MAX_SIDE = 4096
MODES = ("slices", "voxels")
OVERLAYS = ("blocks", "orientation")
QUALITIES = ("moving", "still")
FRAME_KEYS = ("eye", "target", "up", "fov", "size", "shadows", "mode")
VIEW_KEYS = ("type", "seq", "quality", "scale", "camera", "size", "look")
CAMERA_KEYS = ("eye", "target", "up", "fov")
LOOK_KEYS = ("mode", "spacing", "shadows", "light", "exposure", "background", "overlays")
MIN_SCALE = 1 / 16
MAX_EXPOSURE = 10.0


class ParamError(clvox.InputError):
    """A bad request parameter: ``param`` names it, ``reason`` says what is wrong."""

    def __init__(self, param: str, reason: str) -> None:
        super().__init__(f"{param}: {reason}")
        self.param = param
        self.reason = reason

    def to_json(self) -> dict:
        return {"error": self.reason, "param": self.param}


@dataclass(frozen=True)
class Look:
    """What a frame shows besides the camera: ``mode`` (slices: the compositor; voxels: the
    ray-cast grid), slice ``spacing`` (scene units; None: the viewer's default slicing),
    ``shadows``, ``light`` (direction of travel), ``exposure`` (stops), ``background`` (linear
    RGB, None: transparent) and the compositor's ``overlays``."""

    mode: str = "slices"
    spacing: float | None = None
    shadows: bool = True
    light: tuple[float, float, float] = (-0.3, 0.4, -1.0)
    exposure: float = 0.0
    background: tuple[float, float, float] | None = None
    overlays: tuple[str, ...] = ()

    @property
    def needs_grid(self) -> bool:
        return self.mode == "voxels" or bool(self.overlays)


@dataclass(frozen=True)
class FrameRequest:
    """One frame to render: the camera, the look, ``quality`` ("still": full size, lossless;
    "moving": ``scale`` times the size, JPEG) and the page's sequence number ``seq``."""

    camera: clvox.Camera
    look: Look
    quality: str = "still"
    scale: float = 1.0
    seq: int = 0

    def render_camera(self) -> clvox.Camera:
        """The camera at the size rendered (``scale`` of the request's for moving frames)."""
        if self.scale == 1.0:
            return self.camera
        w = max(1, round(self.camera.width * self.scale))
        h = max(1, round(self.camera.height * self.scale))
        return replace(self.camera, width=w, height=h)


# ----------------------------------------------------------------------------------------------
# Values


def number(value, param: str, lo: float | None = None, hi: float | None = None) -> float:
    """A finite number (a JSON number or a decimal string) within [lo, hi]."""
    if isinstance(value, bool):
        raise ParamError(param, f"must be a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParamError(param, f"must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ParamError(param, f"must be finite, got {value!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ParamError(param, f"must lie in [{lo:g}, {hi:g}], got {x:g}")
    return x


def vec3(value, param: str) -> tuple[float, float, float]:
    """Three finite numbers: ``"x,y,z"`` or a list of three."""
    parts = value.split(",") if isinstance(value, str) else value
    if not isinstance(parts, (list, tuple)) or len(parts) != 3:
        raise ParamError(param, f"must be three numbers x,y,z, got {value!r}")
    return tuple(number(p, param) for p in parts)


def size(value, param: str = "size") -> tuple[int, int]:
    """``"WxH"`` or ``[W, H]``, each side an integer in [1, MAX_SIDE]."""
    if isinstance(value, str):
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
        if not m:
            raise ParamError(param, f"must look like 1280x720, got {value!r}")
        parts = [m.group(1), m.group(2)]
    elif isinstance(value, (list, tuple)) and len(value) == 2:
        parts = list(value)
    else:
        raise ParamError(param, f"must be WxH or [W, H], got {value!r}")
    out = []
    for p in parts:
        x = number(p, param)
        if x != int(x) or not 1 <= x <= MAX_SIDE:
            raise ParamError(param, f"each side must be an integer in [1, {MAX_SIDE}], got {p!r}")
        out.append(int(x))
    return out[0], out[1]


def flag(value, param: str) -> bool:
    """``0``/``1`` (query) or a JSON boolean."""
    if isinstance(value, bool):
        return value
    if value in ("0", "1"):
        return value == "1"
    raise ParamError(param, f"must be 0 or 1, got {value!r}")


def choice(value, param: str, choices) -> str:
    if value not in choices:
        raise ParamError(param, f"must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_keys(given, known, prefix: str = "") -> None:
    unknown = [k for k in given if k not in known]
    if unknown:
        raise ParamError(prefix + str(unknown[0]), f"unknown parameter; known: {', '.join(known)}")


def camera(eye, target, up, fov: float, width: int, height: int) -> clvox.Camera:
    """The perspective camera ``clvox.Camera.look_at`` makes of checked values."""
    f = np.subtract(target, eye)
    if not np.linalg.norm(f) > 0:
        raise ParamError("target", "must differ from eye")
    if not np.linalg.norm(np.cross(f, up)) > 1e-9 * np.linalg.norm(f) * np.linalg.norm(up):
        raise ParamError("up", "must not be parallel to the viewing direction (target - eye)")
    return clvox.Camera.look_at(eye, target, up, fov, width, height)


def _fov(value, param: str) -> float:
    x = number(value, param)
    if not 0 < x < 180:
        raise ParamError(param, f"must lie strictly between 0 and 180 degrees, got {x:g}")
    return x


# ----------------------------------------------------------------------------------------------
# Requests


def frame_query(query: Mapping, default: clvox.Camera, light) -> FrameRequest:
    """The request of ``GET /frame.png?eye=x,y,z&target=..&up=..&fov=DEG&size=WxH&shadows=0|1&mode=..``.

    Missing camera values are the default camera's; ``light`` is the server's light direction.
    ``query`` may be a multidict: a parameter given twice is refused.
    """
    check_keys(query.keys(), FRAME_KEYS)
    if hasattr(query, "getall"):  # a multidict, as aiohttp's request.query
        for k in query.keys():
            if len(query.getall(k)) > 1:
                raise ParamError(k, "given more than once")
    eye = vec3(query["eye"], "eye") if "eye" in query else default.eye
    target = vec3(query["target"], "target") if "target" in query else default.target
    up = vec3(query["up"], "up") if "up" in query else default.up
    fov = _fov(query["fov"], "fov") if "fov" in query else default.fov_deg
    w, h = size(query["size"]) if "size" in query else (default.width, default.height)
    shadows = flag(query["shadows"], "shadows") if "shadows" in query else True
    mode = choice(query["mode"], "mode", MODES) if "mode" in query else "slices"
    look = Look(mode=mode, shadows=shadows, light=tuple(light))
    return FrameRequest(camera(eye, target, up, fov, w, h), look)


def view_message(msg: dict) -> FrameRequest:
    """The request of a websocket ``view`` message (see ``clvox/viewer/server.py`` for its fields)."""
    check_keys(msg, VIEW_KEYS)
    for key in ("camera", "size", "look"):
        if key not in msg:
            raise ParamError(key, "missing")
    seq = msg.get("seq", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ParamError("seq", f"must be a non-negative integer, got {seq!r}")
    quality = choice(msg.get("quality", "still"), "quality", QUALITIES)
    scale = number(msg.get("scale", 1.0), "scale", MIN_SCALE, 1.0)
    cam = msg["camera"]
    if not isinstance(cam, dict):
        raise ParamError("camera", f"must be an object with {', '.join(CAMERA_KEYS)}")
    check_keys(cam, CAMERA_KEYS, "camera.")
    for key in CAMERA_KEYS:
        if key not in cam:
            raise ParamError(f"camera.{key}", "missing")
    w, h = size(msg["size"])
    c = camera(vec3(cam["eye"], "camera.eye"), vec3(cam["target"], "camera.target"), vec3(cam["up"], "camera.up"),
               _fov(cam["fov"], "camera.fov"), w, h)
    return FrameRequest(c, look(msg["look"]), quality, scale if quality == "moving" else 1.0, seq)


def look(d) -> Look:
    """A :class:`Look` of a JSON object; missing fields keep the defaults."""
    if not isinstance(d, dict):
        raise ParamError("look", f"must be an object with {', '.join(LOOK_KEYS)}")
    check_keys(d, LOOK_KEYS, "look.")
    out = Look()
    if "mode" in d:
        out = replace(out, mode=choice(d["mode"], "look.mode", MODES))
    if d.get("spacing") is not None:
        out = replace(out, spacing=number(d["spacing"], "look.spacing"))
    if "shadows" in d:
        if not isinstance(d["shadows"], bool):
            raise ParamError("look.shadows", f"must be true or false, got {d['shadows']!r}")
        out = replace(out, shadows=d["shadows"])
    if "light" in d:
        light = vec3(d["light"], "look.light")
        if not any(light):
            raise ParamError("look.light", "must be a non-zero direction")
        out = replace(out, light=light)
    if "exposure" in d:
        out = replace(out, exposure=number(d["exposure"], "look.exposure", -MAX_EXPOSURE, MAX_EXPOSURE))
    if d.get("background") is not None:
        bg = vec3(d["background"], "look.background")
        if min(bg) < 0 or max(bg) > 1:
            raise ParamError("look.background", f"must be linear RGB in [0, 1], got {list(bg)}")
        out = replace(out, background=bg)
    if "overlays" in d:
        ov = d["overlays"]
        if not isinstance(ov, list):
            raise ParamError("look.overlays", f"must be a list of {', '.join(OVERLAYS)}")
        out = replace(out, overlays=tuple(dict.fromkeys(choice(o, "look.overlays", OVERLAYS) for o in ov)))
    return out


def camera_json(cam: clvox.Camera) -> dict:
    """The page's form of a camera: eye, target, up, fov and size."""
    return {"eye": list(cam.eye), "target": list(cam.target), "up": list(cam.up), "fov": cam.fov_deg,
            "size": [cam.width, cam.height]}
