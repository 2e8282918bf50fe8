"""What this machine's GL implementation does where GL leaves it free, and whether clvox's OpenCL
rules match it; then the OpenCL-vs-GL agreement at every sample count the GL offers.

    python bench/gl_probe.py [--device SPEC] [--no-agreement] [--out PATH]

Records (clvox.gl.probe): the renderer and the extensions that matter (bindless textures,
fragment-shader interlock, conservative rasterization), the sample counts offered, their
``glGetMultisamplefv`` positions (with and without attachments) and the positions of the coverage
mask bits measured from coverage, the fill rule on exact ties, the snapping, the centroid rule and
whether plain varyings are taken at the pixel centre; beside each, what the rule set of this
renderer (clvox.types.raster.RULE_SETS, the one the OpenCL kernels follow when compared with it)
says and whether the two agree, and a rule-set entry written from the measurements. Then the bindless layout (where ``GL_ARB_bindless_texture`` exists): which shader
variant compiled and whether it gives the buffer layout's grid bit for bit. Then, unless
``--no-agreement``, the agreement of ``clvox.voxelize`` with ``backend="opencl"`` (``--device``) and
``backend="gl"`` on the scenes of clvox.evaluation.gl_agreement, for every count both offer (1, 2, 4,
8, 16 on NVIDIA; 1, 4 on llvmpipe), with center and centroid interpolation and density max and mean.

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


def measured_entry(result: dict) -> dict:
    """A rule-set entry (clvox.types.raster.RuleSet's fields) written from the measurements: the
    rule every count agrees on (None where they differ or none fit) and the patterns in 1/16 pixel."""
    counts = [s for s in result["sample_counts"] if s <= 16]

    def agreed(values):
        values = set(values)
        return values.pop() if len(values) == 1 else None

    snaps = [set(result.get("snapping", {}).get(str(s), {}).get("consistent", [])) for s in counts]
    return {"fill_rule": agreed(result["fill_rule"][str(s)]["rule"] for s in counts),
            "centroid": agreed(result["centroid"][str(s)]["rule"] for s in counts if s > 1),
            "snapping": sorted(set.intersection(*snaps)) if snaps else [],
            "patterns": {s: [tuple(int(round(16 * v)) for v in p) for p in result["coverage_positions"][str(s)]]
                         for s in counts}}


def bindless_check(gl, runtime) -> dict:
    import clvox
    from clvox.evaluation.gl_agreement import scene, slices_of

    if not gl.bindless:
        return {"available": False}
    out = {"available": True}
    sl = slices_of(scene("weave"), device=runtime)
    for density in ("max", "mean", "last"):
        try:
            a = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-buffer", device=runtime)
            b = clvox.voxelize(sl, 0.125, block_size=8, msaa=4, density=density, backend="gl-bindless",
                               device=runtime)
        except clvox.ClvoxError as exc:
            out[density] = {"error": str(exc)}
            continue
        same = [f for f in a.fields if np.array_equal(a.fields[f], b.fields[f])]
        # "last" keeps whichever fragment each layout's rasterizer ran last: only the hits must agree
        out[density] = {"same_page_table": bool(np.array_equal(a.page_table, b.page_table)), "same_fields": same,
                        "identical": bool(np.array_equal(a.page_table, b.page_table) and len(same) == len(a.fields)),
                        "variant": gl.bindless_variant}
    return out


def agreement(counts, runtime) -> list[dict]:
    from clvox.evaluation.gl_agreement import SCENES, gl_vs_opencl, scene, slices_of

    rows = []
    for name in SCENES:
        sl = slices_of(scene(name), device=runtime)
        for msaa in counts:
            for interpolation in ("center", "centroid"):
                for density in ("max", "mean"):
                    t0 = time.perf_counter()
                    a, b, c = gl_vs_opencl(sl, msaa=msaa, interpolation=interpolation, density=density,
                                           device=runtime)
                    rows.append({"scene": name, "msaa": msaa, "interpolation": interpolation, "density": density,
                                 "rules": a.meta["rules"],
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
    from clvox.errors import InputError
    from clvox.gl import probe as gp
    from clvox.gl.context import create_context, renderer
    from clvox.types.raster import rules_for_renderer

    ctx = create_context(430)
    name = renderer(ctx)
    print(f"GL: {name}, {ctx.info.get('GL_VERSION')}")
    result = gp.probe(ctx)
    result["extensions"] = {e: e in ctx.extensions for e in EXTENSIONS}
    result["limits"] = {k: ctx.info.get(k) for k in (
        "GL_SUBPIXEL_BITS", "GL_MAX_VIEWPORT_DIMS", "GL_MAX_FRAMEBUFFER_WIDTH", "GL_MAX_FRAMEBUFFER_SAMPLES",
        "GL_MAX_SHADER_STORAGE_BLOCK_SIZE", "GL_MAX_3D_TEXTURE_SIZE", "GL_VIEWPORT_BOUNDS_RANGE")}
    try:
        rules = rules_for_renderer(name)
    except InputError as exc:
        print(f"  {exc}")
        rules = None
    result["rule_set"] = rules.name if rules else None
    result["measured_rule_set"] = measured_entry(result)
    print(f"  measured: {result['measured_rule_set']}")
    checks = {}
    for s in result["sample_counts"]:
        key = str(s)
        entry = {"fill_rule": result["fill_rule"][key]["rule"],
                 "snapping": result.get("snapping", {}).get(key, {}).get("consistent")}
        if s > 1:
            entry["centroid"] = result["centroid"][key]["rule"]
        if rules is not None and s in rules.counts:
            entry["rules"] = {"name": rules.name, "fill_rule": rules.fill_rule, "centroid": rules.centroid,
                              "snapping": rules.snapping}
            entry["fill_rule_matches"] = entry["fill_rule"] == rules.fill_rule
            entry["snapping_matches"] = rules.snapping in (entry["snapping"] or [])
            if s > 1:
                entry["centroid_matches"] = entry["centroid"] == rules.centroid
            entry["positions_match"] = bool(np.array_equal(np.asarray(result["coverage_positions"][key]),
                                                           rules.positions(s)))
            entry["matches"] = all(v for k, v in entry.items() if k.endswith("_match") or k.endswith("_matches"))
        checks[key] = entry
        verdict = (f"| rule set {rules.name}: " + ", ".join(f"{k.split('_match')[0]} {'ok' if v else 'DIFFERS'}"
                                                           for k, v in entry.items() if "_match" in k)
                   if "rules" in entry else "| not in the rule set")
        print(f"  {s:2d}x  fill rule {entry['fill_rule']}  snapping {entry['snapping']}  "
              f"centroid {entry.get('centroid', '-')}  {verdict}")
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
        counts = [c for c in result["sample_counts"] if rules is not None and c in rules.counts]
        print(f"agreement, OpenCL {rt.name} (rule set {result['rule_set']}) vs GL {gl.renderer}, {counts}x:")
        result["agreement"] = agreement(counts, rt)
        worst = {c: min(r["agreement"] for r in result["agreement"] if r["msaa"] == c) for c in counts}
        result["worst_agreement"] = worst
        print("  worst agreement per count: " + ", ".join(f"{c}x {100 * v:.3f} %" for c, v in worst.items()))
    out = args.out or str(RESULTS / f"gl_probe-{renderer_tag(name)}.json")
    write_results("gl_probe", rt, result, out)


if __name__ == "__main__":
    main()
