"""clvox on a Dask cluster (the ``dask`` extra, ``dask.distributed``): sequences of frames and
the chunks of one huge grid, each worker process on its own OpenCL device.

* :mod:`.cluster`: :func:`open_client` (a ``LocalCluster`` of N workers, or an existing
  scheduler) and which device each worker opens;
* :mod:`.plugin`: the worker side (:class:`DevicePlugin`, :func:`worker_runtime`);
* :func:`prep`: ``clvox prep`` of a numbered sequence on a ``distributed.Client``;
* ``clvox.voxelize(..., client=...)`` / ``clvox.voxelize_chunks(..., client=...)``: the chunks of
  one grid as tasks (:mod:`clvox.voxelizer.cluster`).

docs/scaling.md shows the set-ups (one host with several GPUs, several hosts). ``import clvox``
never imports dask.
"""
from __future__ import annotations

from .cluster import EXTRA_HINT, open_client, require

__all__ = ["EXTRA_HINT", "open_client", "prep", "require"]


def prep(client, scene: str, output: str, *options: str, progress=None) -> int:
    """``clvox prep SCENE -o OUTPUT OPTIONS...`` with the frames of the sequence ``scene`` (a
    pattern such as ``"frames/frame_%04d.bcc"``) prepared on the workers of ``client`` (a
    ``distributed.Client``). ``options``: prep's command-line options as strings, e.g.
    ``"--common-grid", "--size", "640x360"``; ``progress``: a
    :class:`clvox.commands._progress.Progress` (default: stderr's). Returns the exit status (0, or
    3 when some frames were skipped, each named with its file and reason on stderr and in
    OUTPUT/prep.json); bad input raises :class:`clvox.InputError`, other failures
    :class:`clvox.ClvoxError`."""
    from ..commands import build_parser
    from ..commands.prep import run

    args = build_parser().parse_args(["prep", str(scene), "-o", str(output), *map(str, options)])
    return run(args, progress, client=client)
