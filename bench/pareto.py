"""Speed against accuracy: every setting that trades one for the other, with its Pareto front.

    python bench/pareto.py [--device SPEC] [--quick] [--scenes plain plain-far twill yarn]
                           [--parts voxelize preview] [--repeat N]

Scenes (small enough for the swept-volume reference on two CPU cores): a plain weave
(clvox.generate) at 3 voxels per yarn radius and the same weave seen "far" at 1 voxel per
radius, a 2/2 twill cut from a real WIF draft (tests/data/wif/desired_basic_wif/multi-byte multi
treadled.wif), all with a three-ply profile (empty along the slice square's edge), and a single
twisted yarn at 65 degrees to the xy plane (no axis-aligned slices) with the Scene's default disc
profile (which reaches the square's edge at the middle of its sides).

Voxelizer (part ``voxelize``): from the defaults of :func:`clvox.voxelize` (read from its
signature; the slice spacing it resamples a Scene at, :data:`clvox.voxelizer.SPACING_RATIO` voxel,
or before that rule :func:`clvox.make_slices`' default, a quarter of the radius), one setting at a
time -- ``msaa`` 1/4/8/16, ``interpolation`` center/centroid/sample, ``axes`` xyz/dominant,
``raster_scale`` 1/2, ``density`` (every mode of :data:`clvox.types.raster.DENSITY_MODES`), the
slice spacing (r/8, r/4, r/2, r, and :data:`clvox.planning.SPACING_RATIO` voxels where
:mod:`clvox.plan` exists and it is not the default: the plan's spacing; slices further apart than
voxelize accepts by default are passed with ``spacing=``)
and the voxel size (2x and 3x the nominal one) -- and, without ``--quick``, every combination of
msaa x interpolation x axes x raster_scale. Each point is one setting: its time (slice
generation + voxelization, the best of ``--repeat`` runs after a warm-up run that builds the
kernels, the runs of all points taken in turn; every run's time is kept) and the errors of the grid of that best run against the
swept-volume reference (:func:`clvox.evaluation.swept.swept_volume`, metrics of
:func:`clvox.evaluation.accuracy.compare_to_reference`) on the nominal grid: density RMSE, 1 - volume IoU,
the mean orientation error and the fraction of voxels written outside the volume are charted,
IoU, holes and the mode-matched density error are in the JSON. Grids of a coarser voxel are
compared on the nominal grid (each nominal voxel takes the coarse voxel holding its centre), so
voxel size trades on the same scale.

Preview (part ``preview``): frame time against PSNR to a reference image of the same scene and
camera: slices 4x denser (8x without ``--quick``), 4x (3x) the width and height box-filtered
down, a 4x larger shadow map. Points: from the defaults of :func:`clvox.preview`, slice spacing,
shadow map size, no shadows, 2x2 supersampling and the early-termination threshold ``t_min``,
and (without ``--quick``) the combinations of spacing x shadow map x supersampling.

Per part, scene and metric the Pareto front (the points no other point beats in both time and
error) is drawn and the defaults are starred; the JSON's ``summary.metrics`` gives each default's
``time_factor`` against that front (its time / the fastest front point at no more error) and
``error_factor`` / ``error_gap`` (against the most accurate front point at no more time). The
verdict of a default (``summary.defaults``, printed at the end) takes time and all errors at
once (the charted ones, IoU and holes: the metrics pull in different directions, e.g. more
samples raise IoU and lower volume IoU): "off" where another point is as accurate on every metric (within 1 %, or a
small absolute tolerance) and clearly faster (by NEAR_TIME = 1.25x, or the timing noise if
larger), or no slower and as accurate on every metric and 5 % better on one; "on" where no point
is at least as good on everything; "near" otherwise (beaten only within the tolerances). Timing
noise: the median over points of (slowest / fastest) of their timed runs. Results:
``bench/results/pareto-<device>.json`` (``pareto-quick-...`` with ``--quick``) and the charts
``pareto-voxelize-<device>.png``, ``pareto-preview-<device>.png`` beside it.
"""
from __future__ import annotations

import gc
import importlib
import importlib.util
import inspect
import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _common import ROOT, parser, write_results

import clvox
from clvox.cl import get_runtime
from clvox.errors import InputError
from clvox.types.grid import GridSpec, SparseGrid
from clvox.types.image import psnr

