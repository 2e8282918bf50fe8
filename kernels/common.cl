/* Shared device helpers, included by every stage's kernel file.
 *
 * Conventions (see clvox/resampling/ and clvox/types/grid.py for the host side):
 *  - float3 data in global memory is packed, 3 floats per element (vload3 / vstore3);
 *  - a slice frame is 9 packed floats, rows (side, up, forward), orthonormal, right-handed
 *    (side x up = forward); forward is the slice normal, the yarn tangent;
 *  - a slice's local point (X, Y) lies at center + X * side + Y * up (world units).
 */
#ifndef CLVOX_COMMON_CL
#define CLVOX_COMMON_CL

inline float3 load3(__global const float *a, size_t i) { return vload3(i, a); }
inline void store3(__global float *a, size_t i, float3 v) { vstore3(v, i, a); }

/* Row r (0 side, 1 up, 2 forward) of the frame of slice i. */
inline float3 frame_row(__global const float *frames, size_t i, int r) { return vload3(3 * i + r, frames); }

/* Rotate v about the unit axis k by angle a (Rodrigues). */
inline float3 rotate_about(float3 v, float3 k, float a)
{
    float c = cos(a), s = sin(a);
    return v * c + cross(k, v) * s + k * (dot(k, v) * (1.0f - c));
}

/* The fiber direction of paper eq. 1 in a slice's local frame (side, up, forward), unit length.
 * (X, Y): local position in world units; alpha: twist angle to the next slice (radians);
 * dz: distance to the next slice (world units). A fiber at P in this slice was at R(-alpha) P in
 * the previous one, so its direction is ((I - R(-alpha)) P, dz), normalised. */
inline float3 fiber_direction_local(float2 xy, float alpha, float dz)
{
    float c = cos(alpha), s = sin(alpha);
    float dx = (1.0f - c) * xy.x - s * xy.y;
    float dy = s * xy.x + (1.0f - c) * xy.y;
    return normalize((float3)(dx, dy, dz));
}

/* ---- GL rasterization rules shared by every rasterizing stage (docs/rasterization.md) ---------
 * Window coordinates are GL's: origin at the lower left of the raster, y up. Vertex window
 * coordinates snap to 1/2^CLVOX_SUBPIXEL_BITS pixel (round to nearest even), in every rule set;
 * Python reads the value from this file (clvox/types/raster.py). */
#define CLVOX_SUBPIXEL_BITS 8
#define CLVOX_SUBPIXEL_ONE (1 << CLVOX_SUBPIXEL_BITS)

/* What the GL implementation decides for itself comes from a rule set of the one table of them,
 * clvox.types.raster.RULE_SETS (what clvox.gl.probe measured on each implementation), as build
 * defines (RuleSet.defines); only the rasterizing programs get them:
 *   CLVOX_FILL_TOP       samples exactly on an edge belong to it when the triangle's interior lies
 *                        to its right (a left edge), or, for a horizontal edge, below it (1: top
 *                        edges, y up) or above it (0: bottom edges);
 *   CLVOX_CENTROID_FIRST the centroid of a partly covered pixel is its first covered sample in
 *                        pattern order (1) or the mean of its covered samples (0);
 *   CLVOX_SAMPLE_XY      the sample patterns the set offers, one after the other in the order
 *                        1, 2, 4, 8, 16 samples, x, y pairs in 1/256 pixel in GL's pixel frame
 *                        (origin at the lower left, y up), each in sample (mask bit) order;
 *   CLVOX_SAMPLE_FIRST   for 1, 2, 4, 8, 16 samples, the index of the pattern's first sample there
 *                        (0 for a count the set does not offer: the host never asks for one). */
#ifdef CLVOX_SAMPLE_XY
__constant uchar clvox_sample_xy[] = { CLVOX_SAMPLE_XY };
__constant uchar clvox_sample_first[5] = { CLVOX_SAMPLE_FIRST };

/* Position of sample k of the msaa-sample pattern (msaa a power of two up to 16), in 1/256 pixel. */
inline int2 clvox_sample(int msaa, int k)
{
    int i = clvox_sample_first[popcount(msaa - 1)] + k;
    return (int2)(clvox_sample_xy[2 * i], clvox_sample_xy[2 * i + 1]);
}
#endif

/* fiber_direction_local with cos(alpha) and sin(alpha) computed once per slice. */
inline float3 fiber_direction_cs(float2 xy, float c, float s, float dz)
{
    float dx = (1.0f - c) * xy.x - s * xy.y;
    float dy = s * xy.x + (1.0f - c) * xy.y;
    return normalize((float3)(dx, dy, dz));
}

/* Sort keys: 32-bit patterns mapped to uint32 whose unsigned order is the value order.
 * kind 0: uint32 (unchanged); 1: int32 (sign bit flipped); 2: float32 (positive: sign bit set,
 * negative: all bits flipped; -0 maps to +0, so the two compare equal; every NaN maps to
 * 0xffffffff, after +inf). key_unmap inverts key_map except that -0 comes back as +0 and a NaN
 * as 0x7fc00000; key_special tells the float patterns it does not give back. */
#define KEY_UINT 0
#define KEY_INT 1
#define KEY_FLOAT 2

inline uint key_map(uint b, int kind)
{
    if (kind == KEY_INT)
        return b ^ 0x80000000u;
    if (kind == KEY_FLOAT) {
        uint m = b ^ ((uint)((int)b >> 31) | 0x80000000u);
        m = (b << 1) == 0u ? 0x80000000u : m;
        return (b & 0x7fffffffu) > 0x7f800000u ? 0xffffffffu : m;
    }
    return b;
}

inline uint key_unmap(uint m, int kind)
{
    if (kind == KEY_INT)
        return m ^ 0x80000000u;
    if (kind == KEY_FLOAT) {
        if (m == 0xffffffffu)
            return 0x7fc00000u;
        return (m & 0x80000000u) ? (m & 0x7fffffffu) : ~m;
    }
    return m;
}

inline bool key_special(uint b, int kind)
{
    return kind == KEY_FLOAT && (b == 0x80000000u || ((b & 0x7fffffffu) > 0x7f800000u && b != 0x7fc00000u));
}

/* Exclusive prefix sum of x over the first n work-items of a work-group (n = the local size;
 * Hillis-Steele in local memory, buf holding n uints); *total gets the sum of all. Every
 * work-item must call it. Shared by the radix sort's scans and the compositor's binning. */
inline uint group_exclusive_scan(__local uint *buf, uint x, uint *total, uint n)
{
    uint lid = get_local_id(0);
    buf[lid] = x;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint off = 1; off < n; off <<= 1) {
        uint t = lid >= off ? buf[lid - off] : 0u;
        barrier(CLK_LOCAL_MEM_FENCE);
        buf[lid] += t;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    uint incl = buf[lid];
    *total = buf[n - 1];
    barrier(CLK_LOCAL_MEM_FENCE);
    return incl - x;
}

#endif
