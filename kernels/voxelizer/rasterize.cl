/* Voxelizer stage 2: multisampled scan conversion of slice quads and composition into the block
 * pool (paper sections 3.3-3.5; the rules are in docs/rasterization.md).
 *
 * rasterize_pass: one launch per pass axis. The pixels of every slice's clipped pixel box are
 * numbered consecutively (slice order, then along x first where the raster has it); offsets[]
 * holds each slice's first pixel (an exclusive scan of the occupancy counts). Work-item g takes
 * pixels [g * ppi, (g + 1) * ppi): equal work whatever the slice sizes, each slice's triangle
 * setup redone by every work-item that touches it. Per pixel and triangle, the samples of the
 * pattern are tested against exact int64 edge functions; a covered pixel gives one fragment
 * (interpolated at the pixel centre or the centroid of its covered samples) or one per covered
 * sample. Fragments outside the grid, in an unallocated block or with density <= 0 are dropped.
 * Page-table entries are a pool index, -1 (unallocated: the fragment counts as lost) or -2 (a
 * block that another chunk of a chunked run composes: skipped, not lost).
 *
 * Built with CLVOX_MARK_BLOCKS, rasterize_pass marks instead of composing (the exact occupancy of
 * chunked runs whose occupancy bound is loose): every fragment that would be composed sets
 * hits[cell] = 1 for its coarse cell, and dens32, 8 uint per slice, receives the slice's box of
 * marked cells (atomic min of bx, by, bz at 0..2, initialised to UINT_MAX; atomic max at 4..6,
 * initialised to 0). The page table and the other pool buffers are not used.
 *
 * Composition, per voxel (consecutive fragments of a work-item in the same voxel merged first):
 * a hit count; density as a fixed-point sum of the texel density times the fragment's coverage
 * weight ("coverage", coverage_weight below), the 64-bit atomic max of (order << 32 | density
 * bits) ("last": the latest fragment in GL submission order), the atomic max of the density bits
 * ("max") or a fixed-point sum of the densities ("mean"); fixed-point sums of albedo and of the
 * fiber direction's second moments w w^T. Fixed point: round(value * 2^bits) in 32 bits.
 *
 * block_max_hits, finalize_sums, finalize_last: the largest hit count of each block (blocks with
 * none are compacted away on the host) and the conversion of the sums into means, in place.
 */
#include "voxelizer/slice_raster.cl"

#ifdef CLVOX_INT64_ATOMICS
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable
#endif

#define INTERP_CENTER 0
#define INTERP_CENTROID 1
#define INTERP_SAMPLE 2
#define DENSITY_LAST 0
#define DENSITY_MAX 1
#define DENSITY_MEAN 2
#define DENSITY_COVERAGE 3

/* A 64-bit counter as two uints (low, high): portable without 64-bit atomics. */
inline void add64(volatile __global uint *c, uint v)
{
    if (v) {
        uint old = atomic_add(c, v);
        if (old + v < old)
            atomic_inc(c + 1);
    }
}

/* Fragments a work-item has composed into one voxel but not yet added to the pool: consecutive
 * fragments often hit the same voxel (the samples of a pixel, the pixels of a voxel at
 * raster_scale > 1), and merging them in registers saves atomics. Sums modulo 2^32 and maxima
 * are associative, so the pool ends up bit-identical to adding every fragment on its own. */
typedef struct {
    size_t vox;
    uint hits, dens;
    ulong key;
    uint alb[3], mom[6];
} pending_t;

inline void flush(pending_t *P, int dmode, __global uint *hits, __global uint *dens32, __global ulong *dens64,
                  __global uint *albedo, __global uint *moments)
{
    if (!P->hits)
        return;
    size_t v = P->vox;
    atomic_add(&hits[v], P->hits);
    if (dmode == DENSITY_LAST) {
#ifdef CLVOX_INT64_ATOMICS
        atom_max(&dens64[v], P->key);
#endif
    } else if (dmode == DENSITY_MAX) {
        atomic_max(&dens32[v], P->dens);
    } else {
        atomic_add(&dens32[v], P->dens);
    }
    for (int c = 0; c < 3; ++c)
        atomic_add(&albedo[3 * v + c], P->alb[c]);
    for (int c = 0; c < 6; ++c)
        atomic_add(&moments[6 * v + c], P->mom[c]);
    P->hits = 0;
}

