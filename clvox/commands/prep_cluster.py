"""``clvox prep`` of a sequence on a Dask cluster (:mod:`clvox.commands.prep` says what a run
does): the frames as tasks, their outcomes gathered as they finish, Ctrl-C taken between waits.
A task reads its frame's file itself (a task, unlike scattered data, outlives a worker) and
returns an outcome: its value, or the error that skips the frame, with the notes and stage
times its worker recorded.
"""
from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path

from ..errors import ClvoxError
from .load_args import load, load_options
from .prep_frame import Frame, export_frame, occupied, plan_options, skip, union_note, voxelize_frame


def prepare_on(client, frames, stage: Path, camera, args, progress) -> None:
    """Each frame still standing as a task (two with --common-grid: its bricks, then its export).
    Tasks read their frame's file themselves (a task, unlike scattered data, outlives a worker)."""
    ok = [f for f in frames if f.error is None]
    options = load_options(args)
    jobs = {f.out: Frame(f.number, f.path.resolve(), out=f.out, plan=f.plan) for f in ok}
    bricks = None
    if args.common_grid:
        union = None
        for f, outcome in _gather(client, progress, ok, "bricks", [
                client.submit(frame_bricks, jobs[f.out], options, camera, args, pure=False) for f in ok]):
            union = outcome["bricks"] if union is None else union | outcome["bricks"]
        bricks = union_note(union, frames, progress)
        ok = [f for f in ok if f.error is None]
    for f, outcome in _gather(client, progress, ok, "frames", [
            client.submit(prepare_frame, jobs[f.out], options, str(stage), camera, args, bricks, pure=False)
            for f in ok]):
        f.plan, f.results = outcome["plan"], outcome["results"]


def _gather(client, progress, frames, name: str, futures):
    """``(frame, outcome)`` of each task as it finishes; a frame whose task reports an error is
    skipped (:func:`clvox.commands.prep_frame.skip`); a line per frame and the count done on stderr; Ctrl-C cancels the rest."""
    from ..distributed.cluster import require

    distributed = require()
    by_future = dict(zip(futures, frames))
    done, total = 0, len(futures)
    label = "voxelize for the common bricks" if name == "bricks" else "prepare"
    pending = distributed.as_completed(futures)
    try:
        with progress.stage(name, f"{label} {total} frames on the cluster") as update, _interrupt_flag() as stop:
            while not pending.is_empty():
                batch = pending.next_batch(block=False)
                if stop.is_set():
                    raise KeyboardInterrupt
                if not batch:
                    stop.wait(0.05)
                for fut in batch:
                    f, outcome = by_future[fut], _outcome(fut, distributed)
                    done += 1
                    for line in outcome["notes"]:
                        progress.note(line)
                    for k, v in outcome["times"].items():
                        progress.times[f"worker {k}"] = progress.times.get(f"worker {k}", 0.0) + v
                    if outcome["error"] is not None:
                        skip(f, ClvoxError(outcome["error"]), progress, True)
                    elif progress.mode != "off":
                        what = "bricks counted" if name == "bricks" else "done"
                        progress.note(f"frame {f.number} {what} in {outcome['seconds']:.2f} s on "
                                      f"{outcome['device']} ({done}/{total} frames)")
                    update(done, total)
                    if outcome["error"] is None:
                        yield f, outcome
    except BaseException:
        client.cancel(futures)
        raise


def _outcome(fut, distributed) -> dict:
    """A finished task's outcome; a frame whose workers kept dying (``KilledWorker``, after Dask's
    retries) is a failed frame too."""
    try:
        return fut.result()
    except distributed.KilledWorker as exc:
        return {"error": f"every worker that ran it died ({exc})", "notes": [], "times": {}}
    finally:
        fut.release()


@contextlib.contextmanager
def _interrupt_flag():
    """An Event set by Ctrl-C while the block runs (in the main thread; elsewhere never set), so
    that the interrupt comes between two waits, not inside the client's event loop."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


_running = {"frames": 0}  # per worker process: frame tasks now running (:func:`running_frames`)
_running_lock = threading.Lock()


def running_frames() -> int:
    """The frame tasks running in this worker process (asked by the client after a Ctrl-C)."""
    return _running["frames"]


def wait_for_running_frames(client, timeout: float = 60.0) -> None:
    """Wait until no worker of ``client`` runs a frame task (cancelled ones run to their end)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(client.run(running_frames).values()):
        time.sleep(0.2)


def _worker_outcome(job: Frame, work) -> dict:
    """Run ``work(progress, rt)`` on this worker's device: its result under "value", or its error."""
    import io

    from ..distributed.plugin import DEVICE_LOCK, worker_runtime
    from ._progress import Progress

    notes = io.StringIO()
    progress = Progress("off", notes)
    t0 = time.perf_counter()
    with _running_lock:
        _running["frames"] += 1
    try:
        with DEVICE_LOCK:
            rt = worker_runtime()
            try:
                value, error = work(progress, rt), None
            except ClvoxError as exc:
                value, error = None, str(exc)
    finally:
        with _running_lock:
            _running["frames"] -= 1
    return {"value": value, "error": error, "notes": notes.getvalue().splitlines(), "times": dict(progress.times),
            "seconds": time.perf_counter() - t0, "device": rt.name}


def frame_bricks(job: Frame, options: dict, camera, args) -> dict:
    """Task (--common-grid): the occupied bricks of one frame on the common plan, under "bricks"."""

    def work(progress, rt):
        job.scene = load(job.path, options)
        return occupied(voxelize_frame(job, progress, rt, args, camera), args)

    out = _worker_outcome(job, work)
    out["bricks"] = out.pop("value")
    return out


def prepare_frame(job: Frame, options: dict, stage: str, camera, args, bricks) -> dict:
    """Task: plan (unless the job has the common plan), voxelize, export and preview one frame,
    written atomically into ``stage``/``job.out``; "plan" and "results" as :class:`Frame` holds them."""
    from ..export.outdir import staged_dir
    from ..planning import plan
    from ..types.camera import Light

    def work(progress, rt):
        job.scene = load(job.path, options)
        if job.plan is None:
            job.plan = plan(job.scene, camera, **plan_options(args, rt))
        grid = voxelize_frame(job, progress, rt, args, camera)
        if not Path(stage).is_dir():
            raise ClvoxError(f"the run was stopped: {stage} is gone")
        with staged_dir(Path(stage) / job.out, force=True) as out:
            export_frame(job, grid, out, camera, Light(direction=tuple(args.light_dir)), args, progress, rt, bricks)
        return job.plan

    out = _worker_outcome(job, work)
    out["plan"], out["results"] = out.pop("value"), job.results
    return out
