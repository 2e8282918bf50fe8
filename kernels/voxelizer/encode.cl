/* Voxelizer stage 5: the composed pool (float32 means, kernels/voxelizer/rasterize.cl) encoded
 * into the compact stored grid (clvox/types/encoding.py, whose numpy encoder this file matches
 * bit for bit: every step an IEEE-rounded float +, -, * or comparison in the same order, or an
 * exact power-of-two scaling; no division, no contraction into fma, nothing subnormal).
 *
 * Block j of the compacted pool is block order[j] of the composed one; mask byte t of a block
 * covers its voxels 8 t .. 8 t + 7 (C order of (z, y, x)), bit k voxel 8 t + k, set where hits > 0.
 * The mask is counted in items of ``bytes_per_item`` bytes (8, a 64-bit word, where blocks hold
 * whole words, else 1).
 *
 * voxel_mask: one work-item per item: its mask bytes and its count of occupied voxels (scanned by
 * voxelizer/occupancy.cl's scan into offsets). encode_voxels: one work-item per voxel: an occupied
 * voxel's codes, at its rank among the occupied voxels of the compacted pool (its item's offset
 * and the set bits below it in the item); on PoCL here one voxel a work-item and runs of 8 to 512
 * took the same time.
 */
#pragma OPENCL FP_CONTRACT OFF

#define SQUARINGS 10
#define RANK_ONE 0x1p-22f
#define FLUSH 0x1p-40f
#define THIRD 0x1.555556p-2f
#define SPREAD_SCALE 381.0f
#define DENSITY_STEPS 16383.75f /* codes per unit of density: 65535 / DENSITY_RANGE (4) */
#define RCP_A 0x1.69696ap+1f /* 48/17 */
#define RCP_B 0x1.e1e1e2p+0f /* 32/17 */

__kernel void voxel_mask(__global const uint *hits, __global const uint *order, uint vox_per_block,
                         uint mask_bytes, uint bytes_per_item, ulong base, ulong n_items, __global uchar *mask,
                         __global uint *counts)
{
    ulong g = base + get_global_id(0);
    if (g >= n_items)
        return;
    ulong first = g * bytes_per_item;
    ulong j = first / mask_bytes;
    uint t0 = (uint)(first - j * mask_bytes);
    __global const uint *h = hits + (size_t)order[j] * vox_per_block;
    uint total = 0;
    for (uint t = t0; t < t0 + bytes_per_item; ++t) {
        uint bits = 0;
        for (uint k = 0; k < 8; ++k) {
            uint v = 8 * t + k;
            if (v < vox_per_block && h[v] > 0)
                bits |= 1u << k;
        }
        mask[j * mask_bytes + t] = (uchar)bits;
        total += popcount(bits);
    }
    counts[g] = total;
}

inline float flush_tiny(float x) { return fabs(x) < FLUSH ? 0.0f : x; }

/* 2^-e for x = m 2^e, m in [0.5, 1) (frexp's e), x positive and normal: from the exponent bits. */
inline float inverse_scale(float x) { return as_float((uint)(253 - (int)((as_uint(x) >> 23) & 0xFFu)) << 23); }

/* 1 / x for a positive normal x: a linear start on the mantissa, three Newton steps. */
inline float rcp_exact(float x)
{
    float scale = inverse_scale(x);
    float m = x * scale;
    float r = RCP_A - RCP_B * m;
    for (int i = 0; i < 3; ++i)
        r = r + r * (1.0f - m * r);
    return r * scale;
}

/* The six entries (xx, yy, zz, xy, xz, yz) scaled by a power of two to a trace in [0.5, 1). */
inline void rescale(float *a)
{
    float scale = inverse_scale((a[0] + a[1]) + a[2]);
    for (int c = 0; c < 6; ++c)
        a[c] = flush_tiny(a[c] * scale);
}

inline uint quantize(float x, float q, uint hi) { return min(convert_uint_sat_rte(x * q), hi); }

