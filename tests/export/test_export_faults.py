"""Filesystem faults of output directories (the export and clvox prep): read-only destination, disk
full, -o of the current directory or a parent of it, a destination on another filesystem, and the
staging directories of killed runs. Each: one-line error naming the path and the reason, exit 1
from the CLI, nothing left behind, the previous output intact."""
import contextlib
import errno
import os
import subprocess
import sys
import textwrap

import pytest

import clvox
from clvox.commands import main
from clvox.export import outdir, stream
from clvox.export.outdir import MARKER, OutputError

from test_export import tube_grid

SMALL = ["--size", "48x36", "--quiet", "--no-preview"]


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "weave.npz"
    clvox.save_scene(clvox.generate.plain_weave(3, 3, radius=0.3, twist=3.0), path)
    return path


@contextlib.contextmanager
def tmpfs(path, size: str):
    """A tmpfs of ``size`` mounted at ``path`` (skips the test where this process may not mount)."""
    path.mkdir(exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.decode().strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


@contextlib.contextmanager
def read_only(path):
    """``path`` made read-only: remounted read-only where it is our tmpfs (root ignores modes), else chmod."""
    if os.geteuid() == 0:
        subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True)
        try:
            yield
        finally:
            subprocess.run(["mount", "-o", "remount,rw", str(path)], check=True)
    else:
        os.chmod(path, 0o555)
        try:
            yield
        finally:
            os.chmod(path, 0o755)


def snapshot(folder):
    return sorted((str(p.relative_to(folder)), p.read_bytes()) for p in folder.rglob("*") if p.is_file())


def one_line_error(capsys):
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    return err


def test_read_only_destination(scene_file, tmp_path, capsys):
    with tmpfs(tmp_path / "fs", "8m") if os.geteuid() == 0 else contextlib.nullcontext(tmp_path) as fs:
        out = fs / "out"
        assert main(["prep", str(scene_file), "-o", str(out), *SMALL]) == 0
        before = snapshot(out)
        with read_only(fs):
            assert main(["prep", str(scene_file), "-o", str(out), "--force", *SMALL]) == 1
            err = one_line_error(capsys)
            assert str(fs) in err and ("read-only" in err or "permission denied" in err)
            assert main(["prep", str(scene_file), "-o", str(fs / "new"), *SMALL]) == 1
            one_line_error(capsys)
            with pytest.raises(OutputError, match="cannot write in"):
                clvox.export.mitsuba(tube_grid(), fs / "api")
        assert snapshot(out) == before and sorted(p.name for p in fs.iterdir()) == ["out"]


def test_disk_full_on_a_small_tmpfs(scene_file, tmp_path, capsys):
    with tmpfs(tmp_path / "fs", "300k") as fs:
        out = fs / "out"
        out.mkdir()
        (out / "keep.txt").write_text("previous output")
        assert main(["prep", str(scene_file), "-o", str(out), "--force", "--size", "480x360", "--quiet"]) == 1
        err = one_line_error(capsys)
        assert "No space left on device" in err and f"{out}/" in err and "previous output is unchanged" in err
        assert sorted(p.name for p in fs.iterdir()) == ["out"] and snapshot(out) == [("keep.txt", b"previous output")]


@pytest.mark.parametrize("after", [1, 3, 40])
def test_disk_full_injected_in_the_writes(tmp_path, monkeypatch, after):
    g = tube_grid()
    out = tmp_path / "out"
    clvox.export.mitsuba(g, out, layout="dense")
    before = snapshot(out)
    real, calls = os.pwrite, []

    def pwrite(fd, data, offset):
        calls.append(1)
        if len(calls) > after:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd, data, offset)

    monkeypatch.setattr(stream.os, "pwrite", pwrite)
    with pytest.raises(OutputError) as info:
        clvox.export.mitsuba(g, out, layout="bricks", merge=False, brick_size=4, force=True, compact=True,
                             mitsuba06=True, threads=2)
    msg = str(info.value)
    assert info.value.errno == errno.ENOSPC and "No space left on device" in msg and f"({out}/" in msg
    assert snapshot(out) == before and [p.name for p in tmp_path.iterdir()] == ["out"]


