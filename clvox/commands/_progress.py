"""Progress on stderr for the command-line tool: a line per stage, a bar where a stage counts.

Three modes (:meth:`Progress.for_stream`): ``"bar"`` on a terminal: the stage's line is redrawn
in place with ``\\r`` (its bar, count and seconds; a stage without counts still shows its
seconds, redrawn every ``TICK_S``) and left as ``<stage>  <seconds> s`` when the stage ends;
``"lines"`` when stderr is a file or a pipe: ``<stage>  <seconds> s`` when a stage ends, and a
``<stage> <done>/<total> <seconds> s`` line at most every ``LINE_EVERY_S`` while it runs;
``"off"`` with ``--quiet``. Stage times are recorded in every mode (``times``), for the summary.
"""
from __future__ import annotations

import contextlib
import sys
import threading
import time
from typing import Callable, Iterator, TextIO

BAR_WIDTH = 24
REDRAW_S = 0.1
TICK_S = 0.5
LINE_EVERY_S = 10.0
MODES = ("bar", "lines", "off")


def _amount(n: int, unit: str) -> str:
    if unit == "bytes":
        from ..checks import fmt_bytes

        return fmt_bytes(n)
    return str(n)


class Progress:
    """Stage lines and progress bars (see the module docstring)."""

    def __init__(self, mode: str, stream: TextIO | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"progress mode must be one of {MODES}, got {mode!r}")
        self.stream = stream if stream is not None else sys.stderr
        self.mode = mode
        self.times: dict[str, float] = {}
        self._width = 0
        self._drawn = 0.0
        self._lock = threading.RLock()

    @classmethod
    def for_stream(cls, quiet: bool, stream: TextIO | None = None) -> "Progress":
        """Bars on a terminal, lines elsewhere, nothing with ``quiet``."""
        stream = stream if stream is not None else sys.stderr
        if quiet:
            return cls("off", stream)
        return cls("bar" if getattr(stream, "isatty", lambda: False)() else "lines", stream)

    @contextlib.contextmanager
    def stage(self, name: str, label: str | None = None,
              unit: str = "") -> Iterator[Callable[[int, int], None]]:
        """Time a stage; yields ``update(done, total)`` (``unit="bytes"`` shows sizes). ``label`` is shown."""
        label = label or name
        t0 = time.perf_counter()
        state = {"text": f"{label} ...", "line": t0}
        stop = threading.Event()

        def show(done: int, total: int) -> str:
            frac = min(1.0, done / total) if total else 1.0
            fill = int(round(BAR_WIDTH * frac))
            return f"{label} [{'#' * fill}{'-' * (BAR_WIDTH - fill)}] {_amount(done, unit)}/{_amount(total, unit)}"

        def update(done: int, total: int) -> None:
            now = time.perf_counter()
            with self._lock:
                if self.mode == "bar":
                    state["text"] = show(done, total)
                    self._draw(f"{state['text']}  {now - t0:.1f} s", force=done >= total)
                elif self.mode == "lines" and now - state["line"] >= LINE_EVERY_S and done < total:
                    state["line"] = now
                    self._print(f"{label} {_amount(done, unit)}/{_amount(total, unit)}  {now - t0:.1f} s")

        def tick() -> None:
            while not stop.wait(TICK_S):
                with self._lock:
                    self._draw(f"{state['text']}  {time.perf_counter() - t0:.1f} s", force=True)

        ticker = None
        if self.mode == "bar":
            self._draw(state["text"], force=True)
            ticker = threading.Thread(target=tick, name=f"progress {name}", daemon=True)
            ticker.start()
        try:
            yield update
        except BaseException:
            self._end(stop, ticker)
            self._clear()
            raise
        finally:
            dt = time.perf_counter() - t0
            self.times[name] = self.times.get(name, 0.0) + dt
        self._end(stop, ticker)
        if self.mode == "bar":
            self._draw(f"{label}  {dt:.2f} s", force=True)
            self._newline()
        elif self.mode == "lines":
            self._print(f"{label}  {dt:.2f} s")

    def note(self, text: str) -> None:
        """A line of its own (e.g. a skipped frame), printed in every mode."""
        with self._lock:
            self._clear()
            print(text, file=self.stream, flush=True)

    @staticmethod
    def _end(stop: threading.Event, ticker: threading.Thread | None) -> None:
        stop.set()
        if ticker is not None:
            ticker.join()

    def _print(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _draw(self, text: str, force: bool = False) -> None:
        if self.mode != "bar":
            return
        now = time.perf_counter()
        with self._lock:
            if not force and now - self._drawn < REDRAW_S:
                return
            self._drawn = now
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self.stream.flush()
            self._width = len(text)

    def _clear(self) -> None:
        with self._lock:
            if self.mode == "bar" and self._width:
                self.stream.write("\r" + " " * self._width + "\r")
                self.stream.flush()
                self._width = 0

    def _newline(self) -> None:
        with self._lock:
            if self.mode == "bar":
                self.stream.write("\n")
                self.stream.flush()
                self._width = 0
