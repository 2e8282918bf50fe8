"""A grid in parts on disk: :func:`save_parts` streams the parts of a chunked voxelization
(:func:`clvox.voxelize_chunks`) into a directory, one ``.npz`` archive per part
(:meth:`clvox.SparseGrid.save`; float32 parts as compact format-1 archives) and ``grid.json``;
:func:`iter_parts` and :func:`load_parts` read it back."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import InputError
from ..files import atomic_path
from .grid import FORMAT_VERSION, GridSpec, SparseGrid, join_parts

MANIFEST = "grid.json"


def save_parts(directory: str | os.PathLike, spec: GridSpec, parts: Iterable[tuple[tuple[int, int, int], SparseGrid]],
               meta: dict | None = None, progress=None) -> dict:
    """Stream ``parts`` ``(lo, part)`` into ``directory``: ``part-00000.npz``, ... (compact
    archives, each written atomically as it comes) and, once all are written, ``grid.json``
    (the grid's geometry, each part's file, block offset and block count, ``meta``). A directory
    without ``grid.json`` is incomplete. ``progress(k, part, path)`` is called after each part.
    Returns the manifest, with ``bytes`` the files' total size."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / MANIFEST).exists():
        (directory / MANIFEST).unlink()
    entries, total = [], 0
    for k, (lo, part) in enumerate(parts):
        path = directory / f"part-{k:05d}.npz"
        part.save(path, compact=True)
        size = path.stat().st_size
        total += size
        entries.append({"file": path.name, "lo": [int(v) for v in lo], "blocks": part.n_blocks, "bytes": size})
        if progress is not None:
            progress(k, part, path)
    manifest = {"clvox_parts": FORMAT_VERSION, "origin": list(spec.origin), "voxel_size": spec.voxel_size,
                "shape": list(spec.shape), "block_size": spec.block_size, "parts": entries,
                "blocks": sum(e["blocks"] for e in entries), "bytes": total,
                "meta": json.loads(json.dumps(meta or {}, default=_json_value))}
    with atomic_path(directory / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _json_value(v):
    return v.item() if isinstance(v, np.generic) else v.tolist() if isinstance(v, np.ndarray) else str(v)


def _manifest(directory: Path) -> dict:
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except FileNotFoundError:
        raise InputError(f"{directory}: no {MANIFEST}: not a grid parts directory, or an incomplete one") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{directory / MANIFEST}: not readable ({exc})") from None
    if manifest.get("clvox_parts") != FORMAT_VERSION:
        raise InputError(f"{directory / MANIFEST}: not a clvox parts manifest of format version {FORMAT_VERSION}")
    return manifest


def iter_parts(directory: str | os.PathLike) -> tuple[GridSpec, Iterator[tuple[tuple[int, int, int], SparseGrid]]]:
    """The grid's spec and an iterator of its parts ``(lo, part)`` from a :func:`save_parts` directory."""
    directory = Path(directory)
    m = _manifest(directory)
    spec = GridSpec(tuple(m["origin"]), float(m["voxel_size"]), tuple(m["shape"]), int(m["block_size"]))
    return spec, ((tuple(e["lo"]), SparseGrid.load(directory / e["file"])) for e in m["parts"])


def load_parts(directory: str | os.PathLike) -> SparseGrid:
    """The whole grid of a :func:`save_parts` directory, joined in memory as
    :meth:`SparseGrid.from_parts` joins (reading one part's fields at a time)."""
    directory = Path(directory)
    m = _manifest(directory)
    spec = GridSpec(tuple(m["origin"]), float(m["voxel_size"]), tuple(m["shape"]), int(m["block_size"]))
    headers = []
    for e in m["parts"]:
        with np.load(directory / e["file"], allow_pickle=False) as z:
            header_spec = GridSpec(tuple(z["origin"]), float(z["voxel_size"]), tuple(int(v) for v in z["shape"]),
                                   int(z["block_size"]))
            headers.append((tuple(e["lo"]), SparseGrid(header_spec, z["page_table"], {})))
    return join_parts(spec, headers, lambda k: SparseGrid.load(directory / m["parts"][k]["file"]), m.get("meta"))
