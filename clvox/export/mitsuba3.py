"""Mitsuba 3 export: ``.vol`` grid volumes and a ``scene.xml`` that ``mitsuba.load_file`` loads as it is.

Output directory::

    scene.xml         volpath integrator, camera, light, one cube + heterogeneous medium per box
    export.json       what was written and why (layout, boxes, recommended variant, parameters)
    volumes/          b00000.density.vol, b00000.albedo.vol, b00000.sggx.vol, ... (float32)
    compact.clvc      optional: the paper's 3-byte-per-voxel format (:mod:`clvox.export.compact`)
    mitsuba06/        optional: Mitsuba 0.6 hgridvolume scene (:mod:`clvox.export.mitsuba06`)

Layouts. ``auto`` (the default): a few large boxes around the cloth, each a cube with its own
medium, chosen by a cost model (:func:`clvox.export.layout.split_boxes`): the bounding box of the
occupied bricks of ``AUTO_BRICK`` voxels is split where one box costs more than two, the cost of a
box being its voxels (apron included) plus ``MEDIUM_VOXELS`` per medium, at most ``MAX_MEDIA``
boxes; a single box over the whole grid is written as ``dense``. Rays skip the empty space
outside the boxes, and each medium has its own majorant (Mitsuba 3.9 has no majorant grid: a
mostly empty box pays null collisions everywhere), while the media stay few: ``llvm_ad_rgb``'s
compile time and its per-sample cost grow with the number of media (docs/formats.md, "Media":
what bench/render.py measured, and why these constants). ``dense``: one cube over the whole grid
with one medium. ``bricks``: the grid's box is cut into bricks of ``brick_size`` voxels; each
occupied brick (one that holds interpolated density, see :mod:`clvox.export.layout`) gets a cube
with its own medium, or with ``merge=True`` (the default) the occupied bricks are covered exactly
by fewer boxes.

Geometry (measured with Mitsuba 3.9.1). A ``gridvolume`` fills its local [0, 1]^3, placed by its
``to_world``; voxel centres are at (i + 1/2) / N; a ``cube`` spans [-1, 1]^3. Each box's volume
holds the box's voxels plus a 1-voxel apron of the neighbouring voxels (edge voxels repeated
outside the grid, like the dense volume's ``clamp``), so trilinear lookups inside the box equal
the dense volume's. Each box's cube is shrunk by ``gap / 2`` on every side, with
``gap = GAP_FACTOR * (1 + max |p|)`` (p: the grid's corners, world units): Mitsuba offsets the
ray leaving a cube by about RayEpsilon * (1 + max |p|) (RayEpsilon = 8.9e-5) and so skips an
entry face closer than that. Measured on a 54-brick scene (scalar_rgb, RMSE against the dense
render in units of the dense-vs-dense noise): factor 0 leaves seams (3.2x the noise, 19 %
darker), 1e-5 loses whole bricks (82 % darker), 1e-4, 3e-4, 1e-3 and 3e-3 all match within
noise; 3e-4 keeps a 3x margin over the offset while the vacuum slab stays thin.

Camera and light follow :mod:`clvox.types.camera`: Mitsuba's ``look_at`` with ``fov_axis = "y"`` and a
box pixel filter frames exactly the picture :meth:`Camera.project` describes; the directional
light's ``direction`` is its direction of travel, as Mitsuba's ``directional`` emitter takes it;
the light's ambient term becomes a ``constant`` environment (hidden from camera rays).
"""
from __future__ import annotations

import dataclasses
import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..checks import callback, flag, instance, nonnegative, one_of, positive, positive_int, within
from ..errors import InputError
from ..rendering import LLVM_MAX_MEDIA
from ..types.camera import Camera, Light
from ..types.grid import SparseGrid
from .layout import brick_boxes, cubes_in, merge_boxes, occupied_bricks, split_boxes
from .outdir import check_destination, staged_dir
from .scene_xml import box_transform, light_elements, xml_num, xml_vec
from .stream import TASK_VOXELS, default_threads, run_tasks
from .vol import write_vol_rows
from .volumes import boxes_volumes

