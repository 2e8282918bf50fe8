/* Preview stage 3: per-tile compositing of the binned slabs, the light-space shadow pass, and
 * the block-outline overlay.
 *
 * One work-group per TILE x TILE tile, one work-item per pixel. The group walks its tile's run of
 * the (tile, depth)-sorted entries in batches of BATCH = TILE^2 slabs: each work-item loads one
 * slab of the batch and turns it into a record in local memory (the slab's local coordinates as
 * affine functions of the pixel, slab.cl; its pixel rect, tangent basis and colour), then every
 * work-item cuts its pixel's ray with each slab of the batch. A chord of optical depth tau
 * (slab.cl) covering the part cover of the pixel's footprint (its anti-aliased silhouette) has
 * opacity a = cover (1 - exp(-tau)); blending is front to back,
 *     C += T a c,   T *= (1 - a),
 * which equals back-to-front "over" in the reverse order; a pixel stops once T < t_min and the
 * group stops once all its pixels have (early termination). Sub-pixel slabs cost one rect test
 * per pixel of their tile. (No early return: PoCL 5 miscompiles a group-uniform return placed
 * before the barriers, letting pixels outside the image write.)
 *
 * Where a chord is shaded (docs/compositor.md): colour, tangent and the orientation overlay at
 * its shading point, the mean depth of absorption t_s = t_a + g (t_b - t_a) with
 * g = 1/tau - 1/(e^tau - 1) (uniform extinction along the chord); the light's transmittance at
 * the chord's entry t_a. The depth layer is where T reaches 1/2, interpolated inside the chord
 * (t_a - (t_b - t_a) log(1 + (1 / (2 T_before) - 1) / cover) / tau).
 *
 * Texture lookup: nearest texel, clamp to edge (clvox/types/profile.py): local (x, y) = (X, Y) / r in
 * [-1, 1]^2 -> column floor((x/2 + 1/2) W), row floor((y/2 + 1/2) H).
 *
 * Kajiya-Kay (SHADING 0). T is the unit fiber tangent in world space at the shading point:
 * T = normalize(n' + omega (X u - Y s)), the direction of the twisted fibers (slab_fiber_tangent,
 * slab.cl: paper eq. 1 in the limit of thin slabs, where it no longer depends on the spacing;
 * n' the slab's axis there, omega = twist per unit of Z). L is the unit vector
 * from the surface toward the light, E the unit vector from the surface toward the eye; both
 * point away from the surface. Then
 *     diffuse  = sin(T, L) = sqrt(1 - (T.L)^2)
 *     specular = max(0, sin(T, L) sin(T, E) - (T.L)(T.E))^p
 * the cosine of the angle between E and the cone of mirror directions around T (with the eye
 * direction taken from the eye to the surface instead, V = -E, the familiar form
 * (T.L)(T.V) + sin(T,L) sin(T,V) results). Both terms are even in T: fibers are lines.
 *     colour = albedo (ambient + kd I S diffuse) + ks I S specular
 * with I = light colour * intensity and S the light's transmittance from the shadow map.
 * SHADING 1 is the albedo alone (flat), SHADING 2 the tangent as colour |T|.
 *
 * Shadows (SHADOWS): a deep opacity map, the light seen by an orthographic camera and rendered
 * with the same slabs. Per light pixel z0 is the light depth where the first chord enters
 * (tau > 0) and L_k (k = 1..4) the optical depth in front of z0 + k delta: each chord adds
 * tau clamp((z0 + k delta - t_a) / (t_b - t_a), 0, 1), the part of it in front (uniform
 * extinction). A receiver at light depth z gets tau(z) by linear interpolation through (z0, 0),
 * (z0 + k delta, L_k), constant beyond z0 + 4 delta, and S = exp(-tau), bilinearly weighted over
 * the 4 light pixels around it.
 */
#include "common.cl"
#include "compositor/slab.cl"