/* Hemi-octahedral code (16 bits a coordinate) and spread byte of mean fiber moments m. */
inline void principal_codes(const float *m, uint *direction, uchar *spread)
{
    float v0 = 0.0f, v1 = 0.0f, v2 = 1.0f;
    *spread = 0;
    if ((m[0] + m[1]) + m[2] > 0.0f) {
        float a0[6], p[6];
        for (int c = 0; c < 6; ++c)
            a0[c] = m[c];
        rescale(a0);
        for (int c = 0; c < 6; ++c)
            p[c] = a0[c];
        for (int s = 0; s < SQUARINGS; ++s) {
            float a = p[0], b = p[1], c = p[2], d = p[3], e = p[4], f = p[5];
            p[0] = (a * a + d * d) + e * e;
            p[1] = (d * d + b * b) + f * f;
            p[2] = (e * e + f * f) + c * c;
            p[3] = (a * d + d * b) + e * f;
            p[4] = (a * e + d * f) + e * c;
            p[5] = (d * e + b * f) + f * c;
            rescale(p);
            float t = (p[0] + p[1]) + p[2];
            float fro = ((p[0] * p[0] + p[1] * p[1]) + p[2] * p[2])
                      + 2.0f * ((p[3] * p[3] + p[4] * p[4]) + p[5] * p[5]);
            if (t * t - fro <= t * t * RANK_ONE)
                break; /* of rank one to float precision */
        }
        if (p[0] >= p[1] && p[0] >= p[2]) {
            v0 = p[0]; v1 = p[3]; v2 = p[4];
        } else if (p[1] >= p[2]) {
            v0 = p[3]; v1 = p[1]; v2 = p[5];
        } else {
            v0 = p[4]; v1 = p[5]; v2 = p[2];
        }
        float sign = v2 < 0.0f ? -1.0f : 1.0f;
        v0 *= sign;
        v1 *= sign;
        v2 *= sign;
        float a = a0[0], b = a0[1], c = a0[2], d = a0[3], e = a0[4], f = a0[5];
        float av0 = (a * v0 + d * v1) + e * v2, av1 = (d * v0 + b * v1) + f * v2, av2 = (e * v0 + f * v1) + c * v2;
        float num = (v0 * av0 + v1 * av1) + v2 * av2;
        float den = ((v0 * v0 + v1 * v1) + v2 * v2) * ((a + b) + c);
        float q = num * rcp_exact(den);
        *spread = (uchar)(1u + quantize(fmin(fmax(q, THIRD), 1.0f) - THIRD, SPREAD_SCALE, 254u));
    }
    float r = rcp_exact((fabs(v0) + fabs(v1)) + fabs(v2));
    float px = v0 * r, py = v1 * r;
    uint cu = quantize((px + py) * 0.5f + 0.5f, 65535.0f, 65535u);
    uint cw = quantize((px - py) * 0.5f + 0.5f, 65535.0f, 65535u);
    *direction = cu | (cw << 16);
}

__kernel void encode_voxels(__global const uint *hits, __global const float *density, __global const float *albedo,
                            __global const float *moments, __global const uint *order, uint vox_per_block,
                            uint mask_bytes, uint bytes_per_item, ulong base, ulong n_vox,
                            __global const uchar *mask, __global const ulong *offsets, __global ushort *density_out,
                            __global uchar *albedo_out, __global uint *direction_out, __global uchar *spread_out)
{
    ulong g = base + get_global_id(0); /* a voxel of the compacted pool */
    if (g >= n_vox)
        return;
    ulong j = g / vox_per_block;
    uint v = (uint)(g - j * vox_per_block);
    ulong byte = j * mask_bytes + (v >> 3);
    ulong item = byte / bytes_per_item;
    uint bit = (uint)(byte - item * bytes_per_item) * 8u + (v & 7u);
    ulong word = bytes_per_item == 8 ? ((__global const ulong *)mask)[item] : (ulong)mask[item];
    if (!((word >> bit) & 1UL))
        return;
    ulong pos = offsets[item] + popcount(word & ((1UL << bit) - 1UL));
    size_t src = (size_t)order[j] * vox_per_block + v;
    density_out[pos] = (ushort)quantize(density[src], DENSITY_STEPS, 65535u);
    for (int c = 0; c < 3; ++c)
        albedo_out[3 * pos + c] = (uchar)quantize(albedo[3 * src + c], 255.0f, 255u);
    float m[6];
    for (int c = 0; c < 6; ++c)
        m[c] = moments[6 * src + c];
    uint dir;
    uchar spread;
    principal_codes(m, &dir, &spread);
    direction_out[pos] = dir;
    spread_out[pos] = spread;
}
