"""The preview compositor (paper section 4): slices splatted into screen tiles with Kajiya-Kay
shading and deep-opacity shadows.

Pipeline (OpenCL; each stage a short kernel with one job, as in tile-based splat rasterizers):

1. **distances** (``kernels/project.cl``): per slice the range of pixel centres its square can
   cover (clipped to the near plane) and its sort key, the paper's squared distance from the eye
   to the slice centre (orthographic: the centre's view depth). Slices that cannot be seen or
   hold no pixel centre are culled; the rest are compacted (``kernels/binning.cl``).
2. **sort**: the visible slices by key (front to back), then their (tile, slice) entries by tile
   with a *stable* sort limited to the bits of the tile count: with LSD radix sorting, that makes
   a (tile, depth) order. ``sort="radix"`` uses :func:`clvox.sort.radix_sort` on the device;
   ``sort="numpy"`` is the reference: ``np.argsort(kind="stable")`` of the same keys on the host.
3. **binning** (``kernels/binning.cl``): entries per slice and band of tile rows, an exclusive
   scan, one entry per (tile, slice), and each tile's run of the sorted entries. Bands are split
   in halves until a band's entries fit ``max_entries``.
4. **compositing** (``kernels/composite.cl``): one work-group per tile, 16 x 16 pixels on GPUs
   (8 x 8 on CPUs or devices with fewer than 256 work-items a group), slices loaded cooperatively
   into local memory in batches of the tile's pixel count, blended front to back with early
   termination.
5. **shadows**: the same projection and binning seen from the light (an orthographic camera
   framing the slices' bounds), rendering a deep opacity map (``shadow_tiles``) that the
   compositor reads per fragment.

Shading, texture lookup and the sign conventions of L and E are documented in
``kernels/composite.cl``. ``backend="numpy"`` renders the same maths in float64 on the host
(``clvox/preview_numpy.py``), the reference of the tests; ``clvox/gl/preview.py`` is the paper's
GL pipeline. Overlays (paper Figs. 13-14): ``overlay=("orientation",)`` colours the slices by
the fiber orientation stored in ``grid`` (|w| as RGB; slices where the grid holds no data are
drawn at a quarter of their albedo), ``overlay=("blocks",)`` outlines the grid's occupied blocks
(red; dimmed where behind the cloth).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .camera import Camera, Light
from .errors import InputError, MemoryBudgetError
from .image import Image
from .scene import Scene
from .slices import FIELDS, Slices

SHADINGS = {"kajiya-kay": 0, "flat": 1, "tangent": 2}
OVERLAYS = ("orientation", "blocks")
SORTS = ("radix", "numpy")
MAX_IMAGE_SIDE = 16384
ENTRY_BYTES = 48  # device bytes of a (tile, slice) entry: key and value, twice over in the sort, its scratch
SCAN_ROUNDS = 8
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


def camera_vectors(cam: Camera) -> np.ndarray:
    """(5, 4) float32 camera record of ``kernels/camera.cl``."""
    r, u, f = cam.basis()
    if cam.projection == "perspective":
        t = np.tan(np.radians(cam.fov_deg) / 2)
        sx, sy, ortho = t * cam.aspect, t, 0.0
    else:
        sy = cam.ortho_height / 2
        sx, ortho = sy * cam.aspect, 1.0
    return np.array([[*cam.eye, ortho], [*r, sx], [*u, sy], [*f, cam.near],
                     [cam.width, cam.height, cam.far, 0.0]], dtype=np.float32)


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


def slice_bounds_host(slices: Slices) -> tuple[np.ndarray, np.ndarray, float]:
    """(lo, hi, max radius) of the slice squares, in the float32 arithmetic of the device."""
    if len(slices) == 0:
        return np.zeros(3), np.zeros(3), 0.0
    lo, hi = slices.bounds()
    return lo, hi, float(slices.radius.max())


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
        from .plan import fmt_bytes

        return ", ".join(f"{k} {fmt_bytes(v)}" for k, v in self.parts.items() if v)


#: Host bytes per pixel of writing the image (clvox.image): OpenEXR holds half RGBA, float Z and
#: half coverage copies (14); PNG an RGBA uint8 array and PIL's copy of it (8).
WRITER_BYTES = {".exr": 14, ".png": 8}


def memory_estimate(camera: Camera, slices: Slices | None = None, *, n_slices: int | None = None,
                    shadows: bool = True, shadow_size: int = 512, aovs: bool = False, image_file: str = ".png",
                    global_mem: int | None = None, max_alloc: int | None = None) -> PreviewMemory:
    """What :func:`preview` of ``camera``'s image allocates, before it allocates it.

    Per pixel on the device: RGBA, depth and coverage (24 bytes; AOVs 20 more); on the host the
    same downloaded (24) and the writer's copies (``WRITER_BYTES`` of ``image_file``'s
    extension). The deep opacity map: 20 bytes a texel. The (tile, slice) entries: each slice's
    square bounds the tiles it can touch (its half diagonal at its view depth, in pixels), at
    ``ENTRY_BYTES`` each, capped by one band's ``max_entries`` (:func:`default_max_entries` of the
    device limits, when given). Without ``slices`` only their count ``n_slices`` is known and the
    entries are left out.
    """
    w, h = camera.width, camera.height
    px = w * h
    n = len(slices) if slices is not None else int(n_slices or 0)
    parts = {"image": px * (24 + (20 if aovs else 0)), "shadow map": 20 * shadow_size ** 2 if shadows else 0,
             "slices": n * sum(np.dtype(dt).itemsize * int(np.prod(sh)) for dt, sh in FIELDS.values())}
    if slices is not None and n:
        parts["tile entries"] = ENTRY_BYTES * _entry_bound(slices, camera, global_mem, max_alloc)
    host = {"downloaded image": px * (24 + (20 if aovs else 0)),
            "image file": px * WRITER_BYTES.get(str(image_file).lower(), max(WRITER_BYTES.values()))}
    return PreviewMemory(sum(parts.values()), sum(host.values()), {**parts, **host})


def _entry_bound(slices: Slices, camera: Camera, global_mem, max_alloc) -> int:
    """An upper bound of the entries of the largest band: tiles each slice's square can cover."""
    tile = 8
    tiles_x, tiles_y = -(-camera.width // tile), -(-camera.height // tile)
    r, u, f = camera.basis()
    rel = slices.centers.astype(np.float64) - np.asarray(camera.eye)
    reach = np.sqrt(2.0) * slices.radius.astype(np.float64)
    if camera.projection == "perspective":
        depth = rel @ f
        focal = camera.height / 2 / np.tan(np.radians(camera.fov_deg) / 2)
        with np.errstate(divide="ignore"):
            side = np.where(depth + reach > camera.near, 2 * reach * focal / np.maximum(depth - reach, camera.near), 0)
    else:
        side = 2 * reach * camera.height / camera.ortho_height
    cover = np.minimum(side / tile + 2, tiles_x) * np.minimum(side / tile + 2, tiles_y)
    total = int(np.sum(np.where(side > 0, cover, 0.0)))
    if global_mem is not None and max_alloc is not None:
        total = min(total, default_max_entries(global_mem, max_alloc))
    return total


def check_inputs(camera, light, shading, overlay, grid, sort, shadow_size):
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a clvox.Camera, got {type(camera).__name__}")
    if camera.width > MAX_IMAGE_SIDE or camera.height > MAX_IMAGE_SIDE:
        raise InputError(f"camera image {camera.width}x{camera.height} exceeds {MAX_IMAGE_SIDE} pixels a side")
    if light is not None and not isinstance(light, Light):
        raise InputError(f"light must be a clvox.Light, got {type(light).__name__}")
    if shading not in SHADINGS:
        raise InputError(f"shading must be one of {', '.join(SHADINGS)}; got {shading!r}")
    if sort not in SORTS:
        raise InputError(f"sort must be one of {', '.join(SORTS)}; got {sort!r}")
    unknown = [o for o in overlay if o not in OVERLAYS]
    if unknown:
        raise InputError(f"unknown overlay {unknown[0]!r}; overlays are {', '.join(OVERLAYS)}")
    if overlay and grid is None:
        raise InputError(f"overlay {overlay[0]!r} needs a grid (grid=SparseGrid)")
    if "orientation" in overlay and "moments" not in grid.fields:
        raise InputError("overlay 'orientation' needs a grid with a 'moments' field")
    if int(shadow_size) != shadow_size or not 1 <= int(shadow_size) <= MAX_IMAGE_SIDE:
        raise InputError(f"shadow_size must be an integer in [1, {MAX_IMAGE_SIDE}], got {shadow_size!r}")


def preview(scene_or_slices, camera: Camera, light: Light | None = None, *, shading: str = "kajiya-kay",
            shadows: bool = True, background=(0.0, 0.0, 0.0, 0.0), sort: str = "radix", device=None,
            backend: str = "opencl", specular: float = 0.3, exponent: float = 32.0, diffuse: float = 1.0,
            shadow_size: int = 512, shadow_delta: float | None = None, grid=None, overlay=(),
            aovs: bool = False, samples_per_segment: int | None = None, spacing: float | None = None,
            max_entries: int | None = None, t_min: float = 1e-4) -> Image:
    """Render a preview of a scene's (or ready-made) slices; returns an :class:`~clvox.Image`.

    ``camera``: a :class:`~clvox.Camera`; ``light``: a directional :class:`~clvox.Light`
    (default ``Light()``). ``shading``: ``"kajiya-kay"``, ``"flat"`` (albedo only) or
    ``"tangent"`` (|T| as colour). ``background``: straight RGBA under the cloth (default
    transparent). ``sort``: ``"radix"`` (device) or ``"numpy"`` (host reference). ``backend``:
    ``"opencl"`` or ``"numpy"`` (float64 reference renderer, small scenes only).
    Kajiya-Kay: ``specular`` ks, ``exponent`` p, ``diffuse`` kd (see kernels/composite.cl).
    Shadows: a ``shadow_size``^2 deep opacity map with layers ``shadow_delta`` apart (world
    units; default one yarn diameter, 2 max radius). ``grid``, ``overlay``: see the module
    docstring. ``aovs``: also return the blended albedo (``albedo``, RGBA) and light
    transmittance (``shadow``). A scene is first turned into slices with
    ``samples_per_segment`` / ``spacing`` (:func:`clvox.make_slices`). ``max_entries`` caps the
    (tile, slice) entries of one band (default from the device's memory). Pixels stop blending
    once their transmittance falls below ``t_min``.

    ``Image.timings`` holds the seconds of each stage (``distances``, ``sort``, ``binning``,
    ``compositing``, ``shadows``, ``upload``, ``download``, ``total``; ``slices`` when a scene
    was resampled) and two counts: ``visible_slices`` (after culling) and ``entries`` (tile
    entries composited).
    """
    overlay = (overlay,) if isinstance(overlay, str) else tuple(overlay)
    check_inputs(camera, light, shading, overlay, grid, sort, shadow_size)
    light = light or Light()
    bg = np.asarray(background, dtype=np.float64).reshape(-1)
    if bg.shape == (3,):
        bg = np.append(bg, 1.0)
    if bg.shape != (4,) or not np.all(np.isfinite(bg)) or bg.min() < 0 or bg.max() > 1:
        raise InputError(f"background must be RGB or RGBA in [0, 1], got {background!r}")
    for name, v in (("specular", specular), ("exponent", exponent), ("diffuse", diffuse)):
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"{name} must be a finite number >= 0, got {v!r}")
    if not 0.0 <= t_min < 1.0:
        raise InputError(f"t_min must lie in [0, 1), got {t_min!r}")
    sh = Shading(shading, float(specular), float(exponent), float(diffuse), float(t_min),
                 tuple(float(x) for x in (bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3])))
    t0 = time.perf_counter()
    if isinstance(scene_or_slices, Scene):
        slices = _make_slices(scene_or_slices, samples_per_segment, spacing, device, backend)
    elif isinstance(scene_or_slices, Slices):
        slices = scene_or_slices
    else:
        raise InputError(f"preview needs a clvox.Scene or clvox.Slices, got {type(scene_or_slices).__name__}")
    t_slices = time.perf_counter() - t0
    if shadow_delta is not None and not (np.isfinite(shadow_delta) and shadow_delta > 0):
        raise InputError(f"shadow_delta must be a positive number (world units), got {shadow_delta!r}")
    if backend == "numpy":
        from .preview_numpy import render_numpy

        image = render_numpy(slices, camera, light, sh, shadows=shadows, shadow_size=int(shadow_size),
                             shadow_delta=shadow_delta, grid=grid, overlay=overlay, aovs=aovs, sort=sort)
    elif backend == "opencl":
        image = _OpenCLPreview(device).render(slices, camera, light, sh, shadows=shadows,
                                              shadow_size=int(shadow_size), shadow_delta=shadow_delta, grid=grid,
                                              overlay=overlay, aovs=aovs, sort=sort, max_entries=max_entries)
    else:
        raise InputError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
    if t_slices > 1e-3:
        image.timings["slices"] = t_slices
    image.timings["total"] = time.perf_counter() - t0
    return image


