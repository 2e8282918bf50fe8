"""What the compositor's builds share: shading constants, the shadow map's geometry (the light's
orthographic camera framing the slices), the slice order keys, the overlays' host helpers
(orientation colours of a grid's voxels, block outlines), and the memory a preview needs
(:func:`memory_estimate`, before anything is allocated)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import fmt_bytes
from ..errors import InputError
from ..types.camera import Camera, Light
from ..types.grid import principal_direction
from ..types.slices import FIELDS, Slices

SHADINGS = {"kajiya-kay": 0, "flat": 1, "tangent": 2}
ENTRY_BYTES = 48  # device bytes of a (tile, slice) entry: key and value, twice over in the sort, its scratch
MIN_TILE = 8  # pixels a tile side, the smallest of the OpenCL build's tiles
OUTLINE_RGB = (1.0, 0.0, 0.0)
OUTLINE_HIDDEN = 0.35


@dataclass(frozen=True)
class Shading:
    """Shading constants: Kajiya-Kay weights (``specular`` ks, ``exponent`` p, ``diffuse`` kd),
    the early-termination transmittance ``t_min`` and the premultiplied ``background``."""

    mode: str = "kajiya-kay"
    specular: float = 0.3
    exponent: float = 32.0
    diffuse: float = 1.0
    t_min: float = 1e-4
    background: tuple = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ShadowMap:
    """Geometry of the deep opacity map: the light's orthographic camera, its size and the layer
    spacing ``delta`` (world units along the light)."""

    camera: Camera
    size: int
    delta: float

    def world_to_light(self) -> np.ndarray:
        """(3, 4) affine map of world points to light (column, row, depth), float64."""
        return camera_affine(self.camera)


def camera_affine(cam: Camera) -> np.ndarray:
    """(3, 4) affine map world -> (column, row, view depth) of an orthographic camera."""
    if cam.projection != "orthographic":
        raise InputError("camera_affine needs an orthographic camera")
    r, u, f = cam.basis()
    eye = np.asarray(cam.eye)
    sx, sy = cam.ortho_height / 2 * cam.aspect, cam.ortho_height / 2
    m = np.zeros((3, 4))
    m[0, :3], m[0, 3] = r * (0.5 * cam.width / sx), 0.5 * cam.width - r @ eye * (0.5 * cam.width / sx)
    m[1, :3], m[1, 3] = -u * (0.5 * cam.height / sy), 0.5 * cam.height + u @ eye * (0.5 * cam.height / sy)
    m[2, :3], m[2, 3] = f, -f @ eye
    return m


def light_camera(lo, hi, light: Light, size: int) -> Camera:
    """The orthographic camera of a directional light framing the box [lo, hi] (square pixels)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6 * max(1.0, float(np.abs(centre).max())))
    d = np.asarray(light.direction, np.float64)
    up = np.eye(3)[int(np.argmin(np.abs(d)))]
    probe = Camera.orthographic(centre - d * 2 * radius, centre, up, 1.0, size, size)
    r, u, _ = probe.basis()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) - centre
    extent = 2 * max(np.abs(corners @ r).max(), np.abs(corners @ u).max(), 1e-9 * radius)
    return Camera.orthographic(centre - d * 2 * radius, centre, up, extent * (1 + 2.0 / size), size, size,
                               near=radius * 0.5, far=radius * 3.5)


def sort_keys(slices: Slices, cam: Camera) -> np.ndarray:
    """float32 sort keys as ``project_slices`` computes them."""
    dc = slices.centers.astype(np.float32) - np.asarray(cam.eye, np.float32)
    if cam.projection == "perspective":
        return dc[:, 0] * dc[:, 0] + dc[:, 1] * dc[:, 1] + dc[:, 2] * dc[:, 2]
    f = np.asarray(cam.basis()[2], np.float32)
    return dc[:, 0] * f[0] + dc[:, 1] * f[1] + dc[:, 2] * f[2]


def voxel_colors(grid) -> np.ndarray:
    """(n_blocks * B^3, 4) uint8 per pool voxel: |principal fiber direction| * 255 and a hit flag."""
    cached = getattr(grid, "_preview_voxel_rgb", None)
    if cached is not None:
        return cached
    m = grid.fields["moments"]
    hit = grid.fields["hits"] > 0 if "hits" in grid.fields else np.any(m != 0, axis=-1)
    w = np.abs(principal_direction(m.reshape(-1, 6)))
    rgb = np.round(np.clip(w, 0, 1) * 255).astype(np.uint8)
    out = np.concatenate([rgb, hit.reshape(-1, 1).astype(np.uint8)], axis=1)
    out = np.ascontiguousarray(out)
    grid._preview_voxel_rgb = out
    return out


