"""What the compositor's builds share: shading constants, the chord table of a profile (the slab
rule of docs/compositor.md), the slabs' planes and box, the shadow map's geometry (the light's
orthographic camera framing the slabs), the slice order keys, the overlays' host helpers
(orientation colours of a grid's voxels, block outlines), and the memory a preview needs
(:func:`memory_estimate`, before anything is allocated)."""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from ..checks import fmt_bytes
from ..errors import InputError
from ..types.camera import Camera, Light
from ..types.profile import SliceProfile
from ..types.slices import FIELDS, Slices

SHADINGS = {"kajiya-kay": 0, "flat": 1, "tangent": 2}
DEFAULT_OPACITY = 5.0
CHORD_ANGLES = 64  # line directions of the chord table over half a turn
CHORD_SUPERSAMPLE = 4  # density samples per table step along a line, and 2 offsets per line bin
ENTRY_BYTES = 48  # device bytes of a (tile, slice) entry: key and value, twice over in the sort, its scratch
SLAB_PLANE_BYTES = 20  # device bytes of a slab's planes (project_slices: near plane float4, z_far float)
MIN_TILE = 8  # pixels a tile side, the smallest of the OpenCL build's tiles
SHADOW_SIZE = 512  # light pixels a side of the default shadow map ...
SMALL_SHADOW_SIZE = 256  # ... and of images at most SMALL_IMAGE_SIDE pixels a side
SMALL_IMAGE_SIDE = 512
OUTLINE_RGB = (1.0, 0.0, 0.0)
OUTLINE_HIDDEN = 0.35


@dataclass(frozen=True)
class Shading:
    """Shading constants: Kajiya-Kay weights (``specular`` ks, ``exponent`` p, ``diffuse`` kd),
    the early-termination transmittance ``t_min``, the premultiplied ``background`` and the
    ``opacity``: the optical depth along a diameter of a yarn whose density is its profile's mean
    (dimensionless; 5 leaves 0.7 % of the light through a yarn's centre; docs/compositor.md)."""

    mode: str = "kajiya-kay"
    specular: float = 0.3
    exponent: float = 32.0
    diffuse: float = 1.0
    t_min: float = 1e-4
    background: tuple = (0.0, 0.0, 0.0, 0.0)
    opacity: float = DEFAULT_OPACITY


@dataclass(frozen=True, eq=False)
class ChordTable:
    """Line integrals of a profile's density across its unit disc (docs/compositor.md).

    ``table[k, j, i]`` (float32, (ANGLES, NQ, NS + 1)) is the integral of the density along the line
    of direction d = (cos(pi k / ANGLES), sin(pi k / ANGLES)) at offset q_j = -1 + (2 j + 1) / NQ
    along e = (-d.y, d.x), from s = -1 to s_i = -1 + 2 i / NS (lengths in units of the slice
    radius; the density is the profile's nearest texel inside the unit disc, 0 outside), averaged
    over the offsets of bin j. ``mean_density`` is the profile's mean over the unit disc.
    """

    table: np.ndarray
    mean_density: float

    @property
    def shape(self) -> tuple[int, int, int]:
        """(ANGLES, NQ, NS)."""
        a, q, s1 = self.table.shape
        return a, q, s1 - 1

    def kappa(self, opacity: float) -> float:
        """Extinction per radius of unit density that gives ``opacity`` across a mean yarn."""
        return float(opacity) / (2.0 * self.mean_density) if self.mean_density > 0 else 0.0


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


_chord_tables: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def chord_table(profile: SliceProfile) -> ChordTable:
    """The :class:`ChordTable` of ``profile`` (built once per profile, about 0.1 s at 64 x 64)."""
    cached = _chord_tables.get(profile)
    if cached is not None:
        return cached
    density = profile.density.astype(np.float64)
    th, tw = density.shape
    nq = int(np.clip(max(th, tw), 8, 64))
    ns = 2 * nq
    sub = CHORD_SUPERSAMPLE
    phi = np.pi * np.arange(CHORD_ANGLES) / CHORD_ANGLES
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    e = np.stack([-d[:, 1], d[:, 0]], axis=1)
    q = -1.0 + (np.arange(2 * nq) + 0.5) / nq  # two offsets per bin
    s = -1.0 + (np.arange(ns * sub) + 0.5) * (2.0 / (ns * sub))  # sample midpoints along the line
    x = q[None, :, None] * e[:, None, None, 0] + s[None, None, :] * d[:, None, None, 0]
    y = q[None, :, None] * e[:, None, None, 1] + s[None, None, :] * d[:, None, None, 1]
    row, col = texel_index(x, y, density.shape)
    rho = np.where(x * x + y * y <= 1.0, density[row, col], 0.0)  # (ANGLES, 2 NQ, NS sub)
    rho = rho.reshape(CHORD_ANGLES, nq, 2, ns, sub).mean(axis=2).sum(axis=-1) * (2.0 / (ns * sub))
    table = np.zeros((CHORD_ANGLES, nq, ns + 1))
    table[..., 1:] = np.cumsum(rho, axis=-1)
    cx, cy = profile.texel_centers()
    inside = cx * cx + cy * cy <= 1.0
    mean = float(density[inside].mean()) if inside.any() else 0.0
    out = ChordTable(np.ascontiguousarray(table, np.float32), mean)
    _chord_tables[profile] = out
    return out


def texel_index(x, y, shape):
    """(row, column) of the nearest texel at local (x, y) in [-1, 1]^2 (clamp to edge)."""
    th, tw = shape
    col = np.clip(np.floor((x * 0.5 + 0.5) * tw), 0, tw - 1).astype(np.int64)
    row = np.clip(np.floor((y * 0.5 + 0.5) * th), 0, th - 1).astype(np.int64)
    return row, col


