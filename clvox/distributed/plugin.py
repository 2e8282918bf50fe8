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
        try:
            k = int(worker_name)
        except (TypeError, ValueError):
            raise ClvoxError(f"worker {worker_name!r}: several devices are mapped by worker number, but this worker's "
                             f"name is not a number (start it with `dask worker --name K`, or give it CLVOX_DEVICE)"
                             ) from None
        return self.specs[k % len(self.specs)]

    def setup(self, worker) -> None:
        from ..cl import get_runtime

        _state["runtime"] = get_runtime(self.spec_for(worker.name))

    def teardown(self, worker) -> None:
        _state.pop("runtime", None)


def worker_runtime():
    """The OpenCL runtime of this worker process (opened by :class:`DevicePlugin`; elsewhere the default)."""
    if "runtime" in _state:
        return _state["runtime"]
    from ..cl import get_runtime

    return get_runtime()
