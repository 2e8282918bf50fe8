/* Stage 2: slice frames along each resampled yarn.
 *
 * One work-item per yarn walks its samples in order (parallel transport is sequential):
 *   forward_i = the spline's unit tangent at sample i (stage 1 left it in the forward row; where
 *               the derivative vanishes, unit(c[i+1] - c[i]), and where that does too, forward_{i-1})
 *   spacing_i = |c[i+1] - c[i]|,  alpha_i = twist * spacing_i  (twist angle to the next sample;
 *               the last sample of an open yarn keeps spacing_{i-1}, a closed yarn's last sample
 *               measures to its first)
 *   up_0      = the world axis least aligned with forward_0, made perpendicular to it;
 *   up_i      = R(forward_i, alpha_{i-1}) T(forward_{i-1} -> forward_i) up_{i-1}
 * with T the minimal rotation taking one forward vector to the next (discrete parallel
 * transport), re-orthogonalised against forward_i; side_i = up_i x forward_i.
 * Frames are written as rows (side, up, forward).
 */
#include "common.cl"

inline float3 initial_up(float3 f)
{
    float3 a = fabs(f);
    float3 e = (a.x <= a.y && a.x <= a.z) ? (float3)(1.0f, 0.0f, 0.0f)
             : (a.y <= a.z) ? (float3)(0.0f, 1.0f, 0.0f) : (float3)(0.0f, 0.0f, 1.0f);
    return normalize(e - dot(e, f) * f);
}

/* Minimal rotation taking unit a to unit b, applied to v. */
inline float3 transport(float3 v, float3 a, float3 b)
{
    float c = dot(a, b);
    if (c <= -0.9999f)
        return v - dot(v, b) * b; /* a reversal: no unique rotation, project instead */
    float3 k = cross(a, b);
    float3 kv = cross(k, v);
    return v + kv + cross(k, kv) / (1.0f + c);
}

__kernel void yarn_frames(__global const float *centers, __global const int *yarn_first,
                          __global const int *yarn_count, __global const int *yarn_closed,
                          __global const float *yarn_twist, __global const float *yarn_radius,
                          __global float *frames, __global int *yarn_of, __global float *radius,
                          __global float *alpha, __global float *spacing, int n_yarns)
{
    int y = get_global_id(0);
    if (y >= n_yarns)
        return;
    int base = yarn_first[y], n = yarn_count[y];
    int closed = yarn_closed[y];
    float tw = yarn_twist[y], r = yarn_radius[y];
    float3 f_prev = (float3)(1.0f, 0.0f, 0.0f), up = (float3)(0.0f);
    float dist_prev = 0.0f, alpha_prev = 0.0f;
    float3 c = load3(centers, base);
    for (int i = 0; i < n; ++i) {
        size_t g = (size_t)base + i;
        int has_next = (i + 1 < n) || closed;
        float3 f = frame_row(frames, g, 2);
        float dist = dist_prev;
        float3 nxt = c;
        float3 chord = f_prev;
        if (has_next) {
            nxt = load3(centers, (i + 1 < n) ? g + 1 : (size_t)base);
            float3 d = nxt - c;
            dist = length(d);
            if (dist > 0.0f)
                chord = d / dist;
        }
        if (!(f.x != 0.0f || f.y != 0.0f || f.z != 0.0f))
            f = chord;
        if (i == 0) {
            up = initial_up(f);
        } else {
            up = rotate_about(transport(up, f_prev, f), f, alpha_prev);
        }
        up = normalize(up - dot(up, f) * f);
        float3 side = cross(up, f);
        vstore3(side, 3 * g + 0, frames);
        vstore3(up, 3 * g + 1, frames);
        vstore3(f, 3 * g + 2, frames);
        float a = tw * dist;
        yarn_of[g] = y;
        radius[g] = r;
        alpha[g] = a;
        spacing[g] = dist;
        f_prev = f;
        dist_prev = dist;
        alpha_prev = a;
        c = nxt;
    }
}
