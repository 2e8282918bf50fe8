"""Accuracy of a voxelization against the swept-volume reference (clvox/evaluation/swept.py, docs/accuracy.md).

``compare_to_reference(grid, reference)`` looks at the voxels of the reference's box (a crop of
the grid, or all of it; the two must share the voxel size and voxel boundaries). A voxel is
*occupied* in the grid where a fragment hit it (``hits > 0``) and *true* where some of the
reference's points in it carry fibers (``support > 0``). The figures (a dict of plain numbers):

``iou``                  |occupied and true| / |occupied or true|; ``recall`` = |both| / |true|,
                         ``precision`` = |both| / |occupied|; also ``voxels_grid``, ``voxels_true``,
                         ``voxels_both``, ``missed`` (true, not occupied) and ``extra`` (occupied,
                         not true: near the surface, or outside, below).
``volume_iou``           the IoU of the occupied voxels, taken as full cubes, and the true volume
                         (continuous): sum of ``support`` over occupied voxels / (sum of ``support``
                         + sum of 1 - ``support`` over occupied voxels). Unlike ``iou`` it hardly
                         counts voxels the yarn merely grazes; a voxelization that writes exactly
                         the voxels more than half inside scores highest.
``density_rmse``         RMS of grid density minus the reference's voxel-mean density over the
                         voxels occupied or true: the error in fiber volume fraction, what a renderer
                         sees. "last" and "max" keep one hit's density and so read high at the
                         surface and in the gaps between fibers, by design (paper section 3.5);
                         ``density_bias`` is the mean signed difference.
``density_error``        the error against what the composition mode estimates, over voxels occupied
                         and true, weighted by the reference's ``support`` (a voxel the yarn barely
                         touches counts little): for "mean", grid density minus the mean density of
                         the voxel's fibered part (``density / support``); for "last" and "max", the
                         distance of the grid density from [``density_min``, ``density_max``], the
                         densities the yarn takes inside the voxel (0 when the kept hit is one of
                         them); for "coverage", grid density minus the reference's voxel mean (the
                         fiber volume fraction it estimates).
``orientation_mean_deg`` sign-free angle between the grid's and the reference's principal fiber
``orientation_p95_deg``  directions (acos |a . b|) over voxels occupied and true, weighted by the
                         reference density: mean and 95th percentile. Ill-defined where a voxel
                         holds fibers of several directions (a crossing, a voxel wider than the
                         twist's pitch): there the principal direction of either can swing by up to
                         90 degrees for a small change, and the next figure is the one to read.
``orientation_moments_deg`` the same voxels and weights, the distance of the second-moment matrices
                         M = mean w w^T as an angle: asin(min(1, |M_grid - M_ref|_F / sqrt(2))),
                         which is the angle between a and b when each voxel holds one direction,
                         and 0 when two voxels hold the same mixture of directions.
``outside``              voxels occupied farther than the tolerance band from the true volume: their
``outside_fraction``     centre lies more than (sqrt(3)/2 + ``tolerance``) voxels from the yarns'
                         support tube (``clearance``), i.e. no point of the voxel comes within
                         ``tolerance`` voxels of it. Fraction of the occupied voxels.
``holes``                voxels of the core left empty: the core is the voxels whose every reference
``holes_fraction``       point carries fibers (``support == 1``) and whose 6 neighbours' do too (so
                         a voxel on the surface, where a profile texel can straddle it, does not
                         count); ``core_voxels``; fraction of the core.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types.grid import GridSpec, SparseGrid, principal_direction
from ..types.raster import DENSITY_MODES
from ..voxelizer.common import HOLE_FREE_RATIO
from .swept import CLEARANCE_REACH, SweptVolume

DEFAULT_TOLERANCE = 0.5  # voxels: the band around the true volume where a written voxel is not "outside"
#: Slice spacing / voxel size that leaves no hole in any direction, with a margin (docs/accuracy.md):
#: the limit is max_i |d_i| (d the unit yarn direction), 1/sqrt(3) = 0.577 in the worst direction.
#: clvox.voxelize refuses slices further apart (clvox.voxelizer.HOLE_FREE_RATIO).
SAFE_SPACING_RATIO = HOLE_FREE_RATIO


def hole_free_spacing(voxel_size: float, direction=None, bend: float = 0.0) -> float:
    """The largest slice spacing (world units) that leaves no hole in a yarn's core (docs/accuracy.md).

    A pass along axis i writes, per pixel, one voxel per slice at the slice's depth; consecutive
    slices lie spacing / |d_i| apart along that axis, so the pass leaves no voxel between them
    when spacing <= voxel_size |d_i|, and the best pass decides: voxel_size * max_i |d_i|, which
    is voxel_size / sqrt(3) for the worst ``direction`` (None). ``bend``: curvature times radius
    at the tightest bend; slices fan out by 1 + bend on its outer side, and the limit shrinks by that.
    """
    if direction is None:
        best = 1.0 / np.sqrt(3.0)
    else:
        d = np.asarray(direction, dtype=np.float64)
        best = float(np.max(np.abs(d)) / np.linalg.norm(d))
    return float(voxel_size) * best / (1.0 + max(0.0, float(bend)))


def compare_to_reference(grid: SparseGrid, reference: SweptVolume, *, tolerance: float = DEFAULT_TOLERANCE,
                         density_mode: str | None = None) -> dict:
    """Accuracy figures of ``grid`` against ``reference`` (module docstring) over the reference's box.

    ``tolerance``: width (voxels, at most CLEARANCE_REACH - sqrt(3)/2) of the band around the true
    volume inside which written voxels are not counted as outside. ``density_mode``: the grid's
    composition ("coverage", "last", "max", "mean"; default ``grid.meta["density_mode"]``, else "max").
    """
    if not isinstance(reference, SweptVolume):
        raise InputError(f"reference must be a clvox.evaluation.swept.SweptVolume, got {type(reference).__name__}")
    mode = density_mode or grid.meta.get("density_mode", "max")
    if mode not in DENSITY_MODES:
        raise InputError(f"density_mode must be one of {', '.join(DENSITY_MODES)}, got {mode!r}")
    most = CLEARANCE_REACH - np.sqrt(3.0) / 2
    if not (np.isfinite(tolerance) and 0 <= tolerance <= most):
        raise InputError(f"tolerance must be a number of voxels in [0, {most:.2f}] (the reference's clearance "
                         f"reaches {CLEARANCE_REACH:g} voxels beyond the yarns), got {tolerance!r}")
    win = grid_window(grid, reference.spec, ("density", "hits", "moments"))
    h = reference.spec.voxel_size
    occ = win["hits"] > 0
    true = reference.support > 0
    both, either = occ & true, occ | true
    n_occ, n_true, n_both, n_either = (int(m.sum()) for m in (occ, true, both, either))
    d = win["density"].astype(np.float64)
    rd = reference.density.astype(np.float64)
    diff = (d - rd)[either]
    out = {
        "density_mode": mode, "supersample": reference.supersample, "tolerance_voxels": float(tolerance),
        "voxels_grid": n_occ, "voxels_true": n_true, "voxels_both": n_both,
        "missed": int((true & ~occ).sum()), "extra": int((occ & ~true).sum()),
        "iou": n_both / n_either if n_either else 1.0,
        "recall": n_both / n_true if n_true else 1.0, "precision": n_both / n_occ if n_occ else 1.0,
        "volume_iou": _volume_iou(occ, reference.support),
        "density_rmse": float(np.sqrt(np.mean(diff**2))) if diff.size else 0.0,
        "density_bias": float(diff.mean()) if diff.size else 0.0,
    }
    w = reference.support[both].astype(np.float64)
    if n_both:
        db = d[both]
        if mode == "mean":
            err = db - rd[both] / w
        elif mode == "coverage":
            err = db - rd[both]
        else:
            err = np.maximum(reference.density_min[both] - db, 0) + np.maximum(db - reference.density_max[both], 0)
        out["density_error"] = float(np.sqrt(np.sum(w * err**2) / np.sum(w)))
    else:
        out["density_error"] = 0.0
    out.update(_orientation(win["moments"], reference, both))
    band = (np.sqrt(3.0) / 2 + tolerance) * h
    outside = occ & (reference.clearance > band)
    core = _core(reference.support)
    holes = core & ~occ
    out.update({"outside": int(outside.sum()), "outside_fraction": int(outside.sum()) / max(1, n_occ),
                "core_voxels": int(core.sum()), "holes": int(holes.sum()),
                "holes_fraction": int(holes.sum()) / max(1, int(core.sum()))})
    return out


def _core(support: np.ndarray) -> np.ndarray:
    """Voxels filled with fibers at every reference point, and so are their 6 neighbours (one voxel
    in from the surface, where the profile's texels and the voxels straddle each other)."""
    full = support >= 1.0
    core = full.copy()
    core[0], core[-1], core[:, 0], core[:, -1], core[:, :, 0], core[:, :, -1] = (False,) * 6
    for axis in range(3):
        core &= np.roll(full, 1, axis) & np.roll(full, -1, axis)
    return core


def _volume_iou(occ: np.ndarray, support: np.ndarray) -> float:
    s = support.astype(np.float64)
    inside = float(s[occ].sum())
    union = float(s.sum()) + float((1.0 - s[occ]).sum())
    return inside / union if union > 0 else 1.0


def _orientation(moments: np.ndarray, reference: SweptVolume, both: np.ndarray) -> dict:
    mg = moments[both]
    mr = reference.moments[both]
    ok = np.any(mg != 0, axis=1) & np.any(mr != 0, axis=1)
    if not ok.any():
        return {"orientation_mean_deg": 0.0, "orientation_p95_deg": 0.0, "orientation_moments_deg": 0.0}
    a, b = principal_direction(mg[ok]), principal_direction(mr[ok])
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0)))
    w = reference.density[both][ok].astype(np.float64)
    if w.sum() <= 0:
        w = np.ones_like(w)
    order = np.argsort(ang)
    cum = np.cumsum(w[order])
    p95 = float(ang[order][min(len(ang) - 1, int(np.searchsorted(cum, 0.95 * cum[-1])))])
    dm = mg[ok].astype(np.float64) - mr[ok]
    frob = np.sqrt(np.sum(dm[:, :3] ** 2, axis=1) + 2 * np.sum(dm[:, 3:] ** 2, axis=1))
    mom = np.degrees(np.arcsin(np.minimum(1.0, frob / np.sqrt(2.0))))
    return {"orientation_mean_deg": float(np.sum(w * ang) / w.sum()), "orientation_p95_deg": p95,
            "orientation_moments_deg": float(np.sum(w * mom) / w.sum())}


