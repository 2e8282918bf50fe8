// GL build, fragment stage: each fragment maps its world position into the page-table grid and
// composes the slice's texel into the block pool with atomics (paper sections 3.3-3.5, Fig. 6).
//
// Per fragment, as kernels/voxelizer/rasterize.cl does: voxel = floor((world - origin) / h), dropped outside
// the grid; texel = nearest (clamp to edge, row 0 at v = 0), dropped when its density is <= 0;
// block = page table (-1: not allocated, counted as lost); albedo = texel albedo * yarn colour;
// fiber direction = frame^T * fiber_direction_local(texel centre, alpha, spacing) (paper eq. 1).
// Composition: hits += 1; density "coverage" (fixed-point sum of the density times the coverage
// weight, the covered samples (bitCount(gl_SampleMaskIn[0]): one with per-sample shading) and the
// bend weight max(1 - bend . (world - center), 0), at most 1: rasterize.cl's rule), "last" (an
// atomic exchange, the last one wins: GL does not order the side effects of fragments, so the
// survivor is the rasterizer's choice; an atomic because on NVIDIA the runs that stored it with
// imageStore, the only image stores, failed while its image atomics work), "max" (atomicMax of the
// float bits, all positive) or "mean" (fixed-point sum); albedo and the second moments w w^T as
// fixed-point sums, value * fix_scale rounded to nearest even, off-diagonal moments as two's
// complement.
//
// Layouts (LAYOUT_BINDLESS): 0 = a coarse integer 3D texture of block indices plus one SSBO per
// channel (hits, density, albedo r g b, moments xx yy zz xy xz yz), voxel v of block b at
// b * B^3 + (k * B + j) * B + i, bound chunk by chunk (blocks block_first + [0, block_count));
// 1 = the paper's: one r32ui 3D image per block, of size B x B x (11 B), channel c at depth
// c * B + k, its bindless handle in an SSBO indexed by block.
#version 430
#if LAYOUT_BINDLESS
#extension GL_ARB_bindless_texture : require
#endif

INTERPOLATION in vec3 world;
INTERPOLATION in vec2 texcoord;
flat in vec3 f_side;
flat in vec3 f_up;
flat in vec3 f_fwd;
flat in vec4 f_params;  // radius, cos(alpha), sin(alpha), spacing
flat in vec3 f_color;
flat in vec3 f_center;
flat in vec4 f_cover;  // curvature vector, coverage weight

uniform vec3 origin;
uniform float inv_h;       // 1 / voxel_size
uniform ivec3 shape;       // grid voxels (nx, ny, nz)
uniform int bshift;        // log2(block size)
uniform vec2 tex_size;     // profile (W, H) texels
uniform vec2 tex_step;     // (2 / W, 2 / H)
uniform float fix_scale;   // 2^bits
uniform int block_first;   // the pool chunk this draw composes into: blocks [first, first + count)
uniform int block_count;
uniform int counting;      // count fragments (in the first chunk's draw only)
uniform int single_sample; // msaa 1: a framebuffer without samples, one covered sample per fragment

layout(binding = 0) uniform sampler2D tex_density;
layout(binding = 1) uniform sampler2D tex_albedo;

layout(std430, binding = 11) buffer Counters { uint counters[]; };  // 32 slots x (fragments, lost, -, -)

#if LAYOUT_BINDLESS
// Three spellings of "the image of block b" (GLSL compilers differ in what they accept for
// bindless images); the host uses the first that compiles (BINDLESS_VARIANT 0, 1, 2). 0, the
// images as members of the handle buffer, is the one glslang accepts.
#if BINDLESS_VARIANT == 0
layout(std430, binding = 0) readonly buffer BlockImages { layout(r32ui) uimage3D block_image[]; };
#define BLOCK_IMAGE(b) block_image[b]
#else
layout(std430, binding = 0) readonly buffer BlockHandles { uvec2 block_handle[]; };
#if BINDLESS_VARIANT == 1
layout(r32ui) uimage3D block_image(int b) { return layout(r32ui) uimage3D(block_handle[b]); }
#define BLOCK_IMAGE(b) block_image(b)
#else
#define BLOCK_IMAGE(b) layout(r32ui) uimage3D(block_handle[b])
#endif
#endif
uniform isampler3D page_table;  // texture unit 2
#define ADD(ch, value) imageAtomicAdd(BLOCK_IMAGE(blk), ivec3(o.x, o.y, (ch) * B + o.z), (value))
#define MAX(ch, value) imageAtomicMax(BLOCK_IMAGE(blk), ivec3(o.x, o.y, (ch) * B + o.z), (value))
#define EXCHANGE(ch, value) imageAtomicExchange(BLOCK_IMAGE(blk), ivec3(o.x, o.y, (ch) * B + o.z), (value))
#else
layout(std430, binding = 0) buffer Hits { uint hits[]; };
layout(std430, binding = 1) buffer Density { uint density[]; };
layout(std430, binding = 2) buffer AlbedoR { uint albedo_r[]; };
layout(std430, binding = 3) buffer AlbedoG { uint albedo_g[]; };
layout(std430, binding = 4) buffer AlbedoB { uint albedo_b[]; };
layout(std430, binding = 5) buffer MomXX { uint m_xx[]; };
layout(std430, binding = 6) buffer MomYY { uint m_yy[]; };
layout(std430, binding = 7) buffer MomZZ { uint m_zz[]; };
layout(std430, binding = 8) buffer MomXY { uint m_xy[]; };
layout(std430, binding = 9) buffer MomXZ { uint m_xz[]; };
layout(std430, binding = 10) buffer MomYZ { uint m_yz[]; };
uniform isampler3D page_table;  // texture unit 2
#endif

