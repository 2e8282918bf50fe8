"""BCC (Binary Curve Collection) yarn curves: the format of C. Yuksel's yarn-level cloth models.

Layout (little-endian, no padding)::

    offset size  field
     0      3    "BCC"
     3      1    byte count: 0x44 (4-byte integers, 4-byte floats; the only kind accepted)
     4      2    curve type: "C0" uniform Catmull-Rom control points, or "PL" polyline vertices
     6      1    dimensions: 3
     7      1    up dimension: 0, 1 or 2 (the file's up axis: x, y or z)
     8      8    uint64 curve count
    16      8    uint64 total control point count
    24     40    file info (free text, NUL-padded)
    64     ...   per curve: int32 point count n (negative: a closed curve of |n| points),
                 then |n| x 3 float32 coordinates

Curve types. "C0" control points are what a clvox yarn is (a uniform Catmull-Rom spline through
its knots) and are taken as they are. "PL" polyline vertices are kept as the yarn's knots: the
Catmull-Rom curve then passes through every vertex and follows each straight edge up to a slight
rounding at the corners (for the densely sampled polylines that simulators write the difference
is far below a yarn radius). Open clvox yarns interpolate their first and last knots too (see
:mod:`clvox.resampling`), so nothing is dropped at the ends.

Frames. The reader turns the file's up axis into clvox's +z by a cyclic permutation of the axes
(a rotation, see :func:`clvox.io.common.to_z_up`); ``up_axis=`` overrides the header's value.
The writer stores clvox coordinates with up dimension 2 (z) unless told otherwise.

The format carries no radius, twist, colour or units: the reader fills those from its options
(:data:`clvox.io.common.DEFAULT_RADIUS` for the radius), and ``scale`` multiplies coordinates
into scene units. The writer stores float32: coordinates round to about 7 significant digits.

Every malformed file raises :class:`~clvox.errors.InputError` naming the file and what is wrong;
sizes are checked against the file's length before anything is allocated.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import atomic_path
from ..types.scene import Scene
from .common import DEFAULT_RADIUS, axis_index, check_scale, from_z_up, make_scene, to_z_up

MAGIC = b"BCC"
BYTE_COUNT = 0x44
CURVE_TYPES = {b"C0": "uniform Catmull-Rom", b"PL": "polyline"}
HEADER = struct.Struct("<3sB2sBBQQ40s")
assert HEADER.size == 64


@dataclass(frozen=True)
class BCCCurves:
    """The contents of a BCC file, coordinates as stored (the file's own axes, float32)."""

    curve_type: str  # "C0" or "PL"
    up_dimension: int
    info: str
    curves: list  # of (n_i, 3) float32 arrays
    closed: np.ndarray  # (n_curves,) bool


def read_curves(path: str | os.PathLike) -> BCCCurves:
    """Parse a BCC file into its curves (no Scene; see :func:`read`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read BCC file ({exc.strerror or exc})") from None
    if len(data) < HEADER.size:
        raise InputError(f"{path}: truncated BCC file: {len(data)} bytes, shorter than the 64-byte header")
    magic, byte_count, ctype, dims, up, n_curves, n_points, info = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise InputError(f"{path}: not a BCC file: starts with {magic!r}, expected b'BCC'")
    if byte_count != BYTE_COUNT:
        raise InputError(f"{path}: BCC byte count 0x{byte_count:02x} is not supported "
                         f"(only 0x44: 4-byte integers and floats)")
    if ctype not in CURVE_TYPES:
        raise InputError(f"{path}: BCC curve type {ctype!r} is not supported "
                         f"(only b'C0' uniform Catmull-Rom and b'PL' polyline)")
    if dims != 3:
        raise InputError(f"{path}: BCC curves have {dims} dimensions; only 3 are supported")
    if up > 2:
        raise InputError(f"{path}: BCC up dimension {up} is not 0, 1 or 2")
    body = len(data) - HEADER.size
    need = 4 * n_curves + 12 * n_points
    if need != body:
        raise InputError(f"{path}: BCC header promises {n_curves} curves with {n_points} control points "
                         f"({need} bytes of data), but the file has {body} bytes after the header")
    counts = np.zeros(n_curves, dtype=np.int64)  # n_curves * 4 <= body: bounded by the file's size
    closed = np.zeros(n_curves, dtype=bool)
    off = HEADER.size
    total = 0
    for i in range(n_curves):
        (n,) = struct.unpack_from("<i", data, off)
        m = -n if n < 0 else n
        if m == 0:
            raise InputError(f"{path}: BCC curve {i} has no control points")
        total += m
        if total > n_points:
            raise InputError(f"{path}: BCC curve {i} ({m} points) ends at control point {total}, past the "
                             f"{n_points} the header promises")
        counts[i], closed[i] = m, n < 0
        off += 4 + 12 * m
    if total != n_points:
        raise InputError(f"{path}: BCC curves hold {total} control points, the header promises {n_points}")
    curves = []
    off = HEADER.size
    for m in counts:
        curves.append(np.frombuffer(data, dtype="<f4", count=3 * int(m), offset=off + 4).reshape(-1, 3))
        off += 4 + 12 * int(m)
    return BCCCurves(ctype.decode("ascii"), int(up), info.split(b"\0", 1)[0].decode("utf-8", "replace"),
                     curves, closed)


def read(path: Path, *, radius=None, twist=None, profile=None, color=None, closed=None,
         scale: float = 1.0, up_axis=None) -> Scene:
    """A :class:`Scene` from a BCC file: one yarn per curve, closed where the file says so.

    ``radius`` (default :data:`~clvox.io.common.DEFAULT_RADIUS`), ``twist`` (0), ``profile``,
    ``color`` fill what BCC lacks; ``closed`` overrides the file's closedness; ``scale``
    multiplies coordinates; ``up_axis`` (default: the header's up dimension) is rotated to +z.
    """
    path = Path(path)
    bcc = read_curves(path)
    s = check_scale(path, scale)
    up = bcc.up_dimension if up_axis is None else axis_index(path, up_axis)
    for i, c in enumerate(bcc.curves):
        bad = np.flatnonzero(~np.isfinite(c).all(axis=1))
        if bad.size:
            raise InputError(f"{path}: BCC curve {i}, control point {bad[0]}: coordinate is not finite "
                             f"({c[bad[0]].tolist()})")
    yarns = [to_z_up(c.astype(np.float64), up) * s for c in bcc.curves]
    return make_scene(path, yarns, radius=DEFAULT_RADIUS if radius is None else radius, twist=twist,
                      profile=profile, color=color, closed=bcc.closed if closed is None else closed)


def write(scene: Scene, path: str | os.PathLike, *, curve_type: str = "C0", up_axis=2, info: str = "clvox") -> None:
    """Write ``scene``'s yarns as a BCC file (atomically); only centerlines and closedness are kept.

    ``curve_type`` is the label stored ("C0", or "PL" for tools that want polylines: the same
    points either way). ``up_axis`` is the up dimension written: clvox's +z is stored on that axis.
    ``info`` (at most 40 bytes of UTF-8) fills the header's file info.
    """
    path = Path(path)
    ctype = curve_type.encode("ascii", "replace") if isinstance(curve_type, str) else b""
    if ctype not in CURVE_TYPES:
        raise InputError(f"{path}: BCC curve_type must be 'C0' or 'PL', got {curve_type!r}")
    up = axis_index(path, up_axis)
    text = info.encode("utf-8")
    if len(text) > 40:
        raise InputError(f"{path}: BCC file info is {len(text)} bytes of UTF-8, at most 40 fit")
    with np.errstate(over="ignore"):
        pts = from_z_up(scene.points, up).astype("<f4")
    if not np.isfinite(pts).all():
        j = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        yarn = int(np.searchsorted(scene.offsets, j, side="right") - 1)
        raise InputError(f"{path}: yarn {yarn}, point {j - scene.offsets[yarn]} does not fit float32 "
                         f"({scene.points[j].tolist()})")
    counts = np.diff(scene.offsets)
    if counts.size and counts.max() > 2**31 - 1:
        raise InputError(f"{path}: a yarn has more than 2^31 - 1 points, more than BCC can store")
    parts = [HEADER.pack(MAGIC, BYTE_COUNT, ctype, 3, up, scene.n_yarns, len(scene.points), text)]
    for i in range(scene.n_yarns):
        n = int(counts[i])
        parts.append(struct.pack("<i", -n if scene.closed[i] else n))
        parts.append(pts[scene.offsets[i]:scene.offsets[i + 1]].tobytes())
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(parts))