/* What a work-item keeps of the slice it is rasterizing. */
typedef struct {
    tri_edges e[2];
    int ok[2];
    float rcp[2];
    float3 a0, d1[2], d2[2];
    float3 side, up, fwd, color, ctr, bend;
    float r, cos_a, sin_a, dz, cov;
    int4 box;
} slice_setup;

/* density="coverage" (docs/rasterization.md section 8): the share of a voxel that one covered
 * sample of this slice stands for in pass `axis`. A pixel (h/s)^2 of a slice of unit normal fwd
 * and spacing dz covers the yarn in a prism of volume (h/s)^2 dz / |fwd_a|; pass a is weighted
 * by fwd_a^2 / (sum of fwd_b^2 over the passes drawn: pass_mask's bits, or with 0 this pass
 * alone, as for "dominant"), so that the passes together count the yarn once:
 *   weight = ((dz / h) |fwd_a| / sum) * unit,  unit = 1 / (msaa * raster_scale^2). */
inline float coverage_weight(float3 fwd, int axis, int pass_mask, float dz, float inv_h, float unit)
{
    int mask = pass_mask ? pass_mask : 1 << axis;
    float sum = 0.0f;
    if (mask & 1)
        sum += fwd.x * fwd.x;
    if (mask & 2)
        sum += fwd.y * fwd.y;
    if (mask & 4)
        sum += fwd.z * fwd.z;
    float na = fabs(comp3(fwd, axis));
    return sum > 0.0f ? (((dz * inv_h) * na) / sum) * unit : 0.0f;
}

/* Whether slices i and j = i + 1 are neighbours on one yarn: the same yarn, and j within 1.5
 * spacings of i (slices picked out of a longer run, Slices.select, may have gaps). */
inline int consecutive(__global const float *centers, __global const int *yarn, __global const float *spacing,
                       uint i, uint j)
{
    if (yarn[i] != yarn[j] || !(spacing[i] > 0.0f))
        return 0;
    float3 d = load3(centers, j) - load3(centers, i);
    float lim = 1.5f * spacing[i];
    return (d.x * d.x + d.y * d.y) + d.z * d.z <= lim * lim;
}

/* The curvature vector dT/ds of the yarn at slice s (world units^-1), from its neighbours' forward
 * vectors: (T[s+1] - T[s-1]) / (spacing[s-1] + spacing[s]), one-sided where a neighbour is missing
 * (yarn ends, the wrap of a closed yarn), 0 without either. density="coverage" weights a fragment
 * at offset u from the slice centre by max(1 - bend . u, 0): slices crowd on the inside of a bend,
 * the slab between two slices being (1 - kappa y) as thick at distance y towards the bend's centre. */
inline float3 slice_curvature(__global const float *centers, __global const float *frames, __global const int *yarn,
                              __global const float *spacing, uint s, uint n)
{
    int prev = s > 0 && consecutive(centers, yarn, spacing, s - 1, s);
    int next = s + 1 < n && consecutive(centers, yarn, spacing, s, s + 1);
    float3 f0 = prev ? frame_row(frames, s - 1, 2) : frame_row(frames, s, 2);
    float3 f1 = next ? frame_row(frames, s + 1, 2) : frame_row(frames, s, 2);
    float ds = (prev ? spacing[s - 1] : 0.0f) + (next ? spacing[s] : 0.0f);
    return ds > 0.0f ? (f1 - f0) / ds : (float3)(0.0f);
}

