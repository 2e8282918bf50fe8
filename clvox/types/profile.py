"""Yarn cross-section slice profiles (the paper's slice texture: albedo RGB, fiber density A).

Texture frame. A profile is an (H, W) texture over the slice square. Texel (row r, column c) covers
(u, v) in [c/W, (c+1)/W] x [r/H, (r+1)/H]; (u, v) maps to the slice's local coordinates
(X, Y) = (u - 1/2, v - 1/2) * 2 * radius, X along the slice's side vector, Y along its up vector.
So row 0 is the bottom (Y = -radius). Lookups are nearest-texel with clamp to edge, in every
backend (OpenCL, numpy, GL), so that they agree exactly.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import color, fail, nonnegative_int, positive_int, shown, within
from ..errors import InputError

#: A ply of :meth:`SliceProfile.plies` spans at least this many texels across: finer plies (and
#: their fibers) would be lost between the texels.
MIN_PLY_TEXELS = 4.0
PLACE_BATCH = 128  # fiber candidates drawn and tested at a time


def ply_layout(n_plies: int) -> tuple[float, np.ndarray]:
    """(ply radius, (n, 2) ply centres) in units of the yarn radius: plies on a circle that fill the unit disc."""
    if n_plies == 1:
        return 1.0, np.zeros((1, 2))
    s = np.sin(np.pi / n_plies)
    ply_r = s / (1.0 + s)
    ang = 2.0 * np.pi * np.arange(n_plies) / n_plies + np.pi / 2
    return ply_r, (1.0 - ply_r) * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def max_plies(res: int) -> int:
    """The most plies :meth:`SliceProfile.plies` bakes at ``res`` texels (each MIN_PLY_TEXELS wide)."""
    n = 1
    while ply_layout(n + 1)[0] * res >= MIN_PLY_TEXELS:
        n += 1
    return n


@dataclass(frozen=True, eq=False)
class SliceProfile:
    """A cross-section texture: ``density`` (H, W) in [0, 1], ``albedo`` (H, W, 3) in [0, 1].

    Arrays are stored as C-contiguous float32 copies; row 0 is the bottom of the slice (Y = -radius).
    """

    density: np.ndarray
    albedo: np.ndarray

    def __post_init__(self) -> None:
        try:
            density, albedo = np.asarray(self.density), np.asarray(self.albedo)
        except (TypeError, ValueError):
            raise InputError(f"profile density and albedo must be arrays of numbers, got {shown(self.density)} "
                             f"and {shown(self.albedo)}") from None
        if density.ndim != 2 or min(density.shape) < 1:
            raise InputError(f"profile density must be a 2-D (H, W) array, got shape {density.shape}")
        if albedo.shape != density.shape + (3,):
            raise InputError(f"profile albedo must have shape (H, W, 3) = {density.shape + (3,)}, "
                             f"got {albedo.shape}")
        for name, arr in (("density", density), ("albedo", albedo)):
            if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
                raise InputError(f"profile {name} must be real numbers, got dtype {arr.dtype}")
            if not np.all(np.isfinite(arr)):
                bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
                raise InputError(f"profile {name} has a non-finite value at index {bad}")
            lo, hi = float(arr.min()), float(arr.max())
            if lo < 0.0 or hi > 1.0:
                raise InputError(f"profile {name} values must lie in [0, 1], got range [{lo:g}, {hi:g}]")
        object.__setattr__(self, "density", np.ascontiguousarray(density, dtype=np.float32))
        object.__setattr__(self, "albedo", np.ascontiguousarray(albedo, dtype=np.float32))
        self.density.setflags(write=False)
        self.albedo.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in texels."""
        return self.density.shape

    def rgba(self) -> np.ndarray:
        """(H, W, 4) float32: albedo in RGB, density in A (the paper's slice texture)."""
        return np.ascontiguousarray(np.concatenate([self.albedo, self.density[..., None]], axis=-1))

    def texel_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Local (X, Y) / radius of every texel centre, each (H, W), in [-1, 1]."""
        h, w = self.shape
        x = (np.arange(w) + 0.5) / w * 2.0 - 1.0
        y = (np.arange(h) + 0.5) / h * 2.0 - 1.0
        return np.meshgrid(x.astype(np.float32), y.astype(np.float32))

    @classmethod
    def disc(cls, res: int = 32, albedo=(0.8, 0.8, 0.8)) -> "SliceProfile":
        """Density 1 inside the inscribed circle (texel centres within the unit disc), 0 outside."""
        res = positive_int("res", res, unit="texels a side")
        prof = cls(np.zeros((res, res)), np.zeros((res, res, 3)))
        x, y = prof.texel_centers()
        density = (x * x + y * y <= 1.0).astype(np.float32)
        return cls(density, np.broadcast_to(np.asarray(color("albedo", albedo)), (res, res, 3)))

    @classmethod
    def plies(cls, n_plies: int = 3, fibers_per_ply: int = 60, res: int = 128, seed: int = 0,
              albedo=(0.8, 0.8, 0.8), fiber_radius: float | None = None,
              occlusion: float = 0.6) -> "SliceProfile":
        """A procedural cross-section: ``n_plies`` plies, each a disc packed with round fibers.

        Plies sit on a circle around the yarn centre (one ply: centred) and fill the unit disc.
        Fibers are random, non-overlapping discs of ``fiber_radius`` (in units of the yarn radius;
        default: a packing fraction of about 0.45 per ply). The density is each texel's fiber
        coverage (4x4 supersampled). Ambient occlusion is baked into the albedo as the paper does:
        ``albedo * (1 - occlusion * f)``, with ``f`` the fiber coverage around the texel (a blur
        over about three fiber radii), so that fibers deep inside the yarn are darker.
        """
        res = positive_int("res", res, unit="texels a side")
        n_plies, fibers_per_ply = positive_int("n_plies", n_plies), positive_int("fibers_per_ply", fibers_per_ply)
        most = max_plies(res)
        if n_plies > most:
            raise InputError(f"n_plies {n_plies}: each ply would be {ply_layout(int(n_plies))[0] * res:.3g} texels "
                             f"wide at res {res}; at most {most} plies (each {MIN_PLY_TEXELS:g} texels or more)")
        occlusion = within("occlusion", occlusion, 0.0, 1.0)
        rgb = np.asarray(color("albedo", albedo))
        rng = np.random.default_rng(nonnegative_int("seed", seed))
        ply_r, ply_centres = ply_layout(n_plies)
        if fiber_radius is None:
            fiber_radius = ply_r * np.sqrt(0.45 / fibers_per_ply)
        fr = within("fiber_radius", fiber_radius, 0.0, ply_r, open_lo=True, open_hi=True,
                    unit=f"yarn radii, for {n_plies} plies")
        fib = np.concatenate([_place_fibers(rng, centre, ply_r, fr, fibers_per_ply) for centre in ply_centres])
        ss = 4
        t = (np.arange(res * ss) + 0.5) / (res * ss) * 2.0 - 1.0
        gx, gy = np.meshgrid(t, t)
        cover = np.zeros(gx.shape, dtype=bool)
        for fx, fy in fib:
            lo_x, hi_x = np.searchsorted(t, [fx - fr, fx + fr])
            lo_y, hi_y = np.searchsorted(t, [fy - fr, fy + fr])
            sub = (gx[lo_y:hi_y, lo_x:hi_x] - fx) ** 2 + (gy[lo_y:hi_y, lo_x:hi_x] - fy) ** 2 <= fr * fr
            cover[lo_y:hi_y, lo_x:hi_x] |= sub
        density = cover.reshape(res, ss, res, ss).mean(axis=(1, 3))
        k = max(1, int(round(3.0 * fr * res / 2.0)))
        around = _box_blur(density, k)
        ao = 1.0 - occlusion * np.clip(around / max(float(around.max()), 1e-6), 0.0, 1.0)
        return cls(density, rgb[None, None, :] * ao[..., None])

    @classmethod
    def from_image(cls, path: str | os.PathLike) -> "SliceProfile":
        """Read an RGBA image (PNG or OpenEXR): RGB is the albedo, A the density.

        The picture's top row is the top of the slice (+Y): rows are flipped into texture order.
        8- and 16-bit PNG values are scaled to [0, 1]; EXR values must already lie in [0, 1].
        An image without alpha has density 1 everywhere.
        """
        if not isinstance(path, (str, os.PathLike)):
            fail("path", "a file path (str or os.PathLike)", path, "SliceProfile.from_image")
        path = Path(path)
        if not path.is_file():
            raise InputError(f"profile image {path} does not exist")
        suffix = path.suffix.lower()
        if suffix == ".exr":
            rgba = _read_exr_rgba(path)
        elif suffix == ".png":
            rgba = _read_png_rgba(path)
        else:
            raise InputError(f"profile image {path}: unsupported extension {path.suffix!r} (use .png or .exr)")
        rgba = rgba[::-1]
        try:
            return cls(rgba[..., 3], rgba[..., :3])
        except InputError as exc:
            raise InputError(f"profile image {path}: {exc}") from None


def _place_fibers(rng: np.random.Generator, centre, ply_r: float, fr: float, count: int) -> np.ndarray:
    """Up to ``count`` non-overlapping fibre centres (k, 2) in a ply, by rejection sampling.

    Each try draws a radius and an angle, uniform over the ply's disc less a fibre radius, and
    keeps the point if it lies at least 2 ``fr`` from every fibre kept before it; at most 200
    tries a fibre. Tries are drawn and tested in batches; the generator is left where the
    one-try-at-a-time loop would leave it (after the try that kept the last fibre)."""
    placed = np.zeros((0, 2))
    tries = count * 200
    while len(placed) < count and tries > 0:
        b = min(PLACE_BATCH, tries)
        state = rng.bit_generator.state
        u = rng.random(2 * b).reshape(b, 2)
        r = (ply_r - fr) * np.sqrt(u[:, 0])
        a = 2.0 * np.pi * u[:, 1]
        p = centre + r[:, None] * np.stack([np.cos(a), np.sin(a)], axis=1)
        d = p[:, None, :] - placed[None, :, :]
        free = np.all(np.hypot(d[..., 0], d[..., 1]) >= 2.0 * fr, axis=1)
        idx = np.flatnonzero(free)
        e = p[idx, None, :] - p[None, idx, :]
        clash = np.hypot(e[..., 0], e[..., 1]) < 2.0 * fr  # among the free tries, in try order
        kept: list[int] = []
        last = b - 1
        for k, i in enumerate(idx):
            if not clash[k, kept].any():
                kept.append(k)
                if len(placed) + len(kept) == count:
                    last = int(i)
                    break
        kept = idx[kept]
        placed = np.concatenate([placed, p[kept]])
        tries -= last + 1
        if last < b - 1:  # done mid-batch: leave the generator after the try that finished
            rng.bit_generator.state = state
            rng.random(2 * (last + 1))
    return placed


def _box_blur(a: np.ndarray, k: int) -> np.ndarray:
    """Mean over a (2k+1)^2 window, edges clamped (separable, via cumulative sums)."""
    out = a.astype(np.float64)
    for axis in (0, 1):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (k + 1, k)
        c = np.cumsum(np.pad(out, pad, mode="edge"), axis=axis)
        hi = np.take(c, np.arange(2 * k + 1, c.shape[axis]), axis=axis)
        lo = np.take(c, np.arange(0, c.shape[axis] - 2 * k - 1), axis=axis)
        out = (hi - lo) / (2 * k + 1)
    return out


def _read_png_rgba(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            mode16 = im.mode in ("I;16", "I;16B", "I") and "A" not in im.getbands()
            if mode16:
                arr = np.asarray(im, dtype=np.float64) / 65535.0
                return np.stack([arr, arr, arr, np.ones_like(arr)], axis=-1)
            has_alpha = "A" in im.getbands() or "transparency" in im.info
            arr = np.asarray(im.convert("RGBA"), dtype=np.float64) / 255.0
            if not has_alpha:
                arr[..., 3] = 1.0
            return arr
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InputError(f"profile image {path} is not a readable PNG: {exc}") from None


def _read_exr_rgba(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            channels = {name: np.asarray(ch.pixels, dtype=np.float64) for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain Exceptions for unreadable files
        raise InputError(f"profile image {path} is not a readable OpenEXR file: {exc}") from None
    if "RGBA" in channels:
        return channels["RGBA"]
    if "RGB" in channels:
        rgb = channels["RGB"]
        return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=-1)
    if not {"R", "G", "B"} <= channels.keys():
        raise InputError(f"profile image {path} has no R, G, B channels (has {sorted(channels)})")
    a = channels.get("A", np.ones_like(channels["R"]))
    return np.stack([channels["R"], channels["G"], channels["B"], a], axis=-1)
