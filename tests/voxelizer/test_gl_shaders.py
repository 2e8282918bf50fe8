"""The GL build's shaders, every variant, through glslang (the Khronos reference compiler), where
it is installed (Debian: glslang-tools). This is the only check the bindless layout gets on a
machine without GL_ARB_bindless_texture."""
import itertools
import shutil
import subprocess

import pytest

from clvox.voxelizer.gl import _shader_source, _with_defines

GLSLANG = shutil.which("glslangValidator")
pytestmark = pytest.mark.skipif(GLSLANG is None, reason="glslangValidator not installed (apt-get install "
                                                         "glslang-tools)")


def _compiles(tmp_path, name, defines):
    path = tmp_path / name
    path.write_text(_with_defines(_shader_source(name), defines))
    r = subprocess.run([GLSLANG, str(path)], capture_output=True, text=True, timeout=60)
    return r.returncode == 0, r.stdout


@pytest.mark.parametrize("interp,density", list(itertools.product(["", "centroid", "sample"], [0, 1, 2])))
def test_buffer_layout_shaders_compile(tmp_path, interp, density):
    d = {"INTERPOLATION": interp, "DENSITY_MODE": density, "LAYOUT_BINDLESS": 0}
    for name in ("voxelize.vert", "voxelize.frag"):
        ok, log = _compiles(tmp_path, name, d)
        assert ok, log


@pytest.mark.parametrize("density", [0, 1, 2])
def test_bindless_shader_compiles_in_its_first_variant(tmp_path, density):
    ok, log = _compiles(tmp_path, "voxelize.frag", {"INTERPOLATION": "centroid", "DENSITY_MODE": density,
                                                    "LAYOUT_BINDLESS": 1, "BINDLESS_VARIANT": 0})
    assert ok, log
