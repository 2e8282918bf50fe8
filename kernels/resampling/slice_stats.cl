/* The reductions over slices that planning, the voxelizer and the preview need, so that slices
 * made on the device are never copied back (clvox.resampling.slice_stats; numpy reference
 * clvox.resampling.numpy.slice_stats_numpy):
 *
 *   the box of the slice squares, lo / hi of c -+ (|side| + |up|) r, in the float32 arithmetic of
 *   clvox.types.slices.square_bounds (no contraction into fma: bit for bit the host's values);
 *   the largest radius and spacing (at least 0); per yarn the largest spacing (at least 0).
 *
 * NaN values are skipped (fmin / fmax). Work-group g reduces the slices [g * per_group,
 * (g + 1) * per_group), its work-items striding by the local size, and writes STATS partials
 * (lo.xyz, hi.xyz, r_max, spacing_max) to out[STATS * g ...], reduced on the host. Per yarn, a
 * work-item keeps the running maximum of its current yarn and merges it into
 * out[STATS * groups + yarn] (float bits as int: for values >= 0 their order; zero-filled) with
 * atomic_max when its yarn changes: slices come yarn by yarn, so that is about once per item and
 * yarn boundary. Local size: a power of two. */
#pragma OPENCL FP_CONTRACT OFF
#include "common.cl"

#define STATS 8

inline void merge_yarn_spacing(volatile __global int *yarn_spacing, int yarn, int n_yarns, float s)
{
    if (yarn >= 0 && yarn < n_yarns && s > 0.0f)
        atomic_max(&yarn_spacing[yarn], as_int(s));
}

__kernel void slice_stats(__global const float *centers, __global const float *frames,
                          __global const float *radius, __global const float *spacing,
                          __global const int *yarn, uint n, uint per_group, uint groups, int n_yarns,
                          __global float *out, __local float *scratch)
{
    size_t lid = get_local_id(0), ls = get_local_size(0);
    size_t start = (size_t)get_group_id(0) * per_group;
    size_t end = min((size_t)n, start + per_group);
    volatile __global int *yarn_spacing = (volatile __global int *)(out + STATS * (size_t)groups);
    float v[STATS] = {INFINITY, INFINITY, INFINITY, -INFINITY, -INFINITY, -INFINITY, 0.0f, 0.0f};
    int cur = -1;
    float cur_max = 0.0f;
    for (size_t i = start + lid; i < end; i += ls) {
        float3 c = load3(centers, i);
        float r = radius[i];
        float3 ext = (fabs(frame_row(frames, i, 0)) + fabs(frame_row(frames, i, 1))) * r;
        float3 lo = c - ext, hi = c + ext;
        v[0] = fmin(v[0], lo.x);
        v[1] = fmin(v[1], lo.y);
        v[2] = fmin(v[2], lo.z);
        v[3] = fmax(v[3], hi.x);
        v[4] = fmax(v[4], hi.y);
        v[5] = fmax(v[5], hi.z);
        v[6] = fmax(v[6], r);
        float s = spacing[i];
        v[7] = fmax(v[7], s);
        int y = yarn[i];
        if (y != cur) {
            merge_yarn_spacing(yarn_spacing, cur, n_yarns, cur_max);
            cur = y;
            cur_max = 0.0f;
        }
        cur_max = fmax(cur_max, s);
    }
    merge_yarn_spacing(yarn_spacing, cur, n_yarns, cur_max);
    for (int a = 0; a < STATS; ++a) {
        scratch[lid] = v[a];
        barrier(CLK_LOCAL_MEM_FENCE);
        for (size_t stride = ls / 2; stride > 0; stride >>= 1) {
            if (lid < stride)
                scratch[lid] = a < 3 ? fmin(scratch[lid], scratch[lid + stride])
                                     : fmax(scratch[lid], scratch[lid + stride]);
            barrier(CLK_LOCAL_MEM_FENCE);
        }
        if (lid == 0)
            out[STATS * get_group_id(0) + a] = scratch[0];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}
