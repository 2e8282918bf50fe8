"""Dask clusters for clvox: a client on a local cluster or an existing scheduler, and the OpenCL
device of each worker process.

:func:`open_client` starts a ``LocalCluster`` of N worker processes (one thread each) and closes
it afterwards, or connects to a running scheduler (``dask scheduler`` / ``dask worker``, started
by the user). Either way it registers :class:`clvox.distributed.plugin.DevicePlugin`, which
opens the worker's OpenCL device once, when the worker starts: the device given for that worker
(``device``: one spec for every worker, or a comma-separated list, worker k taking spec k modulo
its length; a spec matching several devices, such as ``gpu`` or ``nvidia``, gives worker k the
k-th of them; workers are numbered by their name, as a ``LocalCluster`` names them and
``dask worker --name K`` does), else the worker's ``$CLVOX_DEVICE``, else the default device
(:mod:`clvox.cl.runtime`). The device's runtime keeps its built programs and kernels for the
life of the process, so every frame or chunk after the first one a worker runs finds its kernels
compiled. One GPU per worker: on a host with G GPUs, ``--workers G --device gpu`` (or
``--device 0:0,0:1,...``, or one ``dask worker`` per GPU with its own ``CLVOX_DEVICE``).

``dask.distributed`` is an optional dependency (the ``dask`` extra): it is imported only here
and in the modules that run tasks, when a cluster is asked for; :func:`require` turns its
absence into one line naming the extra.
"""
from __future__ import annotations

import contextlib
import os
from typing import Iterator

from ..errors import ClvoxError, InputError

EXTRA_HINT = "pip install 'clvox[dask]'"


def require():
    """The ``distributed`` module, or a :class:`ClvoxError` naming the extra that installs it."""
    try:
        import distributed
    except ImportError:
        raise ClvoxError(f"--workers and --scheduler need dask.distributed, which is not installed: "
                         f"{EXTRA_HINT}") from None
    return distributed


def device_specs(device: str | None) -> list[str] | None:
    """``--device`` as a list of specs, one per worker in turn (``"0:0,0:1"``); None: each worker's default."""
    if device is None:
        return None
    specs = [s.strip() for s in str(device).split(",")]
    if not all(specs):
        raise InputError(f"--device {device!r}: give one device spec, or several separated by commas")
    return specs


def worker_env(workers: int) -> dict:
    """Environment of a local cluster's workers: PoCL's CPU device of each gets its share of this
    host's cores (``POCL_CPU_MAX_CU_COUNT``, unless set already), so that N workers on one CPU do
    not each start a thread per core; GPUs are not affected."""
    if "POCL_CPU_MAX_CU_COUNT" in os.environ:
        return {}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return {"POCL_CPU_MAX_CU_COUNT": str(max(1, cores // workers))}


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None, device: str | None = None) -> Iterator:
    """A ``distributed.Client`` on a new ``LocalCluster`` of ``workers`` processes (closed on exit)
    or on the scheduler at ``scheduler``, with :class:`DevicePlugin` registered for ``device``."""
    if (workers is None) == (scheduler is None):
        raise InputError("give --workers N or --scheduler ADDRESS, not both")
    specs = device_specs(device)
    distributed = require()
    with contextlib.ExitStack() as stack:
        if workers is not None:
            if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
                raise InputError(f"--workers must be a positive number of worker processes, got {workers!r}")
            # the scheduler's HTTP routes on a free port: several clusters (and users) on one host
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                silence_logs=40, env=worker_env(workers)))
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = stack.enter_context(distributed.Client(scheduler, timeout=10))
            except (OSError, TimeoutError) as exc:
                raise ClvoxError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        register(client, specs)
        yield client


def register(client, specs: list[str] | None = None) -> None:
    """Register :class:`clvox.distributed.plugin.DevicePlugin` on every worker of ``client`` (and
    on those that join later)."""
    require()
    from .plugin import DevicePlugin

    try:
        client.register_plugin(DevicePlugin(specs), name=DevicePlugin.name)
    except ClvoxError:
        raise
    except Exception as exc:  # a device error on a worker comes back as that worker's exception
        raise ClvoxError(f"a worker could not open its OpenCL device: {exc}") from None

