/* Slabs: the part of a yarn that one slice stands for (docs/compositor.md), shared by the
 * projection, compositing and shadow kernels.
 *
 * Local coordinates of slice i (centre c, frame rows s, u, n, radius r, spacing d), in units of r:
 *     X = s.(p - c) / r,  Y = u.(p - c) / r,  Z = n.(p - c) / r.
 * Its slab is the part of the cylinder X^2 + Y^2 <= 1 between two planes (slab_planes):
 *   near: W = w.(X, Y, Z) + hp >= 0, the far plane of its predecessor along the yarn, so that
 *         neighbouring slabs share their boundary and tile the yarn through its bends (w: the
 *         predecessor's forward in this slice's frame; where the yarn turns by more than 45
 *         degrees in one step, Z >= -hz instead);
 *   far:  Z <= z_far = hz = d / (2 r), half way to the next slice.
 * Neighbours: slice j is the predecessor of slice i, and i the successor of j, when j's step
 * lands on i (|c_j + d_j n_j - c_i| <= 5 % of d_j); the candidates are i - 1 and i + 1 of the same
 * yarn, and across a closed yarn's seam its last and first slices (yarn_first, yarn_last). A
 * yarn's first slice (a successor and no predecessor) starts its slab at Z >= 0 and its last
 * (a predecessor and no successor) ends it at Z <= 0, so that a yarn runs from its first sample
 * to its last whatever the spacing; a lone slice covers -hz <= Z <= hz.
 * The profile is extruded along the axis and turned with the twist: at Z it is the slice's
 * profile turned by omega Z, omega = alpha / (2 hz) (alpha: the twist to the next slice), so
 * that it meets the next slab's at their shared plane.
 *
 * The ray of pixel (px, py), p(t) = O + t D (camera.cl; t the view depth), has X(t) = X0 + t XD
 * and so on, with X0, XD, ... affine in (px, py): a slab record (slab_record) holds those six
 * affine functions and the planes. Per pixel, slab_chord cuts the ray to the cylinder, to both
 * planes and to near <= t <= far, and gives the chord [t_a, t_b] and its optical depth
 *     tau = kappa * rho * l,
 * l the chord's length in units of r and rho the mean density along it: the chord's shadow on
 * the profile is a segment [s_a, s_b] of the line of direction (ux, uy) at offset q (q = Y ux - X uy,
 * s = X ux + Y uy), read from the profile's chord table (clvox.compositor.common.ChordTable:
 * cumulative line integrals; nearest line direction, taken at the chord's midpoint's twist, and
 * offset; linear along the line) over that segment widened to one table step at least.
 * kappa = opacity / (2 * mean density) is the extinction per unit of r and of density.
 */
#ifndef CLVOX_SLAB_CL
#define CLVOX_SLAB_CL

#include "compositor/camera.cl"

#define SLAB_RECORD 6 /* float4 per slab record */
#define FOOTPRINT_SIN2 0.25f /* the footprint only for rays at 30 degrees or more to the axis (slab_chord) */

typedef struct {
    float tau, t_a, t_b;                /* optical depth; view depths where the chord enters and leaves */
    float cover;                        /* the part of the pixel's footprint on the cylinder, (0, 1] */
    float x0, xd, y0, yd, z0, zd, omega; /* X(t) = x0 + t xd, ... at this pixel; the twist per unit of Z */
} chord;

/* Whether the slice's slab holds a volume (r > 0 and spacing > 0); the others are never drawn. */
inline int slab_ok(float r, float spacing) { return r > 0.0f && spacing > 0.0f; }

/* Whether slice j's step lands on the point target (see the header). */
inline int steps_onto(__global const float *centers, __global const float *frames, __global const float *spacing, int j,
                      float3 target)
{
    float d = spacing[j];
    float3 miss = load3(centers, j) + d * frame_row(frames, j, 2) - target;
    return d > 0.0f && dot(miss, miss) <= 0.0025f * d * d;
}

