"""Files streamed from arrays, and export work spread over threads.

:func:`write_at` writes an array's bytes at an offset of an open file (``os.pwrite`` of a
memoryview: no copy into a byte string, and several threads may fill one file). :func:`run_tasks`
runs independent tasks on a thread pool -- numpy releases the GIL in its array loops, LAPACK calls
and file writes -- and hands each result to the caller's thread as it comes.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
from typing import Callable, Iterable, Iterator, TypeVar

import numpy as np

TASK_VOXELS = 1 << 18  # voxels per task of the writers: bounds each thread's temporaries (some 300 B a voxel)

T = TypeVar("T")
R = TypeVar("R")


def default_threads() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def write_at(fd: int, offset: int, data) -> int:
    """Write ``data`` (bytes or a C-contiguous array) at byte ``offset`` of the open file ``fd``; returns its size."""
    view = memoryview(np.ascontiguousarray(data) if isinstance(data, np.ndarray) else data).cast("B")
    done = 0
    while done < len(view):
        done += os.pwrite(fd, view[done:], offset + done)
    return len(view)


def open_for_writing(path: os.PathLike | str) -> int:
    """A file descriptor to write ``path`` (created with the usual mode if it does not exist)."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)


@contextlib.contextmanager
def naming(path: os.PathLike | str) -> Iterator[None]:
    """Give an OSError raised in the block (a write to a file descriptor names no file) ``path`` as its file name."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None or exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror, os.fspath(path)) from None


def run_tasks(fn: Callable[[T], R], tasks: Iterable[T], threads: int, done: Callable[[R], None] | None = None) -> None:
    """``fn(task)`` for every task, on ``threads`` threads (inline for 1), at most 2 per thread
    queued at a time; ``done(result)`` is called in this thread as each finishes. The first
    exception (or Ctrl-C) cancels the tasks not yet started, waits for the running ones and is
    raised."""
    tasks = iter(tasks)
    if threads <= 1:
        for task in tasks:
            result = fn(task)
            if done is not None:
                done(result)
        return
    pool = cf.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="clvox-export")
    pending: set = set()
    try:
        for task in tasks:
            pending.add(pool.submit(fn, task))
            if len(pending) >= 2 * threads:
                pending = _collect(pending, done, cf.FIRST_COMPLETED)
        _collect(pending, done, cf.ALL_COMPLETED)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _collect(pending: set, done, when) -> set:
    finished, rest = cf.wait(pending, return_when=when)
    for f in finished:
        result = f.result()
        if done is not None:
            done(result)
    return rest