uint fixed_u(float v) { return uint(roundEven(v * fix_scale)); }
uint fixed_s(float v) { return uint(int(roundEven(v * fix_scale))); }

void main()
{
    uint slot = uint(gl_FragCoord.x) & 31u;
    if (counting != 0)
        atomicAdd(counters[4u * slot], 1u);
    precise vec3 g = (world - origin) * inv_h;
    vec3 f = floor(g);
    if (any(lessThan(f, vec3(0.0))) || any(greaterThanEqual(f, vec3(shape))))
        return;
    precise float col = min(max(floor(texcoord.x * tex_size.x), 0.0), tex_size.x - 1.0);
    precise float row = min(max(floor(texcoord.y * tex_size.y), 0.0), tex_size.y - 1.0);
    ivec2 texel = ivec2(col, row);
    float dens = texelFetch(tex_density, texel, 0).r;
    if (!(dens > 0.0))
        return;
    ivec3 vi = ivec3(f);
    int blk = texelFetch(page_table, vi >> bshift, 0).r;
    if (blk < 0) {
        if (counting != 0)
            atomicAdd(counters[4u * slot + 1u], 1u);
        return;
    }
    blk -= block_first;
    if (uint(blk) >= uint(block_count))
        return;
    precise vec3 alb = texelFetch(tex_albedo, texel, 0).rgb * f_color;
    float r = f_params.x, c = f_params.y, s = f_params.z, dz = f_params.w;
    precise float x = ((col + 0.5) * tex_step.x - 1.0) * r;
    precise float y = ((row + 0.5) * tex_step.y - 1.0) * r;
    precise float dx = (1.0 - c) * x - s * y;
    precise float dy = s * x + (1.0 - c) * y;
    precise float len2 = (dx * dx + dy * dy) + dz * dz;
    precise vec3 wl = vec3(dx, dy, dz) / sqrt(len2);
    precise vec3 w = (f_side * wl.x + f_up * wl.y) + f_fwd * wl.z;
    uint a_r = fixed_u(alb.r), a_g = fixed_u(alb.g), a_b = fixed_u(alb.b);
    uint mxx = fixed_u(w.x * w.x), myy = fixed_u(w.y * w.y), mzz = fixed_u(w.z * w.z);
    uint mxy = fixed_s(w.x * w.y), mxz = fixed_s(w.x * w.z), myz = fixed_s(w.y * w.z);
#if DENSITY_MODE == 3
    precise float covered = single_sample != 0 ? 1.0 : float(bitCount(gl_SampleMaskIn[0]));
    precise vec3 u = world - f_center;
    precise float thin = max(1.0 - ((f_cover.x * u.x + f_cover.y * u.y) + f_cover.z * u.z), 0.0);
    uint share = fixed_u(min(dens * ((f_cover.w * covered) * thin), 1.0));
#endif
    int bmask = (1 << bshift) - 1;
    ivec3 o = vi & bmask;
#if LAYOUT_BINDLESS
    int B = 1 << bshift;
    ADD(0, 1u);
#if DENSITY_MODE == 0
    EXCHANGE(1, floatBitsToUint(dens));
#elif DENSITY_MODE == 1
    MAX(1, floatBitsToUint(dens));
#elif DENSITY_MODE == 2
    ADD(1, fixed_u(dens));
#else
    ADD(1, share);
#endif
    ADD(2, a_r); ADD(3, a_g); ADD(4, a_b);
    ADD(5, mxx); ADD(6, myy); ADD(7, mzz); ADD(8, mxy); ADD(9, mxz); ADD(10, myz);
#else
    uint v = (uint(blk) << (3 * bshift)) + (uint((o.z << (2 * bshift)) + (o.y << bshift) + o.x));
    atomicAdd(hits[v], 1u);
#if DENSITY_MODE == 0
    atomicExchange(density[v], floatBitsToUint(dens));
#elif DENSITY_MODE == 1
    atomicMax(density[v], floatBitsToUint(dens));
#elif DENSITY_MODE == 2
    atomicAdd(density[v], fixed_u(dens));
#else
    atomicAdd(density[v], share);
#endif
    atomicAdd(albedo_r[v], a_r); atomicAdd(albedo_g[v], a_g); atomicAdd(albedo_b[v], a_b);
    atomicAdd(m_xx[v], mxx); atomicAdd(m_yy[v], myy); atomicAdd(m_zz[v], mzz);
    atomicAdd(m_xy[v], mxy); atomicAdd(m_xz[v], mxz); atomicAdd(m_yz[v], myz);
#endif
}
