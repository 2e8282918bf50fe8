"""Mitsuba 3 as an independent judge: a weave rendered as Mitsuba's own curves and as clvox's
exported volume, from the same camera, compared by coverage (alpha).

The curves: every Catmull-Rom segment of the scene's centrelines (uniform, through the control
points, reflected phantom points at open ends, as docs/inputs.md defines the curve) converted
exactly to a uniform cubic B-spline segment (its four control points ``M_B^-1 M_CR`` times the
segment's, :func:`bspline_segments`) and given to Mitsuba's ``bsplinecurve`` shape (Embree's round
B-spline curves) with the yarn's radius; each segment is a curve of its own, since the
Catmull-Rom spline is only C1 and one B-spline through all of them would smooth its joints. The
volume: ``clvox.export.mitsuba`` of the voxelized scene, unchanged (``dense`` layout), its
``scene.xml`` read back and only the film (``rgba``), the integrator's depth and the lights
(removed: coverage does not depend on them) changed; the curves render is the same file with
the media replaced by the curves. Mitsuba's ``volpath`` sets a pixel sample's alpha when its
path meets a surface or a real collision in a medium (checked by tests/evaluation/test_curves.py:
1 - exp(-sigma L) for a slab), so the volume's alpha is its coverage 1 - transmittance and the
curves' alpha their pixel coverage (box filter).

Figures (:func:`compare`) over the pixels away from the yarns' ends: ``iou`` of alpha >= 1/2 in
the two images, ``edge_offset_px``, the mean distance (pixels, > 0 outward) between the two
silhouettes: (sum of the volume's alpha - sum of the curves') / the curves' silhouette length
(the sum of |grad alpha|), and ``gap_ratio``, the background the volume leaves between the yarns
over the curves' (1 - coverage each).

The judged medium (:func:`weave_figures`): density_scale = OPTICAL_DEPTH / (2 r), the same world
extinction at every voxel size, so that a yarn's centre line of sight has optical depth 10 (alpha
0.99995) and an exact tube of that medium would sit within 0.1 voxel inside the curves'
silhouette. The export's default (1 per voxel) would make a yarn more opaque at finer voxels.
What the volume cannot avoid: Mitsuba interpolates the grid trilinearly, which spreads a
voxel-averaged density up to 1.5 voxels beyond the yarn; in a medium this opaque the spread shows
as an outward edge offset of about 0.15-0.4 voxel even for the exact fill fractions
(docs/accuracy.md), so the figures improve with finer voxels.
"""
from __future__ import annotations

import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

# Catmull-Rom and uniform cubic B-spline bases, rows for 1, t, t^2, t^3
M_CR = 0.5 * np.array([[0, 2, 0, 0], [-1, 0, 1, 0], [2, -5, 4, -1], [-1, 3, -3, 1]], float)
M_B = np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]], float) / 6.0
CR_TO_B = np.linalg.solve(M_B, M_CR)
END_MARGIN_PX = 3.0  # pixels beyond the yarn's projected radius around each open end, left out
WEAVE = {"warps": 4, "wefts": 4, "spacing": 1.0, "radius": 0.25}
OPTICAL_DEPTH = 10.0  # of a yarn (density 1) along its diameter: the judged medium, at every voxel size
VOXELS_PER_FOOTPRINT = (2, 3)  # the two voxel sizes judged: a half and a third of a pixel's footprint

def bspline_segments(points: np.ndarray, closed: bool) -> np.ndarray:
    """(S, 4, 3) uniform cubic B-spline control points, one quadruple per Catmull-Rom segment of
    the yarn through ``points`` (n, 3): the same cubic on t in [0, 1]."""
    p = np.asarray(points, np.float64)
    if closed:
        ext = np.concatenate([p[-1:], p, p[:2]])
        n_seg = len(p)
    else:
        ext = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
        n_seg = len(p) - 1
    quads = np.stack([ext[k:k + 4] for k in range(n_seg)])
    return np.einsum("ij,sjk->sik", CR_TO_B, quads)


