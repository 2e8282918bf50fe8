/* Preview stage 1: distances and screen projection of every slab (one work-item per slice).
 *
 * Per slice: the inclusive range of pixel centres its slab (slab.cl) can cover: the box of 8
 * corners c +- r s +- r u + r Z n, Z from slab_z_min to z_far, holds it, widened by margin pixels
 * (the eye's view: half a pixel, the footprint of the anti-aliased silhouette, slab_chord)
 * (rect = x0, y0, x1, y1; empty, x0 > x1, when the slab is culled), its sort key (the paper's
 * squared distance from the eye to the slice centre, which is the slab's centre; for an
 * orthographic camera the view depth of the centre) and, for the tiles' kernels, its planes
 * (slab_planes: near_planes[i] = (w.xyz, hp), far_z[i] = z_far; written for every slab with volume). The box is clipped to the near plane (z >= near) before its corners are
 * projected: the corners in front and the crossings of its 12 edges, so a slab crossing the near
 * plane gets the box of its visible part and one wholly behind it none. Slabs without volume,
 * beyond the far plane, outside the image or holding no pixel centre (most sub-pixel slabs of a
 * far view) are culled here and never reach the sort.
 */
#include "common.cl"
#include "compositor/slab.cl"

__kernel void project_slices(__global const float *centers, __global const float *frames,
                             __global const float *radius, __global const float *spacing, __global const int *yarn,
                             __global const int *yarn_first, __global const int *yarn_last, int n,
                             __constant const float4 *cam, float margin, __global int4 *rects, __global float *keys,
                             __global float4 *near_planes, __global float *far_z)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    ray_map m = load_camera(cam);
    float3 c = load3(centers, i);
    float3 s = frame_row(frames, i, 0), u = frame_row(frames, i, 1), f = frame_row(frames, i, 2);
    float r = radius[i], d = spacing[i];
    float3 dc = c - m.eye;
    keys[i] = m.ortho ? dot(dc, m.fwd) : dot(dc, dc);
    int4 empty = (int4)(1, 1, 0, 0);
    if (!slab_ok(r, d)) {
        rects[i] = empty;
        return;
    }
    float4 near;
    float z_far = slab_planes(centers, frames, spacing, yarn, yarn_first, yarn_last, n, i, c, s, u, f, r, d, &near);
    near_planes[i] = near;
    far_z[i] = z_far;
    float hi_f = r * z_far;
    float lo_f = r * slab_z_min(near);
    float3 v[8]; /* corner b: c +- r s (bit 0) +- r u (bit 1), then lo_f or hi_f along f (bit 2) */
    float zmin = INFINITY, zmax = -INFINITY;
    for (int b = 0; b < 8; ++b) {
        float3 p = c + ((b & 1) ? r : -r) * s + ((b & 2) ? r : -r) * u + ((b & 4) ? hi_f : lo_f) * f;
        v[b] = to_view(&m, p);
        zmin = fmin(zmin, v[b].z);
        zmax = fmax(zmax, v[b].z);
    }
    if (zmax < m.near || zmin > m.far) {
        rects[i] = empty;
        return;
    }
    float2 lo = (float2)(INFINITY), hi = (float2)(-INFINITY);
    for (int b = 0; b < 8; ++b) {
        if (m.ortho || v[b].z >= m.near) {
            float2 p = view_to_pixel(&m, v[b]);
            lo = fmin(lo, p);
            hi = fmax(hi, p);
        }
    }
    if (!m.ortho && zmin < m.near) {
        /* the box's edges crossing z = near: corners b and b | bit for each bit b lacks */
        for (int b = 0; b < 8; ++b) {
            for (int bit = 1; bit < 8; bit <<= 1) {
                if (b & bit)
                    continue;
                float3 a = v[b], e = v[b | bit];
                if ((a.z >= m.near) != (e.z >= m.near)) {
                    float3 q = a + ((m.near - a.z) / (e.z - a.z)) * (e - a);
                    q.z = m.near;
                    float2 p = view_to_pixel(&m, q);
                    lo = fmin(lo, p);
                    hi = fmax(hi, p);
                }
            }
        }
    }
    int4 rect = pixel_range(lo - margin, hi + margin, (int)m.width, (int)m.height);
    rects[i] = (rect.x <= rect.z && rect.y <= rect.w) ? rect : empty;
}

/* Per yarn the index of its first and last slice (slices of a yarn are consecutive; where they are
 * not, one of its runs: the neighbour tests above still hold). One work-item per slice. */
__kernel void yarn_ends(__global const int *yarn, int n, __global int *yarn_first, __global int *yarn_last)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    int y = yarn[i];
    if (i == 0 || yarn[i - 1] != y)
        yarn_first[y] = i;
    if (i == n - 1 || yarn[i + 1] != y)
        yarn_last[y] = i;
}

/* Per work-group partial sums of the (tile, slice) entries a preview can need
 * (clvox.compositor.memory_estimate; numpy reference clvox.compositor.numpy.tile_entry_bound_numpy):
 * per slice the tiles of min_tile pixels its square can cover, from its half diagonal
 * reach = sqrt(2) r at its view depth z = (c - eye) . forward: side = 2 reach scale /
 * max(z - reach, near) where z + reach > near, else none (perspective; scale = the focal length
 * in pixels), side = 2 reach scale (orthographic; scale = pixels per world unit);
 * cover = min(side / min_tile + 2, tiles_x) * min(side / min_tile + 2, tiles_y).
 * Local size: a power of two. */
__kernel void tile_entry_bound(__global const float *centers, __global const float *radius, uint n,
                               float4 eye, float4 forward, int perspective, float scale, float near,
                               float min_tile, float tiles_x, float tiles_y, __global float *partial,
                               __local float *scratch)
{
    size_t lid = get_local_id(0), ls = get_local_size(0);
    float sum = 0.0f;
    for (size_t i = get_global_id(0); i < n; i += get_global_size(0)) {
        float3 rel = load3(centers, i) - eye.xyz;
        float reach = M_SQRT2_F * radius[i];
        float side = 2.0f * reach * scale;
        if (perspective) {
            float z = dot(rel, forward.xyz);
            side = z + reach > near ? side / fmax(z - reach, near) : 0.0f;
        }
        if (side > 0.0f)
            sum += fmin(side / min_tile + 2.0f, tiles_x) * fmin(side / min_tile + 2.0f, tiles_y);
    }
    scratch[lid] = sum;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (size_t stride = ls / 2; stride > 0; stride >>= 1) {
        if (lid < stride)
            scratch[lid] += scratch[lid + stride];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        partial[get_group_id(0)] = scratch[0];
}
