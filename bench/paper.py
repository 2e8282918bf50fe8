"""The paper's tables beside ours: regenerates ``bench/results/paper.md`` from the benchmarks' results.

    python bench/paper.py                      # tables from the results files in bench/results/
    python bench/paper.py --run                # first run the benchmarks that have no PoCL results yet
    python bench/paper.py --run --quick        # the same at small sizes, into bench/results/quick/

One markdown table per table of the paper, with the paper's figure and ours per device tag
present (``<benchmark>-<tag>.json``: ``pocl`` and ``host`` are this machine, any other tag -- e.g.
``h100-80gb-hbm3`` -- is a column of its own; without one a "GPU" column says "not measured"):

* Table 1 (statistics and voxelization performance, the four configurations far/close x
  low/high density: slices, CPU and device memory, slice generation, one pass) from
  ``slices-*.json`` (bench/slices.py), ``voxelize-*.json`` (bench/voxelize.py) and
  ``preview-*.json`` (bench/preview.py);
* Table 2 (grid layout against file size and render time) from ``render-*.json``
  (bench/render.py);
* Figure 11 (the sort's speed-up over a CPU sort) as clvox's radix sort against numpy's
  argsort from ``sort-*.json`` (bench/sort.py), and the sort's share of a preview frame.

A figure no results file holds is written "not measured", never estimated. The tables are built
by :func:`build_tables`, a pure function of the loaded results (tests/bench/test_bench_paper.py).
``--run`` measures on PoCL (``--device``, default: what clvox picks) what ``--results`` lacks,
each benchmark a subprocess writing its usual JSON into ``--results``.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from _common import RESULTS, ROOT

BENCHMARKS = ("slices", "voxelize", "preview", "render", "sort")
HERE_TAGS = ("pocl", "host")  # this machine: PoCL, and host-only benchmarks (Mitsuba on the CPU)
NOT_MEASURED = "not measured"
GIB = 2**30
MIB = 2**20

# --- the paper's figures (Table 1, Table 2, section 4.1 / Figure 11), as printed --------------
# Table 1, columns in the paper's order: name, label, slices, slices between crossings, view.
CONFIGS = (
    ("far-low", "low density cloth", 2_500_000, 25, "far"),
    ("far-high", "high density cloth", 17_600_000, 25, "far"),
    ("close-low", "low density close-up", 4_080_000, 50, "close"),
    ("close-high", "high density close-up", 35_200_000, 50, "close"),
)
PAPER_TABLE1 = {
    "far-low": {"slices": "2.5M", "cpu": "1.8GB", "gpu": "2.06GB", "generation": "1.43s (0.12s)", "pass": "71ms"},
    "far-high": {"slices": "17.6M", "cpu": "7.2GB", "gpu": "3GB", "generation": "8.67s (0.726)", "pass": "150ms"},
    "close-low": {"slices": "4.08M", "cpu": "9GB", "gpu": "4GB+2GB(shared)", "generation": "2.09s (0.18s)",
                  "pass": "120ms"},
    "close-high": {"slices": "35.2M", "cpu": "12GB", "gpu": "4GB+2GB(shared)", "generation": "17.32s (1.47s)",
                   "pass": "400ms"},
}
PAPER_MACHINE = "eight-core i7-3770S, 16 GB; NVIDIA GeForce GTX TITAN Black, 6 GB (OpenGL + CUDA)"
# Table 2: model, grid (blocks per axis), voxels per block side, file size (MB), render seconds.
PAPER_TABLE2 = (
    ("Shirt", 1, 1024, 1.5 * 1024, 5 * 60 + 10),
    ("Shirt", 32, 64, 391, 60 + 14.5),
    ("Shirt", 64, 64, 1.52 * 1024, 46.1),
    ("Shirt", 128, 32, 554, 36.9),
    ("Snag", 1, 2048, 6 * 1024, 3600 + 26.2 * 60),
    ("Snag", 32, 64, 1.6 * 1024, 37 * 60 + 36),
)
PAPER_SORT = "~100x (\"two orders of magnitude\": Thrust sort-by-key vs std::sort, sorting alone)"
SORT_OURS, SORT_BASELINE = "clvox-radix", "numpy-argsort"
SORT_PEERS = ("torch-sort", "cupy-argsort", "numpy-packed")  # the fastest sorts we measure beside ours


# --------------------------------------------------------------------------------------------
# Loading


@dataclass
class Result:
    """One results file: its benchmark (``-quick`` stripped), device tag, data and whether quick."""

    benchmark: str
    tag: str
    data: dict
    path: str
    quick: bool = False

    @property
    def rows(self) -> list[dict]:
        return self.data.get("rows", [])

    def source(self) -> str:
        m = self.data.get("machine", {})
        what = m.get("device") or f"{m.get('cpu', '?')} (host)"
        return (f"`{Path(self.path).name}`: {what}, {m.get('cores', '?')} cores on {m.get('host', '?')}, "
                f"git {m.get('git', '?')}, {m.get('date', '?')}" + (", QUICK run" if self.quick else ""))


def load_results(results_dir: str | Path, all_quick: bool = False) -> dict[str, dict[str, Result]]:
    """``{benchmark: {tag: Result}}`` from the ``<benchmark>[-quick]-<tag>.json`` files of a directory.

    The benchmark comes from the file's ``"benchmark"`` field, the tag from the rest of its name
    (after the benchmark, with or without its ``-quick``: ``--out`` may name the file); a
    run is quick where the name ends in ``-quick``, the file says ``"quick": true``, or
    ``all_quick`` (a directory of quick runs). Where a quick and a full run share benchmark and tag,
    the full one is kept.
    """
    out: dict[str, dict[str, Result]] = {}
    for path in sorted(Path(results_dir).glob("*.json")):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        name = data.get("benchmark") if isinstance(data, dict) else None
        if not isinstance(name, str):
            continue
        base = name.removesuffix("-quick")
        prefix = next((f"{n}-" for n in (name, base) if path.stem.startswith(f"{n}-")), None)
        if base not in BENCHMARKS or prefix is None:
            continue
        quick = all_quick or name.endswith("-quick") or data.get("quick") is True
        tag = path.stem[len(prefix):]
        old = out.setdefault(base, {}).get(tag)
        if old is None or (old.quick and not quick):
            out[base][tag] = Result(base, tag, data, str(path), quick)
    return out


# --------------------------------------------------------------------------------------------
# Columns and cells


@dataclass
class Column:
    """A column of ours: a header and the tags it reads, in order of preference."""

    header: str
    tags: tuple[str, ...]
    used: list = field(default_factory=list)

    def get(self, results: dict, benchmark: str) -> Result | None:
        for t in self.tags:
            r = results.get(benchmark, {}).get(t)
            if r is not None:
                if r not in self.used:
                    self.used.append(r)
                return r
        return None


def columns(results: dict) -> list[Column]:
    """This machine's column (tags pocl, host) and one per other tag (a GPU), at least one of them."""
    tags = sorted({t for by_tag in results.values() for t in by_tag if t not in HERE_TAGS})
    cols = [Column("ours, PoCL", HERE_TAGS)]
    cols += [Column(f"ours, {t}", (t,)) for t in tags] or [Column("ours, GPU", ())]
    return cols


