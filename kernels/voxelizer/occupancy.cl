/* Voxelizer stage 1: occupancy and allocation (paper section 3.4).
 *
 * occupancy: one work-item per slice. Unless fragments can be extrapolated outside their
 * triangle, a slice whose square misses the grid box (grown by one voxel) is culled at once. For
 * each pass, a triangle whose fragments can reach the grid (fragment_bound) flags every block
 * they can land in: the blocks of its world box that also overlap its region along the slice's
 * own axes. The slice's pixel count in the pass is the size of its quad's clipped pixel box if
 * some triangle can reach the grid, else 0: slices that cannot hit the grid cost no pixels.
 *
 * counts0..2 receive the pixel counts of passes 0..n_passes-1 (unused ones may be any buffer).
 * foot, unless NULL, receives each slice's block footprint per pass: at foot[6 (p n + i)] the
 * coarse box (bx0, by0, bz0, bx1, by1, bz1), inclusive, of the blocks its triangles of pass p
 * flagged (bx0 > bx1 where none). A slice's fragments of a pass land only in blocks flagged for
 * that pass, so chunked runs rasterize a slice in a pass only for the chunks its footprint of the
 * pass meets (per pass: the extrapolated slivers of a slice edge-on to one pass are long, its
 * face-on footprint compact).
 *
 * scan_*: an exclusive prefix sum of uint values into ulong offsets (n + 1 of them, the last
 * being the total), reduce-then-scan in three launches; portable (no inter-group forward
 * progress needed). page_table: flags -> pool indices in coarse z-major order, -1 where empty.
 */
#include "voxelizer/slice_raster.cl"

/* Flag the blocks of the world box [lo, hi] that can meet the fragment region: a separating-axis
 * test along the slice frame (side, up, forward), whose region coordinates span [flo, fhi].
 * Grows [*bmin, *bmax] to every block flagged. Returns 0 when the box misses the grid. */
inline int flag_blocks(float3 lo, float3 hi, float3 pad, float3 flo, float3 fhi, float3 ctr, float3 side, float3 up,
                       float3 fwd, float3 origin, float inv_h, int3 shape, int bshift, int3 coarse, float block_w,
                       __global uint *flags, int3 *bmin, int3 *bmax)
{
    float3 vlo = floor((lo - origin) * inv_h), vhi = floor((hi - origin) * inv_h);
    float3 top = convert_float3(shape - 1);
    if (vhi.x < 0.0f || vhi.y < 0.0f || vhi.z < 0.0f || vlo.x > top.x || vlo.y > top.y || vlo.z > top.z)
        return 0;
    int3 b0 = convert_int3(fmax(vlo, 0.0f)) >> bshift;
    int3 b1 = convert_int3(fmin(vhi, top)) >> bshift;
    float half_w = 0.5f * block_w;
    float slack = 2.0f * ((pad.x + pad.y) + pad.z) + half_w * 0x1p-10f;
    float3 as = fabs(side), au = fabs(up), af = fabs(fwd);
    float3 mid = 0.5f * (flo + fhi);
    float3 reach = (0.5f * (fhi - flo) + half_w * (float3)((as.x + as.y) + as.z, (au.x + au.y) + au.z,
                                                          (af.x + af.y) + af.z)) + slack;
    for (int bz = b0.z; bz <= b1.z; ++bz)
        for (int by = b0.y; by <= b1.y; ++by)
            for (int bx = b0.x; bx <= b1.x; ++bx) {
                float3 bc = origin + (convert_float3((int3)(bx, by, bz)) + 0.5f) * block_w;
                float3 f = fabs(frame_coords(bc - ctr, side, up, fwd) - mid);
                if (f.x <= reach.x && f.y <= reach.y && f.z <= reach.z) {
                    flags[((size_t)bz * coarse.y + by) * coarse.x + bx] = 1u;
                    *bmin = min(*bmin, (int3)(bx, by, bz));
                    *bmax = max(*bmax, (int3)(bx, by, bz));
                }
            }
    return 1;
}