LAYOUTS = ("auto", "bricks", "dense")
GAP_FACTOR = 3e-4
MEDIUM_VOXELS = 1 << 20
MAX_MEDIA = 32
AUTO_BRICK = 8


@dataclass
class ExportResult:
    """What :func:`mitsuba` wrote: ``scene_xml``, the layout and boxes, and why they were chosen."""

    out_dir: Path
    scene_xml: Path
    layout: str
    brick_size: int | None
    n_bricks: int
    n_media: int
    merged: bool
    variant: str
    notes: list[str]
    files: dict[str, int] = field(default_factory=dict)
    density_scale: float = 1.0
    sggx_sigma: float = 0.5
    gap: float = 0.0
    n_cubes: int = 0

    @property
    def volume_bytes(self) -> int:
        """Bytes of the Mitsuba 3 ``.vol`` files."""
        return sum(n for k, n in self.files.items() if k.startswith("volumes/"))

    def bytes_of(self, prefix: str) -> int:
        return sum(n for k, n in self.files.items() if k.startswith(prefix))

    def summary(self) -> str:
        rows = [("scene", str(self.scene_xml)), ("layout", self.layout),
                ("media", str(self.n_media)), ("cubes", str(self.n_cubes)),
                ("Mitsuba 3 volumes", f"{self.volume_bytes / 2**20:.2f} MiB")]
        if self.brick_size:
            rows.insert(2, ("bricks", f"{self.n_bricks} of {self.brick_size}^3"))
        for prefix, label in (("compact.clvc", "compact format"), ("mitsuba06/", "Mitsuba 0.6 files")):
            if self.bytes_of(prefix):
                rows.append((label, f"{self.bytes_of(prefix) / 2**20:.2f} MiB"))
        rows.append(("variant", self.variant))
        width = max(len(k) for k, _ in rows)
        lines = [f"{k:<{width}}  {v}" for k, v in rows]
        return "\n".join(lines + [f"note: {n}" for n in self.notes])

    def __str__(self) -> str:
        return self.summary()


@dataclass(frozen=True)
class Box:
    """A medium of the scene: voxel range [lo, hi) of its volumes, its files (relative to the
    scene), and the voxel boxes of the cubes it fills (inside [lo, hi))."""

    lo: np.ndarray
    hi: np.ndarray
    files: dict
    cubes: list


