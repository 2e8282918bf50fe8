"""The one way clvox enqueues device work: typed kernels, one buffer pool, stage timings.

Every OpenCL build (resampling, voxelizer, sorting, compositor, ray-caster) launches through the
:class:`Launcher` of its queue (:func:`launcher`), shared by every stage on that queue:

- **kernels**: :meth:`Launcher.launch` takes the runtime's shared kernel and sets the types of its
  scalar arguments once, from the numpy scalars of its first launch
  (``Kernel.set_scalar_arg_dtypes``): pyopencl then packs a scalar in well under a microsecond
  instead of ~8 us for an untyped numpy scalar (which dominated small sorts on PoCL). Scalars are
  numpy scalars (``np.uint32(n)``, a structured scalar for a struct such as the voxelizer's grid
  parameters); buffers, ``None`` (NULL) and ``cl.LocalMemory`` pass as they are.
- **buffers**: temporaries and results (:meth:`empty`, :meth:`zeros`, :meth:`upload`,
  :meth:`buffer`) come from one ``pyopencl.tools.MemoryPool`` per OpenCL context: a buffer freed by
  one call is reused by the next (a fresh buffer costs page faults on first touch, about 1 GB/s on
  PoCL, more than a small sort). Buffers sized by a memory budget, whose bytes must really be
  given back when freed (the voxelizer's pool and page table, the slices), are allocated apart
  (``pooled=False``). :func:`free_memory` gives the pools' idle buffers back.
- **timings**: what is enqueued inside ``with lz.stage(times, name):`` (kernels, fills, copies)
  records its event in ``times`` (a :class:`StageTimes`); :meth:`StageTimes.seconds` gives each
  stage's device seconds from the profiling events (the runtime's queue has profiling enabled):
  per entry into a stage, the first command's start to the last one's end, summed over entries.
  Stages may nest (an outer stage records every event of the inner ones). The queues are in
  order, so the events order nothing: the host waits only where it needs data (a blocking read,
  or :meth:`StageTimes.seconds` itself, which waits for the events it reads).
"""
from __future__ import annotations

import contextlib
import threading
from typing import Iterator

import numpy as np
import pyopencl as cl
import pyopencl.array as cla
import pyopencl.tools as clt

from .runtime import Runtime, get_runtime, round_up


class StageTimes:
    """The events of each stage, by entry (see the module docstring)."""

    def __init__(self) -> None:
        self.entries: list[tuple[str, list]] = []

    def seconds(self) -> dict[str, float]:
        """Device seconds per stage (0 for a stage that enqueued nothing); waits for the events."""
        out: dict[str, float] = {}
        events = [ev for _, evs in self.entries for ev in evs]
        if events:
            cl.wait_for_events(events)
        for name, evs in self.entries:
            span = (max(e.profile.end for e in evs) - min(e.profile.start for e in evs)) * 1e-9 if evs else 0.0
            out[name] = out.get(name, 0.0) + span
        return out


