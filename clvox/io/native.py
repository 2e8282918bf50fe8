"""clvox's native scene format, and plain ``.npz`` polylines.

Native: one uncompressed ``.npz`` (numpy zip) archive. Arrays (all exact, so a scene round-trips
bit for bit):
  ``clvox_scene``      int64 scalar, format version (1)
  ``points``           (P, 3) float64, control points of all yarns, concatenated (world units)
  ``offsets``          (n_yarns + 1,) int64, yarn i is points[offsets[i]:offsets[i+1]]
  ``radius``           (n_yarns,) float64, world units
  ``twist``            (n_yarns,) float64, radians per world unit
  ``closed``           (n_yarns,) bool
  ``color``            (n_yarns, 3) float64, RGB tint in [0, 1]
  ``profile_density``  (H, W) float32, row 0 at the bottom of the slice
  ``profile_albedo``   (H, W, 3) float32

Plain polylines: an ``.npz`` without ``clvox_scene`` is read as
  - ``points`` (P, 3) + ``offsets`` (n + 1,) integers, optionally with per-yarn ``radius``,
    ``twist``, ``closed`` (n,) and ``color`` (n, 3) arrays (options override them); or
  - any other set of arrays, each an (n_i, 3) yarn, ordered by name with numbers in names
    compared as numbers (``yarn2`` before ``yarn10``).
Unknown arrays in a native or points+offsets archive are an error, so a typo is not ignored.

Archives are checked before anything is loaded: every member must be a ``.npy`` array whose
header agrees with its stored size, with no Python objects (no pickles are ever loaded).
"""
from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from ..errors import InputError
from ..files import atomic_path
from ..types.profile import SliceProfile
from ..types.scene import Scene
from .common import DEFAULT_RADIUS, axis_index, check_scale, make_scene, to_z_up

VERSION = 1
NATIVE_ARRAYS = frozenset({"clvox_scene", "points", "offsets", "radius", "twist", "closed", "color",
                           "profile_density", "profile_albedo"})
PLAIN_OPTIONAL = ("radius", "twist", "closed", "color")