def mitsuba(grid: SparseGrid, out_dir: str | os.PathLike, *, layout: str = "auto", brick_size: int | None = None,
            merge: bool = True, camera: Camera | None = None, light: Light | None = None,
            density_scale: float | None = None, sggx_sigma: float = 0.5, albedo: float = 0.8, spp: int = 64,
            max_depth: int = 64, compact: bool = False, mitsuba06: bool = False, force: bool = False,
            progress: Callable[[int, int], None] | None = None, bricks: np.ndarray | None = None,
            medium_voxels: float | None = None, max_media: int | None = None,
            threads: int | None = None) -> ExportResult:
    """Write a Mitsuba 3 scene of ``grid`` to ``out_dir`` (see the module docstring).

    ``density_scale``: extinction per world unit of density 1 (default ``1 / voxel_size``: a
    voxel of density 1 has optical depth 1). ``sggx_sigma``: the SGGX fiber roughness (S has
    eigenvalue sigma^2 along the fiber). ``albedo``: used where the grid has no albedo field.
    ``spp`` and ``max_depth`` are the scene's defaults (``mitsuba.load_file(path, spp=...)``
    overrides them). ``compact`` / ``mitsuba06`` add those formats. ``force`` replaces a
    non-empty ``out_dir``. ``progress(done, total)`` is called after each box's volumes are
    written, in bytes of voxel data (of the boxes done, of all boxes; each box counted with its
    apron). ``bricks``: the boolean (nbz, nby, nbx) bricks to export, a superset of the grid's
    occupied ones (e.g. their union over an animation's frames, so that every frame gets the same
    boxes); default: the occupied ones. ``brick_size``: the bricks a layout is built from
    (default :func:`default_brick_size`). ``medium_voxels`` / ``max_media``: the cost of a medium
    in voxels and the most media of ``layout="auto"`` (defaults ``MEDIUM_VOXELS``, ``MAX_MEDIA``).
    ``threads``: threads computing and writing the volumes (default: every CPU this process may
    use). The whole directory appears at once, or not at all; a filesystem fault raises
    :class:`clvox.export.outdir.OutputError`.
    """
    instance("grid", grid, SparseGrid, "a clvox.SparseGrid", where="export.mitsuba")
    if "density" not in grid.fields:
        raise InputError(f"grid has no 'density' field to export (fields: {sorted(grid.fields)})")
    one_of("layout", layout, LAYOUTS)
    b = default_brick_size(grid, layout) if brick_size is None else positive_int("brick_size", brick_size,
                                                                                   unit="voxels")
    h = grid.voxel_size
    scale = 1.0 / h if density_scale is None else positive("density_scale", density_scale, unit="1/world units")
    sggx_sigma = positive("sggx_sigma", sggx_sigma)
    albedo = within("albedo", albedo, 0.0, 1.0)
    spp, max_depth = positive_int("spp", spp), positive_int("max_depth", max_depth)
    merge, compact, mitsuba06 = flag("merge", merge), flag("compact", compact), flag("mitsuba06", mitsuba06)
    if camera is not None:
        instance("camera", camera, Camera, "None or a clvox.Camera", where="export.mitsuba")
    if light is not None:
        instance("light", light, Light, "None or a clvox.Light", where="export.mitsuba")
    callback("progress", progress)
    threads = default_threads() if threads is None else positive_int("threads", threads)
    out = check_destination(out_dir, force)
    camera = camera or Camera.framing(grid.spec.lo, grid.spec.hi)
    light = light or Light()

    notes: list[str] = []
    shape = np.asarray(grid.shape)
    occ = occupied_bricks(grid, b)
    if bricks is not None:
        given = np.asarray(bricks)
        if given.dtype != bool or given.shape != occ.shape or np.any(occ & ~given):
            raise InputError(f"bricks must be a boolean {occ.shape} array covering every occupied brick of {b}^3")
        occ = given
    n_bricks, n_cells = int(occ.sum()), occ.size
    frac = n_bricks / max(1, n_cells)
    chosen = layout
    if layout != "dense" and n_bricks == 0:
        raise InputError("grid has no voxel with non-zero density: nothing to export")
    if layout == "auto":
        k = MEDIUM_VOXELS if medium_voxels is None else nonnegative("medium_voxels", medium_voxels, unit="voxels")
        m = MAX_MEDIA if max_media is None else positive_int("max_media", max_media)
        boxes = split_boxes(occ, b, shape, medium_voxels=k, max_media=m)
        cubes = [cubes_in(occ, b, shape, lo, hi) for lo, hi in boxes]
        chosen = "boxes"
        stored = sum(int(np.prod(hi - lo + 2)) for lo, hi in boxes)
        notes.append(f"layout auto -> {len(boxes)} media over {n_bricks} of {n_cells} occupied bricks of {b}^3 "
                     f"({100 * frac:.1f} %), {stored / max(1, grid.spec.n_voxels):.2f} x the grid's voxels stored, "
                     f"at {k:g} voxels per medium (at most {m} media); {sum(map(len, cubes))} cubes: the "
                     f"occupied bricks of each medium merged exactly")
    if chosen == "dense":
        boxes = [(np.zeros(3, np.int64), shape)]
        merged = False
        notes.append("dense: one cube and one medium over the whole grid")
    elif chosen == "bricks":
        boxes = merge_boxes(occ, b, shape) if merge else brick_boxes(occ, b, shape)
        merged = bool(merge)
        notes.append(f"bricks: {n_bricks} of {n_cells} bricks of {b}^3 occupied ({100 * frac:.1f} %)"
                     + (f", merged exactly into {len(boxes)} boxes" if merge else ", one cube each"))
    else:
        merged = True
    if chosen != "boxes":
        cubes = [[box] for box in boxes]
    variant = "llvm_ad_rgb" if len(boxes) <= LLVM_MAX_MEDIA else "scalar_rgb"
    if variant == "llvm_ad_rgb":
        notes.append(f"variant: llvm_ad_rgb where it runs ({len(boxes)} media <= {LLVM_MAX_MEDIA}), else scalar_rgb")
    else:
        notes.append(f"variant: scalar_rgb, because llvm_ad_rgb compiles for minutes with {len(boxes)} media "
                     f"(> {LLVM_MAX_MEDIA})" + ("" if merge else "; merge=True would need fewer"))

    lo_w, hi_w = grid.spec.lo, grid.spec.hi
    reach = float(np.max(np.abs(np.concatenate([lo_w, hi_w]))))
    gap = GAP_FACTOR * (1.0 + reach) if chosen != "dense" else 0.0
    if gap > 0.25 * h:
        notes.append(f"the brick gap {gap:.3g} (set by Mitsuba's ray offset) is {gap / h:.2f} voxels wide at this "
                     f"voxel size and distance from the origin; thin seams may show (layout='dense' has none)")

    files: dict[str, int] = {}
    with staged_dir(out, force=force) as stage:
        (stage / "volumes").mkdir()
        apron = 0 if chosen == "dense" else 1
        media = write_volumes(grid, stage, boxes, apron=apron, sggx_sigma=sggx_sigma, threads=threads,
                              files=files, progress=progress)
        media = [dataclasses.replace(m, cubes=c) for m, c in zip(media, cubes)]
        xml = scene_xml(grid, media, camera, light, apron=apron, gap=gap, density_scale=scale, albedo=albedo,
                        spp=spp, max_depth=max_depth, notes=notes)
        (stage / "scene.xml").write_text(xml)
        files["scene.xml"] = len(xml.encode())
        if compact:
            from .compact import write_compact

            files["compact.clvc"] = write_compact(grid, stage / "compact.clvc", threads=threads)
        if mitsuba06:
            from .mitsuba06 import write_mitsuba06

            b06 = grid.block_size if brick_size is None else b
            for k, v in write_mitsuba06(grid, stage / "mitsuba06", brick_size=b06, camera=camera, light=light,
                                        density_scale=scale, stddev=sggx_sigma, albedo=albedo, spp=spp,
                                        threads=threads).items():
                files[f"mitsuba06/{k}"] = v
        manifest = {
            "format": "clvox-mitsuba3-export", "version": 1, "layout": chosen, "requested_layout": layout,
            "brick_size": b if chosen != "dense" else None, "bricks_occupied": n_bricks, "bricks_total": n_cells,
            "merged": merged, "media": len(boxes), "recommended_variant": variant, "notes": notes,
            "boxes": [{"lo": [int(v) for v in m.lo], "hi": [int(v) for v in m.hi],
                       "cubes": [[[int(v) for v in lo], [int(v) for v in hi]] for lo, hi in m.cubes]} for m in media],
            "cubes": sum(len(m.cubes) for m in media),
            "density_scale": scale, "sggx_sigma": float(sggx_sigma), "gap": gap, "spp": int(spp),
            "max_depth": int(max_depth),
            "grid": {"origin": list(grid.spec.origin), "voxel_size": h, "shape": list(grid.shape),
                     "block_size": grid.block_size},
            "camera": camera.to_dict(), "light": dataclasses.asdict(light),
            "files": dict(files),
        }
        text = json.dumps(manifest, indent=2) + "\n"
        (stage / "export.json").write_text(text)
        files["export.json"] = len(text.encode())
    return ExportResult(out, out / "scene.xml", chosen, b if chosen != "dense" else None, n_bricks, len(boxes),
                        merged, variant, notes, files, scale, float(sggx_sigma), gap, sum(len(m.cubes) for m in media))