def write_curves(scene, path: Path) -> None:
    """A ``bsplinecurve`` file of ``scene``: "x y z radius" per control point, a blank line
    between curves (one per Catmull-Rom segment)."""
    lines = []
    for i in range(scene.n_yarns):
        r = float(scene.radius[i])
        for quad in bspline_segments(scene.yarn(i), bool(scene.closed[i])):
            lines += [f"{x:.9g} {y:.9g} {z:.9g} {r:.9g}" for x, y, z in quad] + [""]
    Path(path).write_text("\n".join(lines) + "\n")


def _alpha_scene(export_xml: Path, out: Path, curves: Path | None) -> Path:
    """``export_xml`` with an rgba film, no lights and, with ``curves``, the curves instead of the media."""
    tree = ET.parse(export_xml)
    root = tree.getroot()
    for film in root.iter("film"):
        for prop in film.findall("string"):
            if prop.get("name") == "pixel_format":
                prop.set("value", "rgba")
    for em in root.findall("emitter"):
        root.remove(em)
    for medium in root.iter("medium"):  # a path ends at its first real collision: alpha is set, nothing more to trace
        for vol in medium.findall("volume"):
            if vol.get("name") == "albedo":
                medium.remove(vol)
        for prop in medium.findall("float"):
            if prop.get("name") == "albedo":
                medium.remove(prop)
        ET.SubElement(medium, "float", name="albedo", value="0")
    if curves is not None:
        for el in list(root):
            if el.tag == "medium" or (el.tag == "shape" and el.get("type") == "cube"):
                root.remove(el)
        shape = ET.SubElement(root, "shape", type="bsplinecurve")
        ET.SubElement(shape, "string", name="filename", value=curves.name)
        ET.SubElement(shape, "bsdf", type="diffuse")
    tree.write(out)
    return out


def render_alpha(xml: Path, spp: int, seed: int = 0) -> np.ndarray:
    """The alpha channel (H, W) of ``xml`` rendered by Mitsuba 3 (the current variant) with
    ``volpath`` of depth 2 (alpha is set by a path's first real event)."""
    import mitsuba as mi

    scene = mi.load_file(str(xml), spp=int(spp), max_depth=2)
    return np.array(mi.render(scene, spp=int(spp), seed=int(seed)), dtype=np.float64)[..., 3]


def end_mask(scene, camera, width_px: np.ndarray | None = None) -> np.ndarray:
    """(H, W) True away from the open yarns' ends: outside a disc of the yarn's projected radius
    plus END_MARGIN_PX around each end's projection."""
    rows, cols = np.mgrid[0:camera.height, 0:camera.width] + 0.5
    keep = np.ones((camera.height, camera.width), bool)
    for i in np.flatnonzero(~scene.closed):
        y = scene.yarn(i)
        for end in (y[0], y[-1]):
            (c, r), depth = camera.project(end)
            rad = float(scene.radius[i]) / (float(depth) * np.tan(np.radians(camera.fov_deg) / 2)) * camera.height / 2
            keep &= np.hypot(cols - c, rows - r) > rad + END_MARGIN_PX
    return keep


def compare(alpha_volume: np.ndarray, alpha_curves: np.ndarray, mask: np.ndarray) -> dict:
    """Coverage IoU (alpha >= 1/2) and mean edge offset (pixels, outward > 0) of the volume's
    render against the curves', over ``mask``."""
    a, b = alpha_volume >= 0.5, alpha_curves >= 0.5
    union = (a | b) & mask
    gy, gx = np.gradient(alpha_curves)
    edge = float(np.hypot(gx, gy)[mask].sum())
    cv, cc = float(alpha_volume[mask].mean()), float(alpha_curves[mask].mean())
    return {"iou": float((a & b & mask).sum() / max(1, union.sum())),
            "edge_offset_px": float((alpha_volume - alpha_curves)[mask].sum() / max(edge, 1e-9)),
            "gap_ratio": (1.0 - cv) / max(1.0 - cc, 1e-9), "coverage_volume": cv, "coverage_curves": cc,
            "silhouette_px": edge}