def write(scene: Scene, path: Path) -> None:
    arrays = {
        "clvox_scene": np.int64(VERSION), "points": scene.points, "offsets": scene.offsets,
        "radius": scene.radius, "twist": scene.twist, "closed": scene.closed, "color": scene.color,
        "profile_density": scene.profile.density, "profile_albedo": scene.profile.albedo,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def read(path: Path, *, radius=None, twist=None, profile=None, closed=None, color=None,
         scale=None, up_axis=None) -> Scene:
    """A :class:`Scene` from a native clvox ``.npz`` or from plain polylines (module docs).

    Options override what the archive holds. For plain polylines the defaults are radius
    :data:`~clvox.io.common.DEFAULT_RADIUS`, twist 0, open yarns, no tint; ``scale`` multiplies
    coordinates and ``up_axis`` names the file's up axis (rotated to +z; default "z"). A native
    scene is already in clvox's frame and units: ``scale`` and ``up_axis`` do not apply to it.
    """
    path = Path(path)
    data = load_arrays(path)
    if "clvox_scene" in data:
        if scale is not None or up_axis is not None:
            raise InputError(f"{path}: scale and up_axis do not apply to a clvox scene (only to plain polylines)")
        return _read_native(path, data, radius, twist, profile, closed, color)
    s = 1.0 if scale is None else check_scale(path, scale)
    up = 2 if up_axis is None else axis_index(path, up_axis)
    per_yarn = {}
    if "points" in data and "offsets" in data:
        unknown = sorted(data.keys() - {"points", "offsets", *PLAIN_OPTIONAL})
        if unknown:
            raise InputError(f"{path}: unknown arrays {unknown} beside points and offsets "
                             f"(allowed: {', '.join(PLAIN_OPTIONAL)})")
        yarns = _split(path, data["points"], data["offsets"])
        per_yarn = {k: data[k] for k in PLAIN_OPTIONAL if k in data}
    else:
        names = sorted(data, key=_natural_key)
        if not names:
            raise InputError(f"{path}: the archive holds no arrays")
        yarns = []
        for name in names:
            a = data[name]
            if a.ndim != 2 or a.shape[1] != 3 or not _is_real(a):
                raise InputError(f"{path}: array {name!r} is not an (n, 3) array of yarn control points "
                                 f"(shape {a.shape}, dtype {a.dtype})")
            yarns.append(a)
    yarns = [to_z_up(np.asarray(y, dtype=np.float64), up) * s for y in yarns]
    return make_scene(path, yarns,
                      radius=_pick(radius, per_yarn.get("radius"), DEFAULT_RADIUS),
                      twist=_pick(twist, per_yarn.get("twist"), None), profile=profile,
                      closed=_pick(closed, per_yarn.get("closed"), None),
                      color=_pick(color, per_yarn.get("color"), None))


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz``, each checked (a ``.npy`` member, size as its header says, no objects)."""
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if info.is_dir():
                    continue
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with zf.open(info) as fh:
                    out[name] = _read_member(path, info, fh)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
        raise InputError(f"{path}: not a readable .npz archive ({exc})") from None
    return out


def _read_member(path: Path, info: zipfile.ZipInfo, fh) -> np.ndarray:
    try:
        version = npy_format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"npy format version {version} is not supported")
    except ValueError as exc:
        raise InputError(f"{path}: member {info.filename!r} is not a .npy array ({exc})") from None
    if dtype.hasobject:
        raise InputError(f"{path}: array {info.filename!r} holds Python objects, which clvox does not load")
    n = 1
    for d in shape:
        n *= int(d)
    nbytes = n * dtype.itemsize
    stored = info.file_size - fh.tell()
    if nbytes != stored:
        raise InputError(f"{path}: array {info.filename!r} claims shape {shape} of {dtype} ({nbytes} bytes) "
                         f"but stores {stored} bytes")
    raw = fh.read(nbytes)
    if len(raw) != nbytes:
        raise InputError(f"{path}: array {info.filename!r} is truncated")
    a = np.frombuffer(raw, dtype=dtype)
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def _read_native(path, data, radius, twist, profile, closed, color) -> Scene:
    v = data["clvox_scene"]
    if v.shape != () or not np.issubdtype(v.dtype, np.integer):
        raise InputError(f"{path}: clvox_scene must be an integer scalar (the format version), got "
                         f"shape {v.shape}, dtype {v.dtype}")
    version = int(v)
    if version != VERSION:
        raise InputError(f"{path}: clvox scene format version {version} is not supported (expected {VERSION})")
    missing = NATIVE_ARRAYS - data.keys()
    if missing:
        raise InputError(f"{path}: clvox scene is missing arrays {sorted(missing)}")
    unknown = data.keys() - NATIVE_ARRAYS
    if unknown:
        raise InputError(f"{path}: clvox scene holds unknown arrays {sorted(unknown)}")
    for name in ("points", "radius", "twist", "color", "profile_density", "profile_albedo"):
        if not _is_real(data[name]):
            raise InputError(f"{path}: array {name!r} must hold real numbers, got dtype {data[name].dtype}")
    yarns = _split(path, data["points"], data["offsets"])
    if profile is None:
        try:
            profile = SliceProfile(data["profile_density"], data["profile_albedo"])
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    return make_scene(path, yarns, radius=data["radius"] if radius is None else radius,
                      twist=data["twist"] if twist is None else twist, profile=profile,
                      closed=data["closed"] if closed is None else closed,
                      color=data["color"] if color is None else color)


def _pick(option, stored, default):
    if option is not None:
        return option
    return default if stored is None else stored


def _is_real(a: np.ndarray) -> bool:
    return (np.issubdtype(a.dtype, np.number) or a.dtype == bool) and not np.issubdtype(a.dtype, np.complexfloating)


def _natural_key(name: str):
    digits = "".join(ch for ch in name if ch.isdigit())
    return (name.rstrip("0123456789"), int(digits) if digits else -1, name)


def _split(path: Path, points: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    if points.ndim != 2 or points.shape[1] != 3 or not _is_real(points):
        raise InputError(f"{path}: points must be an (P, 3) array of numbers, got shape {points.shape}, "
                         f"dtype {points.dtype}")
    if offsets.ndim != 1 or not np.issubdtype(offsets.dtype, np.integer) or len(offsets) < 1:
        raise InputError(f"{path}: offsets must be a 1-D integer array, got shape {offsets.shape}, "
                         f"dtype {offsets.dtype}")
    offsets = offsets.astype(np.int64)
    if offsets[0] != 0 or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0):
        raise InputError(f"{path}: offsets must rise from 0 to the number of points ({len(points)})")
    return [points[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]
