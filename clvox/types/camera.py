"""Cameras and lights, with one convention shared by the preview and the Mitsuba export.

Camera frame. ``forward = unit(target - eye)``, ``right = unit(forward x up)``,
``true_up = right x forward``. Image columns grow along ``right``, image rows grow downward
(along ``-true_up``); row 0 is the top of the image, and pixel (col, row) has its centre at
(col + 1/2, row + 1/2). ``fov_deg`` is the full *vertical* field of view (Mitsuba:
``fov_axis = "y"``). An orthographic camera sees a ``ortho_height``-tall window (world units).
The view matrix follows OpenGL: view space has +X right, +Y up and the camera looking down -Z.
Mitsuba's ``look_at(eye, target, up)`` with ``fov_axis = "y"`` frames the same picture.

Lights are directional (the paper's parallel light): ``direction`` is the direction the light
travels, as Mitsuba's ``directional`` emitter takes it; shading uses L = -direction, the unit
vector from a surface point toward the light.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..checks import nonnegative, one_of, positive, positive_int, vector, within
from ..errors import InputError

PROJECTIONS = ("perspective", "orthographic")


def _check_view(fov_deg, width, height) -> tuple[float, int, int]:
    """(fov_deg, width, height) checked: an angle strictly inside (0, 180) degrees, positive integer sizes."""
    w = positive_int("width", width, unit="pixels", where="camera")
    h = positive_int("height", height, unit="pixels", where="camera")
    return within("fov_deg", fov_deg, 0.0, 180.0, open_lo=True, open_hi=True, unit="degrees", where="camera"), w, h


@dataclass(frozen=True)
class Camera:
    """A pinhole (``projection="perspective"``) or orthographic camera; see the module docstring."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 40.0
    width: int = 640
    height: int = 480
    projection: str = "perspective"
    ortho_height: float = 1.0
    near: float = 1e-3
    far: float = 1e6

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, vector(name, getattr(self, name), unit="world units", where="camera"))
        one_of("projection", self.projection, PROJECTIONS, types=str, where="camera")
        fov, w, h = _check_view(self.fov_deg, self.width, self.height)
        object.__setattr__(self, "fov_deg", fov)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        for name in ("ortho_height", "near", "far"):
            object.__setattr__(self, name, positive(name, getattr(self, name), unit="world units", where="camera"))
        if not self.near < self.far:
            raise InputError(f"camera: need 0 < near < far, got near={self.near:g}, far={self.far:g}")
        f = np.subtract(self.target, self.eye)
        if np.linalg.norm(f) == 0:
            raise InputError("camera: eye and target coincide")
        if np.linalg.norm(np.cross(f, self.up)) <= 1e-9 * np.linalg.norm(f) * np.linalg.norm(self.up):
            raise InputError(f"camera: up {self.up} is parallel to the viewing direction")

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), fov_deg: float = 40.0, width: int = 640,
                height: int = 480, **kw) -> "Camera":
        """A perspective camera at ``eye`` looking at ``target``; ``fov_deg`` is vertical."""
        return cls(eye, target, up, fov_deg, width, height, **kw)

    @classmethod
    def orthographic(cls, eye, target, up=(0.0, 0.0, 1.0), ortho_height: float = 1.0, width: int = 640,
                     height: int = 480, **kw) -> "Camera":
        """An orthographic camera showing a window ``ortho_height`` world units tall."""
        return cls(eye, target, up, 40.0, width, height, projection="orthographic", ortho_height=ortho_height, **kw)

    @classmethod
    def framing(cls, lo, hi, direction=(1.0, -1.5, 1.2), fov_deg: float = 35.0, width: int = 640,
                height: int = 480, up=(0.0, 0.0, 1.0)) -> "Camera":
        """A perspective camera that sees the box [lo, hi] whole, from ``direction``."""
        fov_deg, width, height = _check_view(fov_deg, width, height)
        lo, hi = (np.asarray(vector(name, v, unit="world units", where="Camera.framing"))
                  for name, v in (("lo", lo), ("hi", hi)))
        centre, radius = (lo + hi) / 2, max(np.linalg.norm(hi - lo) / 2, 1e-9)
        d = np.asarray(vector("direction", direction, where="Camera.framing"))
        if not np.linalg.norm(d) > 0:
            raise InputError("Camera.framing: direction must be non-zero, got (0, 0, 0)")
        d = d / np.linalg.norm(d)
        half = np.radians(fov_deg) / 2 * min(1.0, width / height)
        dist = radius / np.sin(half)
        return cls.look_at(centre + d * dist, centre, up, fov_deg, width, height,
                           near=max(1e-6, (dist - radius) * 0.5), far=(dist + radius) * 2)

    # -- frame --------------------------------------------------------------------------------
    @property
    def aspect(self) -> float:
        return self.width / self.height

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, true_up, forward) unit vectors in world coordinates."""
        f = np.subtract(self.target, self.eye)
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r = r / np.linalg.norm(r)
        return r, np.cross(r, f), f

    def view_matrix(self) -> np.ndarray:
        """4x4 world -> view (OpenGL: +X right, +Y up, looking down -Z)."""
        r, u, f = self.basis()
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = r, u, -f
        m[:3, 3] = -m[:3, :3] @ np.asarray(self.eye)
        return m

    def projection_matrix(self) -> np.ndarray:
        """4x4 view -> clip (OpenGL conventions, depth in [-1, 1] between near and far)."""
        n, fa = float(self.near), float(self.far)
        p = np.zeros((4, 4))
        if self.projection == "perspective":
            t = 1.0 / np.tan(np.radians(self.fov_deg) / 2)
            p[0, 0], p[1, 1] = t / self.aspect, t
            p[2, 2], p[2, 3] = (fa + n) / (n - fa), 2 * fa * n / (n - fa)
            p[3, 2] = -1.0
        else:
            half_h = self.ortho_height / 2
            p[0, 0], p[1, 1] = 1.0 / (half_h * self.aspect), 1.0 / half_h
            p[2, 2], p[2, 3] = -2.0 / (fa - n), -(fa + n) / (fa - n)
            p[3, 3] = 1.0
        return p

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (..., 2) (col, row; continuous) and view depth (...,) along forward."""
        p = np.asarray(points, dtype=np.float64)
        r, u, f = self.basis()
        d = p - np.asarray(self.eye)
        x, y, z = d @ r, d @ u, d @ f
        if self.projection == "perspective":
            t = np.tan(np.radians(self.fov_deg) / 2)
            with np.errstate(divide="ignore", invalid="ignore"):
                ndc_x, ndc_y = x / (z * t * self.aspect), y / (z * t)
        else:
            half_h = self.ortho_height / 2
            ndc_x, ndc_y = x / (half_h * self.aspect), y / half_h
        col = (ndc_x + 1) * 0.5 * self.width
        row = (1 - ndc_y) * 0.5 * self.height
        return np.stack([col, row], axis=-1), z

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions through every pixel centre, each (H, W, 3)."""
        r, u, f = self.basis()
        col = (np.arange(self.width) + 0.5) / self.width * 2 - 1
        row = 1 - (np.arange(self.height) + 0.5) / self.height * 2
        cx, cy = np.meshgrid(col, row)
        if self.projection == "perspective":
            t = np.tan(np.radians(self.fov_deg) / 2)
            d = f + (cx * t * self.aspect)[..., None] * r + (cy * t)[..., None] * u
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            o = np.broadcast_to(np.asarray(self.eye), d.shape)
        else:
            half_h = self.ortho_height / 2
            o = np.asarray(self.eye) + (cx * half_h * self.aspect)[..., None] * r + (cy * half_h)[..., None] * u
            d = np.broadcast_to(f, o.shape)
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    # -- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise InputError(f"unknown camera keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "Camera":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: no such camera file") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: a camera file holds one JSON object")
        try:
            return cls.from_dict(data)
        except (InputError, TypeError) as exc:
            raise InputError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction`` of travel (world), RGB ``color`` and ``intensity``."""

    direction: tuple[float, float, float] = (-0.3, 0.4, -1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 1.0
    ambient: float = field(default=0.15)

    def __post_init__(self) -> None:
        d = np.asarray(vector("direction", self.direction, where="light"))
        if np.linalg.norm(d) == 0:
            raise InputError("light: direction must be non-zero, got (0, 0, 0)")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / np.linalg.norm(d)))
        color = vector("color", self.color, where="light")
        if min(color) < 0:
            raise InputError(f"light: color must be three numbers >= 0, got {self.color!r}")
        object.__setattr__(self, "color", color)
        object.__setattr__(self, "intensity", nonnegative("intensity", self.intensity, where="light"))
        object.__setattr__(self, "ambient", within("ambient", self.ambient, 0.0, 1.0, where="light"))

    @property
    def to_light(self) -> np.ndarray:
        """L: unit vector from a lit point toward the light (= -direction)."""
        return -np.asarray(self.direction)