def grid_window(grid: SparseGrid, spec, fields=("density", "hits", "moments")) -> dict:
    """Dense arrays [k, j, i(, c)] of ``grid``'s fields over the box of ``spec`` (a GridSpec with the
    grid's voxel size, its origin on the grid's voxel boundaries); voxels outside the grid or in
    empty blocks are 0."""
    g = grid.spec
    h = g.voxel_size
    if not np.isclose(spec.voxel_size, h, rtol=1e-9, atol=0):
        raise InputError(f"the reference's voxel size {spec.voxel_size:g} differs from the grid's {h:g}")
    off = (np.asarray(spec.origin) - np.asarray(g.origin)) / h
    lo = np.rint(off).astype(np.int64)
    if not np.allclose(off, lo, rtol=0, atol=1e-6):
        raise InputError(f"the reference's origin {spec.origin} is not on the grid's voxel boundaries "
                         f"(grid origin {g.origin}, voxel size {h:g})")
    shape = np.asarray(spec.shape, dtype=np.int64)
    hi = lo + shape
    b = g.block_size
    out = {}
    for name in fields:
        pool = grid.fields[name]
        out[name] = np.zeros(tuple(shape[::-1]) + pool.shape[4:], pool.dtype)
    b_lo = np.maximum(lo, 0) // b
    b_hi = (np.minimum(hi, np.asarray(g.shape)) - 1) // b
    if np.any(b_hi < b_lo):
        return out
    table = grid.page_table[b_lo[2]:b_hi[2] + 1, b_lo[1]:b_hi[1] + 1, b_lo[0]:b_hi[0] + 1]
    for bz, by, bx in np.argwhere(table >= 0):
        blk = int(table[bz, by, bx])
        base = (np.array([bx, by, bz]) + b_lo) * b
        v0 = np.maximum(base, lo)
        v1 = np.minimum(base + b, hi)
        src = tuple(slice(int(v0[a] - base[a]), int(v1[a] - base[a])) for a in (2, 1, 0))
        dst = tuple(slice(int(v0[a] - lo[a]), int(v1[a] - lo[a])) for a in (2, 1, 0))
        for name in fields:
            out[name][dst] = grid.fields[name][blk][src]
    return out


