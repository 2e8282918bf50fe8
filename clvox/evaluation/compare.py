"""Agreement between two voxelizations of the same grid (e.g. the OpenCL and the GL build).

``compare(a, b)`` looks at every voxel of the union of both grids' allocated blocks (voxels of
blocks neither grid allocated are empty in both and agree). Occupancy means at least one hit
(``SparseGrid.pool("occupied")``). For voxels occupied in both it measures how much the fields
differ: density, albedo, the hit count (float32 grids), and the principal fiber direction as a
sign-free angle (fibers are lines: the angle between directions d1, d2 is acos |d1 . d2|, in
degrees).

Where occupancy differs, each differing voxel is classified: with ``slices`` given, by the
geometry of the slices that pass within a voxel of its centre --
  ``edge-on``     one of them is nearly parallel to a pass axis (|forward . axis| < 0.1 but not 0:
                  its projection along that axis is a sliver, whose interpolated world positions
                  are ill-conditioned, paper Fig. 7);
  ``quad edge``   the voxel centre lies within a voxel of the border of one of their quads
                  (coverage of edge pixels, fill-rule ties, centroid rules);
  ``other``       neither (e.g. a depth coordinate rounding across a voxel face);
  ``no slice``    no slice passes within a voxel (extrapolated pixel centres of ``center``
                  interpolation with MSAA land fragments off the slice);
without slices, by whether the voxel lies on the surface of the occupied region (``surface``:
a 6-neighbour is empty in both grids) or inside it (``interior``).

``output_files(folder)`` reads an output folder of ``clvox prep`` for a byte-for-byte comparison
of two runs (e.g. in-process against a cluster's workers): every file but prep.json's timings.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types.grid import SparseGrid


@dataclass
class Comparison:
    """The figures of :func:`compare` (see the module docstring); ``str()`` gives a short report."""

    shape: tuple
    voxels_compared: int
    occupied_a: int
    occupied_b: int
    occupied_both: int
    agreement: float              # fraction of the grid's voxels whose occupancy agrees
    iou: float                    # |A and B| / |A or B| (1 when both are empty)
    same_page_table: bool
    density_max_diff: float       # over voxels occupied in either (0 where empty)
    density_mean_diff: float      # over voxels occupied in either
    density_identical: float      # fraction of voxels occupied in both with bit-equal density
    albedo_max_diff: float        # over voxels occupied in both, any channel
    hits_identical: float         # fraction of voxels occupied in both with the same hit count
    angle_mean_deg: float         # principal fiber direction, voxels occupied in both
    angle_p99_deg: float
    angle_max_deg: float
    differing: dict = field(default_factory=dict)  # class -> count of voxels whose occupancy differs
    names: tuple = ("a", "b")

    @property
    def only_a(self) -> int:
        return self.occupied_a - self.occupied_both

    @property
    def only_b(self) -> int:
        return self.occupied_b - self.occupied_both

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "names"}
        d.update(only_a=self.only_a, only_b=self.only_b, names=list(self.names), shape=list(self.shape))
        return d

    def report(self) -> str:
        a, b = self.names
        nx, ny, nz = self.shape
        lines = [
            f"grid {nx}x{ny}x{nz}: {self.occupied_a} voxels occupied in {a}, {self.occupied_b} in {b}, "
            f"{self.occupied_both} in both",
            f"occupancy agreement {100 * self.agreement:.4f}% of the grid, IoU {100 * self.iou:.3f}% "
            f"({self.only_a} only in {a}, {self.only_b} only in {b}); page tables "
            f"{'identical' if self.same_page_table else 'differ'}",
            f"density: max |diff| {self.density_max_diff:.4g}, mean |diff| {self.density_mean_diff:.3g} "
            f"(over voxels occupied in either); bit-equal in {100 * self.density_identical:.2f}% of shared voxels",
            f"albedo max |diff| {self.albedo_max_diff:.3g}; hit counts equal in {100 * self.hits_identical:.2f}%",
            f"fiber direction angle (sign-free): mean {self.angle_mean_deg:.3g} deg, 99th percentile "
            f"{self.angle_p99_deg:.3g} deg, max {self.angle_max_deg:.3g} deg",
        ]
        if self.differing:
            lines.append("voxels whose occupancy differs: " +
                         ", ".join(f"{k} {v}" for k, v in self.differing.items()))
        return "\n".join(lines)

    __str__ = report


def compare(a: SparseGrid, b: SparseGrid, slices=None, names=("a", "b")) -> Comparison:
    """Compare two grids of the same geometry (origin, voxel size, shape); ``slices`` (the
    :class:`clvox.Slices` both were made from), if given, classifies voxels whose occupancy differs."""
    sa, sb = a.spec, b.spec
    if not (np.allclose(sa.origin, sb.origin, rtol=0, atol=1e-6 * sa.voxel_size)
            and np.isclose(sa.voxel_size, sb.voxel_size, rtol=1e-9) and sa.shape == sb.shape):
        raise InputError(f"compare needs grids of the same origin, voxel size and shape; got {sa} and {sb}")
    same_table = sa.block_size == sb.block_size and np.array_equal(a.page_table, b.page_table)
    va, vb, ijk = _aligned(a, b)
    occ_a, occ_b = va["occupied"], vb["occupied"]
    both = occ_a & occ_b
    either = occ_a | occ_b
    n_a, n_b, n_both = int(occ_a.sum()), int(occ_b.sum()), int(both.sum())
    n_either = int(either.sum())
    n_grid = int(np.prod(sa.shape, dtype=np.int64))
    n_diff = n_either - n_both
    da, db = va["density"], vb["density"]
    ddiff = np.abs(da.astype(np.float64) - db)[either]
    if n_both:
        alb = float(np.abs(va["albedo"][both].astype(np.float64) - vb["albedo"][both]).max()) \
            if "albedo" in va and "albedo" in vb else float("nan")
        dens_same = float(np.mean(da[both].view(np.uint32) == db[both].view(np.uint32)))
        hits_same = float(np.mean(va["hits"][both] == vb["hits"][both])) if "hits" in va and "hits" in vb \
            else float("nan")
        if "orientation" in va and "orientation" in vb:
            oa, ob = va["orientation"][both], vb["orientation"][both]
            ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(oa * ob, axis=-1)), 0.0, 1.0)))
            ang_stats = float(ang.mean()), float(np.percentile(ang, 99)), float(ang.max())
        else:
            ang_stats = (float("nan"),) * 3
    else:
        alb, dens_same, hits_same, ang_stats = 0.0, 1.0, 1.0, (0.0, 0.0, 0.0)
    diff_mask = either & ~both
    classes = _classify(ijk[diff_mask], sa, slices, ijk[either]) if n_diff else {}
    return Comparison(
        shape=tuple(sa.shape), voxels_compared=len(either), occupied_a=n_a, occupied_b=n_b, occupied_both=n_both,
        agreement=1.0 - n_diff / max(1, n_grid), iou=n_both / n_either if n_either else 1.0,
        same_page_table=bool(same_table), density_max_diff=float(ddiff.max()) if ddiff.size else 0.0,
        density_mean_diff=float(ddiff.mean()) if ddiff.size else 0.0, density_identical=dens_same,
        albedo_max_diff=alb, hits_identical=hits_same, angle_mean_deg=ang_stats[0], angle_p99_deg=ang_stats[1],
        angle_max_deg=ang_stats[2], differing=classes, names=tuple(names))


def _read(g: SparseGrid) -> tuple:
    """The fields compared: the stored ones, occupancy and (with moments) orientation."""
    return g.field_names + ("occupied",) + (("orientation",) if "moments" in g.field_names else ())


def _aligned(a: SparseGrid, b: SparseGrid):
    """Field values of both grids over the voxels of the union of their allocated blocks, as
    flat arrays in the same order, and those voxels' (i, j, k) indices (inside the grid only)."""
    if a.block_size != b.block_size:
        return _aligned_dense(a, b)
    pa, pb = a.page_table, b.page_table
    cells = np.flatnonzero((pa.reshape(-1) >= 0) | (pb.reshape(-1) >= 0))
    bsz = a.block_size
    cz, cy, cx = pa.shape
    bz, by, bx = cells // (cy * cx), (cells // cx) % cy, cells % cx
    k, j, i = np.meshgrid(np.arange(bsz), np.arange(bsz), np.arange(bsz), indexing="ij")
    ijk = np.stack([bx[:, None, None, None] * bsz + i, by[:, None, None, None] * bsz + j,
                    bz[:, None, None, None] * bsz + k], axis=-1).reshape(-1, 3)
    inside = np.all(ijk < np.asarray(a.shape), axis=1)

    def values(g: SparseGrid) -> dict:
        idx = g.page_table.reshape(-1)[cells]
        ok = idx >= 0
        out = {}
        for name in _read(g):
            pool = g.pool(name, idx[ok])
            arr = np.zeros((len(cells),) + pool.shape[1:], pool.dtype)
            arr[ok] = pool
            out[name] = arr.reshape((-1,) + pool.shape[4:])[inside]
        return out

    return values(a), values(b), ijk[inside]


