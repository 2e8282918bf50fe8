/* Bitonic sort of 64-bit words (key_map(key) << 32 | input index): unique words, so the network
 * orders equal keys by index (stable). N2 words, a power of two and a multiple of the tile
 * (tile <= TILE, a power of two); padding words are all ones (after every real key).
 *
 * Stage k (k = 2, 4, ..., N2), step j (j = k/2, ..., 1): word i (bit j clear) meets word i + j;
 * ascending where (i & k) == 0, else descending.
 *   bitonic_local    the steps j < tile of stages k_first..k_last, one tile of words per
 *                    work-group in local memory (BWG work-items, tile / 2 / BWG pairs each; with
 *                    BWG = 1, for CPUs, one work-item walks each step's pairs in order, no barriers);
 *   bitonic_global_R R consecutive steps j, j/2, ..., j / 2^(R-1) (all >= tile) of one stage,
 *                    each work-item holding its 2^R words in registers.
 */
#include "common.cl"

/* Order the words a and b (lvalues in any address space): ascending if up. Branch-free
 * (min/max), so that compilers vectorize it across work-items or loop iterations. */
#define COMPARE_EXCHANGE(a, b, up)              \
    do {                                        \
        ulong lo_ = min((a), (b)), hi_ = max((a), (b)); \
        (a) = (up) ? lo_ : hi_;                 \
        (b) = (up) ? hi_ : lo_;                 \
    } while (0)

__kernel void bitonic_init(__global const uint *keys, uint n, uint n2, int kind, __global ulong *words)
{
    uint i = get_global_id(0);
    if (i < n2)
        words[i] = i < n ? ((ulong)key_map(keys[i], kind) << 32) | i : ~0ul;
}

__kernel __attribute__((reqd_work_group_size(BWG, 1, 1)))
void bitonic_local(__global ulong *words, uint tile, uint k_first, uint k_last)
{
    __local ulong t[TILE];
    uint lid = get_local_id(0);
    size_t base = (size_t)get_group_id(0) * tile;
    for (uint i = lid; i < tile; i += BWG)
        t[i] = words[base + i];
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint k = k_first;; k <<= 1) {
        for (uint j = min(k, tile) >> 1; j > 0; j >>= 1) {
#if BWG == 1
            /* one work-item: runs of j pairs with one direction, contiguous (vectorizable) */
            for (uint r = 0; r < tile; r += 2 * j) {
                bool up = ((base + r) & k) == 0;
                for (uint i = r; i < r + j; i++)
                    COMPARE_EXCHANGE(t[i], t[i + j], up);
            }
#else
            for (uint p = lid; p < tile / 2; p += BWG) {
                uint i = 2 * p - (p & (j - 1));
                COMPARE_EXCHANGE(t[i], t[i + j], ((base + i) & k) == 0);
            }
            barrier(CLK_LOCAL_MEM_FENCE);
#endif
        }
        if (k >= k_last) /* not k <= k_last in the loop test: k may reach 2^31 */
            break;
    }
    for (uint i = lid; i < tile; i += BWG)
        words[base + i] = t[i];
}

/* Work-item g owns the words base + m * s (m < 2^R, s = j >> (R-1)), base = g with R zero bits
 * inserted at bit log2(s). */
#define BITONIC_GLOBAL(R)                                                                  \
    __kernel void bitonic_global_##R(__global ulong *words, uint k, uint j)               \
    {                                                                                      \
        size_t g = get_global_id(0);                                                       \
        size_t s = j >> (R - 1);                                                           \
        size_t base = ((g & ~(s - 1)) << R) | (g & (s - 1));                               \
        ulong x[1 << R];                                                                   \
        for (uint m = 0; m < (1u << R); m++)                                               \
            x[m] = words[base + m * s];                                                    \
        bool up = (base & k) == 0;                                                         \
        for (uint d = 1u << (R - 1); d > 0; d >>= 1)                                       \
            for (uint m = 0; m < (1u << R); m++)                                           \
                if (!(m & d))                                                              \
                    COMPARE_EXCHANGE(x[m], x[m + d], up);                                \
        for (uint m = 0; m < (1u << R); m++)                                               \
            words[base + m * s] = x[m];                                                    \
    }

BITONIC_GLOBAL(1)
BITONIC_GLOBAL(2)
BITONIC_GLOBAL(3)
BITONIC_GLOBAL(4)
BITONIC_GLOBAL(5)

/* flags: 1 write keys, 2 gather values, 4 values are the input indices. */
__kernel void bitonic_output(__global const ulong *words, uint n, uint flags, int kind, __global const uint *keys,
                             __global const uint *values, __global uint *out_keys, __global uint *out_values)
{
    uint i = get_global_id(0);
    if (i >= n)
        return;
    ulong w = words[i];
    uint idx = (uint)w, m = (uint)(w >> 32);
    if (flags & 1u) /* key_unmap is exact except for the float patterns that map to +0 or NaN */
        out_keys[i] = kind == KEY_FLOAT && (m == 0x80000000u || m == 0xffffffffu) ? keys[idx] : key_unmap(m, kind);
    if (flags & 2u)
        out_values[i] = values[idx];
    else if (flags & 4u)
        out_values[i] = idx;
}
