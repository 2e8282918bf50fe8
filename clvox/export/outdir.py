"""Atomic output directories: a whole set of files appears under its final name at once, or not at all.

:func:`staged_dir` yields a fresh hidden directory beside the destination (``.NAME.tmp-XXXX``);
the caller writes every file into it, and on success it takes the destination's name. Replacing
an existing output is one ``renameat2(RENAME_EXCHANGE)`` call; elsewhere it is two renames (the
previous output is moved aside first, and restored if the second fails). An exception (including
Ctrl-C) removes the staging directory and leaves the previous output untouched, so no partial
file ever appears under the destination.

Killed runs. Each staging directory holds a marker file, ``.clvox-staging``, with the writer's
pid, locked (``fcntl.flock``) for as long as the writer lives; the marker is put in place only
once locked, and removed just before the directory takes its final name. A process killed
outright (SIGKILL, power loss) leaves its staging directory behind with an unlocked marker: the
next :func:`staged_dir` into the same parent directory removes such directories -- only those
with our marker, only where the lock can be taken (its writer is dead).

Faults. The destination is refused up front (:func:`check_destination`) when it is a file, a
non-empty directory without ``force`` (:class:`InputError`), the current directory or one of its
parents, a mount point (another filesystem than its parent, where the staging directory lives),
or in a directory this process cannot write (:class:`OutputError`). A filesystem error while the
files are written or renamed (disk full, read-only, I/O error) becomes an :class:`OutputError`
naming the file and the reason, after the staging directory is removed.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..checks import fail, flag
from ..errors import ClvoxError, InputError
from ..files import current_umask

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
MARKER = ".clvox-staging"
FILESYSTEM_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EXDEV,
                     errno.EBUSY, errno.EFBIG, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.EMFILE,
                     errno.ENFILE, errno.ENOENT, errno.EEXIST, errno.ENOTEMPTY}


class OutputError(ClvoxError, OSError):
    """The output directory cannot be written: the message names the path and the reason.

    Raised for a filesystem error while an output is written, it keeps the error's ``errno``,
    ``strerror`` and ``filename`` (the file's final path, not the staging one)."""

    def __init__(self, message: str, error: OSError | None = None, filename: str | None = None) -> None:
        if error is None:
            super().__init__(message)
        else:
            super().__init__(error.errno, error.strerror, filename)
        self.message = message

    def __str__(self) -> str:
        return self.message


def check_destination(out_dir: str | os.PathLike, force: bool) -> Path:
    """``out_dir`` as a Path, refused if it cannot be replaced (see the module docstring)."""
    if not isinstance(out_dir, (str, os.PathLike)) or isinstance(os.fspath(out_dir), bytes):
        fail("out_dir", "a directory path (str or os.PathLike)", out_dir)
    flag("force", force)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a directory")
    here = Path.cwd().resolve()
    full = out.resolve()
    if full == here or full in here.parents:
        raise OutputError(f"output directory {out} is the current directory{'' if full == here else ' or contains it'}; "
                          f"an output directory is replaced as a whole, so give a new one (e.g. -o {full / 'out'})")
    if out.is_dir() and any(p.name != MARKER for p in out.iterdir()) and not force:
        raise InputError(f"output directory {out} exists and is not empty; pass force=True (--force) to replace it")
    parent = _existing_parent(full)
    if out.is_dir() and os.stat(full).st_dev != os.stat(full.parent).st_dev:
        raise OutputError(f"output directory {out} is a mount point (another filesystem than {full.parent}, where it "
                          f"would be staged), so it cannot be replaced; give a new directory inside it "
                          f"(e.g. -o {full / 'out'})")
    if not os.access(parent, os.W_OK | os.X_OK):
        reason = "read-only file system" if _read_only(parent) else "permission denied"
        raise OutputError(f"output directory {out}: cannot write in {parent} ({reason})")
    return out


def _existing_parent(path: Path) -> Path:
    """The nearest existing directory above ``path`` (where the staging directory goes, or is made)."""
    p = path.parent
    while not p.exists():
        p = p.parent
    return p


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


@contextlib.contextmanager
def staged_dir(out_dir: str | os.PathLike, *, force: bool = False) -> Iterator[Path]:
    """Yield an empty staging directory that replaces ``out_dir`` when the block succeeds."""
    out = check_destination(out_dir, force)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_dead_stages(out.parent)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    except OSError as exc:
        raise _output_error(out, exc) from None
    lock = None
    try:
        os.chmod(stage, 0o777 & ~current_umask())  # mkdtemp makes 0700; the output gets the usual mode
        lock = _lock_stage(stage)
        yield stage
        os.unlink(stage / MARKER)
        _commit(stage, out)
    except BaseException as exc:
        shutil.rmtree(stage, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno in FILESYSTEM_ERRORS:
            raise _output_error(out, exc, stage) from None
        raise
    finally:
        if lock is not None:
            os.close(lock)


def _output_error(out: Path, exc: OSError, stage: Path | None = None) -> OutputError:
    """``exc`` as an OutputError about ``out``, its file named as it would have been under ``out``."""
    name = exc.filename
    if name is not None and stage is not None:
        with contextlib.suppress(ValueError):
            name = str(out / Path(os.fsdecode(name)).relative_to(stage))
    where = f" ({name})" if name is not None else ""
    return OutputError(f"output directory {out}: {exc.strerror or exc}{where}; nothing was written"
                       + (", the previous output is unchanged" if out.exists() else ""), exc, name)


def _lock_stage(stage: Path) -> int:
    """Create the locked marker of ``stage`` (locked first, then given its name); returns the open fd."""
    tmp = stage / (MARKER + ".new")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.write(fd, f"{os.getpid()}\n".encode())
        os.rename(tmp, stage / MARKER)
    except BaseException:
        os.close(fd)
        raise
    return fd


def remove_dead_stages(parent: Path) -> list[Path]:
    """Remove the staging directories of dead writers in ``parent`` (see the module docstring); returns them."""
    removed = []
    for entry in parent.glob(".*.tmp-*"):
        marker = entry / MARKER
        try:
            fd = os.open(marker, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue  # not ours, not a directory, or still being set up
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # its writer is alive
        try:
            shutil.rmtree(entry)
            removed.append(entry)
        except OSError:
            pass  # left for a later run (e.g. a read-only parent)
        finally:
            os.close(fd)
    return removed


def _commit(stage: Path, out: Path) -> None:
    """Give ``stage`` the name ``out``. Where ``out`` is itself a staging directory (an export into
    a directory being staged), its locked marker moves into the new contents, so it stays ours."""
    if not out.exists():
        os.rename(stage, out)
        return
    if _exchange(stage, out):
        _carry_marker(stage, out)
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
    _carry_marker(old, out)
    shutil.rmtree(old, ignore_errors=True)


def _carry_marker(old: Path, new: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.rename(old / MARKER, new / MARKER)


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
