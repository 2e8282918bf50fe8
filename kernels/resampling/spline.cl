/* Stage 1: uniform Catmull-Rom resampling of yarn centerlines.
 *
 * One work-item per spline segment. Segment s runs from knot p1 to knot p2 of its control
 * quadruple (p0, p1, p2, p3) (12 packed floats; end segments carry a reflected phantom point,
 * built on the host). It writes seg_count[s] sample centres from index seg_first[s] on, at curve
 * parameters t_j = j / seg_div[s] (j = 0, 1, ...), uniform in t, or with ARC_LENGTH defined at
 * t(j / seg_div[s] of the segment's arc length), the arc length being the 16-chord polyline.
 * Beside each centre it writes the curve's unit tangent there (the analytic derivative; zero where
 * the derivative vanishes) into the forward row of the sample's frame, where stage 2 reads it.
 */
#include "common.cl"

#define ARC_STEPS 16

/* Catmull-Rom point at t of the segment q0..q3, expressed relative to its knot p1. */
inline float3 catmull_rom_rel(float3 q0, float3 q2, float3 q3, float t)
{
    /* With q1 = 0: C(t) = 0.5 * ((q2 - q0) t + (2 q0 + 4 q2 - q3) t^2 + (-q0 - 3 q2 + q3) t^3) */
    float3 a = q2 - q0;
    float3 b = 2.0f * q0 + 4.0f * q2 - q3;
    float3 c = -q0 - 3.0f * q2 + q3;
    return 0.5f * (t * (a + t * (b + t * c)));
}

/* Its derivative dC/dt: 0.5 * (a + t (2 b + 3 t c)). */
inline float3 catmull_rom_tangent(float3 q0, float3 q2, float3 q3, float t)
{
    float3 a = q2 - q0;
    float3 b = 2.0f * q0 + 4.0f * q2 - q3;
    float3 c = -q0 - 3.0f * q2 + q3;
    return 0.5f * (a + t * (2.0f * b + (3.0f * t) * c));
}

__kernel void resample_segments(__global const float *quads, __global const int *seg_first,
                                __global const int *seg_count, __global const float *seg_div,
                                __global float *centers, __global float *frames, int n_segments)
{
    int s = get_global_id(0);
    if (s >= n_segments)
        return;
    float3 p1 = vload3(4 * s + 1, quads);
    float3 q0 = vload3(4 * s + 0, quads) - p1;
    float3 q2 = vload3(4 * s + 2, quads) - p1;
    float3 q3 = vload3(4 * s + 3, quads) - p1;
    int first = seg_first[s], count = seg_count[s];
    float div = seg_div[s];
#ifdef ARC_LENGTH
    float cum[ARC_STEPS + 1];
    cum[0] = 0.0f;
    float3 prev = (float3)(0.0f);
    for (int k = 1; k <= ARC_STEPS; ++k) {
        float3 p = catmull_rom_rel(q0, q2, q3, (float)k / ARC_STEPS);
        cum[k] = cum[k - 1] + length(p - prev);
        prev = p;
    }
    int k = 0;
#endif
    for (int j = 0; j < count; ++j) {
        float f = (float)j / div;
#ifdef ARC_LENGTH
        float target = f * cum[ARC_STEPS];
        while (k < ARC_STEPS - 1 && cum[k + 1] <= target)
            ++k;
        float span = cum[k + 1] - cum[k];
        float t = (k + (span > 0.0f ? clamp((target - cum[k]) / span, 0.0f, 1.0f) : 0.0f)) / ARC_STEPS;
#else
        float t = f;
#endif
        store3(centers, first + j, p1 + catmull_rom_rel(q0, q2, q3, t));
        float3 d = catmull_rom_tangent(q0, q2, q3, t);
        float len = length(d);
        vstore3(len > 0.0f ? d / len : (float3)(0.0f), 3 * (size_t)(first + j) + 2, frames);
    }
}
