"""Mitsuba 0.6's two-level grid: ``hgridvolume`` dictionaries plus one ``gridvolume`` file per block.

For users of the renderer the paper used (Mitsuba 0.x, ``heterogeneous`` medium with the
``microflake`` phase function). Written, and read back by :func:`read_mitsuba06` in the tests;
not rendered here (Mitsuba 0.6 is not installed). Directory::

    scene.xml                    Mitsuba 0.6 scene (version 0.6.0): volpath, camera, light, one cube
    density.hgrid                dictionaries (below), one per field
    albedo.hgrid                 (when the grid has albedo)
    orientation.hgrid            (when the grid has fiber moments)
    blocks/density_XXX_YYY_ZZZ.vol      encoding 3 (uint8 -> [0, 1]), 1 channel
    blocks/albedo_XXX_YYY_ZZZ.vol       encoding 3, 3 channels
    blocks/orientation_XXX_YYY_ZZZ.vol  encoding 4 (quantized directions, 2 bytes per voxel)

A dictionary (read by Mitsuba 0.6's ``hgridvolume``) is little-endian: 6 float32, the box of
the coarse grid (xmin, ymin, zmin, xmax, ymax, zmax; it spans whole bricks, so it may reach past
the grid); 3 int32, the coarse resolution (bricks along x, y, z); then one int32 triple (x, y, z)
per occupied brick, to the end of the file. Brick (x, y, z) is read from
``prefix + "%03i_%03i_%03i" % (x, y, z) + postfix``.

Block files: Mitsuba 0.6's ``gridvolume`` puts sample 0 at the file's bbox min and sample
res - 1 at its max (vertex-centred) and returns 0 outside. Each block file therefore holds the
brick's voxels plus a 1-voxel apron (edge voxels repeated outside the grid) and its bbox runs
from the centre of the first apron voxel to the centre of the last: lookups anywhere inside the
brick interpolate between the same voxel centres as the dense grid. Bricks at the grid's far
faces are cropped to the grid. Empty voxels hold albedo and orientation of their occupied
neighbours (0.6 interpolates every voxel's direction, and encoding 4 cannot store "none").
"""
from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..types.camera import Camera, Light
from ..types.grid import SparseGrid, principal_direction
from .layout import occupied_bricks, pool_index, take
from .stream import TASK_VOXELS, run_tasks
from .vol import ENC_QDIR, ENC_UINT8, quantize_directions, quantize_unit, read_vol, write_vol
from .scene_xml import box_transform, light_elements, xml_num, xml_vec
from .volumes import fill_empty

DICT_HEAD = struct.Struct("<6f3i")


