// GL build, vertex stage: one slice quad per instance, projected orthographically onto the raster
// of one pass axis (paper section 3.4; the rules are those of docs/rasterization.md).
//
// Corners: local (X, Y) = r * corner with corner in {(-1,-1), (1,-1), (1,1), (-1,1)} (c0..c3), world
// = (center + X side) + Y up, computed as kernels/voxelizer/slice_raster.cl does so that the corners agree bit
// for bit. Window coordinate = (world - origin) * inv_pix along the raster axes (u, v); the
// viewport is (-V/2, -V/2, V, V) with V a power of two, so the viewport transform
// window = ndc * V/2 + 0 gives back exactly the window coordinate written here (minus the tile's
// origin, an integer, which subtracts exactly). Depth is 0: no depth test, no depth clipping.
// density="coverage": the slice's coverage weight in this pass, as rasterize.cl's coverage_weight
// computes it, and its curvature vector (from the host, voxelizer/common.py slice_curvature) go
// to the fragment stage.
#version 430

layout(location = 0) in vec2 corner;
layout(location = 1) in vec3 center;
layout(location = 2) in vec3 side;
layout(location = 3) in vec3 up;
layout(location = 4) in vec3 fwd;
layout(location = 5) in vec4 params;  // radius, cos(alpha), sin(alpha), spacing (world units, radians)
layout(location = 6) in vec3 color;
layout(location = 7) in vec3 bend;    // curvature vector dT/ds (world units^-1)

uniform ivec2 plane;       // raster axes (u, v) of the pass axis
uniform vec3 origin;       // grid origin (world)
uniform float inv_pix;     // raster_scale / voxel_size
uniform vec2 tile_origin;  // window coordinates of the current tile's lower left corner (pixels)
uniform float ndc_scale;   // 2 / V
uniform int axis;          // the pass axis (0 x, 1 y, 2 z)
uniform int pass_mask;     // the pass axes every slice is drawn in, as bits; 0: this pass alone ("dominant")
uniform float inv_h;       // 1 / voxel_size
uniform float cov_unit;    // 1 / (msaa * raster_scale^2)

INTERPOLATION out vec3 world;
INTERPOLATION out vec2 texcoord;
flat out vec3 f_side;
flat out vec3 f_up;
flat out vec3 f_fwd;
flat out vec4 f_params;
flat out vec3 f_color;
flat out vec3 f_center;
flat out vec4 f_cover;  // curvature vector, coverage weight

void main()
{
    float r = params.x;
    precise vec3 su = r * side;
    precise vec3 uu = r * up;
    precise vec3 c = (center + corner.x * su) + corner.y * uu;
    precise vec2 win = vec2((c[plane.x] - origin[plane.x]) * inv_pix, (c[plane.y] - origin[plane.y]) * inv_pix);
    precise vec2 local_win = win - tile_origin;
    gl_Position = vec4(local_win * ndc_scale, 0.0, 1.0);
    world = c;
    texcoord = corner * 0.5 + 0.5;
    f_side = side;
    f_up = up;
    f_fwd = fwd;
    f_params = params;
    f_color = color;
    int mask = pass_mask != 0 ? pass_mask : 1 << axis;
    precise float sum = 0.0;
    for (int a = 0; a < 3; ++a)
        if ((mask & (1 << a)) != 0)
            sum += fwd[a] * fwd[a];
    precise float weight = sum > 0.0 ? (((params.w * inv_h) * abs(fwd[axis])) / sum) * cov_unit : 0.0;
    f_center = center;
    f_cover = vec4(bend, weight);
}