class Launcher:
    """Kernels, buffers and stage timings of one runtime's in-order queue."""

    _typed: set = set()  # ids of kernels whose scalar argument types are set (kept alive by their runtime)

    def __init__(self, rt: Runtime, queue: cl.CommandQueue) -> None:
        self.rt, self.queue, self.context = rt, queue, queue.context
        self.pool = _memory_pool(queue)
        self._active: list[list] = []

    # -- kernels -------------------------------------------------------------------------------
    def kernel(self, program: str, name: str, defines: dict | None = None, options=()) -> cl.Kernel:
        """The shared kernel ``name`` of ``kernels/<program>.cl`` built with ``defines``/``options``."""
        return self.rt.kernel(program, name, defines, options)

    def launch(self, program: str, name: str, global_size, local_size, *args, defines: dict | None = None,
               options=(), wait_for=None) -> cl.Event:
        """Enqueue kernel ``name`` of ``kernels/<program>.cl`` over ``global_size`` work-items (an int
        or a tuple; padded up to a multiple of ``local_size``) and return its event."""
        k = self.kernel(program, name, defines, options)
        if id(k) not in Launcher._typed:
            k.set_scalar_arg_dtypes([a.dtype if isinstance(a, np.generic) else None for a in args])
            Launcher._typed.add(id(k))
        local = tuple(local_size) if isinstance(local_size, tuple) else (int(local_size),)
        glob = tuple(global_size) if isinstance(global_size, tuple) else (int(global_size),)
        glob = tuple(round_up(g, l) for g, l in zip(glob, local))
        return self._record(k(self.queue, glob, local, *args, wait_for=wait_for))

    # -- buffers -------------------------------------------------------------------------------
    def buffer(self, nbytes: int, *, pooled: bool = True, host: np.ndarray | None = None):
        """A read-write device buffer of max(nbytes, 4) bytes: from the pool, or (``pooled=False``)
        a buffer of its own; with ``host``, one that wraps that host array (``USE_HOST_PTR``)."""
        mf = cl.mem_flags
        if host is not None:
            return cl.Buffer(self.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host)
        if pooled:
            return self.pool.allocate(max(4, int(nbytes)))
        return cl.Buffer(self.context, mf.READ_WRITE, max(4, int(nbytes)))

    def empty(self, n: int, dtype, *, pooled: bool = True) -> cla.Array:
        """A device array of max(n, 1) elements (from the pool unless ``pooled=False``)."""
        return cla.empty(self.queue, max(1, int(n)), dtype, allocator=self.pool if pooled else None)

    def zeros(self, n: int, dtype, *, pooled: bool = True) -> cla.Array:
        a = self.empty(n, dtype, pooled=pooled)
        self.fill(a.data, np.zeros((), dtype), a.nbytes)
        return a

    def upload(self, host, *, pooled: bool = True) -> cla.Array:
        """A flat device copy of ``host`` (one element, unset, where it is empty)."""
        host = np.ascontiguousarray(host).reshape(-1)
        a = self.empty(host.size, host.dtype, pooled=pooled)
        if host.size:
            self.copy(a.data, host)
        return a

    def constant(self, host) -> cl.Buffer:
        """A read-only float32 copy of ``host`` (camera records, affine maps)."""
        return cl.Buffer(self.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                         hostbuf=np.ascontiguousarray(host, dtype=np.float32))

    # -- fills and copies ----------------------------------------------------------------------
    def fill(self, buf, pattern, nbytes: int, offset: int = 0) -> cl.Event:
        """Fill ``nbytes`` of ``buf`` from ``offset`` with ``pattern`` (a numpy scalar, or a small
        array repeated whole)."""
        return self._record(cl.enqueue_fill_buffer(self.queue, buf, pattern, offset, int(nbytes)))

    def copy(self, dst, src, *, blocking: bool = True, **kw) -> cl.Event:
        """``cl.enqueue_copy`` between host arrays and buffers (``src_offset``, ``byte_count`` ...);
        a copy from or to host memory blocks unless ``blocking=False`` (then it is complete, and
        its host array free to reuse, once its event is)."""
        if isinstance(dst, np.ndarray) or isinstance(src, np.ndarray):
            kw["is_blocking"] = blocking
        return self._record(cl.enqueue_copy(self.queue, dst, src, **kw))

    def read(self, buf, dtype, n: int, offset: int = 0) -> np.ndarray:
        """``n`` elements of ``dtype`` of a buffer from element ``offset`` on, as a host array."""
        out = np.empty(int(n), dtype)
        if n:
            self.copy(out, buf, src_offset=int(offset) * out.itemsize)
        return out

    # -- timings -------------------------------------------------------------------------------
    @contextlib.contextmanager
    def stage(self, times: StageTimes, name: str) -> Iterator[None]:
        """Record the events enqueued in the block as one entry of stage ``name`` of ``times``."""
        events: list = []
        times.entries.append((name, events))
        self._active.append(events)
        try:
            yield
        finally:  # by identity: a nested stage's list holds the same events as the outer one's
            del self._active[next(k for k, e in enumerate(self._active) if e is events)]

    def _record(self, event: cl.Event) -> cl.Event:
        for events in self._active:
            events.append(event)
        return event


_launchers: dict = {}  # queue int_ptr -> Launcher
_pools: dict = {}      # context int_ptr -> MemoryPool
_lock = threading.RLock()


def launcher(where: "Runtime | cl.CommandQueue | str | cl.Device | None" = None) -> Launcher:
    """The shared :class:`Launcher` of a runtime's queue (``where`` as :func:`clvox.cl.get_runtime`
    takes it), or of any pyopencl queue (a context that is not clvox's own gets a runtime of its
    own for its programs)."""
    if isinstance(where, cl.CommandQueue):
        queue = where
        with _lock:
            lz = _launchers.get(queue.int_ptr)
        if lz is not None:
            return lz
        rt = get_runtime(queue.device)
        if rt.context != queue.context or rt.queue != queue:
            rt = Runtime(queue.device, queue.context, queue)
    else:
        rt = get_runtime(where)
        queue = rt.queue
    with _lock:
        lz = _launchers.get(queue.int_ptr)
        if lz is None:
            lz = _launchers[queue.int_ptr] = Launcher(rt, queue)
    return lz


def _memory_pool(queue: cl.CommandQueue) -> clt.MemoryPool:
    with _lock:
        pool = _pools.get(queue.context.int_ptr)
        if pool is None:
            pool = _pools[queue.context.int_ptr] = clt.MemoryPool(clt.ImmediateAllocator(queue))
    return pool


def free_memory() -> None:
    """Release the device memory the pools hold but no array uses."""
    with _lock:
        pools = list(_pools.values())
    for pool in pools:
        pool.free_held()
