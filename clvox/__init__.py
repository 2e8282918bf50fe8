"""clvox: a portable OpenCL voxelizer and slice compositor for yarn-level cloth.

Data flow, one package per stage: scene (:mod:`clvox.types`, :mod:`clvox.io`) -> resampling
(slices) -> voxelizer (grid) | sorting -> compositor (preview) -> export, rendering (files);
planning chooses the voxel size, evaluation checks the results. Each stage holds its OpenCL
build (``opencl.py``), its numpy reference (``numpy.py``) and, where there is one, its GL build
(``gl.py``); device code lives in the top-level ``kernels/``, grouped the same way.
"""
from . import cl  # noqa: F401  first: the OpenCL runtime prepares PoCL's cache directory before any device is listed
from . import export
from . import sorting as sort
from .compositor import preview
from .errors import ClvoxError, DeviceError, InputError, MemoryBudgetError
from .evaluation.accuracy import compare_to_reference
from .evaluation.compare import Comparison, compare
from .evaluation.raycast import raycast
from .evaluation.swept import SweptVolume, swept_volume
from .io import generate, load_scene, save_scene
from .planning import Plan, plan
from .rendering import render
from .resampling import fiber_direction_local, make_slices, orientation_texture
from .sorting import sort_slices
from .types.camera import Camera, Light
from .types.grid import GridSpec, SparseGrid
from .types.image import Image, write_exr, write_png
from .types.profile import SliceProfile
from .types.scene import Scene
from .types.slices import Slices
from .voxelizer import voxelize, voxelize_chunks

__version__ = "0.1.0"

__all__ = [
    "Camera", "ClvoxError", "compare", "compare_to_reference", "Comparison", "DeviceError", "export",
    "fiber_direction_local", "generate", "GridSpec", "Image", "InputError", "Light", "load_scene",
    "make_slices", "MemoryBudgetError", "orientation_texture", "plan", "Plan", "preview", "raycast", "render",
    "save_scene", "Scene", "SliceProfile", "Slices", "sort", "sort_slices", "SparseGrid", "swept_volume",
    "SweptVolume", "voxelize", "voxelize_chunks", "write_exr", "write_png",
]