def write_mitsuba06(grid: SparseGrid, out: Path, *, brick_size: int, camera: Camera, light: Light,
                    density_scale: float, stddev: float, albedo: float, spp: int, threads: int = 1) -> dict[str, int]:
    """Write the Mitsuba 0.6 files of ``grid`` into the new directory ``out``; returns {relative path: bytes}.

    Bricks of one size are computed together, about ``TASK_VOXELS`` voxels at a time, on
    ``threads`` threads."""
    out.mkdir()
    (out / "blocks").mkdir()
    b, h = brick_size, grid.voxel_size
    shape = np.asarray(grid.shape)
    occ = occupied_bricks(grid, b)
    nb = np.asarray(occ.shape[::-1])
    fields = ["density"] + (["albedo"] if "albedo" in grid.fields else []) + (["orientation"] if "moments" in grid.fields else [])
    cells = np.stack(np.nonzero(occ)[::-1], axis=1)  # (x, y, z), z-major order
    lo = cells * b
    size = np.minimum(lo + b, shape) - lo
    tasks = []
    for s in np.unique(size, axis=0):
        same = np.flatnonzero(np.all(size == s, axis=1))
        per = max(1, TASK_VOXELS // int(np.prod(s + 4)))
        tasks += [(same[k:k + per], s) for k in range(0, len(same), per)]
    parts: dict[int, dict[str, int]] = {}

    def run(task) -> tuple[int, dict[str, int]]:
        t, (members, s) = task
        data = _brick_data(grid, lo[members], s, fields)
        written = {}
        for j, k in enumerate(members):
            c = cells[k]
            bbox = (grid.spec.lo + (lo[k] - 0.5) * h, grid.spec.lo + (lo[k] + s + 0.5) * h)
            for name, arr in data.items():
                rel = f"blocks/{name}_{c[0]:03d}_{c[1]:03d}_{c[2]:03d}.vol"
                written[rel] = write_vol(out / rel, arr[j], bbox, ENC_QDIR if name == "orientation" else ENC_UINT8)
        return t, written

    run_tasks(run, enumerate(tasks), threads, lambda r: parts.__setitem__(*r))
    files = {rel: n for t in sorted(parts) for rel, n in parts[t].items()}
    box = np.concatenate([grid.spec.lo, grid.spec.lo + nb * b * h])
    blob = DICT_HEAD.pack(*box, *nb) + cells.astype("<i4").tobytes()
    for name in fields:
        (out / f"{name}.hgrid").write_bytes(blob)
        files[f"{name}.hgrid"] = len(blob)
    xml = scene06_xml(grid, fields, camera, light, density_scale=density_scale, stddev=stddev, albedo=albedo, spp=spp)
    (out / "scene.xml").write_text(xml)
    files["scene.xml"] = len(xml.encode())
    return files


def _brick_data(grid: SparseGrid, lo: np.ndarray, size, fields: list[str]) -> dict[str, np.ndarray]:
    """The bytes of the block files of bricks ``lo`` (n, 3) of one ``size``: (n, Z, Y, X[, C]) uint8
    per field, each brick with its 1-voxel apron (the neighbours' fill needs a second ring)."""
    ring = pool_index(grid, lo - 2, np.asarray(size) + 4)
    inner = (slice(None),) + (slice(1, -1),) * 3
    dens2 = take(grid, "density", ring)
    occupied = dens2 > 0
    data = {"density": quantize_unit(dens2[inner])}
    if "albedo" in fields:
        alb = fill_empty(take(grid, "albedo", ring).astype(np.float32, copy=False), occupied, batch=1)
        data["albedo"] = quantize_unit(alb[inner])
    if "orientation" in fields:
        filled = fill_empty(take(grid, "moments", ring).astype(np.float32, copy=False), occupied, batch=1)
        data["orientation"] = quantize_directions(principal_direction(filled[inner]))
    return data


def scene06_xml(grid: SparseGrid, fields: list[str], camera: Camera, light: Light, *, density_scale: float,
                stddev: float, albedo: float, spp: int) -> str:
    """A Mitsuba 0.6 scene: ``heterogeneous`` medium (Woodcock tracking, microflake phase) in one cube."""
    root = ET.Element("scene", version="0.6.0")
    integ = ET.SubElement(root, "integrator", type="volpath")
    ET.SubElement(integ, "integer", name="maxDepth", value="64")
    ET.SubElement(integ, "boolean", name="hideEmitters", value="true")
    med = ET.SubElement(root, "medium", type="heterogeneous", id="cloth")
    ET.SubElement(med, "string", name="method", value="woodcock")
    for name in fields:
        v = ET.SubElement(med, "volume", name=name, type="hgridvolume")
        ET.SubElement(v, "string", name="filename", value=f"{name}.hgrid")
        ET.SubElement(v, "string", name="prefix", value=f"blocks/{name}_")
        ET.SubElement(v, "string", name="postfix", value=".vol")
    if "albedo" not in fields:
        v = ET.SubElement(med, "volume", name="albedo", type="constvolume")
        ET.SubElement(v, "spectrum", name="value", value=xml_num(albedo))
    ET.SubElement(med, "float", name="scale", value=xml_num(density_scale))
    ph = ET.SubElement(med, "phase", type="microflake")
    ET.SubElement(ph, "float", name="stddev", value=xml_num(stddev))
    shape = ET.SubElement(root, "shape", type="cube")
    box_transform(shape, "toWorld", grid.spec.lo, grid.spec.hi, unit_cube=True)
    ET.SubElement(shape, "ref", name="interior", id="cloth")
    kind = "perspective" if camera.projection == "perspective" else "orthographic"
    sensor = ET.SubElement(root, "sensor", type=kind)
    if kind == "perspective":
        ET.SubElement(sensor, "string", name="fovAxis", value="y")
        ET.SubElement(sensor, "float", name="fov", value=xml_num(camera.fov_deg))
    ET.SubElement(sensor, "float", name="nearClip", value=xml_num(camera.near))
    ET.SubElement(sensor, "float", name="farClip", value=xml_num(camera.far))
    t = ET.SubElement(sensor, "transform", name="toWorld")
    if kind == "orthographic":
        half_w = camera.ortho_height / 2 * camera.aspect
        ET.SubElement(t, "scale", x=xml_num(half_w), y=xml_num(half_w), z="1")
    ET.SubElement(t, "lookat", origin=xml_vec(camera.eye), target=xml_vec(camera.target), up=xml_vec(camera.up))
    smp = ET.SubElement(sensor, "sampler", type="independent")
    ET.SubElement(smp, "integer", name="sampleCount", value=str(int(spp)))
    film = ET.SubElement(sensor, "film", type="hdrfilm")
    ET.SubElement(film, "integer", name="width", value=str(camera.width))
    ET.SubElement(film, "integer", name="height", value=str(camera.height))
    ET.SubElement(film, "rfilter", type="box")
    light_elements(root, light)
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def read_hgrid(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ``.hgrid`` dictionary: (box (2, 3) float32, coarse resolution (3,), brick coords (n, 3) x, y, z)."""
    blob = Path(path).read_bytes()
    *box, rx, ry, rz = DICT_HEAD.unpack_from(blob)
    cells = np.frombuffer(blob, "<i4", offset=DICT_HEAD.size).reshape(-1, 3)
    return np.asarray(box, np.float32).reshape(2, 3), np.array([rx, ry, rz]), cells


def read_mitsuba06(out: Path, field: str) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]]:
    """Per brick (x, y, z) of ``field``'s dictionary: (raw data (Z, Y, X, C) with apron, bbox (2, 3))."""
    out = Path(out)
    _, _, cells = read_hgrid(out / f"{field}.hgrid")
    blocks = {}
    for c in cells:
        data, bbox, _ = read_vol(out / f"blocks/{field}_{c[0]:03d}_{c[1]:03d}_{c[2]:03d}.vol")
        blocks[tuple(int(v) for v in c)] = (data, bbox)
    return blocks
