"""The worker side of a clvox Dask cluster: :class:`DevicePlugin` opens the worker's OpenCL
device when the worker starts (:mod:`clvox.distributed.cluster` says which), and
:func:`worker_runtime` gives it to the tasks that run there. Imported on workers and where a
cluster is asked for (it needs ``dask.distributed``).
"""
from __future__ import annotations

import threading

from distributed import WorkerPlugin

from ..errors import ClvoxError

#: Device work of one worker process runs one task at a time (a worker given several threads
#: still runs clvox's tasks one after another on its device).
DEVICE_LOCK = threading.Lock()
_state: dict = {}


class DevicePlugin(WorkerPlugin):
    """Opens the OpenCL device of a worker process when the worker starts (module docstring)."""

    name = "clvox-device"

    def __init__(self, specs: list[str] | None = None) -> None:
        self.specs = specs

    def spec_for(self, worker_name) -> str | None:
        """The device spec of the worker named ``worker_name`` (None: ``$CLVOX_DEVICE`` or the default)."""
        if not self.specs:
            return None
        if len(self.specs) == 1:
            return self.specs[0]
        k = _number(worker_name)
        if k is None:
            raise ClvoxError(f"worker {worker_name!r}: several devices are mapped by worker number, but this worker's "
                             f"name is not a number (start it with `dask worker --name K`, or give it CLVOX_DEVICE)")
        return self.specs[k % len(self.specs)]

    def device_for(self, worker_name):
        """The device of the worker named ``worker_name``: its spec's device, or where the spec
        matches several (``gpu``, ``nvidia``, ``all``) the k-th of them for worker k (a worker
        without a number: the first); None: ``$CLVOX_DEVICE`` or the default."""
        spec = self.spec_for(worker_name)
        if spec is None:
            return None
        from ..cl import select_devices

        matches = select_devices(spec)
        return matches[(_number(worker_name) or 0) % len(matches)]

    def setup(self, worker) -> None:
        from ..cl import get_runtime

        _state["runtime"] = get_runtime(self.device_for(worker.name))

    def teardown(self, worker) -> None:
        _state.pop("runtime", None)


def _number(worker_name) -> int | None:
    """A worker's number: its name as an int (a LocalCluster's 0, 1, ...; ``dask worker --name K``)."""
    try:
        return int(worker_name)
    except (TypeError, ValueError):
        return None


def worker_runtime():
    """The OpenCL runtime of this worker process (opened by :class:`DevicePlugin`; elsewhere the default)."""
    if "runtime" in _state:
        return _state["runtime"]
    from ..cl import get_runtime

    return get_runtime()