def weave_scene():
    """The judged weave: a 4 x 4 plain weave (spacing 1, yarn radius 1/4: gaps of half a spacing)."""
    from ..io.generate import plain_weave

    w = WEAVE
    return plain_weave(w["warps"], w["wefts"], spacing=w["spacing"], radius=w["radius"])


def weave_camera(width: int = 40, height: int = 30):
    """The weave's central crossings from above (tilted a little off the grid's axes), about 6 pixels
    to a yarn radius; no yarn end in view."""
    from ..types.camera import Camera

    return Camera.look_at((1.5 + 0.25, 1.5 - 0.35, 3.6), (1.5, 1.5, 0.0), (0.0, 1.0, 0.0), 19.0, width, height)


def view_box(scene, camera) -> tuple[np.ndarray, np.ndarray]:
    """The box of the scene's slab (its control points' z range grown by the yarn radius twice, which
    holds every yarn) that the camera's view rays cross: the frame's corner rays met with the slab's
    top and bottom planes, cut to the scene's box. A yarn cut at this box is cut outside the view."""
    from ..types.camera import pixel_rays

    r = 2.0 * float(scene.radius.max())
    lo, hi = scene.points.min(axis=0) - r, scene.points.max(axis=0) + r
    o, d = pixel_rays(camera)
    o, d = o.reshape(camera.height, camera.width, 3), d.reshape(camera.height, camera.width, 3)
    corners = [(0, 0), (0, -1), (-1, 0), (-1, -1)]
    pts = [o[i, j] + (z - o[i, j, 2]) / d[i, j, 2] * d[i, j] for i, j in corners for z in (lo[2], hi[2])]
    # the corner rays pass through pixel centres: half a pixel more, at the farthest depth
    pad = float(np.max([np.linalg.norm(p - camera.eye) for p in pts])) * footprint(camera, camera.target) \
        / float(np.linalg.norm(np.subtract(camera.target, camera.eye)))
    box_lo = np.maximum(np.min(pts, axis=0) - pad, lo)
    box_hi = np.minimum(np.max(pts, axis=0) + pad, hi)
    box_lo[2], box_hi[2] = lo[2], hi[2]
    return box_lo, box_hi


def judge(scene, camera, voxel_size: float, out_dir: Path, *, spp: int = 64, seed: int = 0, device=None,
          density_scale: float | None = None, grid=None, **voxelize_kw) -> dict:
    """Voxelize ``scene`` at ``voxel_size`` over :func:`view_box` (clvox.voxelize's defaults but
    ``voxelize_kw``; or take ``grid``), export it, render it and the curves from ``camera`` and
    :func:`compare` them; with the seconds of the voxelization and of the two renders.
    ``density_scale``: the export's (default: its own)."""
    import clvox

    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    if grid is None:
        grid = clvox.voxelize(scene, voxel_size, bounds=view_box(scene, camera), device=device, **voxelize_kw)
    t1 = time.perf_counter()
    exp = clvox.export.mitsuba(grid, out_dir / "volume", camera=camera, density_scale=density_scale)
    curves = out_dir / "volume" / "curves.txt"
    write_curves(scene, curves)
    vol_xml = _alpha_scene(exp.scene_xml, out_dir / "volume" / "alpha_volume.xml", None)
    cur_xml = _alpha_scene(exp.scene_xml, out_dir / "volume" / "alpha_curves.xml", curves)
    t2 = time.perf_counter()
    av = render_alpha(vol_xml, spp, seed)
    ac = render_alpha(cur_xml, spp, seed + 1)
    t3 = time.perf_counter()
    fig = compare(av, ac, end_mask(scene, camera))
    fig.update(voxel_size=float(voxel_size), density_mode=grid.meta.get("density_mode", "exact fill"),
               spp=int(spp), density_scale=exp.density_scale, seconds_voxelize=t1 - t0, seconds_render=t3 - t2)
    return fig


