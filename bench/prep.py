"""The whole ``clvox prep`` job, stage by stage: load, plan, slices, voxelize, export, preview.

    python bench/prep.py [--device SPEC] [--configs twill-640x360 far-low ...] [--quick]
                         [--compare OTHER_PYTHON] [--repeat N] [--timeout 600]

Each configuration runs ``clvox prep`` in a child process (``python -m clvox prep ... -o DIR``,
the directory removed afterwards) and reads the stage times the job itself recorded in its
``prep.json`` (clvox.commands.prep: one timer per stage, nothing timed twice). Per job: the
seconds of every stage and in all, bytes written (every file of the output directory) and of the
Mitsuba volumes, the export's MB/s (volume bytes / export seconds), media and layout, the peak
resident memory of the child (``os.wait4``), and the plan's estimate of the device memory the
voxelization needs (``plan.memory``). Alongside speed, what the job made: grid shape, slices,
blocks. ``--compare PYTHON`` runs every job a second time with another install's interpreter
(e.g. the previous release's venv, read-only) in the same run, for a side-by-side before/after;
``--repeat N`` runs each job N times, the installs interleaved.

Configurations:

* ``twill-640x360``: examples/scenes/twill.wif, 4 repeats, 3-ply profile, twist 3, 640x360
  (issue 13's job on this machine); ``twill-1920x1080`` (32 repeats) and
  ``twill-1920x1080-final`` (8 repeats, ``--quality final``): issue 13's GPU jobs;
* ``far-low``, ``far-high``, ``close-low``, ``close-high``: the plain weaves of the paper's
  Table 1 (bench/voxelize.py: the weave size that gives the paper's slice count at 25 / 50
  slices per crossing), saved as .npz and prepared at 1280x720 framing the whole cloth -- far:
  ``--quality preview`` (voxels of a pixel), close: ``--quality final`` (half a pixel, twice the
  sampling, as the paper's close views doubled the slices per crossing).

Default: twill-640x360 (and the four Table 1 weaves on a GPU); ``--quick``: the twill with 2
repeats at 320x180 (a check, into bench/results/quick/). Results: bench/results/prep-<device>.json.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _common import RESULTS, ROOT, device_tag, parser, write_results

import clvox
from clvox.cl import get_runtime

TWILL = str(ROOT / "examples" / "scenes" / "twill.wif")
TWILL_ARGS = ["--profile", "plies", "--twist", "3"]
CONFIGS = {
    "twill-640x360": [TWILL, "--repeats", "4", *TWILL_ARGS, "--size", "640x360"],
    "twill-1920x1080": [TWILL, "--repeats", "32", *TWILL_ARGS, "--size", "1920x1080"],
    "twill-1920x1080-final": [TWILL, "--repeats", "8", *TWILL_ARGS, "--size", "1920x1080", "--quality", "final"],
}
TABLE1 = {"far-low": "preview", "far-high": "preview", "close-low": "final", "close-high": "final"}
QUICK = {"quick": [TWILL, "--repeats", "2", *TWILL_ARGS, "--size", "320x180"]}
STAGES = ("load", "plan", "slices", "voxelize", "export", "preview")


def table1_scene(name: str, workdir: Path) -> str:
    """The paper's Table 1 weave of ``name`` (as bench/voxelize.py builds it), saved as .npz."""
    sys.path.insert(0, str(Path(__file__).parent))
    from voxelize import PAPER, weave

    n_slices, per_crossing, _ = PAPER[name]
    path = workdir / f"{name}.npz"
    if not path.exists():
        clvox.save_scene(weave(clvox.generate.plain_weave_size(n_slices, per_crossing)), path)
    return str(path)


def job_argv(name: str, workdir: Path) -> list[str]:
    if name in TABLE1:
        return [table1_scene(name, workdir), "--size", "1280x720", "--quality", TABLE1[name]]
    return (CONFIGS | QUICK)[name]


