"""Files: atomic output, and where the device sources (``kernels/``) are.

Atomic output: nothing half-written is ever left under a final name. Every writer in clvox writes to a temporary file in the destination's directory and renames it
over the destination only once the file is complete (``os.replace`` is atomic on POSIX). On an
exception the temporary file is removed and an earlier file of the same name stays intact.
"""
from __future__ import annotations

import contextlib
import importlib.resources
import importlib.util
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block succeeds.

    The temporary name ends with ``path``'s own extension, for writers that pick a format from it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~current_umask())  # mkstemp makes 0600; finished files get the usual mode
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def kernel_dir():
    """The directory (a Traversable) holding the device sources: the top-level ``kernels/`` of the
    repository, shipped as the package data ``clvox.kernels`` (``.cl`` by stage in subfolders,
    shared helpers in ``common.cl``, the GL build's GLSL in ``voxelizer/``)."""
    if importlib.util.find_spec("clvox.kernels") is not None:
        return importlib.resources.files("clvox.kernels")
    # A source checkout run without installing: kernels/ beside the package.
    return Path(__file__).resolve().parents[1] / "kernels"
