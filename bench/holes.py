"""Which slice spacing leaves no holes? The experiment behind clvox.plan's spacing rule.

    python bench/holes.py [--device SPEC] [--quick]

A straight yarn (disc profile, clvox.voxelize's default settings) is voxelized at voxel size
h = 1 with slices ``ratio * h`` apart (``spacing=`` lets voxelize take the ones it would refuse), for yarn directions from axis-aligned to the main diagonal, radii of 1.5 to 8 voxels and
three sub-voxel offsets of the yarn. A bent yarn (a closed loop of bend radius 4 or 2 yarn radii,
rising and falling out of its plane) adds the fanning of slices on the outside of a bend. A
*hole* is a voxel whose centre lies inside the yarn's core (distance to the centerline at most
radius - h, away from the ends) that no fragment hit. Per ratio the script prints the holes
found (count and fraction of core voxels) and the largest hole-free ratio over all cases;
docs/planning.md holds the result.
"""
from __future__ import annotations

import numpy as np

from _common import Timer, parser, write_results

import clvox
from clvox.cl import get_runtime

DIRECTIONS = {  # name: unit direction of the yarn
    "x": (1.0, 0.0, 0.0),
    "xy 22.5": (np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0),
    "xy 45": (np.sqrt(0.5), np.sqrt(0.5), 0.0),
    "xz 30": (np.cos(np.pi / 6), 0.0, np.sin(np.pi / 6)),
    "xyz": (np.sqrt(1 / 3),) * 3,
    "skew": (0.83, 0.49, 0.27),
}
RATIOS = (0.35, 0.45, 0.5, 0.55, 0.577, 0.6, 0.7, 0.75, 0.8, 0.9, 1.0, 1.25, 1.5)
RADII = (1.5, 3.0, 8.0)  # voxels
BENDS = (4.0, 2.0)  # bend radii of the bent yarn, in yarn radii
OFFSETS = ((0.0, 0.0, 0.0), (0.31, 0.17, 0.43), (0.5, 0.5, 0.5))  # voxels


def straight(direction, radius: float, offset, length_radii: float = 10.0) -> clvox.Scene:
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    half = 0.5 * length_radii * radius
    p0 = np.asarray(offset) - half * d
    return clvox.Scene([np.stack([p0, p0 + 2 * half * d])], radius=radius, profile=clvox.SliceProfile.disc(64))


def bent(radius: float, offset, bend_radii: float = 4.0) -> clvox.Scene:
    big = bend_radii * radius
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    pts = np.stack([big * np.cos(t), big * np.sin(t), 0.4 * big * np.sin(2 * t)], axis=1) + np.asarray(offset)
    return clvox.Scene([pts], radius=radius, closed=True, profile=clvox.SliceProfile.disc(64))


def core_mask(scene: clvox.Scene, spec, step: float = 0.2):
    """Voxels whose centre is within radius - h of the centerline, away from open ends.

    The distance is taken to points ``step`` voxels apart along the Catmull-Rom centerline (an
    overestimate by at most ``step``^2 / 8 / (radius - h): the core is, if anything, too small).
    """
    from clvox.resampling.common import catmull_rom, segment_quads

    quads, _ = segment_quads(scene)
    r, h = float(scene.radius[0]), spec.voxel_size
    fine = catmull_rom(quads, np.broadcast_to(np.linspace(0, 1, 64), (len(quads), 64)))
    seg_len = np.linalg.norm(np.diff(fine, axis=1), axis=2).sum(axis=1)
    k = max(2, int(np.ceil(seg_len.max() / (step * h))))
    line = catmull_rom(quads, np.broadcast_to(np.arange(k) / k, (len(quads), k))).reshape(-1, 3)
    nx, ny, nz = spec.shape
    dist = np.full((nz, ny, nx), np.inf)
    reach = int(np.ceil(r / h)) + 1
    for p in line:
        i, j, kk = np.floor((p - spec.lo) / h).astype(int)
        sl = tuple(slice(max(0, c - reach), min(n, c + reach + 1)) for c, n in ((kk, nz), (j, ny), (i, nx)))
        zs, ys, xs = (spec.lo[a] + (np.arange(s.start, s.stop) + 0.5) * h for a, s in zip((2, 1, 0), sl))
        d2 = (zs[:, None, None] - p[2]) ** 2 + (ys[None, :, None] - p[1]) ** 2 + (xs[None, None, :] - p[0]) ** 2
        dist[sl] = np.minimum(dist[sl], np.sqrt(d2))
    core = dist <= r - h
    if not scene.closed[0]:
        a, b = scene.points[0], scene.points[-1]
        d = (b - a) / np.linalg.norm(b - a)
        x, y, z = spec.voxel_centers()
        s = ((z[:, None, None] - a[2]) * d[2] + (y[None, :, None] - a[1]) * d[1] + (x[None, None, :] - a[0]) * d[0])
        core &= (s > r + h) & (s < np.linalg.norm(b - a) - r - h)
    return core


def holes(scene: clvox.Scene, ratio: float, rt) -> tuple[int, int]:
    h = 1.0
    slices = clvox.make_slices(scene, spacing=ratio * h, device=rt)
    grid = clvox.voxelize(slices, h, block_size=16, spacing=ratio * h, device=rt)  # holes on purpose
    hits = grid.dense("hits")
    core = core_mask(scene, grid.spec)
    return int(np.count_nonzero(core & (hits == 0))), int(np.count_nonzero(core))


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--quick", action="store_true", help="fewer cases (a smoke run)")
    args = p.parse_args()
    rt = get_runtime(args.device)
    print(f"device: {rt.name}")
    directions = dict(list(DIRECTIONS.items())[:3]) if args.quick else DIRECTIONS
    radii = RADII[:2] if args.quick else RADII
    offsets = OFFSETS[:2] if args.quick else OFFSETS
    ratios = RATIOS[1::2] if args.quick else RATIOS
    cases = [(f"straight {n}", r, o, straight(d, r, o)) for n, d in directions.items() for r in radii
             for o in offsets]
    cases += [(f"bent {b:g}r", r, o, bent(r, o, b)) for b in BENDS for r in radii for o in offsets[:1]]
    rows = []
    with Timer() as total:
        for ratio in ratios:
            found = core = 0
            by_case: dict = {}
            for name, r, o, scene in cases:
                n, c = holes(scene, ratio, rt)
                found, core = found + n, core + c
                if n:
                    key = f"{name} r={r:g}h"
                    by_case[key] = by_case.get(key, 0) + n
            rows.append({"ratio": ratio, "holes": found, "core_voxels": core, "holes_by_case": by_case})
            worst = ", ".join(f"{k}: {v}" for k, v in sorted(by_case.items(), key=lambda kv: -kv[1])[:3])
            print(f"spacing/voxel {ratio:5.3f}: {found:6d} holes in {core:8d} core voxels ({100 * found / core:.3f} %)"
                  + (f"  worst: {worst}" if worst else ""))
    clean = [r["ratio"] for r in rows if r["holes"] == 0]
    limit = max((r for r in clean if all(q["holes"] == 0 for q in rows if q["ratio"] <= r)), default=None)
    print(f"largest hole-free spacing/voxel ratio: {limit}  ({len(cases)} cases per ratio, {total.seconds:.1f} s)")
    write_results("holes", rt, {"cases": len(cases), "rows": rows, "largest_hole_free_ratio": limit,
                                "quick": args.quick, "seconds": total.seconds}, args.out)


if __name__ == "__main__":
    main()
