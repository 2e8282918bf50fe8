/* Volume ray casting of a page-table sparse grid (paper section 3.6), one work-item per pixel.
 *
 * The ray of pixel (px, py) (camera.cl) with unit direction d is cut to the grid box and to
 * near <= view depth <= far, then walked through the coarse cells with a 3D DDA
 * (Amanatides-Woo); cells whose page-table entry is -1 are skipped whole. Samples lie on one
 * lattice along the ray, t_k = (k + 1/2) step (t: distance from the ray origin), whatever cell
 * they fall in, so skipping empty blocks changes no sample; each sample reads its nearest voxel
 * through the page table (0 outside the grid or in an empty block).
 *
 * MODE 0, emission-absorption: a sample of value v has opacity 1 - exp(-sigma v step) and the
 * colour cmap((v - vmin) / (vmax - vmin)), blended front to back until T < t_min.
 * MODE 1, maximum intensity: the colour of the largest value on the ray, opaque where it is > 0.
 * The colour map is a table of n_cmap RGB entries read with linear interpolation.
 */
#include "common.cl"
#include "compositor/camera.cl"

#ifndef MODE
#define MODE 0
#endif

inline float grid_value(__global const int *page_table, int4 coarse, float4 origin_h, int4 shape, int block_shift,
                        __global const float *values, float3 p)
{
    int3 v = convert_int3_rtn((p - origin_h.xyz) / origin_h.w);
    if (any(v < (int3)(0)) || v.x >= shape.x || v.y >= shape.y || v.z >= shape.z)
        return 0.0f;
    int3 c = v >> block_shift;
    int page = page_table[(c.z * coarse.y + c.y) * coarse.x + c.x];
    if (page < 0)
        return 0.0f;
    int b = 1 << block_shift, mask = b - 1;
    int3 o = v & mask;
    return values[(((size_t)page * b + o.z) * b + o.y) * b + o.x];
}

inline float3 colormap(__global const float *cmap, int n, float u)
{
    float x = clamp(u, 0.0f, 1.0f) * (float)(n - 1);
    int i = min((int)floor(x), n - 2);
    float f = x - (float)i;
    return mix(vload3(i, cmap), vload3(i + 1, cmap), f);
}

__kernel void raycast(__constant const float4 *cam, __global const int *page_table, int4 coarse, float4 origin_h,
                      int4 shape, int block_shift, __global const float *values, __global const float *cmap,
                      int n_cmap, float vmin, float vmax, float sigma, float step, float t_min, float4 background,
                      __global float4 *out_rgba, __global float *out_depth, __global float *out_coverage)
{
    int ix = get_global_id(0), iy = get_global_id(1);
    ray_map m = load_camera(cam);
    int width = (int)m.width, height = (int)m.height;
    if (ix >= width || iy >= height)
        return;
    float px = (float)ix + 0.5f, py = (float)iy + 0.5f;
    float3 o = ray_origin(&m, px, py), dd = ray_direction(&m, px, py);
    float len = length(dd);
    float3 d = dd / len;
    float3 lo = origin_h.xyz, hi = origin_h.xyz + convert_float3(shape.xyz) * origin_h.w;
    float3 inv = 1.0f / d; /* +-inf for zero components */
    float3 ta = (lo - o) * inv, tb = (hi - o) * inv;
    float3 tn = fmin(ta, tb), tf = fmax(ta, tb);
    /* a zero direction component gives NaN for a ray lying in a face plane: fmin/fmax drop it */
    float t0 = fmax(fmax(fmax(tn.x, tn.y), tn.z), m.near * len);
    float t1 = fmin(fmin(fmin(tf.x, tf.y), tf.z), m.far * len);

    float3 acc = (float3)(0.0f);
    float trans = 1.0f, depth = INFINITY, best = 0.0f, best_t = 0.0f;
    if (t0 < t1) {
        float cs = origin_h.w * (float)(1 << block_shift);
        float3 p0 = o + t0 * d;
        int3 cell = clamp(convert_int3_rtn((p0 - lo) / cs), (int3)(0), coarse.xyz - 1);
        int3 stp = select((int3)(-1), (int3)(1), d > 0.0f);
        float3 plane = lo + convert_float3(cell + select((int3)(0), (int3)(1), d > 0.0f)) * cs;
        float3 tmax = select((plane - o) * inv, (float3)(INFINITY), d == 0.0f);
        float3 tdelta = select(cs * fabs(inv), (float3)(INFINITY), d == 0.0f);
        int k = max(0, (int)ceil(t0 / step - 0.5f));
        while ((k + 0.5f) * step < t0)
            ++k;
        float t = t0;
        int guard = coarse.x + coarse.y + coarse.z + 3;
        while (t < t1 && guard-- > 0 && trans >= t_min) {
            float tnext = fmin(fmin(tmax.x, tmax.y), tmax.z);
            float end = fmin(tnext, t1);
            int page = page_table[(cell.z * coarse.y + cell.y) * coarse.x + cell.x];
            if (page < 0) {
                /* skip the block: k becomes the first sample with t_k >= end, as stepping would */
                int kk = max(k, (int)ceil(end / step - 0.5f));
                while ((kk + 0.5f) * step < end)
                    ++kk;
                while (kk > k && (kk - 0.5f) * step >= end)
                    --kk;
                k = kk;
            }
            for (; page >= 0 && (k + 0.5f) * step < end && trans >= t_min; ++k) {
                float tk = (k + 0.5f) * step;
                float v = grid_value(page_table, coarse, origin_h, shape, block_shift, values, o + tk * d);
                if (!(v > 0.0f))
                    continue;
#if MODE == 0
                float a = 1.0f - exp(-sigma * v * step);
                acc += trans * a * colormap(cmap, n_cmap, (v - vmin) / (vmax - vmin));
                trans *= 1.0f - a;
                if (isinf(depth) && trans <= 0.5f)
                    depth = tk / len;
#else
                if (v > best) {
                    best = v;
                    best_t = tk;
                }
#endif
            }
            t = end;
            if (tnext >= t1)
                break;
            if (tmax.x <= tmax.y && tmax.x <= tmax.z) {
                cell.x += stp.x;
                tmax.x += tdelta.x;
            } else if (tmax.y <= tmax.z) {
                cell.y += stp.y;
                tmax.y += tdelta.y;
            } else {
                cell.z += stp.z;
                tmax.z += tdelta.z;
            }
            if (any(cell < (int3)(0)) || any(cell >= coarse.xyz))
                break;
        }
    }
#if MODE == 1
    if (best > 0.0f) {
        acc = colormap(cmap, n_cmap, (best - vmin) / (vmax - vmin));
        trans = 0.0f;
        depth = best_t / len;
    }
#endif
    int i = iy * width + ix;
    out_rgba[i] = (float4)(acc + trans * background.xyz, 1.0f - trans + trans * background.w);
    out_depth[i] = depth;
    out_coverage[i] = 1.0f - trans;
}