inline void setup_slice(__global const float *centers, __global const float *frames, __global const int *yarn,
                        __global const float *radius, __global const float *alpha, __global const float *spacing,
                        __global const float *yarn_color, uint s, int axis, float3 origin, float inv_pix, int2 wh,
                        slice_setup *S)
{
    float r = radius[s];
    float3 c[4];
    slice_corners(centers, frames, r, s, c);
    int X[4], Y[4];
    quad_window(c, axis, origin, inv_pix, X, Y);
    if (!pixel_box(X, Y, 4, wh.x, wh.y, &S->box))
        S->box = (int4)(0, 0, -1, -1);
    S->a0 = c[0];
    for (int t = 0; t < 2; ++t) {
        S->ok[t] = tri_setup(X, Y, 0, t + 1, t + 2, &S->e[t]);
        S->rcp[t] = S->ok[t] ? 1.0f / convert_float(S->e[t].d) : 0.0f;
        S->d1[t] = c[t + 1] - c[0];
        S->d2[t] = c[t + 2] - c[0];
    }
    S->side = frame_row(frames, s, 0);
    S->up = frame_row(frames, s, 1);
    S->fwd = frame_row(frames, s, 2);
    S->color = load3(yarn_color, yarn[s]);
    S->r = r;
    float a = alpha[s];
    S->cos_a = cos(a);
    S->sin_a = sin(a);
    S->dz = spacing[s];
}

/* The slice of pixel pix: the largest s < n with offsets[s] <= pix (offsets[n] is the total). */
inline uint find_slice(__global const ulong *offsets, uint lo, uint n, ulong pix)
{
    uint hi = n;
    while (hi - lo > 1) {
        uint mid = lo + (hi - lo) / 2;
        if (offsets[mid] <= pix)
            lo = mid;
        else
            hi = mid;
    }
    return lo;
}