def _make_slices(scene, samples_per_segment, spacing, device, backend):
    from .slices import make_slices

    return make_slices(scene, samples_per_segment, spacing, device=device,
                       backend="numpy" if backend == "numpy" else "opencl")


# ----------------------------------------------------------------------------------------------
# Shared host helpers (both backends)


def voxel_colors(grid) -> np.ndarray:
    """(n_blocks * B^3, 4) uint8 per pool voxel: |principal fiber direction| * 255 and a hit flag."""
    from .grid import principal_direction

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
    delta = float(delta) if delta is not None else max(2.0 * max_radius, 1e-9)
    return ShadowMap(light_camera(lo, hi, light, size), size, delta)


def shading_vectors(sh: Shading, light: Light) -> list[np.ndarray]:
    """The four float4 shading arguments of ``composite_tiles``."""
    import pyopencl.cltypes as ct

    rgb = np.asarray(light.color) * light.intensity
    return [ct.make_float4(sh.specular, sh.exponent, sh.diffuse, sh.t_min),
            ct.make_float4(*light.to_light, light.ambient),
            ct.make_float4(*rgb, 0.0), ct.make_float4(*sh.background)]


# ----------------------------------------------------------------------------------------------
# OpenCL backend


class _OpenCLPreview:
    """The OpenCL pipeline on one runtime; see the module docstring for the stages."""

    def __init__(self, device=None, tile: int | None = None) -> None:
        from .cl import get_runtime

        self.rt = get_runtime(device)
        dev = self.rt.device
        # 16 x 16 tiles on GPUs (a work-group of 256 per tile); 8 x 8 on CPUs and small devices,
        # where a sub-pixel slice then costs 64 pixel tests instead of 256 (measured faster on PoCL)
        if tile is None:
            tile = 16 if self.rt.is_gpu and dev.max_work_group_size >= 256 else 8
        if tile not in (8, 16) or tile * tile > dev.max_work_group_size:
            raise InputError(f"tile must be 8 or 16 pixels with tile^2 <= {dev.max_work_group_size}, got {tile!r}")
        self.tile = tile
        self.tile_shift = self.tile.bit_length() - 1
        self.local = min(256, 1 << (int(dev.max_work_group_size).bit_length() - 1))
        self.pool = _memory_pool(self.rt)
        self.defines = {"TILE": self.tile, "TILE_SHIFT": self.tile_shift, "SCAN_ROUNDS": SCAN_ROUNDS}

    # -- small helpers ------------------------------------------------------------------------
    def empty(self, n, dtype):
        import pyopencl.array as cla

        return cla.empty(self.rt.queue, max(1, int(n)), dtype, allocator=self.pool)

    def zeros(self, n, dtype):
        a = self.empty(n, dtype)
        a.fill(0)
        return a

    def upload(self, host):
        import pyopencl.array as cla

        host = np.ascontiguousarray(host)
        if host.size == 0:
            return self.empty(1, host.dtype)
        return cla.to_device(self.rt.queue, host, allocator=self.pool)

    def constant(self, host):
        import pyopencl as cl

        return cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                         hostbuf=np.ascontiguousarray(host, dtype=np.float32))

    def kernel(self, program, name, extra=None):
        return self.rt.kernel(program, name, {**self.defines, **(extra or {})})

    def launch(self, program, name, n, *args, extra=None):
        from .cl import round_up

        if n > 0:
            self.kernel(program, name, extra)(self.rt.queue, (round_up(n, self.local),), (self.local,), *args)

    def max_entries(self, requested) -> int:
        if requested is not None:
            if int(requested) < 1:
                raise InputError(f"max_entries must be a positive integer, got {requested!r}")
            return min(int(requested), 2**31 - 1)
        dev = self.rt.device
        return default_max_entries(dev.global_mem_size, dev.max_mem_alloc_size)

    # -- stages -------------------------------------------------------------------------------
    def project(self, dev, n, cam_buf):
        rects = self.empty(4 * n, np.int32)
        keys = self.empty(n, np.float32)
        self.launch("project", "project_slices", n, dev["centers"].data, dev["frames"].data, dev["radius"].data,
                    np.int32(n), cam_buf, rects.data, keys.data)
        return rects, keys

    def group_count(self, n):
        return (n + self.local * SCAN_ROUNDS - 1) // (self.local * SCAN_ROUNDS)

    def count(self, rects, order, mode, n, band):
        """Per work-group totals of the entry counts (host, uint64) and their sum."""
        import pyopencl as cl

        groups = self.group_count(n)
        sums = self.empty(groups, np.uint64)
        k = self.kernel("binning", "count_reduce")
        k(self.rt.queue, (groups * self.local,), (self.local,), rects.data, order.data, np.int32(mode), np.int32(n),
          np.int32(band[0]), np.int32(band[1]), sums.data, cl.LocalMemory(8 * self.local))
        host = sums.get()[:groups]
        return host, int(host.sum(dtype=np.uint64))

    def scan(self, rects, order, mode, n, band, group_sums, keys_in=None, out_ids=None, out_keys=None,
             offsets=None):
        import pyopencl as cl

        groups = len(group_sums)
        first = np.concatenate([[0], np.cumsum(group_sums, dtype=np.uint64)[:-1]]).astype(np.uint32)
        dummy_f = self.empty(1, np.float32)
        dummy_i = self.empty(1, np.int32)
        dummy_u = self.empty(1, np.uint32)
        k = self.kernel("binning", "scan_scatter")
        pick = lambda a, dummy: (dummy if a is None else a).data  # noqa: E731
        k(self.rt.queue, (groups * self.local,), (self.local,), rects.data, order.data, np.int32(mode), np.int32(n),
          np.int32(band[0]), np.int32(band[1]), self.upload(first).data, pick(keys_in, dummy_f),
          pick(out_ids, dummy_i), pick(out_keys, dummy_f), pick(offsets, dummy_u), cl.LocalMemory(4 * self.local))

    def compact(self, rects, keys, n):
        """Visible slices (ids in slice order) and their keys."""
        dummy = self.empty(1, np.int32)
        if n == 0:
            return self.empty(1, np.int32), self.empty(1, np.float32), 0
        sums, n_vis = self.count(rects, dummy, 0, n, (0, 0))
        ids, vkeys = self.empty(n_vis, np.int32), self.empty(n_vis, np.float32)
        if n_vis:
            self.scan(rects, dummy, 0, n, (0, 0), sums, keys_in=keys, out_ids=ids, out_keys=vkeys)
        return ids, vkeys, n_vis

    def bands(self, rects, order, n, tiles_y, limit):
        """Bands of tile rows (y0, y1, group sums, entries) whose entries fit ``limit``, top to bottom."""
        pending = [(0, tiles_y)]
        while pending:
            y0, y1 = pending.pop(0)
            sums, total = self.count(rects, order, 1, n, (y0, y1))
            if total <= limit:
                yield y0, y1, sums, total
            elif y1 - y0 == 1:
                raise MemoryBudgetError(
                    f"one row of {self.tile}-pixel tiles receives {total} slice entries, more than max_entries = "
                    f"{limit}; render a smaller image, move the camera away from the cloth or raise max_entries")
            else:
                mid = (y0 + y1) // 2
                pending[:0] = [(y0, mid), (mid, y1)]

    def bin_band(self, rects, order, n, band, sums, total, tiles_x, sort, timings):
        """Entries of one band, sorted by (tile, depth), and the band's tile ranges."""
        t0 = time.perf_counter()
        tiles = int(tiles_x) * int(band[1] - band[0])
        offsets = self.empty(n, np.uint32)
        self.scan(rects, order, 1, n, band, sums, offsets=offsets)
        tile_keys, tile_values = self.empty(total, np.uint32), self.empty(total, np.int32)
        self.launch("binning", "duplicate_entries", n, rects.data, order.data, np.int32(n), np.int32(band[0]),
                    np.int32(band[1]), np.int32(tiles_x), offsets.data, tile_keys.data, tile_values.data)
        self.rt.queue.finish()
        t1 = time.perf_counter()
        if total > 1:
            tile_keys, tile_values = sort_pairs(tile_keys, tile_values, sort, total,
                                                key_bits=max(1, (tiles - 1).bit_length()))
        self.rt.queue.finish()
        t2 = time.perf_counter()
        ranges = self.zeros(2 * tiles, np.int32)
        self.launch("binning", "tile_ranges", total, tile_keys.data, np.int32(total), ranges.data)
        self.rt.queue.finish()
        timings["binning"] += (t1 - t0) + (time.perf_counter() - t2)
        timings["sort"] += t2 - t1
        return tile_values, ranges

    def bounds(self, dev, n):
        import pyopencl as cl

        groups = 64
        partial = self.empty(7 * groups, np.float32)
        k = self.kernel("project", "slice_bounds")
        k(self.rt.queue, (groups * self.local,), (self.local,), dev["centers"].data, dev["frames"].data,
          dev["radius"].data, np.int32(n), partial.data, cl.LocalMemory(4 * self.local))
        p = partial.get()[:7 * groups].reshape(groups, 7)
        return p[:, :3].min(axis=0).astype(np.float64), p[:, 3:6].max(axis=0).astype(np.float64), float(p[:, 6].max())

    # -- the frame ----------------------------------------------------------------------------
    def render(self, slices: Slices, camera: Camera, light: Light, sh: Shading, *, shadows, shadow_size, shadow_delta,
               grid, overlay, aovs, sort, max_entries) -> Image:
        q = self.rt.queue
        timings = {"distances": 0.0, "sort": 0.0, "binning": 0.0, "compositing": 0.0, "shadows": 0.0}
        limit = self.max_entries(max_entries)
        n = len(slices)
        t0 = time.perf_counter()
        dev = slices.device_arrays(self.rt) if n else None
        tex = self.upload(slices.profile.rgba().reshape(-1, 4))
        th, tw = slices.profile.shape
        colors = self.upload(np.ascontiguousarray(slices.yarn_color, np.float32).reshape(-1))
        q.finish()
        timings["upload"] = time.perf_counter() - t0

        shadow_args = [self.constant(np.zeros((3, 4))), self.empty(1, np.float32), self.empty(4, np.float32),
                       np.int32(1), np.float32(1.0)]
        defines = {"SHADING": SHADINGS[sh.mode]}
        if shadows and n:
            t0 = time.perf_counter()
            lo, hi, rmax = self.bounds(dev, n)
            smap = shadow_map_geometry(lo, hi, rmax, light, shadow_size, shadow_delta)
            z0, layers = self.shadow_pass(dev, n, smap, tex, tw, th, sort, limit, timings)
            shadow_args = [self.constant(smap.world_to_light()), z0, layers, np.int32(smap.size),
                           np.float32(smap.delta)]
            defines["SHADOWS"] = None
            q.finish()
            timings["shadows"] = time.perf_counter() - t0

        grid_args = [self.empty(1, np.int32), _int4(1, 1, 1), _float4(0, 0, 0, 1), _int4(1, 1, 1), np.int32(0),
                     self.empty(4, np.uint8)]
        if "orientation" in overlay:
            defines["OVERLAY_ORIENTATION"] = None
            cx, cy, cz = grid.spec.coarse_shape
            grid_args = [self.upload(grid.page_table.reshape(-1)), _int4(cx, cy, cz),
                         _float4(*grid.origin, grid.voxel_size), _int4(*grid.shape),
                         np.int32(grid.block_size.bit_length() - 1), self.upload(voxel_colors(grid).reshape(-1))]
        if aovs:
            defines["AOVS"] = None

        w, h = camera.width, camera.height
        out_rgba, out_depth, out_cov = self.empty(4 * w * h, np.float32), self.empty(w * h, np.float32), \
            self.empty(w * h, np.float32)
        out_albedo = self.empty(4 * w * h if aovs else 4, np.float32)
        out_shadow = self.empty(w * h if aovs else 1, np.float32)
        cam_buf = self.constant(camera_vectors(camera))
        tiles_x, tiles_y = -(-w // self.tile), -(-h // self.tile)

        t0 = time.perf_counter()
        if n:
            rects, keys = self.project(dev, n, cam_buf)
            ids, vkeys, n_vis = self.compact(rects, keys, n)
        else:
            rects, ids, vkeys, n_vis = self.empty(4, np.int32), self.empty(1, np.int32), self.empty(1, np.float32), 0
        q.finish()
        timings["distances"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if n_vis > 1:
            vkeys, ids = sort_pairs(vkeys, ids, sort, n_vis)
        q.finish()
        timings["sort"] += time.perf_counter() - t0
        timings["visible_slices"] = n_vis

        comp = self.kernel("composite", "composite_tiles", defines)
        entries = 0
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles_y, limit) if n_vis
                                    else [(0, tiles_y, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles_x, sort, timings)
            else:
                values, ranges = self.empty(1, np.int32), self.zeros(2 * tiles_x * (y1 - y0), np.int32)
            entries += total
            t0 = time.perf_counter()
            comp(q, (tiles_x * self.tile, (y1 - y0) * self.tile), (self.tile, self.tile),
                 dev["centers"].data if n else tex.data, dev["frames"].data if n else tex.data,
                 dev["radius"].data if n else tex.data, dev["alpha"].data if n else tex.data,
                 dev["spacing"].data if n else tex.data, dev["yarn"].data if n else tex.data, colors.data,
                 tex.data, np.int32(tw), np.int32(th), cam_buf, rects.data, values.data, ranges.data,
                 np.int32(y0), np.int32(tiles_x), *shading_vectors(sh, light),
                 shadow_args[0], shadow_args[1].data, shadow_args[2].data, shadow_args[3], shadow_args[4],
                 grid_args[0].data, grid_args[1], grid_args[2], grid_args[3], grid_args[4], grid_args[5].data,
                 out_rgba.data, out_depth.data, out_cov.data, out_albedo.data, out_shadow.data)
            q.finish()
            timings["compositing"] += time.perf_counter() - t0
        timings["entries"] = entries

        t0 = time.perf_counter()
        rgba = out_rgba.get()[:4 * w * h].reshape(h, w, 4)
        depth = out_depth.get()[:w * h].reshape(h, w)
        cov = out_cov.get()[:w * h].reshape(h, w)
        extra = {}
        if aovs:
            extra["albedo"] = out_albedo.get()[:4 * w * h].reshape(h, w, 4)
            extra["shadow"] = out_shadow.get()[:w * h].reshape(h, w)
        timings["download"] = time.perf_counter() - t0
        if "blocks" in overlay:
            t0 = time.perf_counter()
            rgba = blend_outlines(rgba, self.edge_mask(grid, camera, cam_buf, out_depth))
            timings["overlay"] = time.perf_counter() - t0
        return Image(rgba, depth, cov, timings=timings, aovs=extra)

    def shadow_pass(self, dev, n, smap: ShadowMap, tex, tw, th, sort, limit, timings):
        """The deep opacity map of ``smap``: (z0, layers) device arrays of size^2 (and 4 size^2)."""
        size = smap.size
        cam_buf = self.constant(camera_vectors(smap.camera))
        rects, keys = self.project(dev, n, cam_buf)
        ids, _, n_vis = self.compact(rects, keys, n)
        tiles = -(-size // self.tile)
        z0, layers = self.empty(size * size, np.float32), self.empty(4 * size * size, np.float32)
        k = self.kernel("composite", "shadow_tiles")
        scratch = {"binning": 0.0, "sort": 0.0}
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles, limit) if n_vis else [(0, tiles, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles, sort, scratch)
            else:
                values, ranges = self.empty(1, np.int32), self.zeros(2 * tiles * (y1 - y0), np.int32)
            k(self.rt.queue, (tiles * self.tile, (y1 - y0) * self.tile), (self.tile, self.tile), dev["centers"].data,
              dev["frames"].data, dev["radius"].data, tex.data, np.int32(tw), np.int32(th), cam_buf, rects.data,
              values.data, ranges.data, np.int32(y0), np.int32(tiles), np.float32(smap.delta), z0.data, layers.data)
        return z0, layers

    def edge_mask(self, grid, camera, cam_buf, depth):
        edges = block_edges(grid)
        w, h = camera.width, camera.height
        mask = self.zeros(w * h, np.int32)
        if len(edges):
            ends = self.upload(edges.reshape(-1))
            self.launch("composite", "draw_edges", len(edges), ends.data, np.int32(len(edges)), cam_buf, depth.data,
                        np.float32(2 * grid.voxel_size), mask.data)
        return mask.get()[:w * h].reshape(h, w)


def _int4(*v):
    import pyopencl.cltypes as ct

    return ct.make_int4(*(int(x) for x in (*v, 0, 0, 0)[:4]))


def _float4(*v):
    import pyopencl.cltypes as ct

    return ct.make_float4(*(float(x) for x in (*v, 0, 0, 0)[:4]))


_pools: dict = {}


def _memory_pool(rt):
    """A pyopencl memory pool per runtime: per-frame buffers are reused, not reallocated."""
    import pyopencl.tools as clt

    key = id(rt)
    pool = _pools.get(key)
    if pool is None or pool[0] is not rt:
        pool = _pools[key] = (rt, clt.MemoryPool(clt.ImmediateAllocator(rt.queue)))
    return pool[1]


def sort_pairs(keys, values, sort: str, n: int, key_bits: int | None = None):
    """Stable sort of device (keys, values) of length ``n`` (arrays may be longer; the tail is
    ignored). ``"radix"``: :func:`clvox.sort.radix_sort` on the device; ``"numpy"``: the host
    reference, ``np.argsort(kind="stable")`` of the same keys (keys restricted to ``key_bits``,
    as the radix sort does)."""
    import pyopencl.array as cla

    k, v = keys[:n], values[:n]
    if sort == "radix":
        try:
            from .sort import radix_sort
        except ImportError:
            raise InputError("sort='radix' needs clvox.sort, which this build lacks; pass sort='numpy'") from None
        return radix_sort(k, v, key_bits=key_bits)
    hk, hv = k.get(), v.get()
    sk = hk & np.uint32((1 << key_bits) - 1) if key_bits is not None and hk.dtype == np.uint32 else hk
    order = np.argsort(sk, kind="stable")
    q = keys.queue
    return cla.to_device(q, np.ascontiguousarray(hk[order])), cla.to_device(q, np.ascontiguousarray(hv[order]))
