"""The preview compositor (paper section 4): slices drawn into screen tiles with Kajiya-Kay
shading and deep-opacity shadows, each as the slab of its yarn between its neighbours (the slab
rule of docs/compositor.md: a pixel blends the chord its ray cuts through the slab, opacity
1 - exp(-kappa rho l) per unit length, silhouettes anti-aliased over the pixel's footprint).

Pipeline (the OpenCL build, :mod:`.opencl`; each stage a short kernel with one job, as in
tile-based splat rasterizers):

1. **distances** (``kernels/compositor/project.cl``): per slice the range of pixel centres its slab can
   cover (clipped to the near plane, widened by the footprint's half pixel) and its sort key, the paper's squared distance from the eye
   to the slice centre (orthographic: the centre's view depth). Slices that cannot be seen or
   hold no pixel centre are culled; the rest are compacted (``kernels/compositor/binning.cl``).
2. **sort**: the visible slices by key (front to back), then their (tile, slice) entries by tile
   with a *stable* sort limited to the bits of the tile count: with LSD radix sorting, that makes
   a (tile, depth) order. ``sort="radix"`` uses :func:`clvox.sorting.radix_sort` on the device;
   ``sort="numpy"`` is the reference: ``np.argsort(kind="stable")`` of the same keys on the host.
3. **binning** (``kernels/compositor/binning.cl``): entries per slice and band of tile rows, an exclusive
   scan, one entry per (tile, slice), and each tile's run of the sorted entries. Bands are split
   in halves until a band's entries fit ``max_entries``.
4. **compositing** (``kernels/compositor/composite.cl``): one work-group per tile, 16 x 16 pixels on GPUs
   (8 x 8 on CPUs or devices with fewer than 256 work-items a group), slices loaded cooperatively
   into local memory in batches of the tile's pixel count as slab records (``kernels/compositor/slab.cl``),
   each pixel's chords blended front to back with early termination.
5. **shadows**: the same projection and binning seen from the light (an orthographic camera
   framing the slices' bounds), rendering a deep opacity map (``shadow_tiles``) that the
   compositor reads per fragment.

Shading, texture lookup and the sign conventions of L and E are documented in
``kernels/compositor/composite.cl``. ``backend="numpy"`` renders the same maths in float64 on the host
(:mod:`.numpy`), the reference of the tests; :mod:`.gl` is the paper's GL pipeline; :mod:`.common`
holds what they share. Overlays (paper Figs. 13-14): ``overlay=("orientation",)`` colours the slices by
the fiber orientation stored in ``grid`` (|w| as RGB; slices where the grid holds no data are
drawn at a quarter of their albedo), ``overlay=("blocks",)`` outlines the grid's occupied blocks
(red; dimmed where behind the cloth).
"""
from __future__ import annotations

import time

from ..checks import color, fail, flag, instance, nonnegative, one_of, positive, positive_int, within
from ..errors import InputError
from ..resampling import make_slices
from ..types.camera import Camera, Light
from ..types.grid import SparseGrid
from ..types.image import Image
from ..types.scene import Scene
from ..types.slices import Slices
from .common import (DEFAULT_OPACITY, SHADINGS, PreviewMemory, Shading, default_max_entries, default_shadow_size,
                     preview_memory)
from .numpy import render_numpy, tile_entry_bound_numpy
from .opencl import OpenCLPreview, tile_entry_bound_opencl

OVERLAYS = ("orientation", "blocks")
SORTS = ("radix", "numpy")
MAX_IMAGE_SIDE = 16384

__all__ = ["MAX_IMAGE_SIDE", "OVERLAYS", "SORTS", "PreviewMemory", "check_inputs", "default_shadow_size",
           "memory_estimate", "preview"]


def memory_estimate(camera: Camera, slices: Slices | None = None, *, n_slices: int | None = None,
                    shadows: bool = True, shadow_size: int | None = None, aovs: bool = False, image_file: str = ".png",
                    global_mem: int | None = None, max_alloc: int | None = None) -> PreviewMemory:
    """What :func:`preview` of ``camera``'s image allocates, before it allocates it.

    Per pixel on the device: RGBA, depth and coverage (24 bytes; AOVs 20 more); on the host the
    same downloaded (24) and the writer's copies (``common.WRITER_BYTES`` of ``image_file``'s
    extension). The deep opacity map: 20 bytes a texel. The (tile, slice) entries: each slice's
    square bounds the tiles it can touch (its half diagonal at its view depth, in pixels), at
    ``ENTRY_BYTES`` each, capped by one band's ``max_entries`` (:func:`default_max_entries` of the
    device limits, when given); summed on the device where the slices live there (nothing is
    copied to the host), else on the host. Without ``slices`` only their count ``n_slices`` is
    known and the entries are left out.
    """
    n = len(slices) if slices is not None else int(n_slices or 0)
    entries = None
    if slices is not None and n:
        entries = (tile_entry_bound_opencl(slices, camera) if slices.runtime is not None
                   else tile_entry_bound_numpy(slices, camera))
        if global_mem is not None and max_alloc is not None:
            entries = min(entries, default_max_entries(global_mem, max_alloc))
    return preview_memory(camera, n, entries, shadows=shadows, shadow_size=shadow_size, aovs=aovs,
                          image_file=image_file)