/* The planes of slice i's slab (see the header): returns z_far and sets *near = (w.xyz, hp).
 * yarn_first, yarn_last: per yarn the index of a first and a last slice (yarn_ends). */
inline float slab_planes(__global const float *centers, __global const float *frames, __global const float *spacing,
                         __global const int *yarn, __global const int *yarn_first, __global const int *yarn_last,
                         int n, int i, float3 c, float3 s, float3 u, float3 f, float r, float d, float4 *near)
{
    int y = yarn[i];
    float hz = 0.5f * d / r;
    int p = (i > 0 && yarn[i - 1] == y) ? i - 1 : (yarn_first[y] == i ? yarn_last[y] : -1);
    int q = (i + 1 < n && yarn[i + 1] == y) ? i + 1 : (yarn_last[y] == i ? yarn_first[y] : -1);
    int has_next = q >= 0 && q != i && steps_onto(centers, frames, spacing, i, load3(centers, q));
    int has_prev = p >= 0 && p != i && steps_onto(centers, frames, spacing, p, c);
    float4 plane = (float4)(0.0f, 0.0f, 1.0f, has_prev || !has_next ? hz : 0.0f);
    if (has_prev) {
        float3 np = frame_row(frames, p, 2);
        float wz = dot(np, f);
        if (wz >= 0.7f)
            plane = (float4)(dot(np, s), dot(np, u), wz, (dot(np, c - load3(centers, p)) - 0.5f * spacing[p]) / r);
    }
    *near = plane;
    return has_next || !has_prev ? hz : 0.0f;
}

/* The lowest Z of a slab (units of r): where its near plane meets the cylinder's side. */
inline float slab_z_min(float4 plane) { return -(plane.w + sqrt(plane.x * plane.x + plane.y * plane.y)) / plane.z; }

/* The affine coefficients (of px, py, 1) of v.(O - c) / r and v.D / r for a unit vector v. */
inline void local_axis(const ray_map *m, float3 c, float3 v, float inv_r, float4 *at0, float4 *per_t)
{
    *at0 = (float4)(dot(v, m->ox), dot(v, m->oy), dot(v, m->o0 - c), 0.0f) * inv_r;
    *per_t = (float4)(dot(v, m->dx), dot(v, m->dy), dot(v, m->d0), 0.0f) * inv_r;
}

/* A slab's record: rec[0..5].xyz = X0, XD, Y0, YD, Z0, ZD; in .w: z_far, hp, w.x, w.y, w.z, omega.
 * Requires slab_ok. */
inline void slab_record(const ray_map *m, float3 c, float3 s, float3 u, float3 n, float r, float spacing,
                        float alpha, float z_far, float4 plane, float4 *rec)
{
    float inv_r = 1.0f / r;
    local_axis(m, c, s, inv_r, &rec[0], &rec[1]);
    local_axis(m, c, u, inv_r, &rec[2], &rec[3]);
    local_axis(m, c, n, inv_r, &rec[4], &rec[5]);
    float hz = 0.5f * spacing * inv_r;
    rec[0].w = z_far;
    rec[1].w = plane.w;
    rec[2].w = plane.x;
    rec[3].w = plane.y;
    rec[4].w = plane.z;
    rec[5].w = alpha / (2.0f * hz);
}

/* The chord table's cumulative integral along one line at s in [-1, 1] (linear between steps). */
inline float chord_cumulative(__global const float *line, int ns, float s)
{
    float f = clamp((s + 1.0f) * (0.5f * (float)ns), 0.0f, (float)ns);
    int i = min((int)f, ns - 1);
    return mix(line[i], line[i + 1], f - (float)i);
}

/* Mean density over the segment [s_a, s_b] of the line of direction angle phi (units of pi, in
 * the profile's frame) at offset q, widened to one table step at least. */
