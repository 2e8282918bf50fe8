"""clvox on a Dask LocalCluster of 2 worker processes (PoCL): a sequence prepared by the workers
is byte for byte the in-process one (with a bad frame among good ones, with and without a common
grid), a worker killed mid-frame leaves no partial folder and its frame is done again elsewhere,
and the chunks of one grid run as tasks equal one device's run."""
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

import clvox
from clvox.commands import main
from clvox.evaluation.compare import output_files

SMALL = ["--size", "48x36", "--quiet", "--radius", "0.3"]
pytestmark = pytest.mark.slow  # a LocalCluster of 2 processes starts in 6-10 s on two CPU cores


@pytest.fixture(scope="module")
def client():
    from clvox.distributed import open_client

    with open_client(workers=2) as c:
        yield c


@pytest.fixture(scope="module")
def frames(waving_frames):
    return waving_frames


def eight_frames(frames, folder):
    """Frames 1 and 2 of ``frames``, alternating, as a sequence of 8 in ``folder`` (time to interrupt it)."""
    folder.mkdir()
    for n in range(1, 9):
        (folder / f"frame_{n:04d}.bcc").write_bytes((frames / f"frame_{1 + n % 2:04d}.bcc").read_bytes())
    return folder


def hidden(folder):
    """Staging leftovers: hidden entries anywhere under ``folder``."""
    return [str(p) for p in folder.rglob(".*")]


@pytest.mark.parametrize("common", [False, True], ids=["own-grids", "common-grid"])
def test_sequence_on_two_workers_equals_the_in_process_run(client, frames, tmp_path, capsys, common):
    from clvox.distributed import prep

    opts = [*SMALL] + (["--common-grid"] if common else [])
    pattern = str(frames / "frame_%04d.bcc")
    assert main(["prep", pattern, "-o", str(tmp_path / "here"), *opts]) == 3
    capsys.readouterr()
    assert prep(client, pattern, tmp_path / "there", *opts) == 3
    err = capsys.readouterr().err
    assert "frame 3 (" in err and "frame_0003.bcc" in err and "promises" in err  # the file and the reason
    here, there = output_files(tmp_path / "here"), output_files(tmp_path / "there")
    assert sorted(here) == sorted(there)
    assert {"frame_0001/scene.xml", "frame_0002/preview.png", "frame_0004/export.json"} <= set(there)
    assert not any(k.startswith("frame_0003") for k in there)
    for name in here:
        assert here[name] == there[name], name
    assert hidden(tmp_path) == []