def check_inputs(camera, light, shading, overlay, grid, sort, shadow_size):
    """:class:`InputError` naming the first bad argument of :func:`preview`."""
    instance("camera", camera, Camera, "a clvox.Camera", where="preview")
    if camera.width > MAX_IMAGE_SIDE or camera.height > MAX_IMAGE_SIDE:
        raise InputError(f"camera image {camera.width}x{camera.height} exceeds {MAX_IMAGE_SIDE} pixels a side")
    if light is not None:
        instance("light", light, Light, "None or a clvox.Light", where="preview")
    one_of("shading", shading, SHADINGS)
    one_of("sort", sort, SORTS)
    for o in overlay:
        one_of("overlay", o, OVERLAYS)
    if grid is not None:
        instance("grid", grid, SparseGrid, "None or a clvox.SparseGrid", where="preview")
    if overlay and grid is None:
        raise InputError(f"overlay {overlay[0]!r} needs a grid (grid=SparseGrid)")
    if "orientation" in overlay and "moments" not in grid.field_names:
        raise InputError("overlay 'orientation' needs a grid with a 'moments' field")
    if shadow_size is None:
        return
    if positive_int("shadow_size", shadow_size, unit="light pixels a side") > MAX_IMAGE_SIDE:
        fail("shadow_size", f"at most {MAX_IMAGE_SIDE} (light pixels a side)", shadow_size)


def preview(scene_or_slices, camera: Camera, light: Light | None = None, *, shading: str = "kajiya-kay",
            shadows: bool = True, background=(0.0, 0.0, 0.0, 0.0), sort: str = "radix", device=None,
            backend: str = "opencl", specular: float = 0.3, exponent: float = 32.0, diffuse: float = 1.0,
            shadow_size: int | None = None, shadow_delta: float | None = None, grid=None, overlay=(),
            aovs: bool = False, samples_per_segment: int | None = None, spacing: float | None = None,
            max_entries: int | None = None, t_min: float = 1e-4, opacity: float = DEFAULT_OPACITY) -> Image:
    """Render a preview of a scene's (or ready-made) slices; returns an :class:`~clvox.Image`.

    ``camera``: a :class:`~clvox.Camera`; ``light``: a directional :class:`~clvox.Light`
    (default ``Light()``). ``shading``: ``"kajiya-kay"``, ``"flat"`` (albedo only) or
    ``"tangent"`` (|T| as colour). ``background``: straight RGBA under the cloth (default
    transparent). ``sort``: ``"radix"`` (device) or ``"numpy"`` (host reference). ``backend``:
    ``"opencl"`` or ``"numpy"`` (float64 reference renderer, small scenes only).
    Kajiya-Kay: ``specular`` ks, ``exponent`` p, ``diffuse`` kd (see kernels/compositor/composite.cl).
    Shadows: a ``shadow_size``^2 deep opacity map (default :func:`default_shadow_size` of the
    image: 256 up to 512 pixels a side, else 512) with layers ``shadow_delta`` apart (world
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
    if isinstance(overlay, str):
        overlay = (overlay,)
    elif not isinstance(overlay, (tuple, list)):
        fail("overlay", f"a name or a sequence of names ({', '.join(OVERLAYS)})", overlay, "preview")
    overlay = tuple(overlay)
    check_inputs(camera, light, shading, overlay, grid, sort, shadow_size)
    if shadow_size is None:
        shadow_size = default_shadow_size(camera.width, camera.height)
    light = light or Light()
    bg = color("background", background, alpha=True)
    specular, exponent, diffuse = (nonnegative(name, v) for name, v in
                                   (("specular", specular), ("exponent", exponent), ("diffuse", diffuse)))
    t_min = within("t_min", t_min, 0.0, 1.0, open_hi=True)
    shadows, aovs = flag("shadows", shadows), flag("aovs", aovs)
    one_of("backend", backend, ("opencl", "numpy"))
    instance("scene_or_slices", scene_or_slices, (Scene, Slices), "a clvox.Scene or clvox.Slices", where="preview")
    if shadow_delta is not None:
        positive("shadow_delta", shadow_delta, unit="world units")
    if max_entries is not None:
        positive_int("max_entries", max_entries)
    sh = Shading(shading, float(specular), float(exponent), float(diffuse), float(t_min),
                 tuple(float(x) for x in (bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3])),
                 float(nonnegative("opacity", opacity)))
    t0 = time.perf_counter()
    if isinstance(scene_or_slices, Scene):
        slices = _make_slices(scene_or_slices, samples_per_segment, spacing, device, backend)
    else:
        slices = scene_or_slices
    t_slices = time.perf_counter() - t0
    if backend == "numpy":
        image = render_numpy(slices, camera, light, sh, shadows=shadows, shadow_size=int(shadow_size),
                             shadow_delta=shadow_delta, grid=grid, overlay=overlay, aovs=aovs, sort=sort)
    else:
        image = OpenCLPreview(device).render(slices, camera, light, sh, shadows=shadows,
                                             shadow_size=int(shadow_size), shadow_delta=shadow_delta, grid=grid,
                                             overlay=overlay, aovs=aovs, sort=sort, max_entries=max_entries)
    if t_slices > 1e-3:
        image.timings["slices"] = t_slices
    image.timings["total"] = time.perf_counter() - t0
    return image


def _make_slices(scene, samples_per_segment, spacing, device, backend):
    return make_slices(scene, samples_per_segment, spacing, device=device,
                       backend="numpy" if backend == "numpy" else "opencl")
