"""clvox: a portable OpenCL voxelizer and slice compositor for yarn-level cloth.

Data flow: scene -> samples -> slices -> (grid | sort -> composite) -> files.
"""
from . import export, generate
from . import sorting as sort
from .accuracy import compare_to_reference
from .types.camera import Camera, Light
from .compare import compare, Comparison
from .errors import ClvoxError, DeviceError, InputError, MemoryBudgetError
from .types.grid import GridSpec, SparseGrid
from .types.image import Image, write_exr, write_png
from .io import load_scene, save_scene
from .plan import Plan, plan
from .compositor import preview
from .types.profile import SliceProfile
from .raycast import raycast
from .rendering import render
from .types.scene import Scene
from .resampling import fiber_direction_local, make_slices, orientation_texture
from .types.slices import Slices
from .sorting import sort_slices
from .swept import swept_volume, SweptVolume
from .voxelizer import voxelize, voxelize_chunks

__version__ = "0.1.0"

__all__ = [
    "Camera", "ClvoxError", "compare", "compare_to_reference", "Comparison", "DeviceError", "export",
    "fiber_direction_local", "generate", "GridSpec", "Image", "InputError", "Light", "load_scene",
    "make_slices", "MemoryBudgetError", "orientation_texture", "plan", "Plan", "preview", "raycast", "render",
    "save_scene", "Scene", "SliceProfile", "Slices", "sort", "sort_slices", "SparseGrid", "swept_volume",
    "SweptVolume", "voxelize", "voxelize_chunks", "write_exr", "write_png",
]
