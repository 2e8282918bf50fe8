"""bench/paper.py's table builder on small fake results files (the benchmarks themselves are not run)."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture(scope="module")
def paper():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("bench_paper", BENCH / "paper.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(BENCH))


def machine(device="Portable Computing Language / pthread", git="abc1234"):
    return {"host": "vm", "cores": 2, "git": git, "date": "2026-01-01 00:00:00", "device": device}


def slices_row(config="far-low", n=2_498_048, total=0.75, resample=0.125):
    return {"config": config, "slices": n, "weave": "224x224", "samples_per_crossing": 25,
            "seconds": {"layout": 0.05, "upload": 0.01, "resample": resample, "frames": 0.2, "download": 0.3,
                        "total": total},
            "device_MiB": 152.5, "host_peak_GiB": 0.5}


def preview_row(config="far-low", size="1920x1080", frame=0.25, sort=0.02):
    return {"config": config, "size": size, "sort": "radix",
            "seconds": {"distances": 0.01, "sort": sort, "binning": 0.01, "compositing": 0.1, "shadows": 0.1,
                        "frame": frame},
            "frame_no_shadows_s": frame / 2}


def voxelize_row(config="far-low", skipped=None):
    if skipped:
        return {"config": config, "slices": 1, "skipped": skipped}
    return {"config": config, "slices": 2_498_048, "block_size": 64, "passes": 3, "grid": [2048, 2048, 40],
            "voxels_longest_axis": 2048, "blocks_kept": 900, "coarse_cells": 1024,
            "single_pass": {"axis": "z", "seconds": {"rasterize": 0.0625, "total": 0.5}},
            "seconds": {"occupancy": 0.25, "rasterize": 0.375, "finalize": 0.1, "compact": 0.2, "total": 1.5},
            "device_bytes": 3 * 2**30, "host_peak_GiB": 4.0,
            "accuracy": {"iou": 0.9, "density_rmse": 0.25, "orientation_mean_deg": 4.0, "outside_fraction": 0.001,
                         "holes": 0}}


def sort_rows(n, ours_s, numpy_s):
    return [{"method": "clvox-radix", "n": n, "seconds_best": ours_s, "mkeys_per_s": n / ours_s / 1e6,
             "correct": True},
            {"method": "numpy-argsort", "n": n, "seconds_best": numpy_s, "mkeys_per_s": n / numpy_s / 1e6,
             "correct": True},
            {"method": "numpy-stable", "n": n, "seconds_best": numpy_s * 2, "mkeys_per_s": 1.0, "correct": True}]


def render_rows():
    def row(layout, media, vol, render, steady):
        return {"layout": layout, "media": media, "bricks_occupied": media, "brick_size": 32, "vol_MiB": vol,
                "paper_format_MiB": vol / 4, "export_s": 1.0, "render_s": render, "first_pass_s": render / 4,
                "steady_render_s": steady, "psnr_db": {"dense": None, "dense-seed2": 45.0}.get(layout, 40.0)}

    return [row("dense", 1, 400.0, 100.0, 80.0), row("dense-seed2", 1, 400.0, 101.0, 81.0),
            row("bricks32", 50, 100.0, 25.0, 20.0),
            {"layout": "merged64", "media": 5000, "vol_MiB": 90.0, "paper_format_MiB": 20.0,
             "skipped": "5000 media > --max-media 2000"}]


def write(d: Path, name: str, benchmark: str, payload: dict, device=None):
    data = {"benchmark": benchmark, "machine": machine(device) if device else machine(), **payload}
    (d / name).write_text(json.dumps(data))


@pytest.fixture
def results(tmp_path):
    write(tmp_path, "slices-pocl.json", "slices", {"rows": [slices_row()]})
    write(tmp_path, "slices-h100-80gb-hbm3.json", "slices",
          {"rows": [slices_row(total=0.0625, resample=0.001953125),
                    slices_row("close-high", 35_200_000, total=0.5, resample=0.03125)]}, device="NVIDIA H100")
    write(tmp_path, "preview-pocl.json", "preview", {"rows": [preview_row(frame=2.5, sort=0.5)]})
    write(tmp_path, "voxelize-pocl.json", "voxelize",
          {"quick": False, "rows": [voxelize_row(), voxelize_row("far-high", skipped="needs 20 GiB")]})
    write(tmp_path, "sort-pocl.json", "sort", {"rows": sort_rows(1 << 20, 0.05, 0.1)})
    write(tmp_path, "sort-h100-80gb-hbm3.json", "sort", {"rows": sort_rows(1 << 20, 0.001, 0.1)},
          device="NVIDIA H100")
    write(tmp_path, "render-host.json", "render", {"rows": render_rows(), "grid": {"synthetic": True}})
    write(tmp_path, "render-quick-host.json", "render-quick", {"rows": [], "quick": True})
    write(tmp_path, "sort-quick-pocl.json", "sort-quick", {"rows": sort_rows(4096, 1.0, 1.0)})
    write(tmp_path, "render-h100-80gb-hbm3.json", "render-quick", {"rows": render_rows()[:1], "quick": True})
    (tmp_path / "notes.json").write_text(json.dumps({"benchmark": "other", "rows": []}))
    (tmp_path / "broken.json").write_text("{")
    return tmp_path


def table(text: str, heading: str) -> list[list[str]]:
    """The rows (cells) of the first markdown table after ``heading``."""
    body = text.split(heading, 1)[1]
    lines = [ln for ln in body.splitlines() if ln.startswith("|")]
    block = []
    for ln in body.splitlines()[body.splitlines().index(lines[0]):]:
        if not ln.startswith("|"):
            break
        block.append([c.strip() for c in ln.strip("|").split(" | ")])
    return [block[0]] + block[2:]


def cell(rows, first_col_contains, quantity, column):
    header = rows[0]
    j = header.index(column)
    group = None
    for r in rows[1:]:
        if r[0]:
            group = r[0]
        if first_col_contains in group and r[1] == quantity:
            return r[j]
    raise KeyError((first_col_contains, quantity))


def test_load_results_names_tags_and_prefers_full_runs(paper, results):
    got = paper.load_results(results)
    assert set(got) == {"slices", "voxelize", "preview", "sort", "render"}
    assert set(got["slices"]) == {"pocl", "h100-80gb-hbm3"}
    assert set(got["render"]) == {"host", "h100-80gb-hbm3"}
    assert got["render"]["h100-80gb-hbm3"].quick
    assert not got["render"]["host"].quick and not got["sort"]["pocl"].quick
    assert got["sort"]["pocl"].rows[0]["n"] == 1 << 20


def test_quick_results_are_used_and_marked_when_alone(paper, results):
    (results / "sort-pocl.json").unlink()
    got = paper.load_results(results)
    assert got["sort"]["pocl"].quick
    rows = table(paper.build_tables(got), "## Figure 11")
    assert rows[1][0] == "4,096" and rows[1][2].endswith("(quick)")
    assert all(r.quick for by_tag in paper.load_results(results, all_quick=True).values() for r in by_tag.values())


def test_columns_one_per_gpu_tag_and_a_gpu_placeholder(paper, results):
    got = paper.load_results(results)
    assert [c.header for c in paper.columns(got)] == ["ours, PoCL", "ours, h100-80gb-hbm3"]
    only_here = {k: {t: r for t, r in v.items() if t in paper.HERE_TAGS} for k, v in got.items()}
    cols = paper.columns(only_here)
    assert [c.header for c in cols] == ["ours, PoCL", "ours, GPU"]
    rows = table(paper.build_tables(only_here), "## Table 1")
    assert all(r[-1] == paper.NOT_MEASURED for r in rows[1:])


def test_table1_figures_in_their_columns_and_nothing_invented(paper, results):
    text = paper.build_tables(paper.load_results(results))
    rows = table(text, "## Table 1")
    here, gpu = "ours, PoCL", "ours, h100-80gb-hbm3"
    assert rows[0][:3] == ["configuration", "quantity", "paper"]
    assert cell(rows, "far-low", "slices", "paper") == "2.5M"
    assert cell(rows, "far-low", "slices", here).startswith("2.50M")
    assert cell(rows, "far-low", "slice generation (yarn sampling)", here) == "750 ms (125 ms)"
    assert cell(rows, "far-low", "slice generation (yarn sampling)", gpu) == "62.5 ms (1.95 ms)"
    assert cell(rows, "close-high", "slices", gpu).startswith("35.20M")
    assert cell(rows, "close-high", "slices", here) == paper.NOT_MEASURED
    assert cell(rows, "far-low", "GPU (device) memory", gpu).startswith("152 MiB (slices only")
    assert cell(rows, "far-low", "GPU (device) memory", here).startswith("3 GiB (the voxelizer's estimate")
    assert cell(rows, "far-low", "CPU memory", here).startswith("4 GiB (peak RSS of the voxelization")
    assert cell(rows, "far-low", "one voxelization pass", here).startswith("62.5 ms (rasterization of the z pass")
    assert cell(rows, "far-low", "whole voxelization (3 passes)", here).startswith("1.5 s (rasterize 375 ms = 125 ms")
    assert cell(rows, "far-low", "grid", here).startswith("2048x2048x40 voxels, 900 of 1024 blocks of 64^3")
    assert cell(rows, "far-low", "accuracy of the same run", here).startswith("IoU 0.900, density RMSE 0.250")
    assert cell(rows, "far-high", "one voxelization pass", here) == "skipped: needs 20 GiB"
    assert cell(rows, "far-low", "one voxelization pass", gpu) == paper.NOT_MEASURED
    assert cell(rows, "far-low", "one preview frame 1920x1080", here) == "2.5 s with shadows, 1.25 s without"
    assert cell(rows, "far-low", "one preview frame 1920x1080", gpu) == paper.NOT_MEASURED
    for name in ("far-high", "close-low"):
        for q in ("slices", "slice generation (yarn sampling)", "accuracy of the same run"):
            assert cell(rows, name, q, here) == paper.NOT_MEASURED
            assert cell(rows, name, q, gpu) == paper.NOT_MEASURED
    assert cell(rows, "close-high", "one voxelization pass", "paper") == "400ms"


def test_table2_ratios_against_the_dense_layout_of_the_same_run(paper, results):
    rows = table(paper.build_tables(paper.load_results(results)), "## Table 2")
    here, gpu = "ours, PoCL", "ours, h100-80gb-hbm3"
    rel = cell(rows, "bricks of 32", "vs dense (file size, render time)", here)
    assert rel == "size 0.25x, time 0.250x (0.250x without compile)"
    assert "Shirt 128/32: 554 MB = 0.36x" in cell(rows, "bricks of 32", "vs dense (file size, render time)", "paper")
    assert cell(rows, "dense", "render time", here) == ("100 s (without LLVM compile ~80 s), the reference image; "
                                                        "another seed: 45.0 dB (noise floor)")
    assert cell(rows, "bricks of 64", "render time", here) == "5000 media > --max-media 2000"
    assert cell(rows, "bricks of 32", "render time", gpu) == paper.NOT_MEASURED
    assert not any("seed2" in r[0] for r in rows)


def test_sort_peers_share_of_the_same_run(paper, results):
    write(results, "sort-h100-80gb-hbm3.json", "sort", device="NVIDIA H100", payload={"rows": [
        {"method": "clvox-radix", "n": 1 << 24, "seconds_best": 2.0, "mkeys_per_s": 9000.0, "correct": True},
        {"method": "torch-sort", "n": 1 << 24, "seconds_best": 1.5, "mkeys_per_s": 12000.0, "correct": True}]})
    rows = table(paper.build_tables(paper.load_results(results)), "against the fastest sorts")
    assert rows[0][1:] == ["ours, PoCL", "ours, h100-80gb-hbm3"]
    assert rows[1] == ["16.78M", "not measured", "9000 Mkeys/s: 75 % of torch-sort (1.2e+04)"]


def test_figure11_speedup_is_numpy_time_over_ours(paper, results):
    rows = table(paper.build_tables(paper.load_results(results)), "## Figure 11")
    assert rows[1][0] == "1.05M"
    assert rows[1][2].startswith("2x (")
    assert rows[1][3].startswith("100x (")
    share = table(paper.build_tables(paper.load_results(results)), "share of a preview frame")
    assert share[1][2].startswith("500 ms of 2.5 s (20.0 %")


def test_empty_results_give_only_not_measured(paper, tmp_path):
    text = paper.build_tables(paper.load_results(tmp_path))
    for heading in ("## Table 1", "## Table 2", "## Figure 11"):
        rows = table(text, heading)
        assert all(c == paper.NOT_MEASURED for r in rows[1:] for c in r[3 if heading != "## Figure 11" else 2:])
    assert "no results files" in text


def test_sources_name_every_file_used(paper, results):
    text = paper.build_tables(paper.load_results(results))
    sources = text.split("## Sources", 1)[1]
    for name in ("slices-pocl.json", "slices-h100-80gb-hbm3.json", "preview-pocl.json", "sort-pocl.json",
                 "render-host.json", "voxelize-pocl.json"):
        assert name in sources
    assert "render-quick-host.json" not in sources
