"""Fixtures of the viewer's tests: the twill on the test device, a viewer of it."""
import pytest

import clvox
from clvox.viewer import Renderer, Viewer

from .support import GRID_VOXEL, LIGHT, TWILL


@pytest.fixture(scope="session")
def renderer(runtime):
    scene = clvox.load_scene(TWILL)
    camera = clvox.Camera.framing(*scene.bounds(), width=160, height=90)
    return Renderer(scene, camera, device=runtime, voxel_size=GRID_VOXEL)


@pytest.fixture
def viewer(renderer):
    return Viewer(renderer, LIGHT, name="twill.wif")
