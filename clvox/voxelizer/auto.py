"""The grid of a voxelization when the caller leaves choices open: the block size of least
memory (``block_size=None``) and the finest voxel size that fits a memory budget
(``voxel_size=None``), each trial one occupancy run."""
from __future__ import annotations

import math

import numpy as np

from ..checks import fmt_bytes
from ..errors import InputError, MemoryBudgetError
from ..types.grid import GridSpec
from .common import MAX_RASTER, SLICE_BYTES, check_limits, memory_estimate

BLOCK_SIZES = (8, 16, 32, 64)


def grid_spec(engine, lo, hi, pad: int, h: float, block_size: int | None) -> GridSpec:
    """The grid of voxel size h over [lo, hi]; ``block_size=None``: the block size of least memory."""
    if block_size is None:
        specs = [GridSpec.from_bounds(lo, hi, h, b, pad) for b in BLOCK_SIZES]
        return min(specs, key=lambda s: (engine.memory(s, engine.count_blocks(s)).total, -s.block_size))
    return GridSpec.from_bounds(lo, hi, h, block_size, pad)


def auto_spec(engine, lo, hi, pad: int, block_size: int | None, budget: int, max_radius: float,
              finest: float | None = None) -> GridSpec:
    """The finest voxel size (and block size, if ``block_size`` is None) that fits ``budget``, and
    is at least ``finest`` (world units) if given (``max_radius``: the slices' largest radius,
    world units).

    Each trial is one occupancy run (blocks allocated -> bytes). Per block size: a bracket
    [fits, does not fit] of voxel sizes is found from a dense-grid guess by factors of 4, then
    narrowed to 1 % by a secant step on log(bytes) against log(voxel size), kept at least a tenth
    of the bracket away from its ends (bytes are a step function of the voxel size, not strictly
    monotonic, so the result is the finest fitting size found, typically in 6-10 trials).
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    extent = np.maximum(hi - lo, 1e-12 * max(1.0, float(np.max(np.abs(hi)))))
    best = None
    for b in sorted(BLOCK_SIZES if block_size is None else (block_size,), reverse=True):
        tried = {}

        def need(h: float) -> float:
            """Bytes needed at voxel size h (inf where the grid is invalid or over a device limit)."""
            if h not in tried:
                if finest is not None and h < finest:
                    tried[h] = (math.inf, None)
                    return math.inf
                try:
                    spec = GridSpec.from_bounds(lo, hi, h, b, pad)
                    check_limits(spec, len(engine.slices), max_radius, engine.settings)
                except InputError:
                    tried[h] = (math.inf, None)
                    return math.inf
                est = engine.memory(spec, 0)
                if engine.within(est, budget):
                    est = engine.memory(spec, engine.count_blocks(spec))
                tried[h] = (est.total if engine.within(est, budget) or est.total > budget else math.inf, spec)
            return tried[h][0]

        per_voxel = memory_estimate(GridSpec((0, 0, 0), 1.0, (1, 1, 1), b), 1, 0, engine.settings).parts["block pool"]
        h = float(np.cbrt(np.prod(extent) * per_voxel / b**3 / budget))
        h = max(h, float(np.max(extent)) / MAX_RASTER, finest or 0.0)
        h_fit = h_fail = None
        for _ in range(40):
            if need(h) <= budget:
                h_fit = h
                if h_fail is not None:
                    break
                h /= 4.0
            else:
                h_fail = h
                if h_fit is not None:
                    break
                h *= 4.0
        if h_fit is None:
            continue
        if h_fail is None:
            h_fail = h_fit / 4.0
        while h_fit / h_fail > 1.01:
            n_fit, n_fail = need(h_fit), need(h_fail)
            lf, lg = math.log(h_fail), math.log(h_fit)
            t = 0.5
            if math.isfinite(n_fail) and n_fail > n_fit > 0:
                # log(bytes) linear in log(h) through both ends: where does it meet the budget?
                t = (math.log(n_fail) - math.log(budget)) / (math.log(n_fail) - math.log(n_fit))
            t = min(0.9, max(0.1, t))
            mid = math.exp(lf + t * (lg - lf))
            if need(mid) <= budget:
                h_fit = mid
            else:
                h_fail = mid
        spec_fit = tried[h_fit][1]
        if best is None or spec_fit.voxel_size < best.voxel_size:
            best = spec_fit
    if best is None:
        raise MemoryBudgetError(f"no voxel size fits memory_budget {budget} bytes ({fmt_bytes(budget)}) even for a "
                                f"grid of one block; the slices alone need {len(engine.slices) * SLICE_BYTES} bytes")
    return best
