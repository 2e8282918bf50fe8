"""Progress while the user waits: bars on a terminal (with seconds even where nothing counts),
a line per stage otherwise, nothing with --quiet; the voxelizer's and the export's counts."""
import io
import re
import time

import numpy as np
import pytest

import clvox
from clvox.commands import _progress
from clvox.commands._progress import Progress


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_modes_follow_the_stream():
    assert Progress.for_stream(False, Terminal()).mode == "bar"
    assert Progress.for_stream(False, io.StringIO()).mode == "lines"
    assert Progress.for_stream(True, Terminal()).mode == "off"


def test_bar_on_a_terminal():
    buf = Terminal()
    p = Progress("bar", buf)
    with p.stage("export", unit="bytes") as update:
        for i in range(3):
            update((i + 1) << 20, 3 << 20)
    text = buf.getvalue()
    assert "export [" in text and "3.00 MiB/3.00 MiB" in text and re.search(r"\rexport  \d+\.\d\d s +\n$", text)
    assert "export" in p.times
    with pytest.raises(RuntimeError), p.stage("boom"):
        raise RuntimeError
    assert buf.getvalue().endswith("\r")  # the half-drawn line is cleared for the error message


def test_a_stage_without_counts_still_shows_its_seconds(monkeypatch):
    monkeypatch.setattr(_progress, "TICK_S", 0.01)
    buf = Terminal()
    with Progress("bar", buf).stage("render"):
        time.sleep(0.2)
    assert len(re.findall(r"\rrender \.\.\.  \d+\.\d s", buf.getvalue())) >= 3


def test_lines_without_a_terminal(monkeypatch):
    monkeypatch.setattr(_progress, "LINE_EVERY_S", 0.0)
    buf = io.StringIO()
    p = Progress("lines", buf)
    with p.stage("voxelize") as update:
        update(1, 3)
        update(3, 3)
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and re.fullmatch(r"voxelize 1/3  \d+\.\d s", lines[0])
    assert re.fullmatch(r"voxelize  \d+\.\d\d s", lines[-1]) and len(lines) == 2


def test_quiet_prints_nothing_but_times():
    buf = io.StringIO()
    p = Progress("off", buf)
    with p.stage("voxelize") as update:
        update(1, 1)
    assert buf.getvalue() == "" and p.times["voxelize"] >= 0


def test_voxelize_reports_its_passes_and_chunks():
    scene = clvox.generate.plain_weave(3, 3, radius=0.3)
    calls = []
    grid = clvox.voxelize(scene, 0.05, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 3), (2, 3), (3, 3)] and grid.n_blocks > 0
    calls.clear()
    chunked = clvox.voxelize(scene, 0.05, memory_budget=grid.memory_bytes // 3, progress=lambda d, t: calls.append((d, t)))
    chunks = chunked.meta["chunks"]
    assert chunks > 1 and calls[-1] == (3 * chunks, 3 * chunks)
    assert [d for d, _ in calls] == list(range(1, 3 * chunks + 1))
    assert np.array_equal(chunked.dense("density"), grid.dense("density"))