__kernel void rasterize_pass(
    __global const float *centers, __global const float *frames, __global const int *yarn,
    __global const float *radius, __global const float *alpha, __global const float *spacing,
    __global const float *yarn_color, __global const ulong *offsets, uint n_slices, ulong item_base, ulong total,
    uint ppi, int axis, uint order_base, grid_params grid, __global const int *page_table,
    __global const float *tex_density, __global const float *tex_albedo, int tex_w, int tex_h, float tex_sx,
    float tex_sy, int msaa, int interp, int dmode, int pass_mask, float cov_unit, float fix_scale,
    __global uint *hits, __global uint *dens32,
    __global ulong *dens64, __global uint *albedo, __global uint *moments, __global uint *counters)
{
    __local uint group_counts[3];
    if (get_local_id(0) < 3)
        group_counts[get_local_id(0)] = 0;
    barrier(CLK_LOCAL_MEM_FENCE);

    uint n_frag = 0, n_comp = 0, n_lost = 0;
    float3 origin = (float3)(grid.ox, grid.oy, grid.oz);
    int3 shape = (int3)(grid.nx, grid.ny, grid.nz);
    float inv_h = grid.inv_h, inv_pix = grid.inv_pix;
    int bshift = grid.bshift, cx = grid.cx, cy = grid.cy, scale = grid.scale;
    float3 shape_f = convert_float3(shape);
    int2 wh = raster_size(shape, axis, scale);
    int bmask = (1 << bshift) - 1;
    /* Walk each box so that consecutive pixels step along x where the raster has it (voxel stride 1):
     * rows for passes x (y, z) and z (x, y), columns for pass y (z, x). */
    int column_major = axis == 1;
    float tw = (float)tex_w, th = (float)tex_h;
    uint full = msaa == 32 ? 0xffffffffu : (1u << msaa) - 1u;
    uint spp = interp == INTERP_SAMPLE ? (uint)msaa : 1u;

    pending_t P;
    P.hits = 0;
    ulong pix = (item_base + get_global_id(0)) * (ulong)ppi;
    ulong end = min(pix + ppi, total);
    uint s = pix < total ? find_slice(offsets, 0, n_slices, pix) : 0;
    while (pix < end) {
        slice_setup S;
        setup_slice(centers, frames, yarn, radius, alpha, spacing, yarn_color, s, axis, origin, inv_pix, wh, &S);
        if (dmode == DENSITY_COVERAGE) {
            S.cov = coverage_weight(S.fwd, axis, pass_mask, S.dz, inv_h, cov_unit);
            S.ctr = load3(centers, s);
            S.bend = slice_curvature(centers, frames, yarn, spacing, s, n_slices);
        }
        ulong s_end = offsets[s + 1];
#ifdef CLVOX_MARK_BLOCKS
        int3 mark_lo = (int3)(INT_MAX), mark_hi = (int3)(-1);
#endif
        uint li = (uint)(pix - offsets[s]);
        uint bw = (uint)(S.box.z - S.box.x + 1), bh = (uint)(S.box.w - S.box.y + 1);
        int px = S.box.x + (int)(column_major ? li / bh : li % bw);
        int py = S.box.y + (int)(column_major ? li % bh : li / bw);
        ulong stop = min(end, s_end);
        for (; pix < stop; ++pix) {
            for (int t = 0; t < 2; ++t) {
                if (!S.ok[t])
                    continue;
                tri_edges e = S.e[t];
                long dxp = ((long)px << CLVOX_SUBPIXEL_BITS) - e.x0, dyp = ((long)py << CLVOX_SUBPIXEL_BITS) - e.y0;
                long e1p = e.a1 * dxp + e.b1 * dyp, e2p = e.a2 * dxp + e.b2 * dyp;
                uint mask = 0;
                long sum1 = 0, sum2 = 0;
                for (int k = 0; k < msaa; ++k) {
                    int2 sp = clvox_sample(msaa, k);
                    long e1 = e1p + e.a1 * sp.x + e.b1 * sp.y;
                    long e2 = e2p + e.a2 * sp.x + e.b2 * sp.y;
                    if (e.d - e1 - e2 >= e.bias0 && e1 >= e.bias1 && e2 >= e.bias2) {
#if CLVOX_CENTROID_FIRST
                        if (!mask) {
                            sum1 = e1;
                            sum2 = e2;
                        }
#else
                        sum1 += e1;
                        sum2 += e2;
#endif
                        mask |= 1u << k;
                    }
                }
                if (!mask)
                    continue;
                for (int k = 0; k < (int)spp; ++k) {
                    long n1, n2;
                    float rcp = S.rcp[t];
                    if (interp == INTERP_SAMPLE) {
                        if (!(mask & (1u << k)))
                            continue;
                        int2 sp = clvox_sample(msaa, k);
                        n1 = e1p + e.a1 * sp.x + e.b1 * sp.y;
                        n2 = e2p + e.a2 * sp.x + e.b2 * sp.y;
                    } else if (interp == INTERP_CENTER || mask == full) {
                        n1 = e1p + (e.a1 + e.b1) * (CLVOX_SUBPIXEL_ONE / 2);
                        n2 = e2p + (e.a2 + e.b2) * (CLVOX_SUBPIXEL_ONE / 2);
                    } else {
                        n1 = sum1;
                        n2 = sum2;
                        if (!CLVOX_CENTROID_FIRST)
                            rcp = 1.0f / convert_float(e.d * (long)popcount(mask));
                    }
                    ++n_frag;
                    float l1 = convert_float(n1) * rcp, l2 = convert_float(n2) * rcp;
                    float3 p = (S.a0 + l1 * S.d1[t]) + l2 * S.d2[t];
                    float u = t == 0 ? l1 + l2 : l1;
                    float v = t == 0 ? l2 : l1 + l2;
                    float3 f = floor((p - origin) * inv_h);
                    if (any(f < 0.0f) || any(f >= shape_f))
                        continue;
                    int col = (int)fmin(fmax(floor(u * tw), 0.0f), tw - 1.0f);
                    int row = (int)fmin(fmax(floor(v * th), 0.0f), th - 1.0f);
                    int texel = row * tex_w + col;
                    float dens = tex_density[texel];
                    if (!(dens > 0.0f))
                        continue;
                    int3 vi = convert_int3(f);
#ifdef CLVOX_MARK_BLOCKS
                    int3 bc = vi >> bshift;
                    hits[((size_t)bc.z * cy + bc.y) * cx + bc.x] = 1u;
                    mark_lo = min(mark_lo, bc);
                    mark_hi = max(mark_hi, bc);
                    ++n_comp;
                    continue;
#endif
                    int blk = page_table[((size_t)(vi.z >> bshift) * cy + (vi.y >> bshift)) * cx + (vi.x >> bshift)];
                    if (blk < 0) {
                        n_lost += blk == -1; /* -2: a block of another chunk (clvox.voxelize chunks) */
                        continue;
                    }
                    ++n_comp;
                    size_t vox = ((size_t)blk << (3 * bshift)) + ((size_t)(vi.z & bmask) << (2 * bshift))
                               + ((size_t)(vi.y & bmask) << bshift) + (size_t)(vi.x & bmask);
                    float3 alb = vload3(texel, tex_albedo) * S.color;
                    float2 xy = (float2)(((float)col + 0.5f) * tex_sx - 1.0f, ((float)row + 0.5f) * tex_sy - 1.0f)
                              * S.r;
                    float3 wl = fiber_direction_cs(xy, S.cos_a, S.sin_a, S.dz);
                    float3 w = (S.side * wl.x + S.up * wl.y) + S.fwd * wl.z;

                    if (P.hits && P.vox != vox)
                        flush(&P, dmode, hits, dens32, dens64, albedo, moments);
                    /* coverage: this fragment's samples (one with "sample"), thinned or thickened
                     * where the slices fan out in a bend, at most a whole voxel */
                    float dv = dens;
                    if (dmode == DENSITY_COVERAGE) {
                        float covered = interp == INTERP_SAMPLE ? 1.0f : convert_float(popcount(mask));
                        float3 u = p - S.ctr;
                        float bend = fmax(1.0f - ((S.bend.x * u.x + S.bend.y * u.y) + S.bend.z * u.z), 0.0f);
                        dv = fmin(dens * ((S.cov * covered) * bend), 1.0f);
                    }
                    int summed = dmode == DENSITY_MEAN || dmode == DENSITY_COVERAGE;
                    uint fd = summed ? convert_uint_sat_rte(dv * fix_scale) : as_uint(dens);
                    uint order = order_base + ((s * 2u + (uint)t) * spp + (uint)k);
                    ulong key = ((ulong)order << 32) | (ulong)as_uint(dens);
                    uint fa[3] = {convert_uint_sat_rte(alb.x * fix_scale), convert_uint_sat_rte(alb.y * fix_scale),
                                  convert_uint_sat_rte(alb.z * fix_scale)};
                    uint fm[6] = {convert_uint_sat_rte((w.x * w.x) * fix_scale),
                                  convert_uint_sat_rte((w.y * w.y) * fix_scale),
                                  convert_uint_sat_rte((w.z * w.z) * fix_scale),
                                  as_uint(convert_int_sat_rte((w.x * w.y) * fix_scale)),
                                  as_uint(convert_int_sat_rte((w.x * w.z) * fix_scale)),
                                  as_uint(convert_int_sat_rte((w.y * w.z) * fix_scale))};
                    if (!P.hits) {
                        P.vox = vox;
                        P.hits = 1;
                        P.dens = fd;
                        P.key = key;
                        for (int c = 0; c < 3; ++c)
                            P.alb[c] = fa[c];
                        for (int c = 0; c < 6; ++c)
                            P.mom[c] = fm[c];
                    } else {
                        P.hits += 1;
                        P.dens = summed ? P.dens + fd : max(P.dens, fd);
                        P.key = max(P.key, key);
                        for (int c = 0; c < 3; ++c)
                            P.alb[c] += fa[c];
                        for (int c = 0; c < 6; ++c)
                            P.mom[c] += fm[c];
                    }
                }
            }
            if (column_major) {
                if (++py > S.box.w) {
                    py = S.box.y;
                    ++px;
                }
            } else if (++px > S.box.z) {
                px = S.box.x;
                ++py;
            }
        }
#ifdef CLVOX_MARK_BLOCKS
        if (mark_hi.x >= 0) {
            __global uint *box = dens32 + 8 * (size_t)s;
            atomic_min(box, (uint)mark_lo.x);
            atomic_min(box + 1, (uint)mark_lo.y);
            atomic_min(box + 2, (uint)mark_lo.z);
            atomic_max(box + 4, (uint)mark_hi.x);
            atomic_max(box + 5, (uint)mark_hi.y);
            atomic_max(box + 6, (uint)mark_hi.z);
        }
#endif
        if (pix < end) {
            uint next = s + 1;
            while (next < s + 8 && next + 1 < n_slices && offsets[next + 1] <= pix)
                ++next;
            s = offsets[next + 1] > pix ? next : find_slice(offsets, next, n_slices, pix);
        }
    }

    flush(&P, dmode, hits, dens32, dens64, albedo, moments);
    atomic_add(&group_counts[0], n_frag);
    atomic_add(&group_counts[1], n_comp);
    atomic_add(&group_counts[2], n_lost);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (get_local_id(0) < 3)
        add64(counters + 2 * get_local_id(0), group_counts[get_local_id(0)]);
}