#ifndef TILE
#define TILE 16
#endif
#define BATCH (TILE * TILE)
#define LIT_DEPTH 1.0f /* the light's first unit of optical depth into the cloth: its lit skin (header) */
#ifndef SHADING
#define SHADING 0
#endif

typedef struct {
    float4 ks_p_kd_tmin; /* specular weight, exponent, diffuse weight, early-termination transmittance */
    float4 to_light;     /* L (unit, toward the light), ambient */
    float4 light_rgb;    /* light colour * intensity */
    float4 background;   /* premultiplied RGBA */
} shade_params;

inline float3 kajiya_kay(float3 t, float3 l, float3 e, float3 albedo, float shadow, shade_params sp)
{
    float tl = dot(t, l), te = dot(t, e);
    float sin_tl = sqrt(fmax(0.0f, 1.0f - tl * tl));
    float sin_te = sqrt(fmax(0.0f, 1.0f - te * te));
    float cone = fmax(0.0f, sin_tl * sin_te - tl * te);
    float spec = cone > 0.0f ? pow(cone, sp.ks_p_kd_tmin.y) : 0.0f;
    float3 lit = sp.light_rgb.xyz * shadow;
    return albedo * (sp.to_light.w + sp.ks_p_kd_tmin.z * sin_tl * lit) + sp.ks_p_kd_tmin.x * spec * lit;
}

/* Optical depth of the deep opacity map texel t at light depth z. */
inline float layer_tau(__global const float *z0, __global const float4 *layers, int t, float z, float delta)
{
    float first = z0[t];
    if (!(z > first))
        return 0.0f;
    float d = (z - first) / delta;
    float4 a = layers[t];
    if (d >= 4.0f)
        return a.w;
    if (d >= 3.0f)
        return mix(a.z, a.w, d - 3.0f);
    if (d >= 2.0f)
        return mix(a.y, a.z, d - 2.0f);
    if (d >= 1.0f)
        return mix(a.x, a.y, d - 1.0f);
    return a.x * d;
}

/* The light's optical depth at world point p: bilinear over the 4 light pixels around it. */
inline float shadow_depth(float3 p, __constant const float4 *lmap, __global const float *z0,
                          __global const float4 *layers, int size, float delta)
{
    float lx = dot(lmap[0].xyz, p) + lmap[0].w - 0.5f;
    float ly = dot(lmap[1].xyz, p) + lmap[1].w - 0.5f;
    float lz = dot(lmap[2].xyz, p) + lmap[2].w;
    float fx = floor(lx), fy = floor(ly);
    float wx = lx - fx, wy = ly - fy;
    int ix = (int)clamp(fx, -1.0f, (float)size), iy = (int)clamp(fy, -1.0f, (float)size);
    int x0 = clamp(ix, 0, size - 1), x1 = clamp(ix + 1, 0, size - 1);
    int y0 = clamp(iy, 0, size - 1), y1 = clamp(iy + 1, 0, size - 1);
    float t00 = layer_tau(z0, layers, y0 * size + x0, lz, delta), t10 = layer_tau(z0, layers, y0 * size + x1, lz, delta);
    float t01 = layer_tau(z0, layers, y1 * size + x0, lz, delta), t11 = layer_tau(z0, layers, y1 * size + x1, lz, delta);
    return mix(mix(t00, t10, wx), mix(t01, t11, wx), wy);
}

/* (1 - exp(-x)) / x */
inline float one_minus_exp_ratio(float x) { return fabs(x) < 1e-3f ? 1.0f - 0.5f * x : -expm1(-x) / x; }

/* Integral over u in [u0, u1] of tau exp(-tau u) exp(-(a0 + (u - u0) g)). */
inline float shaded_part(float tau, float u0, float u1, float a0, float g)
{
    return tau * exp(-tau * u0 - a0) * (u1 - u0) * one_minus_exp_ratio((tau + g) * (u1 - u0));
}

/* The light a chord scatters, per unit of its opacity a: the mean of the light's transmittance
 * exp(-max(0, tau_l(u) - LIT_DEPTH)) over the chord (u in [0, 1]) weighted by the absorption
 * along it, tau exp(-tau u), for a light optical depth tau_l going linearly from ta at the entry
 * to tb at the exit (exact). */