inline float chord_mean_density(__global const float *table, int4 shape, float phi, float q, float s_a, float s_b)
{
    int na = shape.x, nq = shape.y, ns = shape.z;
    float turns = floor(phi); /* fold phi into [0, 1): a half turn reverses the line */
    phi -= turns;
    int flip = ((int)turns) & 1;
    int k = (int)floor(phi * (float)na + 0.5f);
    if (k >= na) {
        k -= na;
        flip = !flip;
    }
    if (flip) {
        float t = s_a;
        s_a = -s_b;
        s_b = -t;
        q = -q;
    }
    int j = clamp((int)floor((q + 1.0f) * (0.5f * (float)nq)), 0, nq - 1);
    float mid = 0.5f * (s_a + s_b), w = fmax(0.5f * (s_b - s_a), 1.0f / (float)ns);
    __global const float *line = table + ((size_t)k * nq + j) * (ns + 1);
    return (chord_cumulative(line, ns, mid + w) - chord_cumulative(line, ns, mid - w)) / (2.0f * w);
}

/* Cut [t_lo, t_hi] to v0 + t vd >= 0; 0 when nothing is left of it. */
inline int clip_half_space(float v0, float vd, float *t_lo, float *t_hi)
{
    if (vd > 0.0f)
        *t_lo = fmax(*t_lo, -v0 / vd);
    else if (vd < 0.0f)
        *t_hi = fmin(*t_hi, -v0 / vd);
    else if (v0 < 0.0f)
        return 0;
    return 1;
}

/* The chord of a slab record (see the header) at pixel (px, py): 0 where the ray misses the slab
 * or crosses no density, else the chord. With footprint (the eye's view), the pixel is a segment
 * one pixel wide across the cylinder's silhouette: q runs over [q - g/2, q + g/2], g = |dq/dpixel|
 * (exact derivative of q = Y0 ux - X0 uy: d(Y0) ux - d(X0) uy + s0 (uy d(XD) - ux d(YD)) / |(XD, YD)|);
 * cover is the part of it inside |q| < 1 and the chord is that of the ray shifted across the
 * axis (along (-uy, ux)) to the covered part's middle. Without footprint (the light's view), and
 * for rays within 30 degrees of the axis (where q is ill-conditioned and the outline is the end
 * planes'), cover = 1 and the pixel's centre alone decides. */
