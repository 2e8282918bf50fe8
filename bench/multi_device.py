"""Scaling of the voxelizer over several OpenCL devices: chunks spread over 1..N devices.

    python bench/multi_device.py [--devices SPEC] [--split N] [--quick] [--size 2048] [--chunks-per-device 1]

``--devices``: ``all`` (default: every GPU, else every device), ``nvidia`` (every NVIDIA GPU),
or a comma-separated list of specs (``0:0,0:1``). ``--split N`` splits the first device into N
equal sub-devices instead (PoCL's CPU device).

For k = 1, 2, 4, ..., N devices (and N): the scene voxelized with the first k devices, two ways:
``voxelize`` (chunks joined into one grid in host memory) and ``stream`` (``voxelize_chunks``,
each part dropped as it comes: the devices' share alone). Each is split into at least
``--chunks-per-device`` x k chunks. Reported: the best of ``--repeat`` times, speed-up and
efficiency against k = 1, the serial parts (occupancy, marking pass and planning on the first
device; the join on the host), chunks per device, and whether the grid is bit-identical to the
one-device grid. With ``--split``, the whole device's one-run time comes first, for reference.
With k = 1, ``voxelize`` is one run when the grid fits (no chunks); ``stream`` always plans.

Scene: a bent plain weave of ``size / 16`` ends and picks, 16 voxels apart, yarn radius 4 voxels,
32^3 blocks, msaa 8, "center", density "last" (as bench/chunked.py).
"""
from __future__ import annotations

import gc
import time
from collections import Counter

import numpy as np

from _common import parser, peak_rss_gib, write_results

import clvox
from clvox.cl import get_runtime, select_devices, sub_devices
from chunked import SPACING, chunk_budget, weave_slices


def counts_to_try(n: int) -> list[int]:
    ks, k = [], 1
    while k < n:
        ks.append(k)
        k *= 2
    return ks + [n]


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--devices", default="all", help="devices: 'all', a spec matching several ('nvidia'), or a "
                                                   "comma-separated list of specs")
    p.add_argument("--split", type=int, default=0, help="split the first device into N sub-devices and use those")
    p.add_argument("--quick", action="store_true", help="a small scene (256 voxels)")
    p.add_argument("--size", type=int, default=None, help="voxels on the scene's longest axis (default 2048)")
    p.add_argument("--chunks-per-device", type=int, default=1, help="at least this many chunks per device")
    p.add_argument("--repeat", type=int, default=2, help="runs per configuration (the best is kept)")
    args = p.parse_args()
    size = args.size or (256 if args.quick else 2048)
    spec = args.devices.split(",") if "," in args.devices else args.devices
    devices = select_devices(spec)
    if args.split:
        devices = sub_devices(devices[0], args.split)
    runtimes = [get_runtime(d) for d in devices]
    rt0 = runtimes[0]
    print(f"{len(runtimes)} devices: " + "; ".join(sorted(Counter(r.name for r in runtimes))))
    slices, h = weave_slices(size, rt0)
    slices.to_host()
    kw = dict(block_size=32, density="last", spacing=SPACING)
    for rt in runtimes:  # build the programs on every device
        clvox.voxelize(slices, h * 16, device=rt, **kw)
    reference = None
    rows = []
    if args.split:  # the whole device, for reference
        full = get_runtime(select_devices(spec)[0])
        clvox.voxelize(slices, h * 16, device=full, **kw)
        best = min(_timed(lambda: clvox.voxelize(slices, h, device=full, **kw)) for _ in range(args.repeat))
        reference = clvox.voxelize(slices, h, device=full, **kw)
        rows.append({"devices": 0, "mode": "whole device, one run", "time_s": best})
        print(f"  whole device, one run: {best:.3f} s")
    for k in counts_to_try(len(runtimes)):
        devs = runtimes[:k]
        min_chunks = args.chunks_per_device * k
        for mode in ("voxelize", "stream"):
            best = None
            for _ in range(args.repeat):
                gc.collect()
                t0 = time.perf_counter()
                if mode == "voxelize":
                    grid = _voxelize(slices, h, devs, min_chunks, kw)
                    t = time.perf_counter() - t0
                    meta = grid.meta
                    serial = meta.get("time_occupancy", 0) + meta.get("time_plan", 0) + meta.get("time_mark", 0)
                    per_device = Counter()
                else:
                    run = _chunks(slices, h, devs, min_chunks, kw)
                    per_device = Counter()
                    t1 = time.perf_counter()
                    for chunk in run:
                        per_device[chunk.grid.meta["device_index"]] += 1
                    t = time.perf_counter() - t0
                    meta, serial, grid = run.meta, t1 - t0, None
                if best is None or t < best["time_s"]:
                    best = {"devices": k, "mode": mode, "time_s": t, "serial_s": serial,
                            "chunks": meta.get("chunks", 1),
                            "chunks_per_device": sorted(per_device.values()), "pixels": meta.get("pixels")}
                    if grid is not None:
                        best["join_s"] = meta["time_compact"]
                        if reference is None:
                            reference = grid
                        best["identical"] = bool(np.array_equal(grid.page_table, reference.page_table) and all(
                            grid.fields[n].tobytes() == reference.fields[n].tobytes() for n in grid.fields))
                del grid
            base = next((r for r in rows if r["mode"] == mode and r["devices"] == 1), best)
            best["speedup"] = base["time_s"] / best["time_s"]
            best["efficiency"] = best["speedup"] / k
            rows.append(best)
            print(f"  {k} device(s), {mode:8s}: {best['time_s']:.3f} s, x{best['speedup']:.2f} "
                  f"(efficiency {best['efficiency']:.2f}), {best['chunks']} chunks, serial {best['serial_s']:.3f} s"
                  + (f", join {best['join_s']:.3f} s, identical to 1 device: {best['identical']}"
                     if mode == "voxelize" else f", chunks per device {best['chunks_per_device']}"), flush=True)
    write_results("multi_device", rt0, {"quick": args.quick, "size": size, "slices": len(slices),
                                        "devices": [r.name for r in runtimes], "split": args.split,
                                        "rows": rows, "peak_rss_gib": peak_rss_gib()}, args.out)


def _timed(fn) -> float:
    gc.collect()
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _split_budget(slices, h, devs, min_chunks, kw):
    """The chunk count ``voxelize`` picks is at least one per device; more need a budget: one that
    holds the kept blocks over ``min_chunks`` chunks (None when one chunk per device is asked for)."""
    if min_chunks <= len(devs):
        return None
    whole = clvox.voxelize(slices, h, device=devs[0], **kw)
    return chunk_budget(whole, slices, -(-whole.n_blocks // min_chunks))


def _voxelize(slices, h, devs, min_chunks, kw):
    budget = _split_budget(slices, h, devs, min_chunks, kw)
    if len(devs) == 1 and budget is None:
        return clvox.voxelize(slices, h, device=devs[0], **kw)
    return clvox.voxelize(slices, h, devices=devs, memory_budget=budget, **kw)


def _chunks(slices, h, devs, min_chunks, kw):
    return clvox.voxelize_chunks(slices, h, devices=devs, memory_budget=_split_budget(slices, h, devs, min_chunks, kw),
                                 **kw)


if __name__ == "__main__":
    main()