def test_cli_workers_flag_runs_a_local_cluster(frames, tmp_path, capsys):
    frames2 = tmp_path / "two"
    frames2.mkdir()
    for n in (1, 2):
        (frames2 / f"frame_{n:04d}.bcc").write_bytes((frames / f"frame_{n:04d}.bcc").read_bytes())
    rc = main(["prep", str(frames2 / "frame_%04d.bcc"), "-o", str(tmp_path / "out"), "--no-preview",
               "--workers", "1", *SMALL[:2], "--radius", "0.3"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "frame 1 done in" in err and "(2/2 frames)" in err
    assert (tmp_path / "out" / "frame_0002" / "scene.xml").is_file()


def _stall_after_export(flag: str) -> int:
    """On a worker: the first export of any frame, once written, waits to be killed (its pid in ``flag``)."""
    import clvox.export

    real = clvox.export.mitsuba

    def stalled(grid, out, **kw):
        result = real(grid, out, **kw)
        try:
            fd = os.open(flag, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
        except FileExistsError:
            return result
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        time.sleep(120)
        return result

    clvox.export.mitsuba = stalled
    return os.getpid()


def test_a_worker_killed_mid_frame_leaves_no_partial_folder_and_its_frame_is_redone(client, frames, tmp_path):
    import cloudpickle

    from clvox.distributed import prep

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    pattern = str(frames / "frame_%04d.bcc")
    assert main(["prep", pattern, "-o", str(tmp_path / "here"), *SMALL]) == 3
    flag = tmp_path / "stalled.pid"
    before = set(client.run(_stall_after_export, str(flag)).values())
    killed = []

    def kill_when_stalled():
        deadline = time.time() + 120
        while time.time() < deadline:
            if flag.exists() and flag.read_text():
                pid = int(flag.read_text())
                killed.append(pid)
                os.kill(pid, signal.SIGKILL)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_when_stalled, daemon=True)
    killer.start()
    assert prep(client, pattern, tmp_path / "there", *SMALL) == 3
    killer.join()
    assert killed and killed[0] in before
    here, there = output_files(tmp_path / "here"), output_files(tmp_path / "there")
    assert sorted(here) == sorted(there)
    for name in here:
        assert here[name] == there[name], name
    assert hidden(tmp_path / "there") == [] and hidden(tmp_path) == []
    client.wait_for_workers(2, timeout=60)


def test_chunks_on_the_cluster_equal_one_device(client):
    slices = clvox.make_slices(clvox.generate.plain_weave(3, 3, radius=0.3, twist=3.0), spacing=0.02)
    one = clvox.voxelize(slices, 0.05, block_size=8, msaa=4)
    spread = clvox.voxelize(slices, 0.05, block_size=8, msaa=4, client=client)
    assert spread.meta["chunks"] >= 2
    assert np.array_equal(spread.page_table, one.page_table)
    for name, field in one.fields.items():
        assert np.array_equal(spread.fields[name], field), name
    chunks = clvox.voxelize_chunks(slices, 0.05, block_size=8, msaa=4, client=client)
    try:
        parts = list(chunks)
    finally:
        chunks.close()
    assert len(parts) == len(chunks) >= 2
    for box, part in parts:
        lo = np.asarray(box.lo) * 8
        hi = lo + np.asarray(part.shape)
        dense_one = one.dense("density")[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        assert np.array_equal(part.dense("density"), dense_one)


def test_ctrl_c_cancels_the_frames_and_leaves_the_previous_output(frames, tmp_path):
    import subprocess

    many = eight_frames(frames, tmp_path / "many")
    out = tmp_path / "out"
    out.mkdir()
    (out / "previous.txt").write_text("the previous output")
    proc = subprocess.Popen([sys.executable, "-m", "clvox", "prep", str(many / "frame_%04d.bcc"), "-o", str(out),
                             "--force", "--workers", "2", *SMALL[:2], "--radius", "0.3"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if " done in " in line:
            proc.send_signal(signal.SIGINT)
            break
    err = "".join(seen) + proc.stderr.read()
    assert proc.wait(timeout=120) == 130, err
    assert "clvox prep: interrupted" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["previous.txt"]
    assert hidden(tmp_path) == []


def test_ctrl_c_on_a_cluster_of_ones_own_waits_for_the_running_frames(client, frames, tmp_path):
    from clvox.distributed import prep

    many = eight_frames(frames, tmp_path / "many")
    runs = tmp_path / "runs"
    runs.mkdir()

    def interrupt_after_the_first_frame():
        deadline = time.time() + 120
        while time.time() < deadline and not list(runs.glob(".out.tmp-*/frame_*")):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    watcher = threading.Thread(target=interrupt_after_the_first_frame, daemon=True)
    watcher.start()
    with pytest.raises(KeyboardInterrupt):
        prep(client, many / "frame_%04d.bcc", runs / "out", *SMALL)
    watcher.join()
    assert list(runs.iterdir()) == []  # no output, no staging folder: the running frames ended first
    assert sum(client.run(_running_frames).values()) == 0


def _running_frames() -> int:
    from clvox.commands.prep_cluster import running_frames

    return running_frames()


def test_cli_scheduler_flag_uses_a_running_cluster(client, frames, tmp_path, capsys):
    address = client.scheduler.address
    rc = main(["prep", str(frames / "frame_%04d.bcc"), "-o", str(tmp_path / "out"), "--no-preview",
               "--scheduler", address, *SMALL[:2], "--radius", "0.3"])
    assert rc == 3
    err = capsys.readouterr().err
    assert f"connect to {address}" in err and "(3/3 frames)" in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["camera.json", "frame_0001", "frame_0002",
                                                                      "frame_0004", "prep.json"]
    assert client.submit(lambda: 1).result() == 1  # the cluster is still there: clvox closed only its client
