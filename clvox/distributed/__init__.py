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