__kernel void occupancy(__global const float *centers, __global const float *frames, __global const float *radius,
                        uint n, grid_params grid, int n_passes, int axis0, int axis1, int axis2, int dominant,
                        int extrapolate, __global uint *counts0, __global uint *counts1, __global uint *counts2,
                        __global uint *flags, __global uint *live, __global int *foot)
{
    __local uint n_live;
    if (get_local_id(0) == 0)
        n_live = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    uint i = get_global_id(0);
    if (i < n) {
        float3 origin = (float3)(grid.ox, grid.oy, grid.oz), ghi = (float3)(grid.hx, grid.hy, grid.hz);
        int3 shape = (int3)(grid.nx, grid.ny, grid.nz), coarse = (int3)(grid.cx, grid.cy, grid.cz);
        float inv_h = grid.inv_h, inv_pix = grid.inv_pix, cull_margin = grid.cull_margin, block_w = grid.block_w;
        int bshift = grid.bshift, scale = grid.scale;
        float r = radius[i];
        float3 ctr = load3(centers, i);
        float3 side = frame_row(frames, i, 0), up = frame_row(frames, i, 1), fwd = frame_row(frames, i, 2);
        float3 ext = fabs(side) * r + fabs(up) * r;
        float3 slo = ctr - ext, shi = ctr + ext;
        int culled = !extrapolate && (any(shi < origin - cull_margin) || any(slo > ghi + cull_margin));
        float3 c[4];
        slice_corners(centers, frames, r, i, c);
        int dom = dominant_axis(fwd);
        int3 bmin[3] = {(int3)(INT_MAX), (int3)(INT_MAX), (int3)(INT_MAX)};
        int3 bmax[3] = {(int3)(-1), (int3)(-1), (int3)(-1)};
        /* Per pass: the quad's pixel count and which triangles are live (area and pixels in the
         * raster, and, where fragments extrapolate per pass, some block in reach). */
        uint area[3] = {0, 0, 0};
        int live[3] = {0, 0, 0};
        for (int p = 0; p < n_passes; ++p) {
            int a = p == 0 ? axis0 : (p == 1 ? axis1 : axis2);
            if (culled || (dominant && a != dom))
                continue;
            int X[4], Y[4];
            quad_window(c, a, origin, inv_pix, X, Y);
            int2 wh = raster_size(shape, a, scale);
            int4 box;
            if (!pixel_box(X, Y, 4, wh.x, wh.y, &box))
                continue;
            area[p] = (uint)(box.z - box.x + 1) * (uint)(box.w - box.y + 1);
            for (int t = 0; t < 2; ++t) {
                tri_edges te;
                int j0 = tri_corner(t, 0), j1 = tri_corner(t, 1), j2 = tri_corner(t, 2);
                int tx[3] = {X[j0], X[j1], X[j2]}, ty[3] = {Y[j0], Y[j1], Y[j2]};
                int4 tbox;
                if (!tri_setup(X, Y, j0, j1, j2, &te) || !pixel_box(tx, ty, 3, wh.x, wh.y, &tbox))
                    continue;
                if (extrapolate) {
                    float3 lo, hi, pad, flo, fhi;
                    fragment_bound(&te, c[j0], c[j1], c[j2], 1, ctr, side, up, fwd, &lo, &hi, &pad, &flo, &fhi);
                    if (!flag_blocks(lo, hi, pad, flo, fhi, ctr, side, up, fwd, origin, inv_h, shape, bshift,
                                     coarse, block_w, flags, &bmin[p], &bmax[p]))
                        continue;
                }
                live[p] |= 1 << t;
            }
        }
        if (!extrapolate) /* the bound is the triangle whatever the pass: flag it once */
            for (int t = 0; t < 2; ++t) {
                if (!((live[0] | live[1] | live[2]) & (1 << t)))
                    continue;
                tri_edges none;
                float3 lo, hi, pad, flo, fhi;
                fragment_bound(&none, c[0], c[t + 1], c[t + 2], 0, ctr, side, up, fwd, &lo, &hi, &pad, &flo, &fhi);
                if (!flag_blocks(lo, hi, pad, flo, fhi, ctr, side, up, fwd, origin, inv_h, shape, bshift, coarse,
                                 block_w, flags, &bmin[0], &bmax[0]))
                    for (int p = 0; p < 3; ++p)
                        live[p] &= ~(1 << t);
                bmin[1] = bmin[2] = bmin[0];
                bmax[1] = bmax[2] = bmax[0];
            }
        int rasterized = 0;
        for (int p = 0; p < n_passes; ++p) {
            uint count = live[p] ? area[p] : 0u;
            (p == 0 ? counts0 : (p == 1 ? counts1 : counts2))[i] = count;
            rasterized |= count > 0;
        }
        if (rasterized)
            atomic_inc(&n_live);
        if (foot)
            for (int p = 0; p < n_passes; ++p) {
                vstore3(bmin[p], 2 * ((size_t)p * n + i), foot);
                vstore3(bmax[p], 2 * ((size_t)p * n + i) + 1, foot);
            }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (get_local_id(0) == 0 && n_live)
        atomic_add(live, n_live);
}

/* The sum of this work-item's run of a scan: values [base, base + per_item) below n, with
 * base = (global id) * per_item. */
inline ulong scan_item_sum(__global const uint *in, ulong n, uint per_item, ulong base)
{
    ulong s = 0;
    for (uint k = 0; k < per_item; ++k)
        if (base + k < n)
            s += in[base + k];
    return s;
}

/* Scan, phase 1: the sum of each tile of get_local_size(0) * per_item values. */
__kernel void scan_tile_sums(__global const uint *in, ulong n, uint per_item, __global ulong *tile_sums,
                             __local ulong *scratch)
{
    uint lid = get_local_id(0), lsz = get_local_size(0);
    ulong s = scan_item_sum(in, n, per_item, ((ulong)get_group_id(0) * lsz + lid) * per_item);
    scratch[lid] = s;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint stride = lsz / 2; stride > 0; stride /= 2) {
        if (lid < stride)
            scratch[lid] += scratch[lid + stride];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        tile_sums[get_group_id(0)] = scratch[0];
}

/* Inclusive Hillis-Steele scan of scratch[0..lsz) in local memory; returns this item's inclusive sum. */
inline ulong local_inclusive_scan(__local ulong *scratch, ulong v)
{
    uint lid = get_local_id(0), lsz = get_local_size(0);
    scratch[lid] = v;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint stride = 1; stride < lsz; stride *= 2) {
        ulong add = lid >= stride ? scratch[lid - stride] : 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        scratch[lid] += add;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    return scratch[lid];
}

/* Scan, phase 2 (one work-group): tile sums -> exclusive tile offsets, in place. */
__kernel void scan_tile_offsets(__global ulong *tile_sums, uint n_tiles, __local ulong *scratch)
{
    uint lid = get_local_id(0), lsz = get_local_size(0);
    ulong carry = 0;
    for (uint base = 0; base < n_tiles; base += lsz) {
        ulong v = base + lid < n_tiles ? tile_sums[base + lid] : 0;
        ulong incl = local_inclusive_scan(scratch, v);
        ulong total = scratch[lsz - 1];
        if (base + lid < n_tiles)
            tile_sums[base + lid] = carry + incl - v;
        carry += total;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

/* Scan, phase 3: exclusive offsets of every value; out has n + 1 entries, out[n] the total. */
__kernel void scan_tiles(__global const uint *in, ulong n, uint per_item, __global const ulong *tile_offsets,
                         __global ulong *out, __local ulong *scratch)
{
    uint lid = get_local_id(0), lsz = get_local_size(0);
    ulong base = ((ulong)get_group_id(0) * lsz + lid) * per_item;
    ulong s = scan_item_sum(in, n, per_item, base);
    ulong run = tile_offsets[get_group_id(0)] + local_inclusive_scan(scratch, s) - s;
    for (uint k = 0; k < per_item; ++k)
        if (base + k < n) {
            out[base + k] = run;
            run += in[base + k];
        }
    if (base < n && base + per_item >= n)
        out[n] = run;
}

/* Pool index of every coarse cell from the exclusive scan of its flags; -1 where not flagged. */
__kernel void page_table(__global const uint *flags, __global const ulong *offsets, ulong n_cells,
                         __global int *table)
{
    size_t c = get_global_id(0);
    if (c < n_cells)
        table[c] = flags[c] ? (int)offsets[c] : -1;
}
