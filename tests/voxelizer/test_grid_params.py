"""The grid-parameter struct: kernels/voxelizer/grid_params.cl and its host mirror
clvox.voxelizer.occupancy.GRID_PARAMS agree on size and field offsets, and a struct passed by value
through the launcher arrives field for field."""
import numpy as np
import pyopencl as cl

from clvox.cl import kernel_source, launcher
from clvox.types.grid import GridSpec
from clvox.voxelizer.occupancy import GRID_PARAMS, grid_params


def _probe_program(runtime) -> cl.Program:
    names = GRID_PARAMS.names
    offsets = "\n".join(f"    out[{1 + i}] = (int)((__private char *)&probe.{n} - base);" for i, n in enumerate(names))
    echo = len(names) + 1
    src = kernel_source("voxelizer/grid_params") + f"""
__kernel void grid_params_layout(grid_params grid, __global int *out)
{{
    grid_params probe;
    __private char *base = (__private char *)&probe;
    out[0] = (int)sizeof(grid_params);
{offsets}
    __private const int *words = (__private const int *)&grid;
    for (int i = 0; i < (int)(sizeof(grid_params) / 4); ++i)
        out[{echo} + i] = words[i];
}}
"""
    return cl.Program(runtime.context, src).build(options=["-cl-std=CL1.2"])


def test_device_and_host_structs_agree(runtime):
    prog = _probe_program(runtime)
    spec = GridSpec.from_bounds((-1.5, -0.25, 0.1), (2.0, 1.0, 0.9), 0.03, 16, 1)
    g = grid_params(spec, 3)
    n = len(GRID_PARAMS.names)
    out = np.full(1 + n + GRID_PARAMS.itemsize // 4, -1, np.int32)
    lz = launcher(runtime)
    buf = lz.buffer(out.nbytes, pooled=False)
    k = prog.grid_params_layout
    k.set_scalar_arg_dtypes([GRID_PARAMS, None])
    k(lz.queue, (1,), (1,), g, buf)
    lz.copy(out, buf)
    assert out[0] == GRID_PARAMS.itemsize == 72
    assert list(out[1:1 + n]) == [GRID_PARAMS.fields[name][1] for name in GRID_PARAMS.names]
    np.testing.assert_array_equal(out[1 + n:], np.frombuffer(g.tobytes(), np.int32))
    assert g["nx"] == spec.shape[0] and g["cz"] == spec.coarse_shape[2] and g["bshift"] == 4 and g["scale"] == 3