TWILL_DRAFT = ROOT / "tests" / "data" / "wif" / "desired_basic_wif" / "multi-byte multi treadled.wif"
RADIUS = 0.3
LIGHT = dict(direction=(0.4, 0.6, -0.7))
VIEW = (0.6, -1.0, 1.4)
NEAR_TIME = 1.25  # "clearly faster": by this factor at least (or by the timing noise, if larger)
ERROR_TOLERANCE = 0.01  # "no less accurate": within 1 % of the error ...
ABS_TOLERANCE = {"density_rmse": 1e-3, "volume_iou_loss": 1e-3, "orientation_mean_deg": 0.05,
                 "outside_fraction": 1e-4, "iou_loss": 1e-3, "holes_fraction": 1e-4, "psnr_loss_db": 0.1}  # ... or this
BETTER = 0.05  # "more accurate": by 5 % of the error at least
ABS_ONLY = {"psnr_loss_db": 0}  # errors in dB: compared by difference only ...
ABS_BETTER = {"psnr_loss_db": 0.5}  # ... "more accurate" by this many dB
VOXEL_FACTORS = (2, 3)  # coarser voxel sizes, in nominal voxels (integers: compared on the nominal grid)


# --------------------------------------------------------------------------------------------
# Scenes


def profile(albedo=(0.8, 0.8, 0.8)) -> clvox.SliceProfile:
    return clvox.SliceProfile.plies(3, 40, res=64, albedo=albedo)


def plain_scene(quick: bool) -> clvox.Scene:
    n = 4 if quick else 10
    return clvox.generate.plain_weave(n, n, spacing=1.0, radius=RADIUS, twist=4.0, profile=profile(),
                                      warp_color=(0.85, 0.45, 0.3), weft_color=(0.35, 0.5, 0.85))


def twill_scene(quick: bool) -> clvox.Scene:
    from clvox.io.wif import read_draft

    n = 4 if quick else 8
    up = read_draft(TWILL_DRAFT).interlacement()[:n, :n + 2]
    return clvox.generate.woven(up, 1.0, radius=RADIUS, twist=4.0, profile=profile(),
                                warp_color=(0.3, 0.6, 0.35), weft_color=(0.9, 0.85, 0.6))


def yarn_scene(quick: bool) -> clvox.Scene:
    elev, azim = np.radians(65.0), np.radians(30.0)
    d = (np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev))
    return clvox.generate.single_yarn(direction=d, length=4.0 if quick else 10.0, n_points=8, radius=RADIUS,
                                      twist=6.0)  # the Scene's default profile: a disc


@dataclass(frozen=True)
class SceneCase:
    make: object
    title: str
    voxels_per_radius: float  # nominal voxel size = radius / this
    preview: bool = True      # also chart the preview (the far case is the same picture)


SCENES = {
    "plain": SceneCase(plain_scene, "plain weave, r = 3 voxels", 3.0),
    "plain-far": SceneCase(plain_scene, "plain weave far, r = 1 voxel", 1.0, preview=False),
    "twill": SceneCase(twill_scene, "2/2 twill (WIF draft), r = 3 voxels", 3.0),
    "yarn": SceneCase(yarn_scene, "twisted yarn at 65 deg, disc profile, r = 3 voxels", 3.0),
}


# --------------------------------------------------------------------------------------------
# Points and fronts


@dataclass
class Point:
    """One measured setting: ``family`` (what was varied), ``label``, the full ``setting``, ``time``
    (seconds, best run), ``times`` (every timed run), ``errors`` (metric -> value, lower is
    better), ``default`` the APIs whose default this is, and extra measurements."""

    family: str
    label: str
    setting: dict
    time: float = float("nan")
    times: list = field(default_factory=list)
    errors: dict = field(default_factory=dict)
    default: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    failed: str | None = None

    def as_dict(self) -> dict:
        return {"family": self.family, "label": self.label, "setting": self.setting, "time_s": self.time,
                "times_s": self.times, "errors": self.errors, "default_of": self.default, "failed": self.failed,
                **self.extra}


