/* Export: the voxels of boxes of a grid as Mitsuba's volumes read them (density, albedo, SGGX),
 * bit for bit clvox/export/volumes.py's boxes_volumes (the numpy reference).
 *
 * The grid's occupied voxels are rows of tables (voxel_tables): rows[B^3 + p] is the row of pool
 * voxel p (flat: block * B^3 + (z * B + y) * B + x), row 0 the empty voxel (density 0, albedo 0,
 * S = I); the B^3 zeros before them serve the voxels of empty blocks (page table -1).
 *
 * Boxes: n boxes of one size X x Y x Z voxels, box k from grid voxel starts[k] (x, y, z; may lie
 * outside the grid: indices clamp to its edge, as Mitsuba's clamp wrap mode does).
 *
 * ring_rows: one work-item per voxel of the boxes grown by one voxel (the albedo's neighbours):
 * its row and (albedo * w, w), w = 1 where its density is > 0, else 0. box_volumes: one work-item
 * per voxel of the boxes: density and S of its row; albedo its own where w = 1 (albedo * 1 is the
 * albedo), else the mean of the albedo of its 26 neighbours with w = 1 (0 if none), summed as
 * numpy's separable box filter sums: along z, then y, then x, each sum (left + centre) + right --
 * no reassociation, no contraction, the division correctly rounded (built with
 * -cl-fp32-correctly-rounded-divide-sqrt).
 */
#pragma OPENCL FP_CONTRACT OFF

__kernel void ring_rows(__global const int *page_table, __global const int *rows, __global const int *starts,
                        __global const float *density, __global const float *albedo, int nx, int ny, int nz, int cx,
                        int cy, int log2b, int rx, int ry, int rz, int n, __global int *out,
                        __global float4 *weighted)
{
    int x = get_global_id(0), y = get_global_id(1), zk = get_global_id(2);
    if (x >= rx || y >= ry || zk >= rz * n)
        return;
    int k = zk / rz;
    int z = zk - k * rz;
    int gx = clamp(starts[3 * k] - 1 + x, 0, nx - 1);
    int gy = clamp(starts[3 * k + 1] - 1 + y, 0, ny - 1);
    int gz = clamp(starts[3 * k + 2] - 1 + z, 0, nz - 1);
    int mask = (1 << log2b) - 1;
    long blk = page_table[((long)(gz >> log2b) * cy + (gy >> log2b)) * cx + (gx >> log2b)];
    long p = ((blk + 1) << (3 * log2b)) + ((((gz & mask) << log2b) + (gy & mask)) << log2b) + (gx & mask);
    int r = rows[p];
    long g = ((long)zk * ry + y) * rx + x;
    out[g] = r;
#ifdef HAS_ALBEDO
    float w = density[r] > 0.0f ? 1.0f : 0.0f;
    weighted[g] = (float4)(albedo[3 * (long)r] * w, albedo[3 * (long)r + 1] * w, albedo[3 * (long)r + 2] * w, w);
#endif
}

__kernel void box_volumes(__global const int *ring, __global const float4 *weighted, __global const float *density,
                          __global const float *sggx, int X, int Y, int Z, int n, __global float *out_density,
                          __global float *out_albedo, __global float *out_sggx)
{
    int x = get_global_id(0), y = get_global_id(1), zk = get_global_id(2);
    if (x >= X || y >= Y || zk >= Z * n)
        return;
    long k = zk / Z;
    int z = zk - (int)k * Z;
    long g = ((long)zk * Y + y) * X + x;
    long rx = X + 2, ry = Y + 2, rz = Z + 2;
    long sy = rx, sz = rx * ry;
    long centre = ((k * rz + z + 1) * ry + y + 1) * rx + x + 1;
    int r = ring[centre];
    out_density[g] = density[r];
#ifdef HAS_SGGX
    for (int c = 0; c < 6; ++c)
        out_sggx[6 * g + c] = sggx[6 * (long)r + c];
#endif
#ifdef HAS_ALBEDO
    float4 own = weighted[centre];
    float4 v = own;
    if (own.w == 0.0f) {
        float4 sum_x[3];
        for (int dx = -1; dx <= 1; ++dx) {
            float4 sum_y[3];
            for (int dy = -1; dy <= 1; ++dy) {
                long i = centre + dy * sy + dx;
                sum_y[dy + 1] = (weighted[i - sz] + weighted[i]) + weighted[i + sz];
            }
            sum_x[dx + 1] = (sum_y[0] + sum_y[1]) + sum_y[2];
        }
        float4 sum = (sum_x[0] + sum_x[1]) + sum_x[2];
        v = sum.w == 0.0f ? (float4)(0.0f) : sum / sum.w;
    }
    out_albedo[3 * g] = v.x;
    out_albedo[3 * g + 1] = v.y;
    out_albedo[3 * g + 2] = v.z;
#endif
}
