"""What this machine's GL implementation does where GL leaves it free, and whether clvox's OpenCL
rules match it; then the OpenCL-vs-GL agreement at every sample count the GL offers.

    python bench/gl_probe.py [--device SPEC] [--no-agreement] [--out PATH]

Records (clvox.gl.probe): the renderer and the extensions that matter (bindless textures,
fragment-shader interlock, conservative rasterization), the sample counts offered and their
``glGetMultisamplefv`` positions, the fill rule on exact ties, the centroid rule and whether plain
varyings are taken at the pixel centre; beside each, what kernels/common.cl assumes and whether
the two agree. Then the bindless layout (where ``GL_ARB_bindless_texture`` exists): which shader
variant compiled and whether it gives the buffer layout's grid bit for bit. Then, unless
``--no-agreement``, the agreement of ``clvox.voxelize`` with ``backend="opencl"`` (``--device``) and
``backend="gl"`` on the scenes of clvox.evaluation.gl_agreement, for every offered count of 1, 4, 8, 16,
with center and centroid interpolation and density max and mean.

On the GPU machine: ``source .whl/setup-opencl.sh && python3 bench/gl_probe.py --device nvidia``
(the recipe sets CLVOX_GL_LIBGL / CLVOX_GL_LIBEGL). Results: bench/results/gl_probe-<renderer>.json.
"""
from __future__ import annotations

import re
import time

import numpy as np
from _common import RESULTS, parser, write_results

EXTENSIONS = ("GL_ARB_bindless_texture", "GL_ARB_fragment_shader_interlock", "GL_NV_fragment_shader_interlock",
              "GL_NV_conservative_raster", "GL_NV_shader_atomic_float", "GL_ARB_gpu_shader_int64",
              "GL_NV_shader_atomic_int64", "GL_ARB_shader_atomic_counter_ops")


def renderer_tag(name: str) -> str:
    name = name.lower()
    if "llvmpipe" in name:
        return "llvmpipe"
    return re.sub(r"[^a-z0-9]+", "-", name.split("/")[0]).strip("-")[:40] or "gl"


def cl_rules(msaa: int) -> dict:
    from clvox.types.raster import CENTROID_FIRST, FILL_TOP, sample_positions

    return {"fill_rule": "left-top" if FILL_TOP else "left-bottom",
            "centroid": "first covered sample" if CENTROID_FIRST else "mean of covered samples",
            "sample_positions": sample_positions(msaa).tolist()}


def bindless_check(gl, runtime) -> dict:
    import clvox
    from clvox.evaluation.gl_agreement import scene, slices_of

    if not gl.bindless:
        return {"available": False}
    out = {"available": True}
    sl = slices_of(scene("weave"), device=runtime)
    for density in ("max", "mean"):
        try:
            a = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-buffer", device=runtime)
            b = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-bindless",
                               device=runtime)
        except clvox.ClvoxError as exc:
            out[density] = {"error": str(exc)}
            continue
        out[density] = {"identical": bool(np.array_equal(a.page_table, b.page_table) and all(
            np.array_equal(a.fields[f], b.fields[f]) for f in a.fields)), "variant": gl.bindless_variant}
    return out