# --------------------------------------------------------------------------------------------
# The scenes of the stability matrix (tests/evaluation/test_accuracy_matrix.py, docs/accuracy.md)

MATRIX_VOXEL = 1.0
MATRIX_SHAPE = (64, 64, 64)
_CENTRE = np.array([32.3, 32.4, 32.6])  # off the voxel lattice: no exact ties
_T1 = float(np.tan(np.radians(1.0)))
_RANDOM = (0.83, -0.35, 0.44)
MATRIX_SCENES = {
    "axis": "straight yarn along x, radius 3 voxels",
    "axis+1": "1 degree off the x axis: slices nearly edge-on to the y and z passes (paper Fig. 7)",
    "xy45": "45 degrees in the xy plane: slices exactly edge-on to the z pass",
    "xy45+1": "45 degrees in xy, 1 degree out of the plane: slices nearly edge-on to the z pass",
    "diag": "along the body diagonal (1, 1, 1)",
    "random": "a generic direction (0.83, -0.35, 0.44), radius 3",
    "r0.3": "radius 0.3 voxels (sub-voxel), generic direction",
    "r0.6": "radius 0.6 voxels, generic direction",
    "r0.6-xy45": "radius 0.6 voxels at 45 degrees in xy",
    "r0.6-diag": "radius 0.6 voxels along the body diagonal",
    "r0.6-twisted": "radius 0.6 voxels, fibers at 45 degrees at the surface (twist 1/radius), three-ply profile",
    "r1": "radius 1 voxel, generic direction",
    "r8": "radius 8 voxels, generic direction",
    "r20": "radius 20 voxels, 6 degrees off the x axis, 20 voxels long",
    "hairpin": "a hairpin of radius 3 whose legs are 2.2 radii apart (curvature radius about the yarn radius)",
    "corner": "a right-angle corner through one control point, radius 3",
    "circle": "a closed loop of radius 14, radius 3",
    "plies": "radius 4, generic direction, a three-ply profile with fibers and gaps (density modes)",
}