def _aligned_dense(a: SparseGrid, b: SparseGrid):
    nx, ny, nz = a.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    ijk = np.stack([i, j, k], axis=-1).reshape(-1, 3)

    def values(g: SparseGrid) -> dict:
        return {name: (d := g.dense(name)).reshape((nx * ny * nz,) + d.shape[3:]) for name in _read(g)}

    return values(a), values(b), ijk


def _classify(diff_ijk: np.ndarray, spec, slices, occupied_ijk: np.ndarray) -> dict:
    if slices is None:
        return _classify_surface(diff_ijk, occupied_ijk, spec.shape)
    h = spec.voxel_size
    pts = spec.lo + (diff_ijk + 0.5) * h
    c, f, r = slices.centers.astype(np.float64), slices.frames.astype(np.float64), slices.radius.astype(np.float64)
    counts = {"edge-on": 0, "quad edge": 0, "other": 0, "no slice": 0}
    reach = h * np.sqrt(3.0) / 2
    for start in range(0, len(pts), 256):
        p = pts[start:start + 256]
        d = p[:, None, :] - c[None, :, :]                   # (P, N, 3)
        x = np.einsum("pnk,nk->pn", d, f[:, 0])
        y = np.einsum("pnk,nk->pn", d, f[:, 1])
        z = np.einsum("pnk,nk->pn", d, f[:, 2])
        near = (np.abs(z) <= reach) & (np.abs(x) <= r + h) & (np.abs(y) <= r + h)
        fwd = np.abs(f[:, 2])
        grazing = np.any((fwd < 0.1) & (fwd > 0), axis=1)   # (N,)
        border = (np.abs(np.abs(x) - r) <= h) | (np.abs(np.abs(y) - r) <= h)
        for q in range(len(p)):
            sel = near[q]
            if not sel.any():
                counts["no slice"] += 1
            elif np.any(grazing[sel]):
                counts["edge-on"] += 1
            elif np.any(border[q, sel]):
                counts["quad edge"] += 1
            else:
                counts["other"] += 1
    return {k: v for k, v in counts.items() if v}


def _classify_surface(diff_ijk: np.ndarray, occupied_ijk: np.ndarray, shape) -> dict:
    """Count differing voxels with a 6-neighbour empty in both grids (surface) and the rest."""
    nx, ny, _ = shape

    def lin(v):
        return (v[:, 2] * ny + v[:, 1]) * nx + v[:, 0]

    occ = np.sort(lin(occupied_ijk))
    surface = np.zeros(len(diff_ijk), bool)
    for axis in range(3):
        for step in (-1, 1):
            n = diff_ijk.copy()
            n[:, axis] += step
            outside = (n[:, axis] < 0) | (n[:, axis] >= shape[axis])
            surface |= outside | ~np.isin(lin(n), occ)
    out = {"surface": int(surface.sum()), "interior": int((~surface).sum())}
    return {k: v for k, v in out.items() if v}


def output_files(folder: Path) -> dict:
    """Every file under ``folder`` (relative path -> bytes), each prep.json without its timings
    (``seconds``, ``total_seconds``) and with sorted keys."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "prep.json":
                d = json.loads(data)
                d.pop("seconds"), d.pop("total_seconds")
                data = json.dumps(d, sort_keys=True).encode()
            out[str(p.relative_to(folder))] = data
    return out
