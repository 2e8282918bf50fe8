/* Export: the tables of a compact grid's occupied voxels (clvox/export/volumes.py's voxel_tables,
 * the numpy reference, bit for bit): decoded density, albedo, and the SGGX matrix in closed form
 * from the direction and spread codes (sggx_of_direction, float64 then rounded to float32); and
 * the row of every pool voxel (0: not occupied, else 1 + its rank among the occupied voxels).
 * Every step an IEEE-rounded operation in the reference's order: no contraction, division and
 * square root correctly rounded (built with -cl-fp32-correctly-rounded-divide-sqrt).
 */
#pragma OPENCL FP_CONTRACT OFF
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#define THIRD 0x1.555556p-2f
#define SPREAD_SCALE 381.0f
#define DENSITY_STEPS 16383.75f /* clvox/types/encoding.py: density_steps() */

/* rows[i] for i < B^3: 0 (the voxels of empty blocks); rows[B^3 + p], pool voxel p = block * B^3 +
 * offset: 1 + prefix[byte] + the set bits below its own in its mask byte where its bit is set.
 * prefix: the exclusive prefix sum of the set bits of every mask byte, in pool order. */
__kernel void pool_rows(__global const uchar *mask, __global const uint *prefix, uint log2b3, uint mask_bytes,
                        ulong total, __global int *rows)
{
    ulong i = get_global_id(0);
    if (i >= total)
        return;
    ulong b3 = (ulong)1 << log2b3;
    if (i < b3) {
        rows[i] = 0;
        return;
    }
    ulong p = i - b3;
    ulong off = p & (b3 - 1);
    ulong byte = (p >> log2b3) * mask_bytes + (off >> 3);
    uint bits = mask[byte];
    uint bit = (uint)(off & 7);
    rows[i] = (bits >> bit) & 1 ? (int)(prefix[byte] + popcount(bits & ((1u << bit) - 1u)) + 1u) : 0;
}

/* Row v + 1 of each table from occupied voxel v's codes; row 0 (item 0) the empty voxel's. */
__kernel void decode_tables(__global const ushort *density_code, __global const uchar *albedo_code,
                            __global const uint *direction_code, __global const uchar *spread_code, double k,
                            ulong n, __global float *density, __global float *albedo, __global float *sggx)
{
    ulong i = get_global_id(0);
    if (i > n)
        return;
    if (i == 0) {
        density[0] = 0.0f;
#ifdef HAS_ALBEDO
        albedo[0] = albedo[1] = albedo[2] = 0.0f;
#endif
#ifdef HAS_SGGX
        sggx[0] = sggx[1] = sggx[2] = 1.0f;
        sggx[3] = sggx[4] = sggx[5] = 0.0f;
#endif
        return;
    }
    ulong v = i - 1;
    density[i] = (float)density_code[v] / DENSITY_STEPS;
#ifdef HAS_ALBEDO
    for (int c = 0; c < 3; ++c)
        albedo[3 * i + c] = (float)albedo_code[3 * v + c] / 255.0f;
#endif
#ifdef HAS_SGGX
    uint code = direction_code[v];
    float u = ((float)(code & 0xffffu) / 65535.0f) * 2.0f - 1.0f;
    float w = ((float)(code >> 16) / 65535.0f) * 2.0f - 1.0f;
    float px = (u + w) * 0.5f, py = (u - w) * 0.5f;
    float pz = (1.0f - fabs(px)) - fabs(py);
    float norm = sqrt((px * px + py * py) + pz * pz);
    double d[3] = {(double)(px / norm), (double)(py / norm), (double)(pz / norm)};
    uchar s = spread_code[v];
    __global float *out = sggx + 6 * i;
    if (s == 0) {
        out[0] = out[1] = out[2] = 1.0f;
        out[3] = out[4] = out[5] = 0.0f;
        return;
    }
    double q = (double)(THIRD + ((float)s - 1.0f) / SPREAD_SCALE);
    double along = 1.0 - k * min(max(q, 0.0), 1.0);
    double across = 1.0 - k * min(max((1.0 - q) * 0.5, 0.0), 1.0);
    double top = max(1.0, max(along, across));
    along = along / top;
    across = across / top;
    double diff = along - across;
    out[0] = (float)(diff * d[0] * d[0] + across);
    out[1] = (float)(diff * d[1] * d[1] + across);
    out[2] = (float)(diff * d[2] * d[2] + across);
    out[3] = (float)(diff * d[0] * d[1] + 0.0);
    out[4] = (float)(diff * d[0] * d[2] + 0.0);
    out[5] = (float)(diff * d[1] * d[2] + 0.0);
#endif
}
