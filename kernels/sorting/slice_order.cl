/* Slice order for the preview (paper section 4.1): sort keys from the distance to the eye, and
 * the gather of every slice field into the sorted order (one device-to-device pass).
 * Field layouts as clvox/resampling/: centres 3 floats, frames 9 floats, the rest one word each.
 */
#include "common.cl"

#pragma OPENCL FP_CONTRACT OFF

/* keys[i] = ~key_map(d2): ascending keys are descending squared distances d2 of the centres to
 * the eye (world units squared), computed in float32 as (dx*dx + dy*dy) + dz*dz without fusing. */
__kernel void slice_distance_keys(__global const float *centers, uint n, float ex, float ey, float ez,
                                  __global uint *keys)
{
    uint i = get_global_id(0);
    if (i >= n)
        return;
    float dx = centers[3 * (size_t)i] - ex;
    float dy = centers[3 * (size_t)i + 1] - ey;
    float dz = centers[3 * (size_t)i + 2] - ez;
    float xx = dx * dx, yy = dy * dy, zz = dz * dz;
    float d2 = (xx + yy) + zz;
    keys[i] = ~key_map(as_uint(d2), KEY_FLOAT);
}

/* Slice i of the output is slice perm[i] of the input. */
__kernel void gather_slices(__global const uint *perm, uint n,
                            __global const float *centers, __global const float *frames,
                            __global const int *yarn, __global const float *radius,
                            __global const float *alpha, __global const float *spacing,
                            __global float *o_centers, __global float *o_frames, __global int *o_yarn,
                            __global float *o_radius, __global float *o_alpha, __global float *o_spacing)
{
    uint i = get_global_id(0);
    if (i >= n)
        return;
    size_t s = perm[i];
    vstore3(vload3(s, centers), i, o_centers);
    for (int r = 0; r < 3; r++)
        vstore3(vload3(3 * s + r, frames), 3 * (size_t)i + r, o_frames);
    o_yarn[i] = yarn[s];
    o_radius[i] = radius[s];
    o_alpha[i] = alpha[s];
    o_spacing[i] = spacing[s];
}
