"""The chunks of one voxelization as Dask tasks (:func:`clvox.voxelize` and
:func:`clvox.voxelize_chunks` with ``client=``): a grid larger than one machine's devices.

The client plans the chunks on its own device (:func:`clvox.voxelizer.chunks.plan_chunks`, at
least one chunk per worker), then scatters the slices (a host copy) and the plan to every worker
once. Each chunk is a task: the worker's engine (its device from
:mod:`clvox.distributed.plugin`, the slices uploaded once per worker and run) runs
:meth:`OpenCLEngine.run_chunk`, the very code a device of this process runs, so every chunk, and
the grid :func:`clvox.voxelizer.chunks.assemble` makes of them, is bit-identical to one device's.
Parts come back as their tasks finish (in completion order) and are released on the workers.
"""
from __future__ import annotations

import uuid
from typing import Iterator

from ..distributed.cluster import require
from ..errors import DeviceError
from .chunks import ChunkBox, ChunkPlan
from .opencl import OpenCLEngine

_engines: dict = {}  # per worker process: run token -> its OpenCLEngine (slices uploaded once)


def run_chunk(token: str, slices, settings, plan: ChunkPlan, index: int, bits: int | None):
    """Task: chunk ``index`` of ``plan`` on this worker's device; (grid, device name, exact division)."""
    from ..distributed.plugin import DEVICE_LOCK, worker_runtime

    with DEVICE_LOCK:
        eng = _engines.get(token)
        if eng is None:
            eng = _engines[token] = OpenCLEngine(slices, settings, worker_runtime())
        return eng.run_chunk(plan, index, bits), eng.rt.name, eng.exact_div


def workers(client) -> int:
    """The number of workers of ``client``'s cluster."""
    return len(client.scheduler_info().get("workers", {}))


def release(token: str) -> None:
    """Drop the engine of run ``token`` on this worker (its device buffers)."""
    _engines.pop(token, None)


class ClusterRunner:
    """Runs the chunks of a plan as tasks on the workers of ``client`` (a
    :class:`clvox.voxelizer.chunks.DeviceRunner` on a cluster), stepping ``progress`` (a
    :class:`PassCounter`) by a chunk's passes as each comes back; ``close`` frees the workers' copies."""

    def __init__(self, client, slices, plan: ChunkPlan, progress=None) -> None:
        require()
        self.client, self.progress = client, progress
        self.token = f"clvox-chunks-{uuid.uuid4().hex}"
        host = slices.select(slice(None)) if slices.runtime is not None else slices
        # on every worker, so that a worker lost mid-chunk costs only its chunk, done again elsewhere
        self._slices = client.scatter(host, broadcast=True, hash=False)
        self._plan = client.scatter(plan, broadcast=True, hash=False)
        self._names: set[str] = set()
        self._exact = True

    @property
    def devices(self) -> list[str]:
        return sorted(self._names)

    @property
    def exact_div(self) -> bool:
        return self._exact

    def parts(self, plan: ChunkPlan, indices, bits: int | None = None) -> Iterator[tuple[ChunkBox, object]]:
        distributed = require()
        futures = {self.client.submit(run_chunk, self.token, self._slices, plan.settings, self._plan, i, bits,
                                      pure=False, key=f"{self.token}-{i}-{bits}"): i for i in indices}
        try:
            for fut in distributed.as_completed(futures):
                try:
                    part, name, exact = fut.result()
                except distributed.KilledWorker as exc:
                    raise DeviceError(f"chunk {futures[fut]}: every worker that ran it died ({exc})") from None
                self._names.add(name)
                self._exact = self._exact and bool(exact)
                fut.release()
                if self.progress is not None:
                    for _ in plan.settings.pass_axes:
                        self.progress.step()
                yield plan.boxes[futures[fut]], part
        finally:
            self.client.cancel(list(futures))

    def close(self) -> None:
        self.client.run(release, self.token)
        self.client.cancel([self._slices, self._plan])