def default_brick_size(grid: SparseGrid, layout: str) -> int:
    """The bricks a layout is built from when ``brick_size`` is not given: ``AUTO_BRICK`` voxels for
    ``auto`` (fine bricks make tight boxes; the cost model keeps the media few), else the grid's blocks."""
    return AUTO_BRICK if layout == "auto" else grid.block_size


def write_volumes(grid: SparseGrid, stage: Path, boxes, *, apron: int, sggx_sigma: float, threads: int,
                  files: dict[str, int], progress: Callable[[int, int], None] | None = None) -> list[Box]:
    """Write ``volumes/bNNNNN.FIELD.vol`` of every box [(lo, hi), ...] into ``stage`` (sizes into
    ``files``) on ``threads`` threads, in tasks of about ``TASK_VOXELS`` voxels: boxes of
    one size together, or parts of a large box (whole z layers, or rows of one layer);
    ``progress(done, total)`` as each box completes, in bytes of voxel data."""
    h = grid.voxel_size
    names = ["density"] + [k for k, f in (("albedo", "albedo"), ("sggx", "moments")) if f in grid.fields]
    channels = {"density": 1, "albedo": 3, "sggx": 6}
    media, tasks, small = [], [], {}
    box_bytes = np.zeros(len(boxes), np.int64)
    for n, (lo, hi) in enumerate(boxes):
        start, stop = np.asarray(lo) - apron, np.asarray(hi) + apron
        nx, ny, nz = (int(v) for v in stop - start)
        rel = {name: f"volumes/b{n:05d}.{name}.vol" for name in names}
        for name in names:
            files[rel[name]] = 48 + 4 * channels[name] * nx * ny * nz
            box_bytes[n] += 4 * channels[name] * nx * ny * nz
        media.append(Box(np.asarray(lo), np.asarray(hi), rel, [(np.asarray(lo), np.asarray(hi))]))
        if nx * ny * nz <= TASK_VOXELS:
            small.setdefault((nx, ny, nz), []).append(n)
        elif nx * ny <= TASK_VOXELS:
            step = TASK_VOXELS // (nx * ny)
            tasks += [([(n, z, 0)], start[None] + (0, 0, z), (nx, ny, min(step, nz - z))) for z in range(0, nz, step)]
        else:
            step = max(1, TASK_VOXELS // nx)
            tasks += [([(n, z, y)], start[None] + (0, y, z), (nx, min(step, ny - y), 1))
                      for z in range(nz) for y in range(0, ny, step)]
    for size, members in small.items():
        per = max(1, TASK_VOXELS // int(np.prod(size)))
        for k in range(0, len(members), per):
            group = members[k:k + per]
            tasks.append(([(n, 0, 0) for n in group], np.stack([media[n].lo - apron for n in group]), size))
    left = np.zeros(len(boxes), np.int64)
    for members, _, _ in tasks:
        for n, _, _ in members:
            left[n] += 1
    finished = [0]
    total = int(box_bytes.sum())

    def run(task):
        members, starts, size = task
        vols = boxes_volumes(grid, starts, size, sggx_sigma=sggx_sigma)
        for j, (n, z, y) in enumerate(members):
            box = media[n]
            shape = tuple(int(v) for v in (box.hi - box.lo + 2 * apron)[::-1])
            bbox = (grid.spec.lo + (box.lo - apron) * h, grid.spec.lo + (box.hi + apron) * h)
            for name, data in vols.items():
                write_vol_rows(stage / box.files[name], shape, bbox, data[j], (z, y))
        return [n for n, _, _ in members]

    def done(ns):
        for n in ns:
            left[n] -= 1
            if not left[n]:
                finished[0] += int(box_bytes[n])
                if progress is not None:
                    progress(finished[0], total)

    run_tasks(run, tasks, threads, done)
    return media


# -- scene.xml ---------------------------------------------------------------------------------

def _prop(parent: ET.Element, tag: str, name: str, value) -> ET.Element:
    return ET.SubElement(parent, tag, name=name, value=str(value))


def camera_element(parent: ET.Element, camera: Camera, spp="$spp") -> ET.Element:
    """The ``sensor`` of ``camera`` (see the module docstring for the convention)."""
    kind = "perspective" if camera.projection == "perspective" else "orthographic"
    s = ET.SubElement(parent, "sensor", type=kind)
    if kind == "perspective":
        _prop(s, "string", "fov_axis", "y")
        _prop(s, "float", "fov", xml_num(camera.fov_deg))
    _prop(s, "float", "near_clip", xml_num(camera.near))
    _prop(s, "float", "far_clip", xml_num(camera.far))
    t = ET.SubElement(s, "transform", name="to_world")
    if kind == "orthographic":
        # Mitsuba's orthographic film spans [-1, 1] across its width: scale to the window's half width
        half_w = camera.ortho_height / 2 * camera.aspect
        ET.SubElement(t, "scale", x=xml_num(half_w), y=xml_num(half_w), z="1")
    ET.SubElement(t, "lookat", origin=xml_vec(camera.eye), target=xml_vec(camera.target), up=xml_vec(camera.up))
    smp = ET.SubElement(s, "sampler", type="independent")
    _prop(smp, "integer", "sample_count", spp)
    film = ET.SubElement(s, "film", type="hdrfilm")
    _prop(film, "integer", "width", camera.width)
    _prop(film, "integer", "height", camera.height)
    _prop(film, "string", "pixel_format", "rgb")
    ET.SubElement(film, "rfilter", type="box")
    return s


def scene_xml(grid: SparseGrid, media: list[Box], camera: Camera, light: Light, *, apron: int, gap: float,
              density_scale: float, albedo: float, spp: int, max_depth: int, notes: list[str]) -> str:
    """The text of ``scene.xml`` for boxes ``media`` whose files lie relative to it."""
    root = ET.Element("scene", version="3.0.0")
    root.append(ET.Comment(" written by clvox.export.mitsuba; " + "; ".join(notes).replace("--", "-") + " "))
    ET.SubElement(root, "default", name="spp", value=str(int(spp)))
    ET.SubElement(root, "default", name="max_depth", value=str(int(max_depth)))
    integ = ET.SubElement(root, "integrator", type="volpath")
    _prop(integ, "integer", "max_depth", "$max_depth")
    _prop(integ, "boolean", "hide_emitters", "true")
    camera_element(root, camera)
    light_elements(root, light)
    h = grid.voxel_size
    origin = grid.spec.lo
    for n, box in enumerate(media):
        mid = f"medium{n:05d}"
        m = ET.SubElement(root, "medium", type="heterogeneous", id=mid)
        vlo, vhi = origin + (box.lo - apron) * h, origin + (box.hi + apron) * h
        v = ET.SubElement(m, "volume", type="gridvolume", name="sigma_t")
        _prop(v, "string", "filename", box.files["density"])
        box_transform(v, "to_world", vlo, vhi, unit_cube=False)
        if "albedo" in box.files:
            v = ET.SubElement(m, "volume", type="gridvolume", name="albedo")
            _prop(v, "string", "filename", box.files["albedo"])
            box_transform(v, "to_world", vlo, vhi, unit_cube=False)
        else:
            _prop(m, "float", "albedo", xml_num(albedo))
        _prop(m, "float", "scale", xml_num(density_scale))
        if "sggx" in box.files:
            ph = ET.SubElement(m, "phase", type="sggx")
            v = ET.SubElement(ph, "volume", type="gridvolume", name="S")
            _prop(v, "string", "filename", box.files["sggx"])
            box_transform(v, "to_world", vlo, vhi, unit_cube=False)
        else:
            ET.SubElement(m, "phase", type="isotropic")
        for lo, hi in box.cubes:
            s = ET.SubElement(root, "shape", type="cube")
            box_transform(s, "to_world", origin + np.asarray(lo) * h + gap / 2, origin + np.asarray(hi) * h - gap / 2,
                          unit_cube=True)
            ET.SubElement(s, "bsdf", type="null")
            ET.SubElement(s, "ref", name="interior", id=mid)
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