@pytest.mark.parametrize("target", [".", "..", "{cwd}", "{parent}"])
@pytest.mark.parametrize("force", [False, True])
def test_output_of_the_current_directory_or_a_parent_is_refused(scene_file, tmp_path, monkeypatch, capsys,
                                                                 target, force):
    cwd = tmp_path / "a" / "b"
    cwd.mkdir(parents=True)
    (cwd / "mine.txt").write_text("keep")
    monkeypatch.chdir(cwd)
    target = target.format(cwd=cwd, parent=cwd.parent)
    argv = ["prep", str(scene_file), "-o", target, *SMALL] + (["--force"] if force else [])
    assert main(argv) == 1
    err = one_line_error(capsys)
    assert "current directory" in err and f"output directory {target}" in err
    assert (cwd / "mine.txt").read_text() == "keep" and sorted(p.name for p in cwd.iterdir()) == ["mine.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"] and sorted(p.name for p in cwd.parent.iterdir()) == ["b"]


def test_destination_on_another_filesystem_is_refused(scene_file, tmp_path, capsys):
    with tmpfs(tmp_path / "mnt", "4m") as mnt:
        (mnt / "old.txt").write_text("keep")
        assert main(["prep", str(scene_file), "-o", str(mnt), "--force", *SMALL]) == 1
        err = one_line_error(capsys)
        assert "mount point" in err and str(mnt) in err
        assert snapshot(mnt) == [("old.txt", b"keep")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mnt"]


def test_a_failed_commit_becomes_an_output_error_and_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "out"
    clvox.export.mitsuba(tube_grid(), out, layout="dense")
    before = snapshot(out)
    monkeypatch.setattr(outdir, "_exchange", lambda a, b: False)
    real = os.rename

    def rename(a, b):
        if str(b) == str(out) and ".tmp-" in str(a):
            raise OSError(errno.EXDEV, os.strerror(errno.EXDEV), str(a), str(b))
        return real(a, b)

    monkeypatch.setattr(outdir.os, "rename", rename)
    with pytest.raises(OutputError, match="cross-device") as info:
        clvox.export.mitsuba(tube_grid(), out, layout="bricks", force=True)
    assert ".tmp-" not in str(info.value)
    assert snapshot(out) == before and [p.name for p in tmp_path.iterdir()] == ["out"]


STAGE_AND_WAIT = """
import sys, time
from clvox.export.outdir import staged_dir
with staged_dir(sys.argv[1]) as stage:
    (stage / "part.vol").write_bytes(b"x" * 1000)
    print(stage, flush=True)
    time.sleep(60)
"""


def _staging_process(out):
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(STAGE_AND_WAIT), str(out)], stdout=subprocess.PIPE,
                         text=True)
    stage = p.stdout.readline().strip()
    assert stage, "the staging process did not start"
    return p, stage


def test_staging_directories_of_killed_runs_are_removed_by_the_next_run(tmp_path):
    alive, alive_stage = _staging_process(tmp_path / "other")
    try:
        dead, dead_stage = _staging_process(tmp_path / "out")
        dead.kill()
        dead.wait()
        foreign = tmp_path / ".someone.tmp-1234"
        foreign.mkdir()
        (foreign / "data").write_text("not ours")
        assert {os.path.basename(dead_stage), os.path.basename(alive_stage)} <= {p.name for p in tmp_path.iterdir()}
        clvox.export.mitsuba(tube_grid(), tmp_path / "out")
        names = {p.name for p in tmp_path.iterdir()}
        assert os.path.basename(dead_stage) not in names  # killed: removed
        assert os.path.basename(alive_stage) in names  # its writer is alive: kept
        assert (foreign / "data").read_text() == "not ours"  # no marker: not ours, kept
    finally:
        alive.kill()
        alive.wait()


def test_an_export_into_a_staged_directory_keeps_it_locked(tmp_path):
    with outdir.staged_dir(tmp_path / "job") as stage:
        clvox.export.mitsuba(tube_grid(), stage, layout="dense")
        assert (stage / MARKER).exists() and (stage / "scene.xml").exists()
        assert outdir.remove_dead_stages(tmp_path) == []  # still locked by this process's writer
    assert not (tmp_path / "job" / MARKER).exists() and [p.name for p in tmp_path.iterdir()] == ["job"]
    assert sorted(p.name for p in (tmp_path / "job" / "volumes").iterdir()) == [
        "b00000.albedo.vol", "b00000.density.vol", "b00000.sggx.vol"]
