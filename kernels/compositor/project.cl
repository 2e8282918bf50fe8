/* Preview stage 1: distances and screen projection of every slice (one work-item per slice).
 *
 * Per slice: the inclusive range of pixel centres its square can cover (rect = x0, y0, x1, y1;
 * empty, x0 > x1, when the slice is culled) and its sort key (the paper's squared distance from
 * the eye to the slice centre; for an orthographic camera the view depth of the centre).
 * The square is clipped to the near plane (z >= near) before its corners are projected, so a
 * slice crossing the near plane gets the box of its visible part and one wholly behind it none.
 * Slices seen edge-on, beyond the far plane, outside the image or holding no pixel centre (most
 * sub-pixel slices of a far view) are culled here and never reach the sort.
 */
#include "common.cl"
#include "compositor/camera.cl"

__kernel void project_slices(__global const float *centers, __global const float *frames,
                             __global const float *radius, int n, __constant const float4 *cam,
                             __global int4 *rects, __global float *keys)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    ray_map m = load_camera(cam);
    float3 c = load3(centers, i);
    float3 s = frame_row(frames, i, 0), u = frame_row(frames, i, 1), f = frame_row(frames, i, 2);
    float r = radius[i];
    float3 dc = c - m.eye;
    keys[i] = m.ortho ? dot(dc, m.fwd) : dot(dc, dc);
    int4 empty = (int4)(1, 1, 0, 0);
    if (!slice_plane_ok(&m, c, f, r)) {
        rects[i] = empty;
        return;
    }
    float3 v[4];
    v[0] = to_view(&m, c - r * s - r * u);
    v[1] = to_view(&m, c + r * s - r * u);
    v[2] = to_view(&m, c + r * s + r * u);
    v[3] = to_view(&m, c - r * s + r * u);
    float zmin = fmin(fmin(v[0].z, v[1].z), fmin(v[2].z, v[3].z));
    float zmax = fmax(fmax(v[0].z, v[1].z), fmax(v[2].z, v[3].z));
    if (zmax < m.near || zmin > m.far) {
        rects[i] = empty;
        return;
    }
    float2 lo = (float2)(INFINITY), hi = (float2)(-INFINITY);
    if (m.ortho || zmin >= m.near) {
        for (int k = 0; k < 4; ++k) {
            float2 p = view_to_pixel(&m, v[k]);
            lo = fmin(lo, p);
            hi = fmax(hi, p);
        }
    } else {
        /* Sutherland-Hodgman against z >= near: the kept corners and the edge crossings. */
        for (int k = 0; k < 4; ++k) {
            float3 a = v[k], b = v[(k + 1) & 3];
            if (a.z >= m.near) {
                float2 p = view_to_pixel(&m, a);
                lo = fmin(lo, p);
                hi = fmax(hi, p);
            }
            if ((a.z >= m.near) != (b.z >= m.near)) {
                float t = (m.near - a.z) / (b.z - a.z);
                float3 q = a + t * (b - a);
                q.z = m.near;
                float2 p = view_to_pixel(&m, q);
                lo = fmin(lo, p);
                hi = fmax(hi, p);
            }
        }
    }
    int4 rect = pixel_range(lo, hi, (int)m.width, (int)m.height);
    rects[i] = (rect.x <= rect.z && rect.y <= rect.w) ? rect : empty;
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