def run_job(python: str, argv: list[str], device: str | None, workdir: Path, timeout: float) -> dict:
    """One ``clvox prep`` in a child process: its stage times, bytes and peak memory."""
    out = workdir / "out"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [python, "-m", "clvox", "prep", *argv, "-o", str(out), "--quiet"] + (["--device", device] if device else [])
    t0 = time.perf_counter()
    log = workdir / "stderr.txt"
    # the child's own working directory: `python -m` must import that interpreter's clvox, not this tree's
    with open(log, "w") as err:
        child = subprocess.Popen(cmd, cwd=workdir, stdout=subprocess.DEVNULL, stderr=err)
        timer = threading.Timer(timeout, child.kill)
        timer.start()
        _, status, usage = os.wait4(child.pid, 0)  # this child's own rusage: its peak resident memory
        timer.cancel()
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    row = {"python": python, "argv": argv, "exit": code, "wall_s": wall}
    if code != 0:
        row["status"] = f"timed out after {timeout:.0f} s" if wall >= timeout else "failed"
        row["stderr"] = log.read_text().strip().splitlines()[-1:]
        return row
    manifest = json.loads((out / "prep.json").read_text())
    frame = manifest["frames"][0]
    files = [p for p in out.rglob("*") if p.is_file()]
    seconds = manifest["seconds"]
    exp = frame["export"]
    row.update({
        "status": "ok", "seconds": {k: seconds.get(k) for k in STAGES} | {"total": manifest["total_seconds"]},
        "other_seconds": {k: v for k, v in seconds.items() if k not in STAGES},
        "bytes_written": sum(p.stat().st_size for p in files), "files": len(files),
        "volume_bytes": exp["volume_bytes"], "export_MB_s": exp["volume_bytes"] / 1e6 / seconds["export"],
        "media": exp["media"], "layout": exp["layout"], "variant": exp["variant"],
        "grid": frame["grid"], "slices": frame["slices"], "plan_device_bytes": frame["plan"]["memory"],
        "voxel_size": frame["plan"]["voxel_size"],
        "host_peak_GiB": usage.ru_maxrss / 2**20,
    })
    shutil.rmtree(out, ignore_errors=True)
    return row


def report(name: str, row: dict, label: str) -> None:
    if row.get("status") != "ok":
        print(f"{name:24s} {label:6s} {row.get('status')}: {' '.join(row.get('stderr', []))}", flush=True)
        return
    s = row["seconds"]
    stages = ", ".join(f"{k} {s[k]:.2f}" for k in STAGES if s.get(k) is not None)
    print(f"{name:24s} {label:6s} total {s['total']:6.2f} s ({stages}); {row['bytes_written'] / 1e6:7.1f} MB in "
          f"{row['files']} files, export {row['export_MB_s']:6.1f} MB/s, {row['media']} media ({row['layout']}); "
          f"grid {'x'.join(map(str, row['grid']['shape']))}, {row['slices']:,} slices; host peak "
          f"{row['host_peak_GiB']:.2f} GiB, device estimate {row['plan_device_bytes'] / 2**30:.2f} GiB", flush=True)


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--configs", nargs="+", choices=list(CONFIGS) + list(TABLE1), help="default: see the docstring")
    p.add_argument("--quick", action="store_true", help="the twill, 2 repeats at 320x180 (a check, not a measurement)")
    p.add_argument("--compare", metavar="PYTHON", help="also run every job with this interpreter's clvox (before/after)")
    p.add_argument("--timeout", type=float, default=600, help="seconds allowed per job (default 600)")
    p.add_argument("--repeat", type=int, default=1, help="runs of every job (default 1)")
    args = p.parse_args()
    rt = get_runtime(args.device)
    print(f"device: {rt.name}", flush=True)
    names = ["quick"] if args.quick else args.configs or (["twill-640x360"] + (list(TABLE1) if rt.is_gpu else []))
    pythons = [("this", sys.executable)] + ([("other", args.compare)] if args.compare else [])
    rows = []
    with tempfile.TemporaryDirectory(prefix="clvox-bench-prep-") as tmp:
        work = Path(tmp)
        for name in names:
            argv = job_argv(name, work)
            for k in range(args.repeat):
                for label, python in pythons:  # interleaved, so both installs see the same machine load
                    row = run_job(python, argv, args.device, work, args.timeout)
                    row.update(config=name, install=label, run=k)
                    report(name, row, label)
                    rows.append(row)
    out = args.out or (str(RESULTS / "quick" / f"prep-{device_tag(rt)}.json") if args.quick else None)
    write_results("prep", rt, {"quick": bool(args.quick), "compare": args.compare, "rows": rows}, out)


if __name__ == "__main__":
    main()