def agreement(gl_counts, runtime) -> list[dict]:
    from clvox.evaluation.gl_agreement import SCENES, gl_vs_opencl, scene, slices_of
    from clvox.types.raster import MSAA_COUNTS

    rows = []
    for name in SCENES:
        sl = slices_of(scene(name), device=runtime)
        for msaa in [m for m in MSAA_COUNTS if m in gl_counts]:
            for interpolation in ("center", "centroid"):
                for density in ("max", "mean"):
                    t0 = time.perf_counter()
                    a, b, c = gl_vs_opencl(sl, msaa=msaa, interpolation=interpolation, density=density,
                                           device=runtime)
                    rows.append({"scene": name, "msaa": msaa, "interpolation": interpolation, "density": density,
                                 "same_fragments": a.meta["fragments"] == b.meta["fragments"],
                                 "fragments": a.meta["fragments"], "agreement": c.agreement, "iou": c.iou,
                                 "same_page_table": c.same_page_table, "density_max_diff": c.density_max_diff,
                                 "angle_p99_deg": c.angle_p99_deg, "differing": c.differing,
                                 "seconds": time.perf_counter() - t0})
                    r = rows[-1]
                    print(f"  {name:9s} {msaa:2d}x {interpolation:8s} {density:4s} fragments "
                          f"{'equal' if r['same_fragments'] else 'DIFFER'}  agreement {100 * c.agreement:.4f}%  "
                          f"IoU {100 * c.iou:.3f}%  page tables {'equal' if c.same_page_table else 'DIFFER'}  "
                          f"{c.differing}")
    return rows


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--no-agreement", action="store_true", help="skip the OpenCL-vs-GL agreement runs")
    args = p.parse_args()
    from clvox.gl import probe as gp
    from clvox.gl.context import create_context, renderer
    from clvox.types.raster import MSAA_COUNTS

    ctx = create_context(430)
    name = renderer(ctx)
    print(f"GL: {name}, {ctx.info.get('GL_VERSION')}")
    result = gp.probe(ctx)
    result["extensions"] = {e: e in ctx.extensions for e in EXTENSIONS}
    result["limits"] = {k: ctx.info.get(k) for k in (
        "GL_SUBPIXEL_BITS", "GL_MAX_VIEWPORT_DIMS", "GL_MAX_FRAMEBUFFER_WIDTH", "GL_MAX_FRAMEBUFFER_SAMPLES",
        "GL_MAX_SHADER_STORAGE_BLOCK_SIZE", "GL_MAX_3D_TEXTURE_SIZE", "GL_VIEWPORT_BOUNDS_RANGE")}
    checks = {}
    for s in result["sample_counts"]:
        key = str(s)
        entry = {"fill_rule": result["fill_rule"][key]["rule"],
                 "snapping": result.get("snapping", {}).get(key, {}).get("consistent")}
        if s > 1:
            entry["centroid"] = result["centroid"][key]["rule"]
        if s in MSAA_COUNTS:
            want = cl_rules(s)
            entry["cl"] = {k: want[k] for k in ("fill_rule", "centroid")}
            entry["fill_rule_matches_cl"] = entry["fill_rule"] == want["fill_rule"]
            if s > 1:
                entry["centroid_matches_cl"] = entry["centroid"] == want["centroid"]
            entry["positions_match_cl"] = bool(np.array_equal(np.asarray(result["sample_positions"][key]),
                                                              np.asarray(want["sample_positions"])))
        checks[key] = entry
        print(f"  {s:2d}x  fill rule {entry['fill_rule']}  snapping {entry['snapping']}  "
              f"centroid {entry.get('centroid', '-')}  "
              + (f"| CL: positions {'match' if entry['positions_match_cl'] else 'DIFFER'}, fill rule "
                 f"{'matches' if entry['fill_rule_matches_cl'] else 'DIFFERS'}"
                 + (f", centroid {'matches' if entry['centroid_matches_cl'] else 'DIFFERS'}" if s > 1 else "")
                 if "cl" in entry else "| not an msaa count clvox offers"))
    result["checks_against_cl"] = checks
    del ctx

    from clvox.cl import get_runtime
    from clvox.voxelizer.gl import get_voxelizer

    rt = get_runtime(args.device)
    gl = get_voxelizer()
    result["opencl_device"] = rt.name
    result["bindless"] = bindless_check(gl, rt)
    print(f"  bindless layout: {result['bindless']}")
    if not args.no_agreement:
        print(f"agreement, OpenCL {rt.name} vs GL {gl.renderer}:")
        result["agreement"] = agreement(result["sample_counts"], rt)
    out = args.out or str(RESULTS / f"gl_probe-{renderer_tag(name)}.json")
    write_results("gl_probe", rt, result, out)


if __name__ == "__main__":
    main()
