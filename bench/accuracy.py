"""How close are the voxelizer's defaults to the true yarn? Analytic tubes and Mitsuba's own curves as judges.

    python bench/accuracy.py [--device SPEC] [--quick] [--density MODE] [--no-mitsuba] [--baseline DIR]

Table 1 (analytic tubes, :mod:`clvox.evaluation.tubes`, numpy only, 8^3 points per voxel): straight
yarns of radius 1.5, 3 and 6 voxels tilted 0-89 degrees from the x axis (towards a direction 35
degrees out of the xy plane, from an origin off the voxel lattice) and rings of bend radius 3 and 6
yarn radii (about a generic axis), each voxelized by ``clvox.voxelize(scene, 1.0)`` with its
defaults (or ``--density``). Per case: IoU at half density, mass ratio (grid / tube, away from the
ends), the furthest a written voxel lies outside the tube and how many lie more than 1.5 voxels
out, holes in the core, the fiber direction's error (mean and p95, degrees), and the seconds the
run took (slices + voxelization, on the device; the judge's time is not counted).

Table 2 (Mitsuba 3, :mod:`clvox.evaluation.curves`): a small plain weave rendered as Mitsuba's
``bsplinecurve`` shapes (the same Catmull-Rom centrelines, converted exactly) and as the exported
volume from the same camera, at a half and a third of a pixel's footprint: coverage IoU away from
the yarn ends, the mean edge offset in pixels and the background left between the yarns against
the curves'; then the floor of that comparison, a straight yarn voxelized by clvox and as its
exact fill fractions, exported and judged the same way; with the voxelization's and the renders'
seconds. Mitsuba runs in this process (``scalar_rgb``).

``--baseline DIR`` (a checkout of an earlier clvox, e.g. ``git archive main | tar -x -C DIR``)
measures the same tables with that clvox's voxelizer in a child process of the same run (the
judges, :mod:`clvox.evaluation.tubes` and :mod:`clvox.evaluation.curves`, are this tree's, loaded
into it where it lacks them) and stores them under ``"baseline"``: the before/after of
docs/accuracy.md.

Results: ``bench/results/accuracy-<device>.json``. docs/accuracy.md holds the figures.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _common import ROOT, Timer, parser, write_results

import clvox
from clvox.cl import get_runtime

RADII = (1.5, 3.0, 6.0)  # voxels
ANGLES = (0, 15, 30, 45, 60, 75, 89)  # degrees from the x axis
BENDS = (3.0, 6.0)  # ring bend radius / yarn radius
AZIMUTH = math.radians(35.0)  # the plane the straight yarns tilt in, about the x axis
OFFSET = np.array([0.137, 0.291, 0.419])  # voxels: off the lattice
RING_AXIS = (0.3, 0.5, 0.81)
AUTO_BUDGET = 16 << 20  # bytes: voxelize(scene, None, memory_budget=...) of a yarn of radius 1 (world units)


def judge_module(name: str):
    """``clvox.evaluation.<name>`` of the clvox imported or, where it has none (an earlier tree under
    ``--baseline``), this tree's file loaded into that clvox's package."""
    full = f"clvox.evaluation.{name}"
    try:
        return importlib.import_module(full)
    except ModuleNotFoundError:
        spec = importlib.util.spec_from_file_location(full, ROOT / "clvox" / "evaluation" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[full] = mod
        spec.loader.exec_module(mod)
        return mod


tubes_judge = judge_module("tubes")
Tube, judge, reference = tubes_judge.Tube, tubes_judge.judge, tubes_judge.reference


def baseline(directory: str, args) -> dict:
    """This script's payload with the clvox of ``directory`` (a child process: that clvox is imported
    before this tree's can be)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "baseline.json"
        argv = [str(Path(__file__).resolve()), "--out", str(out)] + (["--device", args.device] if args.device else []) \
            + (["--quick"] if args.quick else []) + (["--no-mitsuba"] if args.no_mitsuba else []) \
            + (["--density", args.density] if args.density else [])
        code = (f"import sys; sys.path[:0] = [{str(Path(directory).resolve())!r}, {str(Path(__file__).parent)!r}]; "
                f"import clvox, runpy; sys.argv = {argv!r}; runpy.run_path(sys.argv[0], run_name='__main__')")
        print(f"\nbaseline: clvox of {directory}")
        subprocess.run([sys.executable, "-c", code], check=True)
        data = json.loads(out.read_text())
    return {"clvox": str(Path(directory).resolve()), **{k: data[k] for k in ("machine", "settings", "tubes", "mitsuba")
                                                       if k in data}}


