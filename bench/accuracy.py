"""How close are the voxelizer's defaults to the true yarn? Analytic tubes and Mitsuba's own curves as judges.

    python bench/accuracy.py [--device SPEC] [--quick] [--density MODE] [--no-mitsuba]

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

Results: ``bench/results/accuracy-<device>.json``. docs/accuracy.md holds the figures.
"""
from __future__ import annotations

import math

import numpy as np

from _common import Timer, parser, write_results

import clvox
from clvox.cl import get_runtime
from clvox.evaluation.tubes import Tube, judge, reference

RADII = (1.5, 3.0, 6.0)  # voxels
ANGLES = (0, 15, 30, 45, 60, 75, 89)  # degrees from the x axis
BENDS = (3.0, 6.0)  # ring bend radius / yarn radius
AZIMUTH = math.radians(35.0)  # the plane the straight yarns tilt in, about the x axis
OFFSET = np.array([0.137, 0.291, 0.419])  # voxels: off the lattice
RING_AXIS = (0.3, 0.5, 0.81)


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


def run_case(tube: Tube, rt, kw: dict) -> dict:
    pts, closed = tube.centreline()
    scene = clvox.Scene([pts], radius=tube.radius, closed=closed)
    clvox.voxelize(scene, 1.0, device=rt, **kw)  # warm-up: programs built, pools made
    with Timer() as t:
        g = clvox.voxelize(scene, 1.0, device=rt, **kw)
    spec = g.spec
    ref = reference(tube, spec.origin, spec.voxel_size, spec.shape)
    fig = judge(tube, spec.origin, spec.voxel_size, spec.shape, g.dense("density"), g.dense("hits"),
                g.dense("moments"), ref=ref)
    fig.update(seconds=t.seconds, slices=int(g.meta["slices"]), density_mode=g.meta["density_mode"])
    return fig


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer cases, smaller renders: a check that the script works")
    p.add_argument("--density", default=None, help="density mode to voxelize with (default: voxelize's)")
    p.add_argument("--no-mitsuba", action="store_true", help="skip table 2")
    args = p.parse_args()
    rt = get_runtime(args.device)
    kw = {} if args.density is None else {"density": args.density}
    print(f"device: {rt.name}")
    print(f"{'case':24s} {'IoU':>6s} {'mass':>6s} {'out max':>7s} {'>1.5':>5s} {'holes':>9s} "
          f"{'dir mean':>8s} {'p95':>6s} {'seconds':>8s}")
    rows = []
    for name, tube in tubes(args.quick):
        f = run_case(tube, rt, kw)
        rows.append({"case": name, "kind": tube.kind, "radius": tube.radius, **f})
        print(f"{name:24s} {f['iou']:6.3f} {f['mass_ratio']:6.3f} {f['outside_max']:7.2f} {f['outside']:5d} "
              f"{f['holes']:4d}/{f['core']:<4d} {f['direction_mean_deg']:8.2f} {f['direction_p95_deg']:6.2f} "
              f"{f['seconds']:8.3f}")
    payload = {"settings": kw or "voxelize defaults", "tubes": rows}
    if not args.no_mitsuba:
        import mitsuba as mi

        from clvox.evaluation import curves

        mi.set_variant("scalar_rgb")
        spp = 16 if args.quick else 64
        print(f"\n{'Mitsuba judge':28s} {'vox/px':>6s} {'IoU':>6s} {'edge px':>8s} {'gaps':>6s} "
              f"{'voxelize s':>10s} {'render s':>9s}")
        payload["mitsuba"] = []
        for f in curves.weave_figures(spp=spp, device=rt, **kw) + curves.floor_figures(spp=spp, device=rt, **kw):
            payload["mitsuba"].append(f)
            print(f"{f['scene']:28s} {f['voxels_per_footprint']:6d} {f['iou']:6.3f} {f['edge_offset_px']:8.3f} "
                  f"{f['gap_ratio']:6.3f} {f['seconds_voxelize']:10.3f} {f['seconds_render']:9.2f}")
    write_results("accuracy", rt, payload, args.out)


if __name__ == "__main__":
    main()