def pareto_front(times, errors) -> list[int]:
    """Indices of the points no other point dominates (time and error both <=, one <), by time."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    ok = np.flatnonzero(np.isfinite(t) & np.isfinite(e))
    front, best = [], np.inf
    for i in sorted(ok, key=lambda i: (t[i], e[i])):
        if e[i] < best:
            front.append(int(i))
            best = e[i]
    return front


def timing_noise(points: list[Point]) -> float:
    """Median over points of (slowest / fastest timed run); 1.0 with one run per point."""
    r = [max(p.times) / min(p.times) for p in points if p.failed is None and len(p.times) > 1]
    return float(np.median(r)) if r else 1.0


def slack(i: int, times, errors, front: list[int]) -> dict:
    """Point ``i`` against the front of one metric: ``time_factor`` = its time / the fastest front
    point at no more error; ``error_factor`` (None where that is 0 and ``i``'s is not) and
    ``error_gap`` against the most accurate front point at no more time."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    faster = [j for j in front if e[j] <= e[i]]
    better = [j for j in front if t[j] <= t[i]]
    tf = t[i] / min(t[j] for j in faster) if faster else 1.0
    best_e = min(e[j] for j in better) if better else e[i]
    ef = e[i] / best_e if best_e > 0 else (1.0 if e[i] == 0 else None)
    return {"on_front": i in front, "time_factor": float(tf), "error_factor": ef, "error_gap": float(e[i] - best_e)}


def verdict(i: int, points: list[Point], metrics: list[str], noise: float) -> dict:
    """Point ``i`` against all metrics at once (time and every error; module docstring):

    "off" where some point is (a) no less accurate on every metric (within ``ERROR_TOLERANCE`` or
    ``ABS_TOLERANCE``) and clearly faster (by max(NEAR_TIME, timing noise)), or (b) no slower, no
    less accurate on any metric and better by ``BETTER`` on one; else "on" when no point is at least
    as good in time and every error, else "near". Lists the points of (a) with their speed-up and
    of (b) with their gains (error ratios; for dB metrics the gain in dB).
    """
    ok = [j for j, p in enumerate(points) if p.failed is None and j != i]
    me, t = points[i], points[i].time
    slow = max(NEAR_TIME, noise)

    def within(j, m):
        a, b = points[j].errors[m], me.errors[m]
        return a <= b + (ABS_TOLERANCE[m] if m in ABS_ONLY else max(ERROR_TOLERANCE * abs(b), ABS_TOLERANCE[m]))

    def gain(j, m):
        a, b = points[j].errors[m], me.errors[m]
        if m in ABS_ONLY:
            return a <= b - ABS_BETTER[m]
        return b > 0 and a <= b * (1 - BETTER) and b - a >= ABS_TOLERANCE[m]

    faster = [{"label": points[j].label, "speedup": t / points[j].time} for j in ok  # (a)
              if all(within(j, m) for m in metrics) and points[j].time * slow <= t]
    better = []
    for j in ok:
        if points[j].time <= t and all(within(j, m) for m in metrics):
            gains = {m: me.errors[m] - points[j].errors[m] if m in ABS_ONLY else points[j].errors[m] / me.errors[m]
                     for m in metrics if gain(j, m)}
            if gains:
                better.append({"label": points[j].label, "gains": gains, "time_ratio": points[j].time / t})  # (b)
    exact = any(points[j].time <= t and all(points[j].errors[m] <= me.errors[m] for m in metrics)  # dominated at all
                and (points[j].time < t or any(points[j].errors[m] < me.errors[m] for m in metrics)) for j in ok)
    v = "off" if faster or better else ("near" if exact else "on")
    return {"label": me.label, "verdict": v, "time_s": t, "errors": {m: me.errors[m] for m in metrics},
            "faster_at_equal_accuracy": sorted(faster, key=lambda d: -d["speedup"]),
            "more_accurate_at_no_more_time": better}


def summarize(points: list[Point], metrics: list[str], joint: list[str]) -> dict:
    """Per metric its front and the defaults' slack; the defaults' joint verdict over ``joint``."""
    times = [p.time if p.failed is None else np.nan for p in points]
    noise = timing_noise(points)
    per_metric = {}
    for m in metrics:
        errs = [p.errors.get(m, np.nan) if p.failed is None else np.nan for p in points]
        front = pareto_front(times, errs)
        per_metric[m] = {"front": [points[j].label for j in front],
                         "defaults": {name: slack(i, times, errs, front) for i, p in enumerate(points)
                                      for name in p.default if p.failed is None}}
    defaults = {name: verdict(i, points, joint, noise) for i, p in enumerate(points) for name in p.default
                if p.failed is None}
    return {"timing_noise": noise, "joint_metrics": joint, "defaults": defaults, "metrics": per_metric}


def measure(points: list[Point], run, evaluate, repeat: int, log) -> None:
    """Time every point and evaluate the result of its fastest run.

    ``run(point)`` returns (seconds, result); ``evaluate(point, result)`` fills the point's errors
    from it. One warm-up run per point (kernel builds, caches; an InputError marks the point
    failed), then ``repeat`` rounds over all points in turn, so that a change of the machine's load
    falls on every point alike; a point's result is evaluated each time its run is its fastest so
    far, and dropped, so that its time and errors come from the same run.
    """
    live = []
    for p in points:
        try:
            run(p)
            live.append(p)
        except InputError as exc:
            p.failed = str(exc)
            log(f"  {p.label:28s} failed: {exc}")
    for _ in range(repeat):
        for p in live:
            gc.collect()
            seconds, result = run(p)
            p.times.append(seconds)
            if not seconds >= p.time:  # first run (time is nan) or a faster one
                p.time = seconds
                evaluate(p, result)
            del result


def default_spacing(scene: clvox.Scene) -> float:
    """The slice spacing :func:`clvox.make_slices` picks without ``spacing`` / ``samples_per_segment``."""
    sl = clvox.make_slices(scene, backend="numpy")
    return float(np.median(sl.spacing[sl.spacing > 0]))


# --------------------------------------------------------------------------------------------
# Voxelizer


def voxelize_defaults() -> dict:
    ps = inspect.signature(clvox.voxelize).parameters
    return {k: ps[k].default for k in ("msaa", "interpolation", "axes", "raster_scale", "density")}


def plan_spacing_ratio() -> float | None:
    """:data:`clvox.planning.SPACING_RATIO` (slice spacing / voxel size of :func:`clvox.plan`), if it exists."""
    try:
        return float(importlib.import_module("clvox.planning").SPACING_RATIO)
    except (ImportError, AttributeError):
        return None


def voxelize_spacing(scene: clvox.Scene, h0: float) -> float:
    """The slice spacing ``clvox.voxelize(scene, h0)`` resamples at: SPACING_RATIO voxel where
    clvox.voxelizer has that rule, else make_slices' default."""
    try:
        return float(importlib.import_module("clvox.voxelizer").SPACING_RATIO) * h0
    except AttributeError:
        return default_spacing(scene)


def density_modes() -> tuple:
    return tuple(importlib.import_module("clvox.types.raster").DENSITY_MODES)


def voxel_points(scene: clvox.Scene, h0: float, quick: bool) -> list[Point]:
    s0 = voxelize_spacing(scene, h0)
    base = dict(voxelize_defaults(), spacing=s0, voxel_size=h0)
    ratio = plan_spacing_ratio()
    plan_is_default = ratio is not None and np.isclose(ratio * h0, s0)
    pts = [Point("default", "defaults", dict(base), default=["voxelize"] + (["plan (spacing)"] if plan_is_default
                                                                             else []))]

    def vary(key, values):
        for v in values:
            if v != base[key]:
                pts.append(Point(key, f"{key}={v}", dict(base, **{key: v})))

    vary("msaa", (1, 4, 8, 16))
    vary("interpolation", ("center", "centroid", "sample"))
    vary("axes", ("xyz", "dominant"))
    vary("raster_scale", (1, 2))
    vary("density", density_modes())
    r = float(scene.radius.min())
    for f in (8, 4, 2, 1):
        if not np.isclose(r / f, s0):
            pts.append(Point("spacing", f"spacing=r/{f}", dict(base, spacing=r / f)))
    if ratio is not None and not plan_is_default:
        pts.append(Point("spacing", f"spacing={ratio:g} voxel (plan)", dict(base, spacing=ratio * h0),
                         default=["plan (spacing)"]))
    for f in VOXEL_FACTORS:
        pts.append(Point("voxel_size", f"voxel x{f}", dict(base, voxel_size=h0 * f)))
    if not quick:
        seen = {tuple(sorted(p.setting.items())) for p in pts}
        for msaa, interp, axes, rs in itertools.product((1, 4, 8, 16), ("center", "centroid", "sample"),
                                                         ("xyz", "dominant"), (1, 2)):
            st = dict(base, msaa=msaa, interpolation=interp, axes=axes, raster_scale=rs)
            if tuple(sorted(st.items())) not in seen:
                pts.append(Point("combination", f"{msaa}x {interp} {axes} s{rs}", st))
    return pts


def grid_box(scene: clvox.Scene, h0: float):
    """Bounds (lo, hi) shared by every grid of a scene: its padded box grown by a coarse voxel and
    snapped outwards to multiples of ``h0 * lcm(VOXEL_FACTORS)``, so coarse voxels are unions of
    nominal ones."""
    step = h0 * int(np.lcm.reduce(VOXEL_FACTORS))
    lo, hi = scene.bounds()
    return np.floor(lo / step - 1) * step, np.ceil(hi / step + 1) * step


def on_grid(grid: SparseGrid, spec: GridSpec) -> SparseGrid:
    """``grid`` resampled on ``spec`` (a finer grid): each voxel of ``spec`` takes the value of the
    voxel of ``grid`` holding its centre (nearest neighbour)."""
    if np.isclose(grid.voxel_size, spec.voxel_size) and np.allclose(grid.spec.lo, spec.lo):
        return grid
    x, y, z = spec.voxel_centers()
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    centres = np.stack([xx, yy, zz], axis=-1)  # (nz, ny, nx, 3)
    fields = {name: grid.sample(centres, name) for name in ("density", "moments", "occupied")}
    occupied = fields.pop("occupied")
    return SparseGrid.from_dense(spec, {**fields, "hits": occupied.astype(np.uint32)}, keep=occupied)


class Reference:
    """The swept-volume reference of a scene on its nominal grid (clvox.evaluation.swept), and the accuracy
    metrics of a grid against it (clvox.evaluation.accuracy.compare_to_reference)."""

    def __init__(self, scene: clvox.Scene, spec: GridSpec, supersample: int):
        from clvox.evaluation.swept import swept_volume

        self.spec = spec
        t0 = time.perf_counter()
        self.volume = swept_volume(scene, spec, supersample=supersample)
        self.seconds = time.perf_counter() - t0

    def errors(self, grid: SparseGrid, density_mode: str) -> tuple[dict, dict]:
        """(the errors charted and summarized, lower is better; every figure of compare_to_reference)."""
        from clvox.evaluation.accuracy import compare_to_reference

        m = compare_to_reference(on_grid(grid, self.spec), self.volume, density_mode=density_mode)
        errors = {"density_rmse": m["density_rmse"], "volume_iou_loss": 1.0 - m["volume_iou"],
                  "orientation_mean_deg": m["orientation_mean_deg"], "outside_fraction": m["outside_fraction"],
                  "iou_loss": 1.0 - m["iou"], "holes_fraction": m["holes_fraction"],
                  "density_error": m["density_error"]}
        return {k: float(v) for k, v in errors.items()}, m


CHART_METRICS = ("density_rmse", "volume_iou_loss", "orientation_mean_deg", "outside_fraction")
SUMMARY_METRICS = CHART_METRICS + ("iou_loss", "holes_fraction")  # the verdicts weigh all of them


def run_voxelize(scene: clvox.Scene, case: SceneCase, rt, quick: bool, repeat: int, supersample: int, log) -> dict:
    h0 = float(scene.radius.min()) / case.voxels_per_radius
    pts = voxel_points(scene, h0, quick)
    lo, hi = grid_box(scene, h0)
    nominal = GridSpec.from_bounds(lo, hi, h0, 32, 0)
    ref = Reference(scene, nominal, supersample)
    log(f"  reference: {nominal.shape} voxels of {h0:.4g}, supersample {supersample}, {ref.seconds:.1f} s")
    def run(p):
        s = p.setting
        t0 = time.perf_counter()
        sl = clvox.make_slices(scene, spacing=s["spacing"], device=rt)
        t1 = time.perf_counter()
        g = clvox.voxelize(sl, s["voxel_size"], msaa=s["msaa"], interpolation=s["interpolation"], axes=s["axes"],
                           raster_scale=s["raster_scale"], density=s["density"], bounds=(lo, hi),
                           spacing=s["spacing"], device=rt)
        t2 = time.perf_counter()
        return t2 - t0, (g, t1 - t0, t2 - t1, len(sl))

    def evaluate(p, result):
        grid, t_sl, t_vox, n = result
        p.errors, figures = ref.errors(grid, p.setting["density"])
        p.extra = {"slices": n, "slices_s": t_sl, "voxelize_s": t_vox, "fragments": grid.meta.get("fragments"),
                   "blocks_kept": grid.meta.get("blocks_kept"), "grid_shape": list(grid.shape),
                   "accuracy": figures}

    measure(pts, run, evaluate, repeat, log)
    for p in pts:
        if p.failed is None:
            log(f"  {p.label:28s} {p.time * 1e3:8.1f} ms  "
                + "  ".join(f"{k} {p.errors[k]:.4g}" for k in CHART_METRICS))
    return {"nominal_voxel_size": h0, "bounds": [lo.tolist(), hi.tolist()],
            "reference": {"shape": list(nominal.shape), "voxel_size": h0, "supersample": supersample,
                          "seconds": ref.seconds},
            "defaults": voxelize_defaults(), "default_spacing": voxelize_spacing(scene, h0),
            "plan_spacing_ratio": plan_spacing_ratio(), "points": [p.as_dict() for p in pts],
            "summary": summarize(pts, list(SUMMARY_METRICS), list(SUMMARY_METRICS)), "metrics": list(CHART_METRICS)}


# --------------------------------------------------------------------------------------------
# Preview


def preview_defaults() -> dict:
    ps = inspect.signature(clvox.preview).parameters
    return {k: ps[k].default for k in ("shadows", "shadow_size", "t_min")}


def map_size(s: dict, size) -> int:
    """The shadow map size of setting ``s`` at image ``size`` (None: the preview's default)."""
    from clvox.compositor import default_shadow_size

    return int(s["shadow_size"]) if s["shadow_size"] is not None else default_shadow_size(*size)


def box_down(rgba: np.ndarray, f: int) -> np.ndarray:
    """Box-filter an (H*f, W*f, 4) premultiplied image down by ``f``."""
    h, w = rgba.shape[0] // f, rgba.shape[1] // f
    return rgba[:h * f, :w * f].reshape(h, f, w, f, -1).mean(axis=(1, 3))


def preview_points(scene: clvox.Scene, quick: bool, size) -> list[Point]:
    s0 = default_spacing(scene)
    base = dict(preview_defaults(), spacing=s0, supersample=1)
    n0 = map_size(base, size)
    pts = [Point("default", "defaults", dict(base), default=["preview"])]
    for f in (0.5, 2.0, 4.0) if quick else (0.25, 0.5, 2.0, 4.0):
        pts.append(Point("spacing", f"spacing x{f:g}", dict(base, spacing=s0 * f)))
    for n in (256, 512, 2048):
        if n != n0:
            pts.append(Point("shadow_size", f"shadow map {n}", dict(base, shadow_size=n)))
    pts.append(Point("shadows", "no shadows", dict(base, shadows=False)))
    pts.append(Point("supersample", "2x2 supersampled", dict(base, supersample=2)))
    for t in (1e-3, 1e-2):
        pts.append(Point("t_min", f"t_min={t:g}", dict(base, t_min=t)))
    if not quick:
        seen = {tuple(sorted(p.setting.items())) for p in pts}
        for f, n, ss in itertools.product((0.5, 1.0, 2.0), (256, 512, 1024, 2048), (1, 2)):
            st = dict(base, spacing=s0 * f, shadow_size=n, supersample=ss)
            if tuple(sorted(st.items())) not in seen and not (f == 1.0 and n == n0 and ss == 1):
                pts.append(Point("combination", f"spacing x{f:g} map {n} ss{ss}", st))
    return pts


def render_preview(scene, s: dict, size, rt, slices_cache: dict) -> tuple[float, np.ndarray]:
    """(frame seconds, premultiplied RGBA at ``size``) for setting ``s``; the slices of its spacing
    are made once (``slices_cache``), outside the frame time, as for a preview of fixed geometry."""
    key = s["spacing"]
    if key not in slices_cache:
        slices_cache[key] = clvox.make_slices(scene, spacing=key, device=rt)
    sl = slices_cache[key]
    f = int(s["supersample"])
    w, h = size
    lo, hi = scene.bounds()
    cam = clvox.Camera.framing(lo, hi, direction=VIEW, width=w * f, height=h * f)
    sort = "radix" if importlib.util.find_spec("clvox.sorting") is not None else "numpy"
    t0 = time.perf_counter()
    im = clvox.preview(sl, cam, clvox.Light(**LIGHT), shadows=s["shadows"],
                       shadow_size=None if s["shadow_size"] is None else int(s["shadow_size"]),
                       t_min=s["t_min"], sort=sort, device=rt)
    rgba = box_down(im.rgba.astype(np.float64), f) if f > 1 else im.rgba.astype(np.float64)
    return time.perf_counter() - t0, rgba


def run_preview(scene: clvox.Scene, rt, quick: bool, repeat: int, log) -> dict:
    size, k_size, k_slices = ((240, 180), 4, 4) if quick else ((480, 360), 3, 8)
    pts = preview_points(scene, quick, size)
    d = preview_defaults()
    s0 = default_spacing(scene)
    ref_setting = dict(d, spacing=s0 / k_slices, supersample=k_size, shadow_size=min(4 * map_size(d, size), 8192))
    cache: dict = {}
    t0 = time.perf_counter()
    _, ref = render_preview(scene, ref_setting, size, rt, cache)
    t_ref = time.perf_counter() - t0
    log(f"  reference image: {size[0] * k_size}x{size[1] * k_size} box-filtered to {size[0]}x{size[1]}, spacing "
        f"{s0 / k_slices:.4g}, shadow map {ref_setting['shadow_size']} ({t_ref:.1f} s)")
    cache.clear()
    def evaluate(p, rgba):
        db = psnr(rgba, ref)
        p.errors = {"psnr_loss_db": float(100.0 - min(db, 100.0))}
        p.extra = {"psnr_db": float(db), "slices": len(cache[p.setting["spacing"]]),
                   "coverage": float(rgba[..., 3].mean())}

    measure(pts, lambda p: render_preview(scene, p.setting, size, rt, cache), evaluate, repeat, log)
    for p in pts:
        log(f"  {p.label:28s} {p.time * 1e3:8.1f} ms  PSNR {p.extra['psnr_db']:.2f} dB  coverage "
            f"{p.extra['coverage']:.4f}")
    return {"size": list(size), "reference": dict(ref_setting, seconds=t_ref, coverage=float(ref[..., 3].mean())),
            "sort": "radix" if importlib.util.find_spec("clvox.sorting") is not None else "numpy",
            "defaults": d, "default_spacing": s0, "points": [p.as_dict() for p in pts],
            "summary": summarize(pts, ["psnr_loss_db"], ["psnr_loss_db"]), "metrics": ["psnr_loss_db"]}


# --------------------------------------------------------------------------------------------
# Charts


FAMILY_COLORS = {"default": "black", "msaa": "tab:blue", "interpolation": "tab:orange", "axes": "tab:green",
                 "raster_scale": "tab:red", "density": "tab:purple", "spacing": "tab:brown",
                 "voxel_size": "tab:pink", "combination": "0.75", "shadow_size": "tab:blue", "shadows": "tab:red",
                 "supersample": "tab:green", "t_min": "tab:purple"}
METRIC_LABELS = {"density_rmse": "density RMSE", "volume_iou_loss": "1 - volume IoU", "iou_loss": "1 - IoU",
                 "orientation_mean_deg": "orientation error, mean (deg)",
                 "outside_fraction": "voxels outside the volume (fraction)", "psnr_loss_db": "PSNR (dB)"}


def chart(part: str, results: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from clvox.files import atomic_path

    def log_axis(axis):
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(NullFormatter())

    names = [n for n in results if part in results[n]]
    metrics = results[names[0]][part]["metrics"]
    fig, axes = plt.subplots(len(names), len(metrics), figsize=(max(8.0, 4.8 * len(metrics) + 1), 3.8 * len(names)),
                             squeeze=False)
    for row, name in enumerate(names):
        res = results[name][part]
        pts = [p for p in res["points"] if p["failed"] is None]
        for col, m in enumerate(metrics):
            ax = axes[row][col]
            t = np.array([p["time_s"] for p in pts]) * 1e3
            e = np.array([p["psnr_db"] if part == "preview" else p["errors"][m] for p in pts])
            for fam in dict.fromkeys(p["family"] for p in pts):
                sel = [i for i, p in enumerate(pts) if p["family"] == fam]
                ax.scatter(t[sel], e[sel], s=14, color=FAMILY_COLORS.get(fam, "0.5"), label=fam, zorder=3)
            by_label = {p["label"]: i for i, p in enumerate(pts)}
            fi = [by_label[lab] for lab in res["summary"]["metrics"][m]["front"]]
            if fi:
                ax.step(t[fi], e[fi], where="post", color="k", lw=1, alpha=0.6, zorder=2, label="Pareto front")
            for i, p in enumerate(pts):
                if p["default_of"]:
                    ax.scatter([t[i]], [e[i]], s=150, marker="*", facecolor="gold", edgecolor="k", zorder=4)
                    ax.annotate(" / ".join(p["default_of"]) + " default", (t[i], e[i]), fontsize=7,
                                xytext=(5, 5), textcoords="offset points")
                elif i in fi or p["family"] != "combination":
                    ax.annotate(p["label"], (t[i], e[i]), fontsize=5.5, xytext=(3, -8), textcoords="offset points",
                                color="0.3")
            ax.set_xscale("log")
            log_axis(ax.xaxis)
            if part == "preview":
                ax.set_ylabel("PSNR vs reference (dB), higher is better")
            else:
                ax.set_ylabel(METRIC_LABELS.get(m, m) + ", lower is better")
                if np.nanmin(e) > 0:
                    ax.set_yscale("log")
                    log_axis(ax.yaxis)
            ax.set_xlabel("time (ms)" + (" per frame" if part == "preview" else ", slices + voxelization"))
            ax.set_title(SCENES[name].title, fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def verdict_lines(results: dict) -> list[str]:
    lines = []
    for name, res in results.items():
        for part in ("voxelize", "preview"):
            if part not in res:
                continue
            summ = res[part]["summary"]
            for who, d in summ["defaults"].items():
                errs = ", ".join(f"PSNR {100 - v:.2f} dB" if m == "psnr_loss_db" else f"{m} {v:.4g}"
                                 for m, v in d["errors"].items())
                line = f"{name:9s} {part:8s} {who} default ({d['label']}: {d['time_s'] * 1e3:.1f} ms, {errs}): " \
                       f"{d['verdict'].upper()}"
                if d["faster_at_equal_accuracy"]:
                    line += "; as accurate and faster: " + ", ".join(
                        f"{f['label']} (x{f['speedup']:.2f})" for f in d["faster_at_equal_accuracy"][:4])
                if d["more_accurate_at_no_more_time"]:
                    line += "; more accurate at no more time: " + ", ".join(
                        f"{b['label']} (" + ", ".join(f"{m} gain {r:.2f} dB" if m in ABS_ONLY else f"{m} x{r:.2f}"
                                                       for m, r in b["gains"].items()) + ")"
                        for b in d["more_accurate_at_no_more_time"][:4])
                lines.append(line)
            lines.append(f"{name:9s} {part:8s} timing noise (slowest / fastest run of a point, median): "
                         f"{summ['timing_noise']:.2f}")
    return lines


# --------------------------------------------------------------------------------------------


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--quick", action="store_true", help="smaller scenes, one setting at a time (a check)")
    p.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    p.add_argument("--parts", nargs="+", choices=["voxelize", "preview"], default=["voxelize", "preview"])
    p.add_argument("--repeat", type=int, help="timed runs per point after a warm-up, the best kept "
                                              "(default 5, quick 2)")
    p.add_argument("--supersample", type=int, help="swept-volume reference points per voxel side (default 4, quick 3)")
    args = p.parse_args()
    repeat = args.repeat or (2 if args.quick else 5)
    supersample = args.supersample or (3 if args.quick else 4)
    rt = get_runtime(args.device)
    print(f"device: {rt.name}")
    results: dict = {}
    for name in args.scenes:
        case = SCENES[name]
        scene = case.make(args.quick)
        print(f"{name}: {case.title}, {scene.n_yarns} yarns, radius {RADIUS}")
        results[name] = {}
        t0 = time.perf_counter()
        if "voxelize" in args.parts:
            results[name]["voxelize"] = run_voxelize(scene, case, rt, args.quick, repeat, supersample, print)
        if "preview" in args.parts and case.preview:
            results[name]["preview"] = run_preview(scene, rt, args.quick, repeat, print)
        results[name]["seconds"] = time.perf_counter() - t0
        print(f"  ({results[name]['seconds']:.0f} s)")
    lines = verdict_lines(results)
    out = write_results("pareto" + ("-quick" if args.quick else ""), rt,
                        {"quick": args.quick, "repeat": repeat,
                         "criteria": {"clearly_faster": NEAR_TIME, "error_tolerance": ERROR_TOLERANCE,
                                      "abs_tolerance": ABS_TOLERANCE, "better": BETTER},
                         "scenes": results, "verdicts": lines}, args.out)
    suffix = out.stem[len("pareto"):] if out.stem.startswith("pareto") else f"-{out.stem}"
    for part in args.parts:
        if any(part in r for r in results.values()):
            chart(part, results, out.parent / f"pareto-{part}{suffix}.png",
                  f"{part}: speed against accuracy on {rt.name}\n({'quick' if args.quick else 'full'} run; "
                  f"star: the default; line: the Pareto front)")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
