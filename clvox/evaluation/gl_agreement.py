"""Small scenes that exercise where a GL rasterizer and clvox's OpenCL kernels can disagree, and
:func:`gl_vs_opencl`, which voxelizes one of them (or any scene) both ways and compares.

Every scene is a few yarns in a box of about 4 world units, voxelized at ``VOXEL = 1/8`` (a power
of two, so that grid coordinates are exact in float32 and axis-aligned slices have edges exactly
on sample positions): a grid of about 30^3 voxels, cheap on llvmpipe and PoCL.

  ``axis``      yarns along x and y centred on voxel centres, radius 2 voxels: quad edges pass
                exactly through pixel centres and sample rows (fill-rule ties)
  ``diagonal``  yarns at 45 degrees in the xy and xz planes
  ``random``    straight yarns of random directions and radii
  ``edge-on``   yarns 1-3 degrees off an axis: their slices are almost parallel to two pass axes,
                slivers in those passes (paper Fig. 7)
  ``thin``      sub-voxel radius (0.3 voxels)
  ``thick``     large radius (6 voxels)
  ``bend``      a hairpin and a right-angle bend (sharp turns: slices fan out and overlap)
  ``weave``     a 3 x 3 plain weave with twist
"""
from __future__ import annotations

import numpy as np

from ..types.profile import SliceProfile
from ..types.scene import Scene

VOXEL = 0.125


def _profile() -> SliceProfile:
    return SliceProfile.plies(3, 12, res=24, seed=3)


def _scene(yarns, radius, twist=3.0, color=None) -> Scene:
    n = len(yarns)
    if color is None:
        color = np.stack([np.linspace(0.4, 1.0, n), np.full(n, 0.7), np.linspace(1.0, 0.5, n)], axis=1)
    return Scene([np.asarray(y, float) for y in yarns], radius=radius, twist=twist, profile=_profile(), color=color)


def _axis() -> Scene:
    c = 1.0 + VOXEL / 2  # a voxel centre
    return _scene([[(0.0, c, c), (3.0, c, c)], [(2.0 + VOXEL / 2, 0.0, c + 1.0), (2.0 + VOXEL / 2, 3.0, c + 1.0)]],
                  radius=2 * VOXEL, twist=0.0)


def _diagonal() -> Scene:
    return _scene([[(0.0, 0.0, 1.0), (2.5, 2.5, 1.0)], [(0.0, 1.5, 0.0), (2.5, 1.5, 2.5)]], radius=0.3)


def _random() -> Scene:
    rng = np.random.default_rng(7)
    yarns, radii = [], []
    for _ in range(4):
        a = rng.uniform(0.5, 2.5, 3)
        d = rng.normal(size=3)
        yarns.append([a - d / np.linalg.norm(d), a + d / np.linalg.norm(d)])
        radii.append(rng.uniform(0.08, 0.4))
    return _scene(yarns, radius=radii)


def _edge_on() -> Scene:
    yarns = []
    for deg, z in ((1.0, 0.8), (3.0, 1.8)):
        t = np.radians(deg)
        yarns.append([(0.0, 1.0, z), (3.0, 1.0 + 3.0 * np.tan(t), z + 1.5 * np.tan(t))])
    return _scene(yarns, radius=0.3)


def _thin() -> Scene:
    return _scene([[(0.0, 0.5, 0.5), (3.0, 1.7, 1.1)], [(0.3, 2.0, 0.2), (2.2, 0.4, 2.4)]], radius=0.3 * VOXEL)


def _thick() -> Scene:
    return _scene([[(0.0, 1.0, 1.0), (3.0, 1.6, 1.3)]], radius=6 * VOXEL)


def _bend() -> Scene:
    hairpin = [(0.0, 0.6, 1.0), (2.0, 0.6, 1.0), (2.3, 0.9, 1.0), (2.0, 1.2, 1.0), (0.0, 1.2, 1.0)]
    corner = [(0.5, 2.0, 0.2), (2.0, 2.0, 0.2), (2.0, 2.0, 2.0)]
    return _scene([hairpin, corner], radius=0.15)


def _weave() -> Scene:
    from ..io.generate import plain_weave

    return plain_weave(3, 3, spacing=1.0, radius=0.25, twist=6.0, profile=_profile(),
                       warp_color=(0.9, 0.4, 0.3), weft_color=(0.3, 0.5, 0.9))


SCENES = {"axis": _axis, "diagonal": _diagonal, "random": _random, "edge-on": _edge_on, "thin": _thin,
          "thick": _thick, "bend": _bend, "weave": _weave}


def scene(name: str) -> Scene:
    """One of :data:`SCENES` by name."""
    from ..errors import InputError

    if name not in SCENES:
        raise InputError(f"no agreement scene {name!r}; scenes: {', '.join(SCENES)}")
    return SCENES[name]()


def slices_of(scene_: Scene, spacing: float = VOXEL / 2, device=None):
    """The slices of a scene, half a voxel apart (so that consecutive slices leave no holes)."""
    from ..resampling import make_slices

    return make_slices(scene_, spacing=spacing, device=device)


def gl_vs_opencl(slices, voxel_size: float = VOXEL, *, block_size: int = 8, device=None, layout: str = "auto",
                 rules: str | None = None, **settings):
    """Voxelize ``slices`` with the OpenCL and the GL backend (same settings, the OpenCL side
    following the rule set of the GL renderer, :func:`clvox.voxelizer.gl.renderer_rules`) and
    compare: returns (opencl grid, gl grid, :class:`clvox.evaluation.compare.Comparison`)."""
    from .compare import compare
    from ..voxelizer import voxelize
    from ..voxelizer.gl import renderer_rules

    backend = "gl" if layout == "auto" else f"gl-{layout}"
    settings["rules"] = renderer_rules(rules)
    a = voxelize(slices, voxel_size, block_size=block_size, device=device, **settings)
    b = voxelize(slices, voxel_size, block_size=block_size, device=device, backend=backend, **settings)
    return a, b, compare(a, b, slices, names=("opencl", "gl"))