inline float chord_light(float ta, float tb, float tau, float a)
{
    float lo = ta - LIT_DEPTH, hi = tb - LIT_DEPTH, g = hi - lo;
    float f;
    if (lo <= 0.0f && hi <= 0.0f)
        return 1.0f;
    if (lo >= 0.0f && hi >= 0.0f) {
        f = shaded_part(tau, 0.0f, 1.0f, lo, g);
    } else {
        float u = -lo / g; /* where the light's optical depth crosses LIT_DEPTH */
        if (lo < 0.0f)
            f = -expm1(-tau * u) + shaded_part(tau, u, 1.0f, 0.0f, g);
        else
            f = shaded_part(tau, 0.0f, u, lo, g) + exp(-tau * u) - exp(-tau);
    }
    return clamp(f / a, 0.0f, 1.0f);
}

/* Nearest texel of the profile at local (x, y) in [-1, 1]^2 (clamp to edge). */
inline float4 profile_texel(__global const float4 *tex, int tw, int th, float x, float y)
{
    int col = clamp((int)floor((x * 0.5f + 0.5f) * (float)tw), 0, tw - 1);
    int row = clamp((int)floor((y * 0.5f + 0.5f) * (float)th), 0, th - 1);
    return tex[row * tw + col];
}

/* Slot "slot" of a tile's batch in local memory: the slab record of slice id (slab.cl; the
 * slices that reach a batch have passed slab_ok in project_slices, which wrote their planes) and
 * its pixel rect. */
inline void load_batch_entry(const ray_map *m, __global const float *centers, __global const float *frames,
                             __global const float *radius, __global const float *spacing,
                             __global const float *alpha, __global const float4 *near_planes,
                             __global const float *far_z, __global const int4 *rects, int id, int slot, __local float4 *l_rec,
                             __local int4 *l_rect)
{
    float3 c = load3(centers, id);
    float3 s = frame_row(frames, id, 0), u = frame_row(frames, id, 1), n = frame_row(frames, id, 2);
    float r = radius[id], d = spacing[id];
    float4 rec[SLAB_RECORD];
    slab_record(m, c, s, u, n, r, d, alpha[id], far_z[id], near_planes[id], rec);
    for (int k = 0; k < SLAB_RECORD; ++k)
        l_rec[SLAB_RECORD * slot + k] = rec[k];
    l_rect[slot] = rects[id];
}

inline int in_rect(__local const int4 *l_rect, int j, int ix, int iy)
{
    int4 rc = l_rect[j];
    return ix >= rc.x && ix <= rc.z && iy >= rc.y && iy <= rc.w;
}

/* This work-item's pixel of its group's tile: lid its slot in the batch (0 .. BATCH-1), [first,
 * end) the tile's run of the sorted entries, (ix, iy) the pixel in image pixels (the group's row
 * of tiles counted from the band's first, band_y0), (px, py) its centre; width x height the image
 * in pixels. */
typedef struct {
    int lid, first, end, width, height, ix, iy;
    float px, py;
} tile_pixel;

inline tile_pixel load_tile_pixel(const ray_map *m, __global const int *ranges, int band_y0, int tiles_x)
{
    tile_pixel t;
    int lx = get_local_id(0), ly = get_local_id(1);
    int tile = get_group_id(1) * tiles_x + get_group_id(0);
    t.lid = ly * TILE + lx;
    t.first = ranges[2 * tile];
    t.end = ranges[2 * tile + 1];
    t.width = (int)m->width;
    t.height = (int)m->height;
    t.ix = get_group_id(0) * TILE + lx;
    t.iy = (band_y0 + get_group_id(1)) * TILE + ly;
    t.px = (float)t.ix + 0.5f;
    t.py = (float)t.iy + 0.5f;
    return t;
}

