/* Preview stage 2: binning slices into screen tiles (tile-based splat rasterization).
 *
 * Tiles are TILE x TILE pixels (TILE = 1 << TILE_SHIFT); tile (tx, ty) holds pixels
 * [tx TILE, (tx+1) TILE) x [ty TILE, (ty+1) TILE). A band is the tile rows [band_y0, band_y1)
 * rendered in one go (the host splits the image into bands when the entries would not fit).
 *
 * Counting modes (entry_count):
 *   0  visibility: element i is slice i, counting 1 if its pixel rect is non-empty;
 *   1  tile entries: element i is slice order[i], counting the tiles of the band its rect meets.
 * An exclusive scan of the counts is done in two kernels, reduce-then-scan with the partial sums
 * of each work-group scanned on the host in 64-bit (no inter-group communication, so no reliance
 * on forward progress): count_reduce gives each group's total; scan_scatter rescans each group
 * and writes, in mode 0, the compacted visible slices (ids and sort keys, in slice order) and, in
 * mode 1, every element's first entry. A group covers SCAN_ROUNDS rounds of its local size of
 * consecutive elements (coalesced loads); the local size must be a power of two.
 */
#include "common.cl"

#ifndef TILE_SHIFT
#define TILE_SHIFT 4
#endif
#ifndef SCAN_ROUNDS
#define SCAN_ROUNDS 8
#endif

inline uint entry_count(__global const int4 *rects, __global const int *order, int mode, int i, int band_y0,
                        int band_y1)
{
    int4 r = rects[mode ? order[i] : i];
    if (r.x > r.z || r.y > r.w)
        return 0u;
    if (mode == 0)
        return 1u;
    int ty0 = max(r.y >> TILE_SHIFT, band_y0), ty1 = min(r.w >> TILE_SHIFT, band_y1 - 1);
    if (ty0 > ty1)
        return 0u;
    return (uint)((r.z >> TILE_SHIFT) - (r.x >> TILE_SHIFT) + 1) * (uint)(ty1 - ty0 + 1);
}

/* Group totals in 64 bits: a group's entries may pass 2^32 (a band is then split on the host). */
__kernel void count_reduce(__global const int4 *rects, __global const int *order, int mode, int n, int band_y0,
                           int band_y1, __global ulong *group_sums, __local ulong *buf)
{
    int lid = get_local_id(0), ls = get_local_size(0);
    int base = get_group_id(0) * ls * SCAN_ROUNDS;
    ulong sum = 0;
    for (int k = 0; k < SCAN_ROUNDS; ++k) {
        int e = base + k * ls + lid;
        if (e < n)
            sum += entry_count(rects, order, mode, e, band_y0, band_y1);
    }
    buf[lid] = sum;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int stride = ls / 2; stride > 0; stride >>= 1) {
        if (lid < stride)
            buf[lid] += buf[lid + stride];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        group_sums[get_group_id(0)] = buf[0];
}

__kernel void scan_scatter(__global const int4 *rects, __global const int *order, int mode, int n, int band_y0,
                           int band_y1, __global const uint *group_offsets, __global const float *keys_in,
                           __global int *out_ids, __global float *out_keys, __global uint *offsets,
                           __local uint *buf)
{
    int lid = get_local_id(0), ls = get_local_size(0);
    int base = get_group_id(0) * ls * SCAN_ROUNDS;
    uint running = group_offsets[get_group_id(0)];
    for (int k = 0; k < SCAN_ROUNDS; ++k) {
        if (base + k * ls >= n) /* uniform across the group */
            break;
        int e = base + k * ls + lid;
        uint c = e < n ? entry_count(rects, order, mode, e, band_y0, band_y1) : 0u;
        uint total;
        uint off = running + group_exclusive_scan(buf, c, &total, get_local_size(0));
        if (e < n) {
            if (mode == 0) {
                if (c) {
                    out_ids[off] = e;
                    out_keys[off] = keys_in[e];
                }
            } else {
                offsets[e] = off;
            }
        }
        running += total;
    }
}

/* One work-item per element: write its (tile, slice) entries, tiles in row-major order.
 * Tile keys are band-relative: (ty - band_y0) * tiles_x + tx. */
__kernel void duplicate_entries(__global const int4 *rects, __global const int *order, int n, int band_y0,
                                int band_y1, int tiles_x, __global const uint *offsets, __global uint *tile_keys,
                                __global int *tile_values)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    int id = order[i];
    int4 r = rects[id];
    if (r.x > r.z || r.y > r.w)
        return;
    int ty0 = max(r.y >> TILE_SHIFT, band_y0), ty1 = min(r.w >> TILE_SHIFT, band_y1 - 1);
    int tx0 = r.x >> TILE_SHIFT, tx1 = r.z >> TILE_SHIFT;
    uint o = offsets[i];
    for (int ty = ty0; ty <= ty1; ++ty) {
        uint row = (uint)(ty - band_y0) * (uint)tiles_x;
        for (int tx = tx0; tx <= tx1; ++tx) {
            tile_keys[o] = row + (uint)tx;
            tile_values[o] = id;
            ++o;
        }
    }
}

/* ranges[2t], ranges[2t+1] = first and end of tile t's run in the tile-sorted entries; ranges
 * start zeroed (scalar stores: two work-items may write the two halves of one tile's range). */
__kernel void tile_ranges(__global const uint *tile_keys, int m, __global int *ranges)
{
    int i = get_global_id(0);
    if (i >= m)
        return;
    uint k = tile_keys[i];
    if (i == 0 || tile_keys[i - 1] != k)
        ranges[2 * k] = i;
    if (i == m - 1 || tile_keys[i + 1] != k)
        ranges[2 * k + 1] = i + 1;
}