def footprint(camera, point) -> float:
    """The world size of a pixel at ``point`` (perspective camera)."""
    _, depth = camera.project(np.asarray(point, np.float64))
    return float(depth) * 2.0 * np.tan(np.radians(camera.fov_deg) / 2) / camera.height


def weave_figures(*, spp: int = 32, device=None, out_dir=None, **voxelize_kw) -> list[dict]:
    """:func:`judge` of :func:`weave_scene` from :func:`weave_camera` at the voxel sizes of
    VOXELS_PER_FOOTPRINT (of the footprint at the weave's centre), with the yarn's medium of
    OPTICAL_DEPTH across its diameter."""
    import tempfile

    scene, camera = weave_scene(), weave_camera()
    fp = footprint(camera, (1.5, 1.5, 0.0))
    scale = OPTICAL_DEPTH / (2.0 * WEAVE["radius"])
    out = []
    for k in VOXELS_PER_FOOTPRINT:
        with tempfile.TemporaryDirectory(dir=out_dir) as d:
            f = judge(scene, camera, fp / k, Path(d), spp=spp, device=device, density_scale=scale, **voxelize_kw)
        f.update(scene="plain weave", voxels_per_footprint=k, footprint=fp, radius_px=WEAVE["radius"] / fp)
        out.append(f)
    return out


def floor_figures(*, spp: int = 32, device=None, out_dir=None, **voxelize_kw) -> list[dict]:
    """The reconstruction floor: a straight yarn of the weave's radius, from the weave camera's
    distance, voxelized by clvox and as its exact fill fractions (:mod:`.tubes`, 8^3 points per
    voxel, exported the same way), judged as :func:`weave_figures` does, at the same voxel sizes.
    ``seconds_voxelize``: clvox's voxelization, or the exact fill's supersampling."""
    import tempfile

    from ..types.camera import Camera
    from ..types.grid import SparseGrid
    from .tubes import Tube, reference
    import clvox

    r = WEAVE["radius"]
    tube = Tube.segment((-2.0, 0.013, 0.021), (2.0, 0.013, 0.021), r)
    pts, _ = tube.centreline()
    scene = clvox.Scene([pts], radius=r)
    ref_cam = weave_camera()
    dist = float(np.linalg.norm(np.subtract(ref_cam.eye, ref_cam.target)))
    camera = Camera.look_at((0.15, -0.2, dist), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), ref_cam.fov_deg, ref_cam.width,
                            ref_cam.height)
    fp = footprint(camera, (0.0, 0.0, 0.0))
    scale = OPTICAL_DEPTH / (2.0 * r)
    out = []
    for k in VOXELS_PER_FOOTPRINT:
        t0 = time.perf_counter()
        grid = clvox.voxelize(scene, fp / k, bounds=view_box(scene, camera), device=device, **voxelize_kw)
        t1 = time.perf_counter()
        spec = grid.spec
        fill = reference(tube, spec.origin, spec.voxel_size, spec.shape)["fill"].astype(np.float32)
        exact = SparseGrid.from_dense(spec, {"density": fill, "hits": (fill > 0).astype(np.uint32)}, keep=fill > 0)
        t2 = time.perf_counter()
        for name, g, seconds in (("clvox", grid, t1 - t0), ("exact fill", exact, t2 - t1)):
            with tempfile.TemporaryDirectory(dir=out_dir) as d:
                f = judge(scene, camera, fp / k, Path(d), spp=spp, density_scale=scale, grid=g)
            f.update(scene=f"straight yarn, {name}", voxels_per_footprint=k, footprint=fp, radius_px=r / fp,
                     seconds_voxelize=seconds)
            out.append(f)
    return out
