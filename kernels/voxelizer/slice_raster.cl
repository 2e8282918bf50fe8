/* Slice quads in a pass's raster: corners, snapped window coordinates, triangle setup, and the
 * bounds of where a triangle's fragments can land. Included by occupancy.cl and rasterize.cl so
 * that both compute bit-identical setups; clvox/voxelizer/numpy.py repeats every operation in numpy,
 * in the same float32 order (docs/rasterization.md states the rules).
 *
 * Pass axis a rasterizes onto the plane of axes (u, v) = ((a + 1) % 3, (a + 2) % 3):
 * x -> (y, z), y -> (z, x), z -> (x, y). Window coordinate = (world - origin) * inv_pix with
 * inv_pix = raster_scale / voxel_size, pixel (pu, pv) covering [pu, pu + 1) x [pv, pv + 1).
 */
#ifndef CLVOX_SLICE_RASTER_CL
#define CLVOX_SLICE_RASTER_CL
#include "common.cl"
#include "voxelizer/grid_params.cl"
#ifndef CLVOX_SAMPLE_XY
#error "rasterizing kernels are built with a rule set's defines (clvox.types.raster.RuleSet.defines)"
#endif

#pragma OPENCL FP_CONTRACT OFF

inline float comp3(float3 v, int a) { return a == 0 ? v.x : (a == 1 ? v.y : v.z); }
inline int icomp3(int3 v, int a) { return a == 0 ? v.x : (a == 1 ? v.y : v.z); }

/* Raster size (pixels) of pass axis a over a grid of shape voxels at raster scale s. */
inline int2 raster_size(int3 shape, int a, int s)
{
    return (int2)(icomp3(shape, (a + 1) % 3), icomp3(shape, (a + 2) % 3)) * s;
}

/* The corners c0..c3 of slice i at local (X, Y) = r(-1,-1), r(1,-1), r(1,1), r(-1,1). */
inline void slice_corners(__global const float *centers, __global const float *frames, float r, uint i,
                          float3 *c)
{
    float3 ctr = load3(centers, i);
    float3 su = r * frame_row(frames, i, 0);
    float3 uu = r * frame_row(frames, i, 1);
    c[0] = (ctr - su) - uu;
    c[1] = (ctr + su) - uu;
    c[2] = (ctr + su) + uu;
    c[3] = (ctr - su) + uu;
}

/* The pass axis of largest projected area: the largest |forward| component, ties to x, then y. */
inline int dominant_axis(float3 f)
{
    float3 a = fabs(f);
    return (a.x >= a.y && a.x >= a.z) ? 0 : (a.y >= a.z ? 1 : 2);
}

/* A window coordinate snapped to 1/2^SUBPIXEL_BITS pixel, round to nearest even; saturated to the
 * int range, which only slices far outside the raster reach (their pixel boxes are then empty). */
inline int snap(float w) { return convert_int_sat_rte(w * (float)CLVOX_SUBPIXEL_ONE); }

/* Snapped window coordinates (X, Y) of the four corners in the raster of pass axis a. */
inline void quad_window(const float3 *c, int a, float3 origin, float inv_pix, int *X, int *Y)
{
    int ua = (a + 1) % 3, va = (a + 2) % 3;
    float ou = comp3(origin, ua), ov = comp3(origin, va);
    for (int k = 0; k < 4; ++k) {
        X[k] = snap((comp3(c[k], ua) - ou) * inv_pix);
        Y[k] = snap((comp3(c[k], va) - ov) * inv_pix);
    }
}

/* The pixels (px0, py0, px1, py1), inclusive, whose samples can fall inside the box of n snapped
 * points, clipped to a w x h raster; returns 0 when that is empty. */
inline int pixel_box(const int *X, const int *Y, int n, int w, int h, int4 *box)
{
    int x0 = X[0], x1 = X[0], y0 = Y[0], y1 = Y[0];
    for (int k = 1; k < n; ++k) {
        x0 = min(x0, X[k]);
        x1 = max(x1, X[k]);
        y0 = min(y0, Y[k]);
        y1 = max(y1, Y[k]);
    }
    if (x1 < 0 || y1 < 0 || x0 >= (w << CLVOX_SUBPIXEL_BITS) || y0 >= (h << CLVOX_SUBPIXEL_BITS))
        return 0;
    *box = (int4)(max(x0, 0) >> CLVOX_SUBPIXEL_BITS, max(y0, 0) >> CLVOX_SUBPIXEL_BITS,
                  min(x1, (w << CLVOX_SUBPIXEL_BITS) - 1) >> CLVOX_SUBPIXEL_BITS,
                  min(y1, (h << CLVOX_SUBPIXEL_BITS) - 1) >> CLVOX_SUBPIXEL_BITS);
    return 1;
}

/* Exact integer edge functions of a triangle on snapped vertices, normalised to be positive
 * inside. With (dx, dy) a point relative to vertex 0 (1/256 pixel):
 *   E1 = a1 dx + b1 dy   (edge v2 -> v0, the barycentric numerator of v1),
 *   E2 = a2 dx + b2 dy   (edge v0 -> v1, numerator of v2),
 *   E0 = d - E1 - E2     (edge v1 -> v2), d = twice the area (> 0).
 * A point is covered when E_e >= bias_e for every edge; bias_e = 0 on an edge that owns its
 * points (CLVOX_FILL_TOP, a rule set's define), else 1. */
