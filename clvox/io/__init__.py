"""Scene files: clvox's own ``.npz`` format and the readers of other formats.

:func:`load_scene` picks the reader by extension (``READERS``), or by content for an unknown
extension; :func:`save_scene` writes ``.npz`` (native) or ``.bcc`` (curves only);
:func:`expand_sequence` lists the files of a numbered sequence such as ``frame_%04d.bcc``.
docs/inputs.md describes every format, its units, defaults and what is tolerated.
"""
from __future__ import annotations

import inspect
import os
import re
from pathlib import Path

from ..errors import InputError
from ..types.profile import SliceProfile
from ..types.scene import Scene
from . import bcc, native, obj, wif
from .common import DEFAULT_RADIUS, ReaderWarning
from .wif import ThreadSystem, WifDraft, read_draft

READERS = {".npz": native.read, ".bcc": bcc.read, ".obj": obj.read, ".wif": wif.read}
WRITERS = {".npz": native.write, ".bcc": bcc.write}

__all__ = ["DEFAULT_RADIUS", "READERS", "ReaderWarning", "ThreadSystem", "WRITERS", "WifDraft", "expand_sequence",
           "load_scene", "read_draft", "save_scene", "sniff_format"]


def load_scene(path: str | os.PathLike, *, radius=None, twist=None, profile=None, color=None, **options) -> Scene:
    """Read a scene file; the reader is chosen by extension, else by content (:func:`sniff_format`).

    What a file does not carry is filled with defaults; these options override the file:

    ``radius``   yarn radius, scene units: one float or one per yarn. Default: the file's
                 (native .npz; WIF thickness / 2, else spacing / 4), else ``DEFAULT_RADIUS`` (0.1).
    ``twist``    fiber twist, radians per scene unit (one or per yarn). Default: the file's, else 0.
    ``profile``  a :class:`~clvox.SliceProfile`, or the path of an RGBA image for
                 :meth:`SliceProfile.from_image`. Default: the file's (native), else a disc.
    ``color``    RGB tint in [0, 1], one triple or one per yarn. Default: the file's (native, WIF
                 colour table, OBJ vertex colours), else none (white).

    Per format (each documented in its reader, and all in docs/inputs.md):

    ======= ==================================================================================
    .wif    ``units`` ("mm"), ``warp_spacing``, ``weft_spacing`` (scene units), ``repeats``
            ((1, 1)), ``crimp`` (1.0), ``bend`` (0.0)                       :func:`wif.read`
    .bcc    ``closed`` (the file's), ``scale`` (1.0), ``up_axis`` (the header's)  :func:`bcc.read`
    .obj    ``closed`` (repeated first vertex), ``scale`` (1.0), ``up_axis`` ("z") :func:`obj.read`
    .npz    ``closed``; plain polylines also ``scale``, ``up_axis``        :func:`native.read`
    ======= ==================================================================================

    An option a reader does not take is an :class:`InputError` naming it, as is a ``path`` that is
    not a file path (str or os.PathLike) or names a directory.
    """
    if not isinstance(path, (str, os.PathLike)) or isinstance(os.fspath(path), bytes):
        raise InputError(f"load_scene: path must be a file path (str or os.PathLike), got {type(path).__name__} "
                         f"{path!r:.60}")
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a scene file")
    suffix = path.suffix.lower()
    if suffix not in READERS:
        sniffed = sniff_format(path) if path.is_file() else None
        if sniffed is None:
            raise InputError(f"{path}: unknown scene file type {path.suffix!r}; known: {', '.join(sorted(READERS))}")
        suffix = sniffed
    if not path.is_file():
        raise InputError(f"{path}: no such scene file")
    reader = READERS[suffix]
    allowed = [n for n, p in inspect.signature(reader).parameters.items() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise InputError(f"{path}: option(s) {', '.join(unknown)} do not apply to {suffix} files "
                         f"(options: {', '.join(allowed)})")
    if isinstance(profile, (str, os.PathLike)):
        profile = SliceProfile.from_image(profile)
    return reader(path, radius=radius, twist=twist, profile=profile, color=color, **options)


def sniff_format(path: str | os.PathLike) -> str | None:
    """The reader extension that ``path``'s first bytes suggest (".bcc", ".npz", ".wif", ".obj"), or None."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    if head.startswith(bcc.MAGIC):
        return ".bcc"
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return ".npz"
    if b"\0" in head:
        return None
    text = head.decode("latin-1")
    if re.search(r"^\s*\[\s*WIF\s*\]", text, re.IGNORECASE | re.MULTILINE):
        return ".wif"
    if re.search(r"^\s*l(\s+-?\d+(/\S*)?){2,}\s*$", text, re.MULTILINE):
        return ".obj"
    return None


def save_scene(scene: Scene, path: str | os.PathLike, **options) -> None:
    """Write ``scene`` by extension, atomically: ``.npz`` (native, exact) or ``.bcc`` (centerlines only).

    ``options`` go to the writer (:func:`bcc.write`: ``curve_type``, ``up_axis``, ``info``).
    """
    path = Path(path)
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise InputError(f"{path}: scenes are saved as {' or '.join(sorted(WRITERS))}")
    if options and writer is native.write:
        raise InputError(f"{path}: the .npz writer takes no options (got {', '.join(sorted(options))})")
    writer(scene, path, **options)


_FIELD = re.compile(r"%(0?)(\d*)d")


def expand_sequence(pattern: str | os.PathLike) -> list[tuple[int, Path]]:
    """The existing files of a numbered sequence, as (frame number, path) sorted by frame.

    ``pattern`` holds one printf-style field: ``%d`` (any number without leading zeros) or
    ``%0Nd`` (zero-padded to at least N digits, as printf writes it), e.g. ``out/frame_%04d.bcc``;
    ``%%`` is a literal ``%``. Only the file name may hold the field. Gaps in the numbering are
    kept as they are (the caller decides whether a missing frame matters).
    """
    pattern = Path(pattern)
    name = pattern.name
    fields = list(_FIELD.finditer(name.replace("%%", "\0\0")))
    if "%" in str(pattern.parent).replace("%%", ""):
        raise InputError(f"{pattern}: only the file name may hold the frame number field")
    if len(fields) != 1:
        raise InputError(f"{pattern}: a sequence pattern needs exactly one frame number field such as %04d "
                         f"(found {len(fields)})")
    f = fields[0]
    width = int(f.group(2)) if f.group(2) else 0
    if f.group(2) and not f.group(1):
        raise InputError(f"{pattern}: {f.group(0)!r} pads with spaces; use %0{width}d or %d")
    head = name[:f.start()].replace("%%", "%")
    tail = name[f.end():].replace("%%", "%")
    if width > 1:
        digits = rf"(\d{{{width}}}|[1-9]\d{{{width},}})"
    else:
        digits = r"(0|[1-9]\d*)"
    rx = re.compile(re.escape(head) + digits + re.escape(tail) + r"\Z")
    folder = pattern.parent
    if not folder.is_dir():
        raise InputError(f"{pattern}: folder {folder} does not exist")
    found = []
    for entry in folder.iterdir():
        m = rx.match(entry.name)
        if m and entry.is_file():
            found.append((int(m.group(1)), entry))
    if not found:
        raise InputError(f"{pattern}: no files match the sequence pattern in {folder}")
    found.sort()
    return found