def matrix_spec(block_size: int = 16) -> GridSpec:
    """The grid of every matrix scene: 64^3 voxels of size 1 from the origin."""
    return GridSpec((0.0, 0.0, 0.0), MATRIX_VOXEL, MATRIX_SHAPE, block_size)


def matrix_supersample(name: str) -> int:
    """Reference points per voxel and axis for a matrix scene (fewer for thick yarns: their
    surface voxels are a small share, and the reference's cost grows with the volume)."""
    return {"r8": 3, "r20": 2}.get(name, 4)


def matrix_scene(name: str):
    """One scene of :data:`MATRIX_SCENES` (world units = voxels of :func:`matrix_spec`)."""
    from ..types.profile import SliceProfile
    from ..types.scene import Scene

    disc = SliceProfile.disc(32)

    def straight(direction, radius=3.0, length=40.0, twist=None, profile=disc):
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        pts = _CENTRE + np.linspace(-length / 2, length / 2, 5)[:, None] * d
        return Scene([pts], radius=radius, twist=0.3 / max(radius, 1.0) if twist is None else twist, profile=profile)

    c = _CENTRE
    if name not in MATRIX_SCENES:
        raise InputError(f"no matrix scene {name!r}; scenes: {', '.join(MATRIX_SCENES)}")
    if name == "axis":
        return straight((1, 0, 0))
    if name == "axis+1":
        return straight((1, _T1, _T1))
    if name == "xy45":
        return straight((1, 1, 0))
    if name == "xy45+1":
        return straight((1, 1, np.sqrt(2) * _T1))
    if name == "diag":
        return straight((1, 1, 1))
    if name == "random":
        return straight(_RANDOM)
    if name == "r0.6-twisted":
        return straight(_RANDOM, radius=0.6, twist=1 / 0.6, profile=SliceProfile.plies(3, 20, res=32, seed=1))
    if name.startswith("r0.6-"):
        return straight((1, 1, 0) if name.endswith("xy45") else (1, 1, 1), radius=0.6)
    if name.startswith("r") and name[1:].replace(".", "").isdigit():
        r = float(name[1:])
        if r >= 10:
            return straight((1, 0.1, 0.05), radius=r, length=20.0)
        return straight(_RANDOM, radius=r)
    if name == "plies":
        return straight(_RANDOM, radius=4.0, profile=SliceProfile.plies(3, 20, res=32, seed=1))
    r = 3.0
    if name == "hairpin":
        g = 1.1 * r
        pts = [c + (-18, -g, 0), c + (8, -g, 0), c + (8 + g, 0, 0), c + (8, g, 0), c + (-18, g, 0)]
        return Scene([np.array(pts)], radius=r, twist=0.1, profile=disc)
    if name == "corner":
        pts = [c + (-18, -14, 0), c + (10, -14, 0), c + (10, 14, 3)]
        return Scene([np.array(pts)], radius=r, twist=0.1, profile=disc)
    a = np.linspace(0, 2 * np.pi, 9)[:-1]  # circle
    pts = c + np.stack([14 * np.cos(a), 12.6 * np.sin(a), 5.6 * np.sin(a)], 1)
    return Scene([pts], radius=r, twist=0.1, profile=disc, closed=True)
