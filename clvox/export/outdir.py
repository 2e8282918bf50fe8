"""Whole output directories written atomically.

:func:`staged_dir` yields a fresh hidden directory beside the destination (``.NAME.tmp-XXXX``);
writers fill it, and only when the block succeeds does it take the destination's name. On
Linux the swap with an existing output is one ``renameat2(RENAME_EXCHANGE)`` call; elsewhere it
is two renames (the previous output is moved aside first, and restored if the second fails).
An exception (including Ctrl-C) removes the staging directory and leaves the previous output
untouched, so no partial file ever appears under the destination. A process killed outright
(SIGKILL, power loss) can leave a hidden ``.NAME.tmp-*`` directory behind, never a partial output.

A destination that exists and is not empty is refused unless ``force`` is set.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..checks import fail, flag
from ..errors import InputError
from ..files import current_umask

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def check_destination(out_dir: str | os.PathLike, force: bool) -> Path:
    """``out_dir`` as a Path, or an :class:`InputError` if it is no path, a file or a non-empty
    directory without ``force``."""
    if not isinstance(out_dir, (str, os.PathLike)) or isinstance(os.fspath(out_dir), bytes):
        fail("out_dir", "a directory path (str or os.PathLike)", out_dir)
    flag("force", force)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"output directory {out} exists and is not empty; pass force=True (--force) to replace it")
    return out


@contextlib.contextmanager
def staged_dir(out_dir: str | os.PathLike, *, force: bool = False) -> Iterator[Path]:
    """Yield an empty staging directory that replaces ``out_dir`` when the block succeeds."""
    out = check_destination(out_dir, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    os.chmod(stage, 0o777 & ~current_umask())  # mkdtemp makes 0700; the output gets the usual mode
    try:
        yield stage
        _commit(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def _commit(stage: Path, out: Path) -> None:
    if not out.exists():
        os.rename(stage, out)
        return
    if _exchange(stage, out):
        shutil.rmtree(stage, ignore_errors=True)  # now holds the previous output
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.rmdir(old)
    os.rename(out, old)
    try:
        os.rename(stage, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with Linux's renameat2; False where it is unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0
