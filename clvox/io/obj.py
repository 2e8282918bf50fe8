"""Yarn polylines from Wavefront OBJ line elements.

Each ``l`` statement is one yarn whose knots are its vertices, in order (a clvox yarn is a
Catmull-Rom spline through its knots, so it passes through every vertex). What is read:

- ``v x y z [w]``: a vertex (``w``, the rational weight, is ignored); ``v x y z r g b`` adds a
  vertex colour in [0, 1]. If every vertex has one, a yarn's colour is the mean of its vertices'.
- ``l i j k ...``: indices are 1-based, or negative (relative: -1 is the last vertex defined so
  far); ``i/t`` pairs (vertex/texture) use the vertex index. Any number of ``l`` per object or
  group. An ``l`` whose last index repeats its first is a closed yarn (the repeat is dropped).
- ``#`` starts a comment; a line ending in ``\\`` continues on the next.
- Faces, normals, texture coordinates, groups, materials and the other OBJ statements are
  ignored (a statement that is not OBJ at all draws one warning). A file with no ``l`` is an error.

OBJ carries no radius, twist or units: options fill them (:func:`read`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types.scene import Scene
from .common import DEFAULT_RADIUS, axis_index, check_scale, make_scene, to_z_up, warn

#: Statements of the OBJ specification that carry nothing a yarn needs; they are skipped quietly.
OTHER_STATEMENTS = frozenset(
    "vt vn vp f fo p o g s usemtl mtllib cstype deg bmat step curv curv2 surf parm trim hole scrv sp end "
    "con mg lod usemap maplib bevel c_interp d_interp trace_obj shadow_obj ctech stech call csh".split())


def read(path: Path, *, radius=None, twist=None, profile=None, color=None, closed=None,
         scale: float = 1.0, up_axis="z") -> Scene:
    """A :class:`Scene` with one yarn per OBJ ``l`` element.

    ``radius`` (default :data:`~clvox.io.common.DEFAULT_RADIUS`), ``twist`` (0), ``profile`` fill
    what OBJ lacks; ``color`` overrides vertex colours; ``closed`` overrides closedness; ``scale``
    multiplies coordinates; ``up_axis`` names the file's up axis (default "z": taken as it is;
    "y" for the usual Y-up exports), which is rotated to clvox's +z.
    """
    path = Path(path)
    s = check_scale(path, scale)
    up = axis_index(path, up_axis)
    verts: list[list[float]] = []
    rgbs: list[list[float] | None] = []
    lines: list[tuple[int, list[int]]] = []  # (line number, resolved 0-based indices)
    n_faces = 0
    foreign: dict[str, int] = {}
    for lineno, text in _logical_lines(path):
        tokens = text.split()
        if not tokens:
            continue
        key, args = tokens[0], tokens[1:]
        if key == "v":
            try:
                values = [float(a) for a in args]
            except ValueError:
                raise InputError(f"{path}, line {lineno}: vertex coordinates must be numbers: "
                                 f"{text.strip()!r}") from None
            if len(values) not in (3, 4, 6):
                raise InputError(f"{path}, line {lineno}: a vertex has 3 or 4 coordinates (x y z [w]) or 6 "
                                 f"(x y z r g b), got {len(values)}")
            if not all(np.isfinite(values)):
                raise InputError(f"{path}, line {lineno}: vertex {len(verts) + 1} is not finite: {text.strip()!r}")
            verts.append(values[:3])
            rgbs.append(values[3:] if len(values) == 6 else None)
        elif key == "l":
            if len(args) < 2:
                raise InputError(f"{path}, line {lineno}: a line element needs at least 2 vertices, got {len(args)}")
            idx = []
            for a in args:
                try:
                    k = int(a.split("/", 1)[0])
                except ValueError:
                    raise InputError(f"{path}, line {lineno}: vertex index {a!r} is not an integer") from None
                if k == 0:
                    raise InputError(f"{path}, line {lineno}: vertex index 0 (OBJ indices start at 1, "
                                     f"or count back from -1)")
                if k < 0:
                    if -k > len(verts):
                        raise InputError(f"{path}, line {lineno}: vertex index {k} reaches before the first "
                                         f"vertex ({len(verts)} defined so far)")
                    k = len(verts) + k + 1
                idx.append(k - 1)
            lines.append((lineno, idx))
        elif key in ("f", "fo"):
            n_faces += 1
        elif key not in OTHER_STATEMENTS:
            foreign.setdefault(key, lineno)
    if foreign:
        first = ", ".join(f"{k!r} (line {n})" for k, n in list(foreign.items())[:5])
        warn(f"{path}: skipped statements that are not OBJ: {first}")
    if not lines:
        raise InputError(f"{path}: no line elements ('l'); clvox reads yarns from OBJ polylines"
                         + (f", and the file's {n_faces} faces are not yarns" if n_faces else ""))
    points = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    yarns, is_closed, members = [], [], []
    for lineno, idx in lines:
        bad = [k + 1 for k in idx if k >= len(points)]
        if bad:
            raise InputError(f"{path}, line {lineno}: vertex index {bad[0]} is past the last vertex ({len(points)})")
        loop = len(idx) > 3 and idx[0] == idx[-1]
        if loop:
            idx = idx[:-1]
        yarns.append(to_z_up(points[idx], up) * s)
        is_closed.append(loop)
        members.append(idx)
    if color is None and rgbs and all(c is not None for c in rgbs):
        vc = np.asarray(rgbs, dtype=np.float64)
        bad = np.flatnonzero(((vc < 0) | (vc > 1)).any(axis=1))
        if bad.size:
            raise InputError(f"{path}: vertex {bad[0] + 1} colour {vc[bad[0]].tolist()} is outside [0, 1]")
        color = np.array([vc[m].mean(axis=0) for m in members])
    elif color is None and any(c is not None for c in rgbs):
        warn(f"{path}: only some vertices have colours; vertex colours are ignored")
    return make_scene(path, yarns, radius=DEFAULT_RADIUS if radius is None else radius, twist=twist,
                      profile=profile, color=color, closed=np.array(is_closed) if closed is None else closed)


def _logical_lines(path: Path):
    """(first line number, text) of each statement: comments cut, ``\\``-continued lines joined."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read OBJ file ({exc.strerror or exc})") from None
    if b"\0" in raw[:4096]:
        raise InputError(f"{path}: not an OBJ file (binary content)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    pending, start = "", 0
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0]
        if not pending:
            start = lineno
        stripped = line.rstrip()
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        yield start, pending + line
        pending = ""
    if pending:
        yield start, pending