def tubes(quick: bool):
    radii = (1.5, 3.0) if quick else RADII
    angles = (0, 45, 89) if quick else ANGLES
    for r in radii:
        length = 10.0 * r + 20.0
        for a in angles:
            t = math.radians(a)
            d = np.array([math.cos(t), math.sin(t) * math.cos(AZIMUTH), math.sin(t) * math.sin(AZIMUTH)])
            yield f"r{r:g} straight {a:d} deg", Tube.segment(OFFSET, OFFSET + length * d, r)
        for b in (BENDS[:1] if quick else BENDS):
            yield f"r{r:g} ring R={b:g}r", Tube.ring(OFFSET, RING_AXIS, b * r, r)


def run_case(tube: Tube, rt, kw: dict, voxel_size: float | None = 1.0) -> dict:
    """clvox.voxelize of the tube's Scene (``voxel_size`` None: sized by ``kw``'s memory_budget),
    judged at the grid's voxel size; ``seconds``: the second of two runs (the first builds the
    programs)."""
    pts, closed = tube.centreline()
    scene = clvox.Scene([pts], radius=tube.radius, closed=closed)
    clvox.voxelize(scene, voxel_size, device=rt, **kw)  # warm-up: programs built, pools made
    with Timer() as t:
        g = clvox.voxelize(scene, voxel_size, device=rt, **kw)
    spec = g.spec
    ref = reference(tube, spec.origin, spec.voxel_size, spec.shape)
    fig = judge(tube, spec.origin, spec.voxel_size, spec.shape, g.dense("density"), g.dense("hits"),
                g.dense("moments"), ref=ref)
    fig.update(seconds=t.seconds, slices=int(g.meta["slices"]), density_mode=g.meta["density_mode"],
               voxel_size=float(spec.voxel_size))
    return fig


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer cases, smaller renders: a check that the script works")
    p.add_argument("--density", default=None, help="density mode to voxelize with (default: voxelize's)")
    p.add_argument("--no-mitsuba", action="store_true", help="skip table 2")
    p.add_argument("--baseline", metavar="DIR", help="also measure the clvox checkout in DIR (same tables, same run)")
    args = p.parse_args()
    rt = get_runtime(args.device)
    kw = {} if args.density is None else {"density": args.density}
    print(f"device: {rt.name}")
    print(f"{'case':26s} {'IoU':>6s} {'mass':>6s} {'out max':>7s} {'>1.5':>5s} {'holes':>10s} "
          f"{'dir mean':>8s} {'p95':>6s} {'seconds':>8s}")
    rows = []
    cases = [(name, tube, 1.0, kw) for name, tube in tubes(args.quick)]
    auto = Tube.segment(OFFSET * 0.1, OFFSET * 0.1 + np.array([4.0, 2.5, 1.5]), 1.0)
    cases.append(("r1 world, auto size 16 MiB", auto, None, dict(kw, memory_budget=AUTO_BUDGET)))
    for name, tube, h, case_kw in cases:
        f = run_case(tube, rt, case_kw, h)
        rows.append({"case": name, "kind": tube.kind, "radius": tube.radius, **f})
        print(f"{name:26s} {f['iou']:6.3f} {f['mass_ratio']:6.3f} {f['outside_max']:7.2f} {f['outside']:5d} "
              f"{f['holes']:4d}/{f['core']:<5d} {f['direction_mean_deg']:8.2f} {f['direction_p95_deg']:6.2f} "
              f"{f['seconds']:8.3f}")
    payload = {"settings": kw or "voxelize defaults", "tubes": rows}
    if not args.no_mitsuba:
        import mitsuba as mi

        curves = judge_module("curves")
        mi.set_variant("scalar_rgb")
        spp = 16 if args.quick else 64
        print(f"\n{'Mitsuba judge':28s} {'vox/px':>6s} {'IoU':>6s} {'edge px':>8s} {'gaps':>6s} "
              f"{'voxelize s':>10s} {'render s':>9s}")
        payload["mitsuba"] = []
        for f in curves.weave_figures(spp=spp, device=rt, **kw) + curves.floor_figures(spp=spp, device=rt, **kw):
            payload["mitsuba"].append(f)
            print(f"{f['scene']:28s} {f['voxels_per_footprint']:6d} {f['iou']:6.3f} {f['edge_offset_px']:8.3f} "
                  f"{f['gap_ratio']:6.3f} {f['seconds_voxelize']:10.3f} {f['seconds_render']:9.2f}")
    if args.baseline:
        payload["baseline"] = baseline(args.baseline, args)
    write_results("accuracy", rt, payload, args.out)


if __name__ == "__main__":
    main()
