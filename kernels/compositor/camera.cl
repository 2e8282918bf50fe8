/* Cameras on the device, shared by projection, compositing and ray casting.
 *
 * Camera buffer (5 float4, written by clvox.types.camera.camera_vectors, clvox/types/camera.py conventions):
 *   cam[0] = (eye, ortho)        ortho: 0 perspective, 1 orthographic
 *   cam[1] = (right, sx)         sx: tan(fov/2) * aspect (perspective) or half window width (ortho)
 *   cam[2] = (up, sy)            sy: tan(fov/2) or half window height (ortho)
 *   cam[3] = (forward, near)
 *   cam[4] = (width, height, far, 0)
 * Pixel coordinates are continuous (col, row) with row 0 at the top; pixel (i, j) has its centre
 * at (i + 1/2, j + 1/2). The ray through pixel point (px, py) is O(px, py) + z D(px, py) with
 * dot(D, forward) = 1, so z is the view depth along forward (world units). O and D are affine in
 * (px, py): a perspective camera has O = eye, an orthographic one D = forward.
 */
#ifndef CLVOX_CAMERA_CL
#define CLVOX_CAMERA_CL

typedef struct {
    float3 o0, ox, oy; /* ray origin O = o0 + px ox + py oy */
    float3 d0, dx, dy; /* ray direction D = d0 + px dx + py dy, dot(D, forward) = 1 */
    float3 eye, right, up, fwd;
    float sx, sy, near, far, width, height;
    int ortho;
} ray_map;

inline ray_map load_camera(__constant const float4 *cam)
{
    ray_map m;
    m.eye = cam[0].xyz;
    m.ortho = cam[0].w != 0.0f;
    m.right = cam[1].xyz;
    m.sx = cam[1].w;
    m.up = cam[2].xyz;
    m.sy = cam[2].w;
    m.fwd = cam[3].xyz;
    m.near = cam[3].w;
    m.width = cam[4].x;
    m.height = cam[4].y;
    m.far = cam[4].z;
    /* ndc_x = 2 px / W - 1, ndc_y = 1 - 2 py / H; offset = ndc_x sx right + ndc_y sy up */
    float3 base = m.up * m.sy - m.right * m.sx;
    float3 step_x = m.right * (2.0f * m.sx / m.width);
    float3 step_y = m.up * (-2.0f * m.sy / m.height);
    if (m.ortho) {
        m.o0 = m.eye + base;
        m.ox = step_x;
        m.oy = step_y;
        m.d0 = m.fwd;
        m.dx = (float3)(0.0f);
        m.dy = (float3)(0.0f);
    } else {
        m.o0 = m.eye;
        m.ox = (float3)(0.0f);
        m.oy = (float3)(0.0f);
        m.d0 = m.fwd + base;
        m.dx = step_x;
        m.dy = step_y;
    }
    return m;
}

inline float3 ray_origin(const ray_map *m, float px, float py) { return m->o0 + px * m->ox + py * m->oy; }
inline float3 ray_direction(const ray_map *m, float px, float py) { return m->d0 + px * m->dx + py * m->dy; }

/* View-space (x, y, z) of a world point: z along forward. */
inline float3 to_view(const ray_map *m, float3 p)
{
    float3 d = p - m->eye;
    return (float3)(dot(d, m->right), dot(d, m->up), dot(d, m->fwd));
}

/* Continuous pixel coordinates of a view-space point (perspective: z > 0). */
inline float2 view_to_pixel(const ray_map *m, float3 v)
{
    float inv = m->ortho ? 1.0f : 1.0f / v.z;
    float nx = v.x * inv / m->sx, ny = v.y * inv / m->sy;
    return (float2)((nx + 1.0f) * 0.5f * m->width, (1.0f - ny) * 0.5f * m->height);
}

/* An affine function of the pixel position: h.x px + h.y py + h.z. */
inline float affine2(float3 h, float px, float py) { return fma(h.x, px, fma(h.y, py, h.z)); }

/* Map a continuous bounding box in pixels to the inclusive range of pixel centres it holds,
 * clipped to the image: (x0, y0, x1, y1), empty when x0 > x1 or y0 > y1. A small margin keeps
 * the range conservative against rounding. */
inline int4 pixel_range(float2 lo, float2 hi, int width, int height)
{
    const float margin = 1.0f / 64.0f;
    lo = clamp(lo, (float2)(-2.0f), (float2)((float)width + 2.0f, (float)height + 2.0f));
    hi = clamp(hi, (float2)(-2.0f), (float2)((float)width + 2.0f, (float)height + 2.0f));
    int x0 = max(0, (int)ceil(lo.x - 0.5f - margin));
    int y0 = max(0, (int)ceil(lo.y - 0.5f - margin));
    int x1 = min(width - 1, (int)floor(hi.x - 0.5f + margin));
    int y1 = min(height - 1, (int)floor(hi.y - 0.5f + margin));
    return (int4)(x0, y0, x1, y1);
}

#endif