def yarn_ends(yarn: np.ndarray, n_yarns: int) -> tuple[np.ndarray, np.ndarray]:
    """Per yarn the index of its first and last slice (-1 for a yarn without slices; ``yarn_ends``
    of kernels/compositor/project.cl, the last run of a yarn whose slices are not consecutive)."""
    first, last = np.full(n_yarns, -1, np.int64), np.full(n_yarns, -1, np.int64)
    n = len(yarn)
    if n:
        starts = np.flatnonzero(np.concatenate([[True], yarn[1:] != yarn[:-1]]))
        ends = np.flatnonzero(np.concatenate([yarn[1:] != yarn[:-1], [True]]))
        first[yarn[starts]] = starts
        last[yarn[ends]] = ends
    return first, last


def slab_planes(slices: Slices, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """The planes of every slab (``slab_planes`` of kernels/compositor/slab.cl): the near plane
    (N, 4) (w, hp), the slab's near side being ``w . (X, Y, Z) + hp >= 0`` in its local
    coordinates (units of r), and z_far (N,), its far side ``Z <= z_far``."""
    n = len(slices)
    c, f = slices.centers.astype(dtype), slices.frames.astype(dtype)
    r, d, yarn = slices.radius.astype(dtype), slices.spacing.astype(dtype), slices.yarn
    first, last = yarn_ends(yarn, len(slices.yarn_color))
    i = np.arange(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        hz = 0.5 * d / r
    prev_same = np.concatenate([[False], yarn[1:] == yarn[:-1]])
    next_same = np.concatenate([yarn[1:] == yarn[:-1], [False]])
    p = np.where(prev_same, i - 1, np.where(first[yarn] == i, last[yarn], -1))
    q = np.where(next_same, i + 1, np.where(last[yarn] == i, first[yarn], -1))

    def steps_onto(j, target):
        miss = c[j] + d[j, None] * f[j, 2] - target
        return (d[j] > 0) & (np.sum(miss * miss, axis=1) <= 0.0025 * d[j] * d[j])

    has_next = (q >= 0) & (q != i) & steps_onto(i, c[np.maximum(q, 0)])
    has_prev = (p >= 0) & (p != i) & steps_onto(np.maximum(p, 0), c)
    pp = np.maximum(p, 0)
    prev_f = f[pp, 2]
    wz = np.sum(prev_f * f[:, 2], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tilted = np.stack([np.sum(prev_f * f[:, 0], axis=1), np.sum(prev_f * f[:, 1], axis=1), wz,
                           (np.sum(prev_f * (c - c[pp]), axis=1) - 0.5 * d[pp]) / r], axis=1)
    flat = np.stack([np.zeros(n), np.zeros(n), np.ones(n), np.where(has_prev | ~has_next, hz, 0.0)], axis=1)
    near = np.where((has_prev & (wz >= 0.7))[:, None], tilted, flat).astype(dtype)
    return near, np.where(has_next | ~has_prev, hz, 0.0).astype(dtype)


def slab_z_min(planes: np.ndarray) -> np.ndarray:
    """Lowest local Z (units of r) of each slab: where its near plane meets the cylinder."""
    return -(planes[:, 3] + np.hypot(planes[:, 0], planes[:, 1])) / planes[:, 2]


def slab_box(stats) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) holding every slab: the slice squares' box of ``stats``
    (:class:`clvox.resampling.SliceStats`) widened on every side by the slabs' largest reach
    along their axes, 0.79 d + 1.03 r (d, r: the largest spacing and radius). A slab spans
    z_min <= Z <= z_far (units of r; slab.cl); z_far r <= d / 2, and a tilted near plane (wz >= 0.7,
    hp r <= 0.55 d: the predecessor's step lands within 5 % of d on the slice) gives
    -z_min r = (hp r + sqrt(1 - wz^2) r) / wz <= 0.786 d + 1.0202 r."""
    pad = 0.79 * float(stats.max_spacing) + 1.03 * float(stats.max_radius)
    return np.asarray(stats.lo, np.float64) - pad, np.asarray(stats.hi, np.float64) + pad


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
    hit = grid.pool("occupied")
    w = np.abs(grid.pool("orientation").reshape(-1, 3))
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


def default_shadow_size(width: int, height: int) -> int:
    """The shadow map's light pixels a side when :func:`clvox.preview` is given none: 256 for
    images at most 512 pixels a side, else 512. Measured on PoCL at 240x180 (bench/pareto.py
    --quick --parts preview, bench/results/pareto-quick-preview-pocl.json): 256 is within 0.05 dB of 512 and 2048 against
    the reference on three scenes and 1.2-2.2x faster than 512; docs/accuracy.md. Larger frames
    keep 512 (the GPU's 1080p frame-time budget, bench/preview.py)."""
    return SMALL_SHADOW_SIZE if max(int(width), int(height)) <= SMALL_IMAGE_SIDE else SHADOW_SIZE


def preview_memory(camera: Camera, n_slices: int, tile_entries: int | None, *, shadows: bool = True,
                   shadow_size: int | None = None, aovs: bool = False, image_file: str = ".png") -> PreviewMemory:
    """The bytes of :func:`clvox.compositor.memory_estimate` for ``n_slices`` slices whose tile
    entries are bounded by ``tile_entries`` (None: unknown, left out)."""
    if shadow_size is None:
        shadow_size = default_shadow_size(camera.width, camera.height)
    px = camera.width * camera.height
    parts = {"image": px * (24 + (20 if aovs else 0)), "shadow map": 20 * shadow_size ** 2 if shadows else 0,
             "slices": n_slices * sum(np.dtype(dt).itemsize * int(np.prod(sh)) for dt, sh in FIELDS.values()),
             "slab planes": n_slices * SLAB_PLANE_BYTES}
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
