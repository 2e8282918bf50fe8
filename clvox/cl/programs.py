"""Kernel sources and the program cache.

Kernel sources live in the top-level ``kernels/`` directory of the repository, grouped by stage
(``kernels/<stage>/<name>.cl``, shared helpers in ``kernels/common.cl``), shipped in the wheel as
the package data ``clvox.kernels`` (:func:`clvox.files.kernel_dir`); :func:`kernel_source` is the
one loader. A program is named by its path below ``kernels/`` without ``.cl``
(``"voxelizer/occupancy"``). A line ``#include "path.cl"`` (a path below ``kernels/``, e.g.
``"common.cl"`` or ``"compositor/camera.cl"``) is replaced by that file's text (once per
program), so a program's source string alone determines its binary.

Built binaries are cached on disk, keyed by the SHA-256 of the source, the build options and the
device (platform, device name, driver version): the compile cost is paid once per machine.
The cache lives in ``$CLVOX_CACHE_DIR``, else ``$XDG_CACHE_HOME/clvox`` or ``~/.cache/clvox``; an
unwritable cache directory only costs the rebuild.
"""
from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import pyopencl as cl

from ..errors import DeviceError
from ..files import kernel_dir

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([A-Za-z0-9_./]+)"\s*$', re.M)
CACHE_FORMAT = 1


def kernel_source(name: str) -> str:
    """The full source of ``kernels/<name>.cl`` (``name`` a path below ``kernels/``) with its
    includes expanded."""
    root = kernel_dir()
    seen: set[str] = set()

    def load(fname: str) -> str:
        if fname in seen:
            return ""
        seen.add(fname)
        path = root
        for part in fname.split("/"):  # one step at a time: a namespace package's path takes one
            path = path / part
        if not path.is_file():
            raise DeviceError(f"kernel source {fname!r} not found in {root}")
        text = path.read_text()
        return _INCLUDE.sub(lambda m: load(m.group(1)), text)

    return load(name if name.endswith(".cl") else name + ".cl")


def build_options(defines: dict | None, options=()) -> list[str]:
    """``-cl-std=CL1.2``, then ``options`` (extra compiler flags), then ``-D`` for each define."""
    opts = ["-cl-std=CL1.2", *options]
    for key, value in sorted((defines or {}).items()):
        opts.append(f"-D{key}={value}" if value is not None else f"-D{key}")
    return opts


def cache_dir() -> Path:
    if os.environ.get("CLVOX_CACHE_DIR"):
        return Path(os.environ["CLVOX_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "clvox"


def cache_key(source: str, options: list[str], device: cl.Device) -> str:
    h = hashlib.sha256()
    for part in (str(CACHE_FORMAT), source, " ".join(options), device.platform.name, device.platform.version,
                 device.name, device.driver_version):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def build_program(context: cl.Context, device: cl.Device, name: str, defines: dict | None = None,
                  options=()) -> cl.Program:
    """Build ``kernels/<name>.cl`` for ``device`` with ``defines`` and extra compiler ``options``,
    through the on-disk binary cache."""
    source = kernel_source(name)
    options = build_options(defines, options)
    path = cache_dir() / (cache_key(source, options, device) + ".bin")
    if path.is_file():
        try:
            prog = cl.Program(context, [device], [path.read_bytes()])
            return prog.build(options=options)
        except (cl.Error, OSError):
            pass  # a stale or foreign binary: rebuild from source below
    try:
        prog = cl.Program(context, source).build(options=options, devices=[device])
    except cl.Error as exc:
        raise DeviceError(f"kernels/{name}.cl failed to build for {device.name.strip()} "
                          f"with {' '.join(options)}:\n{exc}") from exc
    try:
        binary = prog.get_info(cl.program_info.BINARIES)[0]
        if binary:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_bytes(binary)
            os.replace(tmp, path)
    except OSError:
        pass
    return prog
