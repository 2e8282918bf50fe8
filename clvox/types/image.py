"""Rendered images (preview and ray casting) and their files.

An :class:`Image` holds float32 layers, row 0 at the top (the camera convention of
``clvox/types/camera.py``):

``rgba`` (H, W, 4)
    *Premultiplied* linear RGB and alpha, composited over the render's background (itself
    premultiplied): ``rgb = sum_i T_i a_i c_i + T bg.rgb * bg.a``, ``alpha = 1 - T + T bg.a``
    with ``T`` the transmittance left after every slice. Over a transparent background ``alpha``
    equals ``coverage``.
``depth`` (H, W)
    View depth (world units along the camera's forward axis) where the accumulated coverage
    first reaches 1/2; ``inf`` where it never does.
``coverage`` (H, W)
    ``1 - T``: the opacity of the cloth alone.
``aovs``
    Optional extra layers by name, each (H, W) or (H, W, C).
``timings``
    Seconds per stage of the render that made it (and a few counts; see :func:`clvox.preview`).

Files. :func:`write_exr` writes OpenEXR (linear, premultiplied, as EXR expects) with channels
``R G B A`` (half or float), ``Z`` (float, the depth), ``coverage`` and each AOV (one channel
under its name, three as ``name.R name.G name.B``, four adds ``name.A``). :func:`write_png`
writes 8-bit sRGB PNG, with straight (un-premultiplied) alpha, or opaque over a given colour.
Both write atomically (``clvox.files.atomic_path``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import atomic_path


@dataclass
class Image:
    """A rendered image; see the module docstring for the meaning of every layer."""

    rgba: np.ndarray
    depth: np.ndarray
    coverage: np.ndarray
    timings: dict = field(default_factory=dict)
    aovs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rgba = np.ascontiguousarray(self.rgba, dtype=np.float32)
        if self.rgba.ndim != 3 or self.rgba.shape[2] != 4:
            raise InputError(f"image rgba must have shape (H, W, 4), got {self.rgba.shape}")
        hw = self.rgba.shape[:2]
        self.depth = np.ascontiguousarray(self.depth, dtype=np.float32)
        self.coverage = np.ascontiguousarray(self.coverage, dtype=np.float32)
        for name in ("depth", "coverage"):
            if getattr(self, name).shape != hw:
                raise InputError(f"image {name} must have shape {hw}, got {getattr(self, name).shape}")
        aovs = {}
        for name, a in self.aovs.items():
            a = np.ascontiguousarray(a, dtype=np.float32)
            if a.shape[:2] != hw or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] > 4):
                raise InputError(f"AOV {name!r} must have shape {hw} or {hw} + (C <= 4,), got {a.shape}")
            aovs[name] = a
        self.aovs = aovs

    @property
    def height(self) -> int:
        return self.rgba.shape[0]

    @property
    def width(self) -> int:
        return self.rgba.shape[1]

    def straight_rgba(self) -> np.ndarray:
        """(H, W, 4) with colour divided by alpha (0 where alpha is 0)."""
        a = self.rgba[..., 3:4]
        rgb = np.divide(self.rgba[..., :3], a, out=np.zeros_like(self.rgba[..., :3]), where=a > 0)
        return np.concatenate([rgb, a], axis=-1)

    def over(self, color=(0.0, 0.0, 0.0)) -> np.ndarray:
        """(H, W, 3) linear RGB composited over an opaque ``color``."""
        c = np.asarray(color, dtype=np.float32).reshape(1, 1, 3)
        return self.rgba[..., :3] + (1.0 - self.rgba[..., 3:4]) * c

    def __repr__(self) -> str:
        total = self.timings.get("total")
        t = f", {total * 1e3:.1f} ms" if total is not None else ""
        return f"Image({self.width}x{self.height}, coverage {float(self.coverage.mean()):.3f}{t})"


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio (dB) between two arrays of the same shape (inf if equal)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise InputError(f"psnr needs arrays of one shape, got {a.shape} and {b.shape}")
    mse = float(np.mean((a - b) ** 2)) if a.size else 0.0
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def _contiguous(a: np.ndarray, dtype) -> np.ndarray:
    # The OpenEXR package reads a channel's buffer ignoring numpy strides: always hand it
    # a fresh C-contiguous array of the channel alone.
    return np.ascontiguousarray(np.array(a, dtype=dtype, copy=True))


def exr_channels(image: Image, half: bool = True) -> dict[str, np.ndarray]:
    """The EXR channels :func:`write_exr` writes: name -> (H, W) contiguous array."""
    dt = np.float16 if half else np.float32
    ch = {name: _contiguous(image.rgba[..., i], dt) for i, name in enumerate("RGBA")}
    ch["Z"] = _contiguous(image.depth, np.float32)
    ch["coverage"] = _contiguous(image.coverage, dt)
    for name, a in image.aovs.items():
        if not name or any(c in name for c in ". \t\n"):
            raise InputError(f"AOV name {name!r} must be non-empty, without dots or spaces")
        if name in ("R", "G", "B", "A", "Z", "coverage"):
            raise InputError(f"AOV name {name!r} clashes with a standard channel")
        if a.ndim == 2:
            ch[name] = _contiguous(a, dt)
        else:
            for i in range(a.shape[2]):
                ch[f"{name}.{'RGBA'[i]}"] = _contiguous(a[..., i], dt)
    return ch


def write_exr(path: str | os.PathLike, image: Image, *, half: bool = True) -> Path:
    """Write ``image`` as OpenEXR (ZIP compression); colour, coverage and AOVs as half floats
    (``half=False``: 32-bit floats), depth ``Z`` always as 32-bit floats. Atomic."""
    import OpenEXR

    path = Path(path)
    if path.suffix.lower() != ".exr":
        raise InputError(f"{path}: an OpenEXR file name must end in .exr")
    if not isinstance(image, Image):
        raise InputError(f"write_exr needs a clvox.Image, got {type(image).__name__}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = exr_channels(image, half)
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))
    return path


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every channel of an OpenEXR file by name, as (H, W) arrays (for tests and tools)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return {name: np.array(c.pixels) for name, c in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain Exceptions for unreadable files
        raise InputError(f"{path}: not a readable OpenEXR file ({exc})") from None


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function of linear values in [0, 1] (clipped)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


PNG_ROWS = 64  # rows converted at a time: the float64 temporaries stay a few MB at any image size


def to_png_array(image: Image, background=None, srgb: bool = True) -> np.ndarray:
    """The 8-bit (H, W, 4) RGBA (``background`` None) or (H, W, 3) RGB array :func:`write_png` writes."""
    out = np.empty((image.height, image.width, 4 if background is None else 3), np.uint8)
    for y0 in range(0, image.height, PNG_ROWS):
        rows = Image(image.rgba[y0:y0 + PNG_ROWS], image.depth[y0:y0 + PNG_ROWS], image.coverage[y0:y0 + PNG_ROWS])
        if background is None:
            s = rows.straight_rgba()
            rgb, alpha = s[..., :3], s[..., 3:4]
            enc = srgb_encode(rgb) if srgb else np.clip(rgb, 0, 1)
            block = np.concatenate([enc, np.clip(alpha, 0, 1)], axis=-1)
        else:
            rgb = rows.over(background)
            block = srgb_encode(rgb) if srgb else np.clip(rgb, 0, 1)
        out[y0:y0 + PNG_ROWS] = np.round(block * 255.0)
    return out


def write_png(path: str | os.PathLike, image: Image, *, background=None, srgb: bool = True) -> Path:
    """Write ``image`` as an 8-bit PNG: sRGB-encoded (``srgb=False``: linear values) with straight
    alpha, or opaque over the linear RGB ``background``. Atomic."""
    from PIL import Image as PILImage

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"{path}: a PNG file name must end in .png")
    if not isinstance(image, Image):
        raise InputError(f"write_png needs a clvox.Image, got {type(image).__name__}")
    arr = to_png_array(image, background, srgb)
    with atomic_path(path) as tmp:
        PILImage.fromarray(arr, "RGBA" if arr.shape[2] == 4 else "RGB").save(tmp, format="PNG")
    return path


def write_image(path: str | os.PathLike, image: Image, **kw) -> Path:
    """:func:`write_exr` or :func:`write_png` by the extension of ``path``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".exr":
        return write_exr(path, image, **kw)
    if suffix == ".png":
        return write_png(path, image, **kw)
    raise InputError(f"{path}: unknown image type {suffix!r}; use .exr or .png")