inline int slab_chord(__local const float4 *rec, float px, float py, float near, float far,
                      __global const float *table, int4 table_shape, float kappa, int footprint, chord *out)
{
    float x0 = affine2(rec[0].xyz, px, py), xd = affine2(rec[1].xyz, px, py);
    float y0 = affine2(rec[2].xyz, px, py), yd = affine2(rec[3].xyz, px, py);
    float a = xd * xd + yd * yd;
    float zd = affine2(rec[5].xyz, px, py);
    int axial = a <= 1e-12f * (a + zd * zd); /* along the axis: the chord's shadow is a point */
    float root = sqrt(a);
    float inv = axial ? 0.0f : 1.0f / root;
    float ux = axial ? 1.0f : xd * inv, uy = axial ? 0.0f : yd * inv;
    float q = y0 * ux - x0 * uy, s0 = x0 * ux + y0 * uy;
    float cover = 1.0f;
    if (footprint && a >= FOOTPRINT_SIN2 * (a + zd * zd)) {
        float k = s0 * inv;
        float gx = rec[2].x * ux - rec[0].x * uy + (uy * rec[1].x - ux * rec[3].x) * k;
        float gy = rec[2].y * ux - rec[0].y * uy + (uy * rec[1].y - ux * rec[3].y) * k;
        float half_g = 0.5f * sqrt(gx * gx + gy * gy);
        if (half_g > 0.0f) {
            float lo = fmax(q - half_g, -1.0f), hi = fmin(q + half_g, 1.0f);
            if (!(hi > lo))
                return 0;
            float dq = 0.5f * (lo + hi) - q;
            cover = fmin((hi - lo) / (2.0f * half_g), 1.0f);
            x0 -= dq * uy;
            y0 += dq * ux;
            q += dq;
        }
    }
    if (!(fabs(q) < 1.0f))
        return 0;
    float h = sqrt(1.0f - q * q);
    float t_lo = near, t_hi = far;
    if (axial) {
        if (!(fabs(s0) < h))
            return 0;
    } else {
        t_lo = fmax(t_lo, (-h - s0) * inv);
        t_hi = fmin(t_hi, (h - s0) * inv);
    }
    float z0 = affine2(rec[4].xyz, px, py);
    float4 wr = (float4)(rec[2].w, rec[3].w, rec[4].w, rec[1].w); /* near plane w.xyz, hp */
    if (!clip_half_space(rec[0].w - z0, -zd, &t_lo, &t_hi) ||
        !clip_half_space(wr.x * x0 + wr.y * y0 + wr.z * z0 + wr.w, wr.x * xd + wr.y * yd + wr.z * zd, &t_lo,
                         &t_hi) ||
        !(t_hi > t_lo))
        return 0;
    float dt = t_hi - t_lo, step = axial ? 0.0f : root, omega = rec[5].w;
    float turn = omega * (z0 + 0.5f * (t_lo + t_hi) * zd); /* the profile's turn at the chord's midpoint */
    float rho = chord_mean_density(table, table_shape, atan2pi(uy, ux) - turn * M_1_PI_F, q, s0 + t_lo * step,
                                   s0 + t_hi * step);
    float tau = kappa * rho * dt * sqrt(a + zd * zd);
    if (!(tau > 0.0f))
        return 0;
    out->tau = tau;
    out->cover = cover;
    out->t_a = t_lo;
    out->t_b = t_hi;
    out->x0 = x0;
    out->xd = xd;
    out->y0 = y0;
    out->yd = yd;
    out->z0 = z0;
    out->zd = zd;
    out->omega = omega;
    return 1;
}

/* Mean depth of absorption along a chord of uniform optical depth tau (opacity alpha), as a
 * fraction of the chord: 1/tau - 1/(e^tau - 1). */
inline float absorption_fraction(float tau, float alpha)
{
    return tau < 1e-2f ? 0.5f - tau * (1.0f / 12.0f) : 1.0f / tau - 1.0f / alpha + 1.0f;
}

/* The unit fiber tangent (world) at the chord's point of view depth t: the fibers of the slab's
 * profile, turned by omega Z, run along axis + omega (-Y, X, 0) in the slab's frame (s, u, n), the
 * limit of paper eq. 1 for thin slabs. The axis turns from the near plane's normal w to n across
 * the slab (weights: the distances to the two planes), so that the tangent meets the next slab's
 * at their shared plane. */
inline float3 slab_fiber_tangent(__local const float4 *rec, const chord *ch, float t, float3 s, float3 u, float3 n)
{
    float x = ch->x0 + t * ch->xd, y = ch->y0 + t * ch->yd, z = ch->z0 + t * ch->zd;
    float3 w = (float3)(rec[2].w, rec[3].w, rec[4].w);
    float to_far = fmax(rec[0].w - z, 0.0f), to_near = fmax(w.x * x + w.y * y + w.z * z + rec[1].w, 0.0f);
    float lam = to_far + to_near > 0.0f ? to_far / (to_far + to_near) : 0.0f;
    float omega = ch->omega;
    return normalize((lam * w.x - omega * y) * s + (lam * w.y + omega * x) * u + (1.0f - lam + lam * w.z) * n);
}

/* The profile coordinates of the chord's point at view depth t: its local (X, Y) turned back by
 * the twist omega Z. */
inline float2 chord_profile_point(const chord *ch, float t)
{
    float x = ch->x0 + t * ch->xd, y = ch->y0 + t * ch->yd;
    float c, s = sincos(ch->omega * (ch->z0 + t * ch->zd), &c);
    return (float2)(c * x + s * y, c * y - s * x);
}

#endif