def camera_vectors(cam: Camera) -> np.ndarray:
    """(5, 4) float32 camera record of ``kernels/compositor/camera.cl``."""
    r, u, f = cam.basis()
    if cam.projection == "perspective":
        t = np.tan(np.radians(cam.fov_deg) / 2)
        sx, sy, ortho = t * cam.aspect, t, 0.0
    else:
        sy = cam.ortho_height / 2
        sx, ortho = sy * cam.aspect, 1.0
    return np.array([[*cam.eye, ortho], [*r, sx], [*u, sy], [*f, cam.near],
                     [cam.width, cam.height, cam.far, 0.0]], dtype=np.float32)


def pixel_ray_steps(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The change of :func:`pixel_rays`' O and D per pixel to the right and per pixel down:
    (dO/dx, dO/dy, dD/dx, dD/dy), each (3,) (the rays are affine in the pixel position)."""
    r, u, _ = cam.basis()
    if cam.projection == "perspective":
        t = np.tan(np.radians(cam.fov_deg) / 2)
        sx, sy, ortho = t * cam.aspect, t, False
    else:
        sy = cam.ortho_height / 2
        sx, ortho = sy * cam.aspect, True
    step_x, step_y = r * (2 * sx / cam.width), -u * (2 * sy / cam.height)
    zero = np.zeros(3)
    return (step_x, step_y, zero, zero) if ortho else (zero, zero, step_x, step_y)


def pixel_rays(cam: Camera, width: int | None = None, height: int | None = None):
    """Per pixel centre (row-major) the ray origin O and direction D with D . forward = 1, (P, 3)."""
    r, u, f = cam.basis()
    w, h = cam.width, cam.height
    ndc_x = (np.arange(w) + 0.5) / w * 2 - 1
    ndc_y = 1 - (np.arange(h) + 0.5) / h * 2
    gx, gy = (a.reshape(-1) for a in np.meshgrid(ndc_x, ndc_y))
    if cam.projection == "perspective":
        t = np.tan(np.radians(cam.fov_deg) / 2)
        d = f + (gx * t * cam.aspect)[:, None] * r + (gy * t)[:, None] * u
        o = np.broadcast_to(np.asarray(cam.eye, np.float64), d.shape)
    else:
        hh = cam.ortho_height / 2
        o = np.asarray(cam.eye) + (gx * hh * cam.aspect)[:, None] * r + (gy * hh)[:, None] * u
        d = np.broadcast_to(f, o.shape)
    return np.ascontiguousarray(o), np.ascontiguousarray(d)
