"""Frames per second of ``clvox prep`` on a sequence: in-process vs a local Dask cluster of 1 and 2
workers (``--workers N``), with the outputs compared byte for byte.

    python bench/distributed.py [--device SPEC] [--frames 8] [--size 160x120] [--weave 4]
                                [--workers 1 2] [--repeat 1] [--common-grid] [--all-cores] [--quick]

A sequence of ``--frames`` waving plain weaves (``--weave`` yarns a side, written as .bcc) is
prepared by ``python -m clvox prep 'frame_%04d.bcc' -o DIR`` in a child process, once in-process
and once per worker count, the modes interleaved over ``--repeat`` rounds. Per run: the child's
wall time (cluster start and stop included), the cluster's start (the job's own ``cluster``
stage, from its prep.json) and the frames stage alone (``frames``: the tasks from the first
submitted to the last done; in-process, the sum of the per-frame stages), frames per second of
each, and whether every file of every frame equals the in-process run's (accuracy beside speed:
prep.json compared without its timings). Results: bench/results/distributed-<device>.json.
On a machine of C cores, N PoCL workers share them: more workers than cores cannot gain; a local
cluster gives each worker's PoCL device C / N of them (``--all-cores`` also runs N workers that
each use all C, side by side). (This
script imports no dask: run as ``python bench/distributed.py``, its own name would shadow the
``distributed`` package; the jobs run in child processes.)
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import RESULTS, device_tag, parser, write_results

import numpy as np

import clvox
from clvox.cl import get_runtime
from clvox.evaluation.compare import output_files
from clvox.io import bcc

FRAME_STAGES = ("plan", "slices", "voxelize", "export", "preview")


def write_frames(folder: Path, n: int, weave: int) -> str:
    """``n`` frames of a plain weave of ``weave`` x ``weave`` yarns, a wave travelling along x."""
    base = clvox.generate.plain_weave(weave, weave, spacing=1.0, radius=0.3)
    for f in range(1, n + 1):
        yarns = [y + np.stack([0 * y[:, 0], 0 * y[:, 0], 0.3 * np.sin(0.8 * y[:, 0] + 0.5 * f)], axis=1)
                 for y in base.yarns]
        bcc.write(clvox.Scene(yarns, radius=0.3), folder / f"frame_{f:04d}.bcc")
    return str(folder / "frame_%04d.bcc")


def run(pattern: str, out: Path, argv: list[str], device: str | None, env: dict) -> dict:
    cmd = [sys.executable, "-m", "clvox", "prep", pattern, "-o", str(out), "--force", "--quiet", *argv]
    if device:  # in-process: the first of a list of specs (each worker gets its own)
        cmd += ["--device", device if "--workers" in argv else device.split(",")[0]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **env})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    seconds = json.loads((out / "prep.json").read_text())["seconds"]
    return {"wall_s": wall, "stages_s": seconds}


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", default="160x120")
    p.add_argument("--weave", type=int, default=4)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--common-grid", action="store_true")
    p.add_argument("--all-cores", action="store_true",
                   help="also N workers whose PoCL devices each use every core (POCL_CPU_MAX_CU_COUNT=cores; "
                        "by default a local cluster gives each worker cores / N)")
    p.add_argument("--quick", action="store_true", help="4 frames of a 3x3 weave at 64x48 (a check)")
    args = p.parse_args()
    if args.quick:
        args.frames, args.weave, args.size = 4, 3, "64x48"
    rt = get_runtime(args.device)
    argv = ["--size", args.size, "--radius", "0.3"] + (["--common-grid"] if args.common_grid else [])
    cores = len(os.sched_getaffinity(0))
    modes = {"in-process": ([], {})}
    for n in args.workers:
        modes[f"workers-{n}"] = (["--workers", str(n)], {})
        if args.all_cores and n > 1:
            modes[f"workers-{n}-all-cores"] = (["--workers", str(n)], {"POCL_CPU_MAX_CU_COUNT": str(cores)})
    work = Path(tempfile.mkdtemp(prefix="clvox-bench-distributed-"))
    try:
        (work / "frames").mkdir()
        pattern = write_frames(work / "frames", args.frames, args.weave)
        runs: dict = {m: [] for m in modes}
        reference = None
        for r in range(args.repeat):
            for mode, (extra, env) in modes.items():
                out = work / mode
                res = run(pattern, out, argv + extra, args.device, env)
                files = output_files(out)
                if reference is None:
                    reference = files
                res["identical_to_in_process"] = files == reference
                st = res["stages_s"]
                frames_s = st["frames"] if "frames" in st else sum(st.get(k, 0.0) for k in FRAME_STAGES)
                res["frames_stage_s"] = frames_s
                res["cluster_start_s"] = st.get("cluster", 0.0)
                res["frames_per_s"] = args.frames / res["wall_s"]
                res["frames_per_s_frames_stage"] = args.frames / frames_s
                runs[mode].append(res)
                print(f"round {r + 1} {mode:>10}: wall {res['wall_s']:6.2f} s ({res['frames_per_s']:.2f} frames/s), "
                      f"cluster start {res['cluster_start_s']:5.2f} s, frames stage {frames_s:6.2f} s "
                      f"({res['frames_per_s_frames_stage']:.2f} frames/s), identical: {res['identical_to_in_process']}")
                shutil.rmtree(out)
        best = {m: {"wall_s": min(x["wall_s"] for x in v), "frames_stage_s": min(x["frames_stage_s"] for x in v),
                    "identical_to_in_process": all(x["identical_to_in_process"] for x in v)} for m, v in runs.items()}
        for m, b in best.items():
            b["frames_per_s"] = args.frames / b["wall_s"]
            b["frames_per_s_frames_stage"] = args.frames / b["frames_stage_s"]
        base = best["in-process"]
        for m, b in best.items():
            b["speedup_wall"] = base["wall_s"] / b["wall_s"]
            b["speedup_frames_stage"] = base["frames_stage_s"] / b["frames_stage_s"]
        print("best of rounds: " + "; ".join(f"{m} {b['frames_per_s']:.2f} frames/s (frames stage "
                                             f"{b['frames_per_s_frames_stage']:.2f})" for m, b in best.items()))
        out = args.out or (str(RESULTS / "quick" / f"distributed-{device_tag(rt)}.json") if args.quick else None)
        write_results("distributed", rt, {
            "config": {"frames": args.frames, "weave": args.weave, "size": args.size, "common_grid": args.common_grid,
                       "repeat": args.repeat, "workers": args.workers, "cores": cores},
            "best": best, "runs": runs}, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