__kernel __attribute__((reqd_work_group_size(TILE, TILE, 1)))
void composite_tiles(__global const float *centers, __global const float *frames, __global const float *radius,
                     __global const float *alpha, __global const float *spacing, __global const int *yarn,
                     __global const float4 *near_planes, __global const float *far_z,
                     __global const float *yarn_color, __global const float4 *tex, int tex_w, int tex_h,
                     __global const float *chord_table, int4 table_shape, float kappa,
                     __constant const float4 *cam, __global const int4 *rects, __global const int *tile_values,
                     __global const int *ranges, int band_y0, int tiles_x, float4 sp_ks_p_kd_tmin, float4 sp_to_light,
                     float4 sp_light_rgb, float4 sp_background,
                     __constant const float4 *lmap, __global const float *shadow_z0,
                     __global const float4 *shadow_layers, int shadow_size, float shadow_delta,
                     __global const int *page_table, int4 coarse, float4 grid_origin_h, int4 grid_shape,
                     int block_shift, __global const uchar4 *voxel_rgb,
                     __global float4 *out_rgba, __global float *out_depth, __global float *out_coverage,
                     __global float4 *out_albedo, __global float *out_shadow)
{
    __local float4 l_rec[SLAB_RECORD * BATCH];
    __local float4 l_s[BATCH], l_u[BATCH], l_n[BATCH]; /* frame rows; w: the yarn's colour */
    __local int4 l_rect[BATCH];
    __local int n_done;

    shade_params sp = {sp_ks_p_kd_tmin, sp_to_light, sp_light_rgb, sp_background};
    ray_map m = load_camera(cam);
    tile_pixel tp = load_tile_pixel(&m, ranges, band_y0, tiles_x);
    int lid = tp.lid, first = tp.first, end = tp.end, width = tp.width, height = tp.height, ix = tp.ix, iy = tp.iy;
    float px = tp.px, py = tp.py;
    int inside = ix < width && iy < height;
    float3 ro = ray_origin(&m, px, py), rd = ray_direction(&m, px, py);
    float3 e = m.ortho ? -m.fwd : -normalize(rd);
    float3 l = sp.to_light.xyz;
    float tmin = sp.ks_p_kd_tmin.w;

    float3 acc = (float3)(0.0f), acc_albedo = (float3)(0.0f);
    float acc_shadow = 0.0f, trans = 1.0f, depth = INFINITY;
    int done = !inside;
    if (lid == 0)
        n_done = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (done)
        atomic_inc(&n_done);

    for (int b = first; b < end; b += BATCH) {
        barrier(CLK_LOCAL_MEM_FENCE);
        if (n_done == BATCH) /* read between two barriers: uniform across the group */
            break;
        int k = b + lid;
        if (k < end) {
            int id = tile_values[k];
            load_batch_entry(&m, centers, frames, radius, spacing, alpha, near_planes, far_z, rects, id, lid, l_rec,
                             l_rect);
            float3 rgb = vload3(yarn[id], yarn_color);
            l_s[lid] = (float4)(frame_row(frames, id, 0), rgb.x);
            l_u[lid] = (float4)(frame_row(frames, id, 1), rgb.y);
            l_n[lid] = (float4)(frame_row(frames, id, 2), rgb.z);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        int count = min(BATCH, end - b);
        for (int j = 0; j < count && !done; ++j) {
            chord ch;
            if (!in_rect(l_rect, j, ix, iy) ||
                !slab_chord(l_rec + SLAB_RECORD * j, px, py, m.near, m.far, chord_table, table_shape, kappa, 1, &ch))
                continue;
            float a_chord = -expm1(-ch.tau), a = ch.cover * a_chord;
            float ts = ch.t_a + absorption_fraction(ch.tau, a_chord) * (ch.t_b - ch.t_a);
            float2 pp = chord_profile_point(&ch, ts);
            float4 texel = profile_texel(tex, tex_w, tex_h, pp.x, pp.y);
            float4 fs = l_s[j], fu = l_u[j], fn = l_n[j];
            float3 albedo = texel.xyz * (float3)(fs.w, fu.w, fn.w);
            float3 p = ro + ts * rd;
#ifdef OVERLAY_ORIENTATION
            {
                float3 g = (p - grid_origin_h.xyz) / grid_origin_h.w;
                int3 v = convert_int3_rtn(g);
                int mask = (1 << block_shift) - 1;
                float3 over = albedo * 0.25f;
                if (all(v >= (int3)(0)) && v.x < grid_shape.x && v.y < grid_shape.y && v.z < grid_shape.z) {
                    int3 cc = v >> block_shift;
                    int page = page_table[(cc.z * coarse.y + cc.y) * coarse.x + cc.x];
                    if (page >= 0) {
                        int bs = 1 << block_shift;
                        int3 o = v & mask;
                        uchar4 q = voxel_rgb[(((size_t)page * bs + o.z) * bs + o.y) * bs + o.x];
                        if (q.w)
                            over = convert_float3(q.xyz) / 255.0f;
                    }
                }
                albedo = over;
            }
#endif
            float shadow = 1.0f;
#ifdef SHADOWS
            shadow = chord_light(shadow_depth(ro + ch.t_a * rd, lmap, shadow_z0, shadow_layers, shadow_size, shadow_delta),
                                 shadow_depth(ro + ch.t_b * rd, lmap, shadow_z0, shadow_layers, shadow_size, shadow_delta),
                                 ch.tau, a_chord);
#endif
            float3 t = slab_fiber_tangent(l_rec + SLAB_RECORD * j, &ch, ts, fs.xyz, fu.xyz, fn.xyz);
#if SHADING == 0
            float3 col = kajiya_kay(t, l, e, albedo, shadow, sp);
#elif SHADING == 1
            float3 col = albedo;
#else
            float3 col = fabs(t);
#endif
            float w = trans * a;
            acc += w * col;
            acc_albedo += w * albedo;
            acc_shadow += w * shadow;
            float after = trans * (1.0f - a);
            if (isinf(depth) && after <= 0.5f)
                depth = ch.t_a - (ch.t_b - ch.t_a) * log1p((0.5f / trans - 1.0f) / ch.cover) / ch.tau;
            trans = after;
            if (trans < tmin) {
                done = 1;
                atomic_inc(&n_done);
            }
        }
    }
    if (inside) {
        int o = iy * width + ix;
        float4 bg = sp.background;
        out_rgba[o] = (float4)(acc + trans * bg.xyz, 1.0f - trans + trans * bg.w);
        out_depth[o] = depth;
        out_coverage[o] = 1.0f - trans;
#ifdef AOVS
        out_albedo[o] = (float4)(acc_albedo, 1.0f - trans);
        out_shadow[o] = acc_shadow;
#endif
    }
}

/* The deep opacity map: per light pixel (an orthographic light camera) z0 and the four layer
 * sums L_k (see the header). Two walks over the tile's entries: first z0, then the sums. */
__kernel __attribute__((reqd_work_group_size(TILE, TILE, 1)))
void shadow_tiles(__global const float *centers, __global const float *frames, __global const float *radius,
                  __global const float *alpha, __global const float *spacing,
                  __global const float4 *near_planes, __global const float *far_z,
                  __global const float *chord_table, int4 table_shape, float kappa,
                  __constant const float4 *cam, __global const int4 *rects, __global const int *tile_values,
                  __global const int *ranges, int band_y0, int tiles_x, float delta, __global float *out_z0,
                  __global float4 *out_layers)
{
    __local float4 l_rec[SLAB_RECORD * BATCH];
    __local int4 l_rect[BATCH];

    ray_map m = load_camera(cam);
    tile_pixel tp = load_tile_pixel(&m, ranges, band_y0, tiles_x);
    int lid = tp.lid, first = tp.first, end = tp.end, width = tp.width, height = tp.height, ix = tp.ix, iy = tp.iy;
    float px = tp.px, py = tp.py;
    float z0 = INFINITY;
    float4 sums = (float4)(0.0f);
    for (int pass = 0; pass < 2 && first < end; ++pass) {
        float4 bound = z0 + delta * (float4)(1.0f, 2.0f, 3.0f, 4.0f);
        for (int b = first; b < end; b += BATCH) {
            barrier(CLK_LOCAL_MEM_FENCE);
            int k = b + lid;
            if (k < end)
                load_batch_entry(&m, centers, frames, radius, spacing, alpha, near_planes, far_z, rects,
                                 tile_values[k], lid, l_rec, l_rect);
            barrier(CLK_LOCAL_MEM_FENCE);
            int count = min(BATCH, end - b);
            for (int j = 0; j < count; ++j) {
                chord ch;
                if (!in_rect(l_rect, j, ix, iy) ||
                    !slab_chord(l_rec + SLAB_RECORD * j, px, py, m.near, m.far, chord_table, table_shape, kappa, 0,
                                &ch))
                    continue;
                if (pass == 0)
                    z0 = fmin(z0, ch.t_a);
                else
                    sums += ch.tau * clamp((bound - ch.t_a) / (ch.t_b - ch.t_a), 0.0f, 1.0f);
            }
        }
    }
    if (ix < width && iy < height) {
        out_z0[iy * width + ix] = z0;
        out_layers[iy * width + ix] = sums;
    }
}

/* Block outlines: one work-item per edge (world endpoints a, b), stepped every half pixel; a
 * pixel gets 2 where the edge is in front of the image's depth (+ tolerance), else 1
 * (atomic_max, so the result does not depend on the order of the edges). */
__kernel void draw_edges(__global const float *ends, int n_edges, __constant const float4 *cam,
                         __global const float *image_depth, float tolerance, __global int *mask)
{
    int i = get_global_id(0);
    if (i >= n_edges)
        return;
    ray_map m = load_camera(cam);
    float3 a = to_view(&m, load3(ends, 2 * i)), b = to_view(&m, load3(ends, 2 * i + 1));
    if (!m.ortho) {
        if (a.z < m.near && b.z < m.near)
            return;
        if (a.z < m.near)
            a = b + (a - b) * ((b.z - m.near) / (b.z - a.z));
        else if (b.z < m.near)
            b = a + (b - a) * ((a.z - m.near) / (a.z - b.z));
        a.z = fmax(a.z, m.near);
        b.z = fmax(b.z, m.near);
    }
    float2 pa = view_to_pixel(&m, a), pb = view_to_pixel(&m, b);
    float2 lim = (float2)(m.width, m.height);
    /* clip the screen segment to the image (parametric, Liang-Barsky) */
    float t0 = 0.0f, t1 = 1.0f;
    float2 d = pb - pa;
    for (int ax = 0; ax < 2; ++ax) {
        float p0 = ax ? pa.y : pa.x, dd = ax ? d.y : d.x, hi = ax ? lim.y : lim.x;
        if (fabs(dd) < 1e-12f) {
            if (p0 < 0.0f || p0 > hi)
                return;
            continue;
        }
        float ta = (0.0f - p0) / dd, tb = (hi - p0) / dd;
        t0 = fmax(t0, fmin(ta, tb));
        t1 = fmin(t1, fmax(ta, tb));
    }
    if (t0 > t1)
        return;
    int steps = (int)ceil(2.0f * length(d) * (t1 - t0)) + 1;
    int width = (int)m.width, height = (int)m.height;
    for (int s = 0; s <= steps; ++s) {
        float t = t0 + (t1 - t0) * (float)s / (float)steps;
        float2 p = pa + t * d;
        int x = (int)floor(p.x), y = (int)floor(p.y);
        if (x < 0 || y < 0 || x >= width || y >= height)
            continue;
        float z = m.ortho ? mix(a.z, b.z, t) : 1.0f / mix(1.0f / a.z, 1.0f / b.z, t);
        int code = z <= image_depth[y * width + x] + tolerance ? 2 : 1;
        atomic_max(&mask[y * width + x], code);
    }
}