def block_edges(grid) -> np.ndarray:
    """(E, 2, 3) float32 world endpoints of the unique edges of the grid's occupied blocks."""
    coords = grid.block_coords().astype(np.int64)
    if len(coords) == 0:
        return np.zeros((0, 2, 3), np.float32)
    size = grid.block_size * grid.voxel_size
    out = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        starts = []
        for d0 in (0, 1):
            for d1 in (0, 1):
                s = coords.copy()
                s[:, others[0]] += d0
                s[:, others[1]] += d1
                starts.append(s)
        starts = np.unique(np.concatenate(starts), axis=0)
        ends = starts.copy()
        ends[:, axis] += 1
        out.append(np.stack([starts, ends], axis=1))
    edges = np.concatenate(out).astype(np.float64) * size + np.asarray(grid.origin)
    return np.ascontiguousarray(edges.astype(np.float32))


def blend_outlines(rgba: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Outline colour over ``rgba`` (premultiplied) where ``mask`` is 2 (in front) or 1 (hidden)."""
    w = np.where(mask == 2, 1.0, np.where(mask == 1, OUTLINE_HIDDEN, 0.0)).astype(np.float32)[..., None]
    line = np.array([*OUTLINE_RGB, 1.0], np.float32)
    return np.ascontiguousarray(rgba * (1 - w) + line * w)


def shadow_map_geometry(lo, hi, max_radius, light, size, delta) -> ShadowMap:
    """The shadow map of ``size``^2 light pixels over the box [lo, hi]; layers ``delta`` apart (world
    units; default one yarn diameter, 2 ``max_radius``)."""
    delta = float(delta) if delta is not None else max(2.0 * max_radius, 1e-9)
    return ShadowMap(light_camera(lo, hi, light, size), size, delta)


# --------------------------------------------------------------------------------------------
# Memory


def default_max_entries(global_mem: int, max_alloc: int) -> int:
    """The (tile, slice) entries one band may hold on a device of these limits (bytes)."""
    return int(max(2**20, min(max_alloc // 4, global_mem // ENTRY_BYTES, 2**31 - 1)))


@dataclass(frozen=True)
class PreviewMemory:
    """Bytes a preview needs, by where they live: ``device`` (the OpenCL buffers) and ``host``
    (the downloaded image and the file writer's arrays); ``parts`` names each figure."""

    device: int
    host: int
    parts: dict

    def describe(self) -> str:
        return ", ".join(f"{k} {fmt_bytes(v)}" for k, v in self.parts.items() if v)


#: Host bytes per pixel of writing the image (clvox.types.image): OpenEXR holds half RGBA, float Z
#: and half coverage copies (14); PNG an RGBA uint8 array and PIL's copy of it (8).
WRITER_BYTES = {".exr": 14, ".png": 8}


def preview_memory(camera: Camera, n_slices: int, tile_entries: int | None, *, shadows: bool = True,
                   shadow_size: int = 512, aovs: bool = False, image_file: str = ".png") -> PreviewMemory:
    """The bytes of :func:`clvox.compositor.memory_estimate` for ``n_slices`` slices whose tile
    entries are bounded by ``tile_entries`` (None: unknown, left out)."""
    px = camera.width * camera.height
    parts = {"image": px * (24 + (20 if aovs else 0)), "shadow map": 20 * shadow_size ** 2 if shadows else 0,
             "slices": n_slices * sum(np.dtype(dt).itemsize * int(np.prod(sh)) for dt, sh in FIELDS.values())}
    if tile_entries is not None:
        parts["tile entries"] = ENTRY_BYTES * tile_entries
    host = {"downloaded image": px * (24 + (20 if aovs else 0)),
            "image file": px * WRITER_BYTES.get(str(image_file).lower(), max(WRITER_BYTES.values()))}
    return PreviewMemory(sum(parts.values()), sum(host.values()), {**parts, **host})


def entry_bound_camera(camera: Camera) -> tuple[bool, float, int, int]:
    """What the tile entry bound needs of ``camera``: (perspective, scale: the focal length in
    pixels, else pixels per world unit, tiles across, tiles down) for tiles of ``MIN_TILE`` pixels."""
    tiles_x, tiles_y = -(-camera.width // MIN_TILE), -(-camera.height // MIN_TILE)
    if camera.projection == "perspective":
        return True, camera.height / 2 / np.tan(np.radians(camera.fov_deg) / 2), tiles_x, tiles_y
    return False, camera.height / camera.ortho_height, tiles_x, tiles_y