typedef struct {
    long a1, b1, a2, b2, d;
    int x0, y0;
    int bias0, bias1, bias2;
} tri_edges;

inline int edge_bias(long a, long b)
{
    int owns = a > 0 || (a == 0 && (CLVOX_FILL_TOP ? b < 0 : b > 0));
    return owns ? 0 : 1;
}

/* Set up the triangle (X[i0], Y[i0]), (X[i1], Y[i1]), (X[i2], Y[i2]); 0 when its area is zero. */
inline int tri_setup(const int *X, const int *Y, int i0, int i1, int i2, tri_edges *t)
{
    long x0 = X[i0], y0 = Y[i0];
    long ex1 = X[i1] - x0, ey1 = Y[i1] - y0, ex2 = X[i2] - x0, ey2 = Y[i2] - y0;
    long d = ex1 * ey2 - ey1 * ex2;
    if (d == 0)
        return 0;
    long sg = d > 0 ? 1 : -1;
    t->a1 = sg * ey2;
    t->b1 = -sg * ex2;
    t->a2 = -sg * ey1;
    t->b2 = sg * ex1;
    t->d = sg * d;
    t->x0 = X[i0];
    t->y0 = Y[i0];
    t->bias0 = edge_bias(-(t->a1 + t->a2), -(t->b1 + t->b2));
    t->bias1 = edge_bias(t->a1, t->b1);
    t->bias2 = edge_bias(t->a2, t->b2);
    return 1;
}

/* Indices of the corners of triangle t of a slice quad: (c0, c1, c2) and (c0, c2, c3). */
inline int tri_corner(int t, int k) { return k == 0 ? 0 : t + k; }

/* Where the fragments of a triangle (world vertices a0, a1, a2; edges t) can land. Fragment
 * positions are (a0 + l1 (a1 - a0)) + l2 (a2 - a0) with barycentrics l from the edge functions,
 * an affine map of the window position. Evaluated at covered samples or their centroid, they lie
 * in the triangle; at the pixel centre of a multisampled pixel (extrapolate != 0) they lie within
 * half a pixel (per axis) of a covered sample: in the triangle plus the image of that square,
 * {s gx + t gy : |s|, |t| <= 1} with gx, gy the position's change over half a pixel in x and y.
 * Output: the world box [lo, hi] of that region grown by pad (2^-16 of the terms' magnitude,
 * which dwarfs float32 rounding) and its coordinate ranges [flo, fhi] along the slice frame
 * (side, up, forward) relative to ctr. */
inline float3 frame_coords(float3 d, float3 side, float3 up, float3 fwd)
{
    return (float3)((side.x * d.x + side.y * d.y) + side.z * d.z, (up.x * d.x + up.y * d.y) + up.z * d.z,
                    (fwd.x * d.x + fwd.y * d.y) + fwd.z * d.z);
}

inline void fragment_bound(const tri_edges *t, float3 a0, float3 a1, float3 a2, int extrapolate, float3 ctr,
                           float3 side, float3 up, float3 fwd, float3 *lo, float3 *hi, float3 *pad, float3 *flo,
                           float3 *fhi)
{
    float3 d1 = a1 - a0, d2 = a2 - a0;
    float3 f0 = frame_coords(a0 - ctr, side, up, fwd), f1 = frame_coords(a1 - ctr, side, up, fwd);
    float3 f2 = frame_coords(a2 - ctr, side, up, fwd);
    float3 spread = (float3)(0.0f), fspread = (float3)(0.0f);
    float L1 = 1.0f, L2 = 1.0f;
    if (extrapolate) {
        const long h = CLVOX_SUBPIXEL_ONE / 2;
        float rcp = 1.0f / convert_float(t->d);
        float l1x = convert_float(t->a1 * h) * rcp, l1y = convert_float(t->b1 * h) * rcp;
        float l2x = convert_float(t->a2 * h) * rcp, l2y = convert_float(t->b2 * h) * rcp;
        float3 gx = l1x * d1 + l2x * d2, gy = l1y * d1 + l2y * d2;
        spread = fabs(gx) + fabs(gy);
        fspread = fabs(frame_coords(gx, side, up, fwd)) + fabs(frame_coords(gy, side, up, fwd));
        L1 = (1.0f + fabs(l1x)) + fabs(l1y);
        L2 = (1.0f + fabs(l2x)) + fabs(l2y);
    }
    *pad = (fabs(a0) + (L1 * fabs(d1) + L2 * fabs(d2))) * 0x1p-16f;
    *lo = (fmin(fmin(a0, a1), a2) - spread) - *pad;
    *hi = (fmax(fmax(a0, a1), a2) + spread) + *pad;
    *flo = fmin(fmin(f0, f1), f2) - fspread;
    *fhi = fmax(fmax(f0, f1), f2) + fspread;
}

#endif