/* The largest hit count of each pool block (one work-group per block). */
__kernel void block_max_hits(__global const uint *hits, uint vox_per_block, __global uint *block_max,
                             __local uint *scratch)
{
    uint lid = get_local_id(0), lsz = get_local_size(0);
    __global const uint *h = hits + (size_t)get_group_id(0) * vox_per_block;
    uint m = 0;
    for (uint v = lid; v < vox_per_block; v += lsz)
        m = max(m, h[v]);
    scratch[lid] = m;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint stride = lsz / 2; stride > 0; stride /= 2) {
        if (lid < stride)
            scratch[lid] = max(scratch[lid], scratch[lid + stride]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        block_max[get_group_id(0)] = scratch[0];
}

/* Fixed-point sums -> float32 means, in place: (float(sum) * 2^-bits) / float(hits), 0 where no hit.
 * Albedo and the diagonal moments are unsigned sums, the off-diagonal moments signed; the density
 * sum of "coverage" is not divided: float(sum) * 2^-bits. */
__kernel void finalize_sums(__global const uint *hits, __global uint *dens32, __global uint *albedo,
                            __global uint *moments, ulong base, ulong n_vox, int dmode, float inv_scale)
{
    ulong v = base + get_global_id(0);
    if (v >= n_vox)
        return;
    uint n = hits[v];
    if (n == 0) /* every sum is 0 = the bits of 0.0f; not writing leaves untouched pages untouched */
        return;
    float fn = convert_float(n);
    if (dmode == DENSITY_MEAN)
        dens32[v] = as_uint((convert_float(dens32[v]) * inv_scale) / fn);
    else if (dmode == DENSITY_COVERAGE)
        dens32[v] = as_uint(convert_float(dens32[v]) * inv_scale);
    for (int c = 0; c < 3; ++c)
        albedo[3 * v + c] = as_uint((convert_float(albedo[3 * v + c]) * inv_scale) / fn);
    for (int c = 0; c < 6; ++c) {
        uint raw = moments[6 * v + c];
        float sum = c < 3 ? convert_float(raw) : convert_float(as_int(raw));
        moments[6 * v + c] = as_uint((sum * inv_scale) / fn);
    }
}

/* "last" keys -> the density bits they carry. */
__kernel void finalize_last(__global const ulong *dens64, __global uint *out, ulong base, ulong n_vox)
{
    ulong v = base + get_global_id(0);
    if (v < n_vox) {
        ulong key = dens64[v];
        if (key) /* the output starts zeroed */
            out[v] = (uint)(key & 0xffffffffUL);
    }
}