def fmt_count(n) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n:,}"


def fmt_seconds(s) -> str:
    if s is None or not math.isfinite(s):
        return NOT_MEASURED
    if s < 1.0:
        return f"{s * 1e3:.3g} ms"
    if s < 120:
        return f"{s:.3g} s"
    if s < 3600:
        return f"{int(s // 60)} min {s % 60:.1f} s"
    return f"{int(s // 3600)} h {s % 3600 / 60:.1f} min"


def fmt_bytes(b) -> str:
    if b is None:
        return NOT_MEASURED
    return f"{b / GIB:.3g} GiB" if b >= GIB else f"{b / MIB:.3g} MiB"


def _quick(r: Result | None, text: str) -> str:
    return f"{text} (quick)" if r is not None and r.quick and text != NOT_MEASURED else text


def _row(results, benchmark: str, col: Column, **match) -> tuple[Result | None, dict | None]:
    r = col.get(results, benchmark)
    if r is None:
        return None, None
    for row in r.rows:
        if all(row.get(k) == v for k, v in match.items()):
            return r, row
    return r, None


def _table(header: list[str], rows: list[list[str]]) -> str:
    esc = [[c.replace("|", "\\|") for c in row] for row in [header] + rows]
    lines = ["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in esc[1:]]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Table 1


def _slices_cells(results, col: Column, name: str) -> dict:
    r, row = _row(results, "slices", col, config=name)
    if row is None:
        return {}
    s = row["seconds"]
    return {"slices": _quick(r, f"{fmt_count(row['slices'])} ({row.get('weave', '?')} weave)"),
            "generation": _quick(r, f"{fmt_seconds(s['total'])} ({fmt_seconds(s['resample'])})"),
            "slices_device": row["device_MiB"] * MIB, "slices_host": row["host_peak_GiB"] * GIB, "result": r}


def _voxelize_cells(results, col: Column, name: str) -> dict:
    """Cells from bench/voxelize.py: its one pass (``single_pass``, the z axis), the three-axis run
    (``seconds``), the voxelizer's device memory estimate, the peak RSS and the accuracy on a crop."""
    r, row = _row(results, "voxelize", col, config=name)
    if row is None:
        return {}
    cells = {"result": r}
    if "skipped" in row:
        for k in ("pass", "three", "grid"):
            cells[k] = _quick(r, f"skipped: {row['skipped']}")
        return cells
    one, t = row.get("single_pass", {}), row.get("seconds", {})
    if "rasterize" in one.get("seconds", {}):
        cells["pass"] = _quick(r, f"{fmt_seconds(one['seconds']['rasterize'])} (rasterization of the "
                                  f"{one.get('axis', '?')} pass; the whole call {fmt_seconds(one['seconds']['total'])})")
    if "rasterize" in t:
        passes = row.get("passes", 3)
        cells["three"] = _quick(r, f"{fmt_seconds(t['total'])} (rasterize {fmt_seconds(t['rasterize'])} = "
                                   f"{fmt_seconds(t['rasterize'] / passes)} a pass; occupancy "
                                   f"{fmt_seconds(t.get('occupancy', math.nan))}, compact "
                                   f"{fmt_seconds(t.get('compact', math.nan))})")
    if row.get("grid"):
        cells["grid"] = _quick(r, f"{'x'.join(map(str, row['grid']))} voxels, {row.get('blocks_kept', '?')} of "
                                  f"{row.get('coarse_cells', '?')} blocks of {row.get('block_size', '?')}^3 kept")
    if row.get("device_bytes") is not None:
        cells["device"] = row["device_bytes"]
    if row.get("host_peak_GiB") is not None:
        cells["host"] = row["host_peak_GiB"] * GIB
    acc = row.get("accuracy")
    if acc:
        cells["accuracy"] = _quick(r, f"IoU {acc['iou']:.3f}, density RMSE {acc['density_rmse']:.3f}, orientation "
                                      f"{acc['orientation_mean_deg']:.1f} deg, outside {100 * acc['outside_fraction']:.2f} %, "
                                      f"holes {acc.get('holes', '?')} (on a crop, vs the swept-volume reference)")
    return cells


def _memory(sl: dict, vx: dict, kind: str) -> str:
    if kind == "device":
        if "device" in vx:
            return _quick(vx["result"], f"{fmt_bytes(vx['device'])} (the voxelizer's estimate of its buffers, "
                                        f"slices included)")
        if "slices_device" in sl:
            return _quick(sl["result"], f"{fmt_bytes(sl['slices_device'])} (slices only; voxelization "
                                        f"{NOT_MEASURED})")
        return NOT_MEASURED
    if "host" in vx:
        return _quick(vx["result"], f"{fmt_bytes(vx['host'])} (peak RSS of the voxelization benchmark)")
    if "slices_host" in sl:
        return _quick(sl["result"], f"{fmt_bytes(sl['slices_host'])} (peak RSS of the slices benchmark)")
    return NOT_MEASURED


def table1(results: dict, cols: list[Column]) -> str:
    header = ["configuration", "quantity", "paper"] + [c.header for c in cols]
    sizes = sorted({row["size"] for by_tag in [results.get("preview", {})] for r in by_tag.values()
                    for row in r.rows if "size" in row}, key=lambda s: [int(v) for v in s.split("x")])
    rows = []
    for name, label, _, per_crossing, view in CONFIGS:
        paper = PAPER_TABLE1[name]
        sl = [_slices_cells(results, c, name) for c in cols]
        vx = [_voxelize_cells(results, c, name) for c in cols]
        first = f"{label} ({name}: {view}, {per_crossing} slices between crossings)"
        rows.append([first, "slices", paper["slices"]] + [s.get("slices", NOT_MEASURED) for s in sl])
        rows.append(["", "CPU memory", paper["cpu"]] + [_memory(s, v, "host") for s, v in zip(sl, vx)])
        rows.append(["", "GPU (device) memory", paper["gpu"]] + [_memory(s, v, "device") for s, v in zip(sl, vx)])
        rows.append(["", "slice generation (yarn sampling)", paper["generation"]]
                    + [s.get("generation", NOT_MEASURED) for s in sl])
        rows.append(["", "grid", "one block, up to 2048 voxels on the longest axis"]
                    + [v.get("grid", NOT_MEASURED) for v in vx])
        rows.append(["", "one voxelization pass", paper["pass"]] + [v.get("pass", NOT_MEASURED) for v in vx])
        rows.append(["", "whole voxelization (3 passes)", "-"] + [v.get("three", NOT_MEASURED) for v in vx])
        rows.append(["", "accuracy of the same run", "-"] + [v.get("accuracy", NOT_MEASURED) for v in vx])
        for size in sizes or ["1920x1080"]:
            cells = []
            for c in cols:
                r, row = _row(results, "preview", c, config=name, size=size)
                if row is None:
                    cells.append(NOT_MEASURED)
                    continue
                cells.append(_quick(r, f"{fmt_seconds(row['seconds']['frame'])} with shadows, "
                                       f"{fmt_seconds(row['frame_no_shadows_s'])} without"))
            rows.append(["", f"one preview frame {size}", paper["pass"]] + cells)
    return _table(header, rows)


# --------------------------------------------------------------------------------------------
# Table 2


def _render_rows(results, col: Column) -> tuple[Result | None, dict]:
    r = col.get(results, "render")
    return r, ({row["layout"]: row for row in r.rows} if r is not None else {})


def _paper_layout(block: int | None) -> str:
    """The paper's Table 2 rows of single blocks (``None``) or of blocks of ``block`` voxels a side,
    with size and render time relative to the same model's single block."""
    dense = {m: (size, t) for m, g, _, size, t in PAPER_TABLE2 if g == 1}
    out = []
    for model, g, b, size, t in PAPER_TABLE2:
        if block is None and g == 1:
            out.append(f"{model} 1/{b}: {size / 1024:.3g} GB, {fmt_seconds(t)}")
        elif block is not None and g > 1 and b == block:
            ds, dt = dense[model]
            out.append(f"{model} {g}/{b}: {size:.4g} MB = {size / ds:.2f}x, {fmt_seconds(t)} = {t / dt:.3f}x")
    return "; ".join(out) or "(not in the paper)"


def table2(results: dict, cols: list[Column]) -> str:
    header = ["layout (ours) / the paper's grid/voxels", "quantity", "paper"] + [c.header for c in cols]
    per_col = [_render_rows(results, c) for c in cols]
    layouts = list(dict.fromkeys(name for _, rows in per_col for name in rows if name != "dense-seed2"))
    rows = []
    if not layouts:
        layouts = ["dense"]
    for name in layouts:
        if name.startswith("auto"):
            label = ("the default: cost-model boxes" if name == "auto" else
                     f"cost-model boxes at {name[len('auto-k'):]} voxels per medium")
            paper = "(not in the paper)"
        else:
            block = None if name == "dense" else int("".join(ch for ch in name if ch.isdigit()) or 0)
            label = ("dense, one block" if name == "dense" else
                     f"bricks of {block}^3, {'merged into boxes' if name.startswith('merged') else 'one cube each'}")
            paper = _paper_layout(block) if not name.startswith("merged") else "(not in the paper)"
        size_cells, time_cells, rel_cells = [], [], []
        for r, by_name in per_col:
            row = by_name.get(name)
            dense = by_name.get("dense")
            if row is None:
                size_cells.append(NOT_MEASURED)
                time_cells.append(NOT_MEASURED)
                rel_cells.append(NOT_MEASURED)
                continue
            size_cells.append(_quick(r, f"{row['vol_MiB']:.4g} MiB .vol, {row['paper_format_MiB']:.4g} MiB in the "
                                        f"paper's 3 B/voxel; {row['media']} media"))
            if "render_s" not in row:
                time_cells.append(row.get("skipped", NOT_MEASURED))
                rel_cells.append(NOT_MEASURED)
                continue
            if row is dense:
                seed2 = by_name.get("dense-seed2", {}).get("psnr_db")
                quality = f"the reference image; another seed: {_db(seed2)} (noise floor)"
            else:
                quality = f"PSNR vs dense {_db(row.get('psnr_db'))}"
            time_cells.append(_quick(r, f"{fmt_seconds(row['render_s'])} (without LLVM compile "
                                        f"~{fmt_seconds(row['steady_render_s'])}), {quality}"))
            if dense is not None and "render_s" in dense and dense is not row:
                rel_cells.append(_quick(r, f"size {row['vol_MiB'] / dense['vol_MiB']:.2f}x, time "
                                           f"{row['render_s'] / dense['render_s']:.3f}x "
                                           f"({row['steady_render_s'] / dense['steady_render_s']:.3f}x without "
                                           f"compile)"))
            else:
                rel_cells.append("1x" if dense is row else NOT_MEASURED)
        rows.append([label, "file size", paper if name == "dense" else ""] + size_cells)
        rows.append(["", "render time", ""] + time_cells)
        rows.append(["", "vs dense (file size, render time)", "1x" if name == "dense" else paper] + rel_cells)
    return _table(header, rows)


def _db(v) -> str:
    if v is None:
        return NOT_MEASURED
    return "identical" if math.isinf(v) else f"{v:.1f} dB"


def render_setup(results: dict, cols: list[Column]) -> list[str]:
    out = []
    for c in cols:
        r = c.get(results, "render")
        if r is None:
            continue
        d = r.data
        g = d.get("grid", {})
        out.append(f"- {c.header}: {'SYNTHETIC ' if g.get('synthetic') else ''}grid {g.get('source', '?')}, "
                   f"shape {g.get('shape')}, image {d.get('image')}, {d.get('spp')} spp, Mitsuba 3 "
                   f"`{d.get('variant')}`")
    return out


# --------------------------------------------------------------------------------------------
# Figure 11


def _throughput(r: Result, method: str) -> dict[int, dict]:
    return {row["n"]: row for row in r.rows if row.get("method") == method and "seconds_best" in row}


def figure11(results: dict, cols: list[Column]) -> str:
    header = ["N (key-value pairs)", "paper"] + [f"{c.header}: {SORT_OURS} vs {SORT_BASELINE}" for c in cols]
    per_col = []
    for c in cols:
        r = c.get(results, "sort")
        per_col.append((r, _throughput(r, SORT_OURS) if r else {}, _throughput(r, SORT_BASELINE) if r else {}))
    sizes = sorted({n for _, ours, base in per_col for n in ours if n in base})
    rows = []
    for i, n in enumerate(sizes or [None]):
        cells = []
        for r, ours, base in per_col:
            if n is None or n not in ours or n not in base:
                cells.append(NOT_MEASURED)
                continue
            a, b = ours[n], base[n]
            ok = "" if a.get("correct", True) else ", WRONG result"
            cells.append(_quick(r, f"{b['seconds_best'] / a['seconds_best']:.3g}x ({a['mkeys_per_s']:.4g} vs "
                                   f"{b['mkeys_per_s']:.4g} Mkeys/s{ok})"))
        rows.append([fmt_count(n) if n else "-", PAPER_SORT if i == 0 else ""] + cells)
    return _table(header, rows)


def sort_peers(results: dict, cols: list[Column]) -> str:
    """clvox's radix sort against the fastest peers of the same run (CUB through torch.sort and
    CuPy on a GPU, numpy's packed 64-bit sort on the host): ours as a share of each."""
    header = ["N (key-value pairs)"] + [c.header for c in cols]
    per_col = [(r, {m: _throughput(r, m) for m in (SORT_OURS, *SORT_PEERS)} if r else {})
               for r in (c.get(results, "sort") for c in cols)]
    sizes = sorted({n for _, by in per_col for m in SORT_PEERS for n in by.get(m, {}) if n in by[SORT_OURS]})
    rows = []
    for n in sizes or [None]:
        cells = []
        for r, by in per_col:
            ours = by.get(SORT_OURS, {}).get(n)
            peers = [(m, by[m][n]) for m in SORT_PEERS if n in by.get(m, {})]
            if ours is None or not peers:
                cells.append(NOT_MEASURED)
                continue
            ok = "" if ours.get("correct", True) else " (WRONG result)"
            cells.append(_quick(r, f"{ours['mkeys_per_s']:.4g} Mkeys/s{ok}: " + ", ".join(
                f"{100 * ours['mkeys_per_s'] / row['mkeys_per_s']:.0f} % of {m} ({row['mkeys_per_s']:.4g})"
                for m, row in peers)))
        rows.append([fmt_count(n) if n else "-"] + cells)
    return _table(header, rows)


def sort_share(results: dict, cols: list[Column]) -> str:
    """The sort stage's share of a preview frame (the paper: "negligible" after its GPU sort)."""
    header = ["preview case", "paper"] + [c.header for c in cols]
    per_col = [c.get(results, "preview") for c in cols]
    cases = list(dict.fromkeys((row["config"], row["size"]) for r in per_col if r for row in r.rows))
    rows = []
    for i, (cfg, size) in enumerate(cases or [("-", "-")]):
        cells = []
        for r in per_col:
            row = next((x for x in (r.rows if r else []) if (x["config"], x["size"]) == (cfg, size)), None)
            if row is None:
                cells.append(NOT_MEASURED)
                continue
            s = row["seconds"]
            cells.append(_quick(r, f"{fmt_seconds(s['sort'])} of {fmt_seconds(s['frame'])} "
                                   f"({100 * s['sort'] / s['frame']:.1f} %, sort={row.get('sort', '?')})"))
        rows.append([f"{cfg} {size}", "negligible" if i == 0 else ""] + cells)
    return _table(header, rows)


# --------------------------------------------------------------------------------------------
# The page


def build_tables(results: dict[str, dict[str, Result]]) -> str:
    """The markdown of ``paper.md`` from loaded results (:func:`load_results`): pure, no I/O."""
    cols = columns(results)
    parts = [
        "# The paper's tables beside ours",
        "",
        "Regenerated by `python bench/paper.py` from the results files listed at the end; "
        f"\"{NOT_MEASURED}\" where none holds the figure. The paper's machine: {PAPER_MACHINE}.",
        "",
        "## Table 1: statistics and voxelization performance",
        "",
        "The paper: a single-block grid, up to 2048 voxels on the longest axis. Slice generation is "
        "ours from the scene to slices on the host (bench/slices.py: layout, upload, resampling and frame "
        "kernels, download), in brackets the resampling kernel alone; the paper's bracket is its yarn "
        "sampling. One voxelization pass is bench/voxelize.py's rasterization of the pass along the cloth's "
        "normal (a call with axes=\"z\"; in brackets the whole call), beside its three-axis run and that run's "
        "accuracy; "
        "a preview frame is bench/preview.py's whole frame (distances, sorts, binning, compositing, "
        "shadow pass). CPU memory is the benchmark process's peak resident set (ru_maxrss: in a run of "
        "several configurations, the largest so far).",
        "",
        table1(results, cols),
        "",
        "## Table 2: grid layout against file size and render time",
        "",
        "The paper: Mitsuba 0.6 renders of its shirt and snag at 1024x768 (grid = blocks per axis, voxels = "
        "a block's side). Ours: bench/render.py, Mitsuba 3, the same grid exported in each layout "
        "(ratios against our own dense export of the same run).",
        "",
        table2(results, cols),
        "",
        *render_setup(results, cols),
        "",
        "## Figure 11: the sort's speed-up",
        "",
        f"The paper compares its CUDA sort (Thrust) with std::sort on the CPU. Ours: bench/sort.py, "
        f"`{SORT_OURS}` (clvox.sort on device arrays) against `{SORT_BASELINE}` (np.argsort plus the "
        f"gather of keys and values), float32 keys with uint32 values; speed-up = numpy's best time / ours.",
        "",
        figure11(results, cols),
        "",
        f"`{SORT_OURS}` against the fastest sorts of the same run (torch.sort, CuPy: CUB's radix sort on "
        "the GPU, plus a gather of the values; numpy-packed: np.sort of (key << 32 | value) as uint64):",
        "",
        sort_peers(results, cols),
        "",
        "The sort's share of a preview frame (bench/preview.py, stage `sort`: depth and tile sorts):",
        "",
        sort_share(results, cols),
        "",
        "## Sources",
        "",
    ]
    for c in cols:
        parts.append(f"- {c.header}: " + ("no results files" if not c.used else ""))
        parts += [f"  - {r.benchmark}: {r.source()}" for r in c.used]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------------------------
# Running the missing measurements


def bench_commands(quick: bool) -> dict[str, list[str]]:
    """Per benchmark, its arguments for a run on PoCL, full or quick (quick: the first paper
    configuration, small, or the benchmark's own ``--quick``)."""
    if quick:
        return {"slices": ["--configs", "far-low", "--repeat", "1"],
                "voxelize": ["--configs", "far-low", "--longest", "256", "--crop", "32", "--supersample", "2"],
                "preview": ["--configs", "far-low", "--sizes", "320x180", "--repeat", "1"],
                "render": ["--quick"], "sort": ["--quick"]}
    full = {name: [] for name in BENCHMARKS}
    full["voxelize"] = ["--configs", "far-low", "far-high", "close-low"]  # close-high (35.2M) on a GPU
    return full


def run_missing(results_dir: Path, quick: bool, device: str | None, only: list[str] | None) -> None:
    from _common import device_tag

    from clvox.cl import get_runtime

    tag = device_tag(get_runtime(device))
    have = load_results(results_dir)
    for name, extra in bench_commands(quick).items():
        if only and name not in only:
            continue
        script = ROOT / "bench" / f"{name}.py"
        run_tag = "host" if name == "render" else tag
        if run_tag in have.get(name, {}) and (quick or not have[name][run_tag].quick):
            print(f"{name}: {have[name][run_tag].path} exists, not rerun")
            continue
        if not script.exists():
            print(f"{name}: {script.relative_to(ROOT)} does not exist here: {NOT_MEASURED}")
            continue
        cmd = [sys.executable, str(script), *extra, "--out", str(results_dir / f"{name}-{run_tag}.json")]
        if device and name != "render":
            cmd += ["--device", device]
        if name == "render":
            cmd += ["--images", str(results_dir / "render")]
        print("$", " ".join(cmd), flush=True)
        done = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if done.returncode:
            print(f"{name}: exit status {done.returncode}; its figures stay {NOT_MEASURED}")


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", help="directory of the results files (default bench/results, "
                                     "with --quick bench/results/quick)")
    p.add_argument("--run", action="store_true", help="first run the benchmarks whose results this machine lacks")
    p.add_argument("--quick", action="store_true", help="with --run: small sizes (a check, not a measurement)")
    p.add_argument("--only", nargs="+", choices=BENCHMARKS, help="with --run: only these benchmarks")
    p.add_argument("--device", default=None, help="with --run: OpenCL device spec (default as clvox picks)")
    p.add_argument("--out", help="markdown path (default <results>/paper.md)")
    args = p.parse_args()
    results_dir = Path(args.results) if args.results else RESULTS / "quick" if args.quick else RESULTS
    results_dir.mkdir(parents=True, exist_ok=True)
    if args.run:
        run_missing(results_dir, args.quick, args.device, args.only)
    text = build_tables(load_results(results_dir, all_quick=args.quick))
    out = Path(args.out) if args.out else results_dir / "paper.md"
    from clvox.files import atomic_path

    with atomic_path(out) as tmp:
        tmp.write_text(text)
    print(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
