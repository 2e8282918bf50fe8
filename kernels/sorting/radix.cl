/* LSD radix sort of 32-bit keys (with optional 32-bit values), DIGIT_BITS-bit digits (8 on GPUs;
 * on CPUs 11 from 512K keys, else 8), reduce-then-scan.
 *
 * A pass sorts by digit = (key >> shift) & dmask, stably, over blocks of consecutive elements:
 *   reduce   per block, the count of each digit              -> counts[digit * nb + block]
 *   scan     the counts in this digit-major order, scanned  -> counts = global offsets
 *   scatter  per block, each element to offset[digit] + its stable rank in the block.
 * Before the passes a histogram kernel looks at every key once; the host reads a few numbers back
 * from it to skip passes whose digit is the same for every key. No work-group waits for another:
 * the kernels of a pass are ordered by the queue alone.
 *
 * Two builds of the same algorithm, chosen by the host per device:
 *   SERIAL=1 (CPU devices): a work-group is one work-item that walks its block (2^tile_shift
 *     elements, at most BLOCKS blocks) in order; the rank is a running per-digit counter, so the
 *     scatter is stable by construction and has no barriers (PoCL runs a work-group as loops over
 *     work-items; barriers cost context saves). The reduce step is folded into other passes:
 *     radix_histogram_blocks writes the first pass's block counts (and the key range, which
 *     tells the leading digits every key shares), radix_scatter_count counts what it writes per
 *     destination block for the next pass, so elements are read once a pass, and scans the
 *     counts itself: one kernel per pass (PoCL spends tens of microseconds per command). Its
 *     element loop is compiled once per flag set of the host's passes (a switch on the flags).
 *   SERIAL=0 (GPUs): WG work-items, TILE = WG * ITEMS elements per block, loaded in ITEMS
 *     coalesced rounds of WG. radix_histogram counts all four digits of every key (the totals,
 *     which also tell every pass whose digit is the same for all keys); per pass radix_upsweep
 *     counts a block's digits with local atomics and radix_scan scans them per digit row. In
 *     radix_scatter the stable rank of an element within its round comes from per-digit bit
 *     masks of the round's work-items (atomic_or into local memory, then popcount of the lower
 *     bits; one barrier per round), the rounds' per-digit counts carry it across rounds. The
 *     block is then placed in local memory in digit order and written out from there, so
 *     consecutive work-items write consecutive addresses of each digit's run (coalesced).
 *
 * Element layouts (flags): the first pass reads the caller's keys (mapped by key_map) and values
 * (or the element index); intermediate passes may store (key, value) interleaved as uint2
 * (half the write streams of a CPU scatter); the last pass writes keys (unmapped) and values apart.
 */
#include "common.cl"

#define RADIX (1u << DIGIT_BITS) /* digit values; DIGIT_BITS from the host: 8 on GPUs, 11 on CPUs */

#define F_IN_PAIRS 1u   /* source is interleaved (key, value) */
#define F_IN_INDEX 2u   /* source value = element index */
#define F_OUT_PAIRS 4u  /* destination is interleaved (key, value) */
#define F_VALUES 8u     /* values are carried */
#define F_OUT_KEYS 16u  /* destination keys are written (else values only) */
#define F_MAP 32u       /* source keys are the caller's: apply key_map */
#define F_UNMAP 64u     /* destination keys are the caller's: apply key_unmap */

inline uint2 load_elem(__global const uint *sk, __global const uint *sv, uint i, uint flags, int kind)
{
    uint2 kv;
    if (flags & F_IN_PAIRS) {
        kv = vload2(i, sk);
    } else {
        kv.x = sk[i];
        kv.y = (flags & F_IN_INDEX) ? i : ((flags & F_VALUES) ? sv[i] : 0u);
    }
    if (flags & F_MAP)
        kv.x = key_map(kv.x, kind);
    return kv;
}

/* Gather of 32-bit words: dst[i] = src[index[i]] (the original keys and values after a sort by
 * index, used where key_unmap cannot give the caller's key patterns back). */
__kernel void gather_u32(__global const uint *index, __global const uint *src, __global uint *dst, uint n)
{
    uint i = get_global_id(0);
    if (i < n)
        dst[i] = src[index[i]];
}

#if SERIAL

/* Blocks are 2^tile_shift consecutive elements, at most BLOCKS of them (block = group id).
 * Per block, the counts of the first pass's digit (k & (RADIX - 1) of k = key_map(key) & keymask)
 * go to counts[digit * nb + block], and range[3 * block + 0, 1, 2] get the block's minimum k,
 * maximum k and count of key_special patterns. Keys between the minimum and the maximum share
 * every digit above the highest bit where those two differ, so the host skips the passes of
 * those digits. Each block also zeroes its share of `zero` (RADIX * nb counts the first scatter
 * accumulates into). Two interleaved copies of the counters halve the store-to-load chains of
 * repeated digits. */
__kernel __attribute__((reqd_work_group_size(1, 1, 1)))
void radix_histogram_blocks(__global const uint *keys, uint n, int kind, uint keymask, uint tile_shift,
                            __global uint *range, __global uint *counts, __global uint *zero)
{
    uint h[2 * RADIX];
    for (uint d = 0; d < 2 * RADIX; d++)
        h[d] = 0;
    uint special = 0, kmin = 0xffffffffu, kmax = 0;
    uint b = get_group_id(0), nb = get_num_groups(0);
    uint lo = b << tile_shift, hi = min(n, lo + (1u << tile_shift));
    for (uint i = lo; i < hi; i++) {
        uint x = keys[i];
        special += key_special(x, kind);
        uint k = key_map(x, kind) & keymask;
        kmin = min(kmin, k);
        kmax = max(kmax, k);
        h[((i & 1u) << DIGIT_BITS) + (k & (RADIX - 1u))]++;
    }
    for (uint d = 0; d < RADIX; d++) {
        counts[(size_t)d * nb + b] = h[d] + h[RADIX + d];
        zero[(size_t)d * nb + b] = 0;
    }
    range[3 * b] = kmin;
    range[3 * b + 1] = kmax;
    range[3 * b + 2] = special;
}

/* STORE_LINE(p, w): the 16 words w[0..15] (private) to the uint pointer p, a multiple of 64 bytes
 * from the start of its buffer: one 64-byte store, bypassing the caches where the compiler offers
 * that (clang's builtin) and buffers are 64-byte aligned (LINE_ALIGNED, from the device's base
 * address alignment). */
#if LINE_ALIGNED && defined(__has_builtin)
#if __has_builtin(__builtin_nontemporal_store)
#define STORE_LINE(p, w) __builtin_nontemporal_store(vload16(0, (w)), (__global uint16 *)(p))
#endif
#endif
#ifndef STORE_LINE
#define STORE_LINE(p, w) vstore16(vload16(0, (w)), 0, (p))
#endif

/* Words [from, to] of a digit's write-combining line(s) lk / lv (16 words each, private) to their
 * destinations: with F_OUT_PAIRS element j is the pair at words 2 (j & 7) of lk, else word j & 15
 * of lk (key) and of lv (value). */
inline void flush_elems(__global uint *dk, __global uint *dv, uint from, uint to, const uint *lk, const uint *lv,
                        uint flags)
{
    for (uint j = from; j <= to; j++) {
        if (flags & F_OUT_PAIRS) {
            dk[2 * (size_t)j] = lk[2 * (j & 7u)];
            dk[2 * (size_t)j + 1] = lk[2 * (j & 7u) + 1];
        } else {
            if (flags & F_OUT_KEYS)
                dk[j] = lk[j & 15u];
            if (flags & F_VALUES)
                dv[j] = lv[j & 15u];
        }
    }
}

/* The pass's scatter, in element order (stable). Block b starts digit d at the count of all
 * smaller digits plus that of digit d in blocks before b (from the pass's block counts; every
 * block sums them itself, so no scan kernel runs between passes). Software write-combining:
 * per digit, one 64-byte line of each output array is gathered in private memory (plain word
 * arrays: no vector-typed private arrays accessed through other pointer types) and written with
 * one store (STORE_LINE) once full, at a multiple of 64 bytes from the buffer's start; the partial
 * lines at the ends of a digit's run are written element by element.
 * With next_counts != NULL it also counts, per destination block and next-pass digit, the
 * elements it writes (added to next_counts[digit * nb + block], zeroed beforehand): the next
 * pass's reduce step without reading the elements again. Each block zeroes its share of
 * zero_counts (if not NULL), the counts the pass after next accumulates into. */
inline __attribute__((always_inline))
void scatter_impl(__global const uint *sk, __global const uint *sv, __global uint *dk, __global uint *dv,
                         uint n, uint flags, int kind, uint shift, uint dmask, uint tile_shift,
                         __global const uint *counts, uint next_shift, uint next_dmask,
                         __global uint *next_counts, __global uint *zero_counts)
{
    uint b = get_group_id(0), nb = get_num_groups(0);
    uint off[RADIX], start[RADIX];
    uint lk[16 * RADIX], lv[16 * RADIX];
    uint cnt[BLOCKS * RADIX];
    uint base = 0;
    for (uint d = 0; d < RADIX; d++) {
        uint before = 0, total = 0;
        for (uint t = 0; t < nb; t++) {
            uint c = counts[(size_t)d * nb + t];
            before += t < b ? c : 0u;
            total += c;
        }
        start[d] = off[d] = base + before;
        base += total;
    }
    if (zero_counts)
        for (uint d = 0; d < RADIX; d++)
            zero_counts[(size_t)d * nb + b] = 0;
    const bool count = next_counts != 0;
    if (count)
        for (uint j = 0; j < nb * RADIX; j++)
            cnt[j] = 0;
    const uint span = (flags & F_OUT_PAIRS) ? 8u : 16u; /* elements per 64-byte line */
    uint lo = b << tile_shift, hi = min(n, lo + (1u << tile_shift));
    for (uint i = lo; i < hi; i++) {
        uint2 kv = load_elem(sk, sv, i, flags, kind);
        uint d = (kv.x >> shift) & dmask;
        uint p = off[d]++;
        if (count)
            cnt[((p >> tile_shift) << DIGIT_BITS) + ((kv.x >> next_shift) & next_dmask)]++;
        uint s = p & (span - 1u);
        uint *wk = lk + 16 * d, *wv = lv + 16 * d;
        if (flags & F_OUT_PAIRS) {
            wk[2 * s] = kv.x;
            wk[2 * s + 1] = kv.y;
        } else {
            if (flags & F_OUT_KEYS)
                wk[s] = (flags & F_UNMAP) ? key_unmap(kv.x, kind) : kv.x;
            if (flags & F_VALUES)
                wv[s] = kv.y;
        }
        if (s == span - 1u) {
            uint first = p - s;
            if (first < start[d]) {
                flush_elems(dk, dv, start[d], p, wk, wv, flags);
            } else if (flags & F_OUT_PAIRS) {
                STORE_LINE(dk + 2 * (size_t)first, wk);
            } else {
                if (flags & F_OUT_KEYS)
                    STORE_LINE(dk + first, wk);
                if (flags & F_VALUES)
                    STORE_LINE(dv + first, wv);
            }
        }
    }
    for (uint d = 0; d < RADIX; d++)
        if (off[d] > start[d])
            flush_elems(dk, dv, max(start[d], off[d] & ~(span - 1u)), off[d] - 1u, lk + 16 * d, lv + 16 * d, flags);
    if (count)
        for (uint t = 0; t < nb; t++)
            for (uint d = 0; d < RADIX; d++)
                if (cnt[(t << DIGIT_BITS) + d])
                    atomic_add(&next_counts[(size_t)d * nb + t], cnt[(t << DIGIT_BITS) + d]);
}

__kernel __attribute__((reqd_work_group_size(1, 1, 1)))
void radix_scatter_count(__global const uint *sk, __global const uint *sv, __global uint *dk, __global uint *dv,
                         uint n, uint flags, int kind, uint shift, uint dmask, uint tile_shift,
                         __global const uint *counts, uint next_shift, uint next_dmask,
                         __global uint *next_counts, __global uint *zero_counts)
{
#define SCATTER_AS(f) scatter_impl(sk, sv, dk, dv, n, (f), kind, shift, dmask, tile_shift, counts, next_shift, \
                                   next_dmask, next_counts, zero_counts)
    switch (flags) {
    /* first passes of key-value sorts (pairs out), of the caller's values or the element index */
    case F_VALUES | F_OUT_KEYS | F_OUT_PAIRS: SCATTER_AS(F_VALUES | F_OUT_KEYS | F_OUT_PAIRS); return;
    case F_VALUES | F_MAP | F_OUT_KEYS | F_OUT_PAIRS: SCATTER_AS(F_VALUES | F_MAP | F_OUT_KEYS | F_OUT_PAIRS); return;
    case F_VALUES | F_IN_INDEX | F_OUT_KEYS | F_OUT_PAIRS: SCATTER_AS(F_VALUES | F_IN_INDEX | F_OUT_KEYS | F_OUT_PAIRS); return;
    case F_VALUES | F_IN_INDEX | F_MAP | F_OUT_KEYS | F_OUT_PAIRS:
        SCATTER_AS(F_VALUES | F_IN_INDEX | F_MAP | F_OUT_KEYS | F_OUT_PAIRS); return;
    /* middle passes (pairs in and out) */
    case F_VALUES | F_IN_PAIRS | F_OUT_KEYS | F_OUT_PAIRS: SCATTER_AS(F_VALUES | F_IN_PAIRS | F_OUT_KEYS | F_OUT_PAIRS); return;
    /* last passes (pairs in; keys and values, keys unmapped, or values alone out) */
    case F_VALUES | F_IN_PAIRS | F_OUT_KEYS: SCATTER_AS(F_VALUES | F_IN_PAIRS | F_OUT_KEYS); return;
    case F_VALUES | F_IN_PAIRS | F_OUT_KEYS | F_UNMAP: SCATTER_AS(F_VALUES | F_IN_PAIRS | F_OUT_KEYS | F_UNMAP); return;
    case F_VALUES | F_IN_PAIRS: SCATTER_AS(F_VALUES | F_IN_PAIRS); return;
    default: SCATTER_AS(flags);
    }
}

#else /* work-groups of WG cooperating work-items */

/* Global offsets from block counts, in place, per digit row (one work-group per digit, SCAN_WG
 * work-items): an exclusive scan over the nb blocks, offset by the digit's base = the sum of
 * the pass's totals hist[totals_at + e] for e < digit. */
__kernel __attribute__((reqd_work_group_size(SCAN_WG, 1, 1)))
void radix_scan(__global uint *block_hist, uint nb, __global const uint *hist, uint totals_at)
{
    __local uint buf[SCAN_WG];
    uint d = get_group_id(0), lid = get_local_id(0), total;
    __global const uint *totals = hist + totals_at;
    uint s = 0;
    for (uint e = lid; e < d; e += SCAN_WG)
        s += totals[e];
    group_exclusive_scan(buf, s, &total, SCAN_WG);
    uint base = total;
    __global uint *row = block_hist + (size_t)d * nb;
    uint per = (nb + SCAN_WG - 1) / SCAN_WG;
    uint lo = min(nb, lid * per), hi = min(nb, lo + per);
    s = 0;
    for (uint i = lo; i < hi; i++)
        s += row[i];
    uint run = base + group_exclusive_scan(buf, s, &total, SCAN_WG);
    for (uint i = lo; i < hi; i++) {
        uint c = row[i];
        row[i] = run;
        run += c;
    }
}

inline uint load_key(__global const uint *sk, uint i, uint flags, int kind)
{
    uint k = (flags & F_IN_PAIRS) ? sk[2 * (size_t)i] : sk[i];
    return (flags & F_MAP) ? key_map(k, kind) : k;
}

inline void store_elem(__global uint *dk, __global uint *dv, uint p, uint2 kv, uint flags, int kind)
{
    if (flags & F_OUT_PAIRS) {
        vstore2(kv, p, dk);
        return;
    }
    if (flags & F_OUT_KEYS)
        dk[p] = (flags & F_UNMAP) ? key_unmap(kv.x, kind) : kv.x;
    if (flags & F_VALUES)
        dv[p] = kv.y;
}

#define TILE (WG * ITEMS)
#define MASK_WORDS (WG / 32)
#define DIGITS_PER_ITEM (RADIX / WG)
#define STAGE_WORDS (2 * TILE > 3 * MASK_WORDS * RADIX ? 2 * TILE : 3 * MASK_WORDS * RADIX)

/* Counts of all four digits of k = key_map(key) & keymask, over `chunk` elements per work-group,
 * added to hist[p * RADIX + digit] (pass p's totals); hist[1024] += the key_special count. */
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void radix_histogram(__global const uint *keys, uint n, int kind, uint keymask, uint chunk, __global uint *hist)
{
    __local uint h[4 * RADIX + 1];
    uint lid = get_local_id(0);
    for (uint d = lid; d <= 4 * RADIX; d += WG)
        h[d] = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    uint lo = get_group_id(0) * chunk, hi = min(n, lo + chunk);
    for (uint i = lo + lid; i < hi; i += WG) {
        uint b = keys[i];
        if (key_special(b, kind))
            atomic_inc(&h[4 * RADIX]);
        uint k = key_map(b, kind) & keymask;
        atomic_inc(&h[k & 255u]);
        atomic_inc(&h[256 + ((k >> 8) & 255u)]);
        atomic_inc(&h[512 + ((k >> 16) & 255u)]);
        atomic_inc(&h[768 + (k >> 24)]);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint d = lid; d <= 4 * RADIX; d += WG)
        if (h[d])
            atomic_add(&hist[d], h[d]);
}

__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void radix_upsweep(__global const uint *sk, uint n, uint flags, int kind, uint shift, uint dmask,
                   __global uint *block_hist)
{
    __local uint h[RADIX];
    uint lid = get_local_id(0), b = get_group_id(0), nb = get_num_groups(0);
    for (uint d = lid; d < RADIX; d += WG)
        h[d] = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    uint lo = b * TILE;
#pragma unroll
    for (uint r = 0; r < ITEMS; r++) {
        uint i = lo + r * WG + lid;
        if (i < n)
            atomic_inc(&h[(load_key(sk, i, flags, kind) >> shift) & dmask]);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint d = lid; d < RADIX; d += WG)
        block_hist[(size_t)d * nb + b] = h[d];
}

/* Exclusive prefix sum of x over the WG work-items (WG a multiple of 32), in three barriers:
 * each of the first WG / 32 work-items scans 32 consecutive values in buf (WG words), one of
 * them the totals of those runs (in sums, WG / 32 words); *total gets the sum of all. */
inline uint digit_scan(__local uint *buf, __local uint *sums, uint x, uint *total)
{
    uint lid = get_local_id(0);
    buf[lid] = x;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid < WG / 32) {
        uint run = 0;
        for (uint j = 0; j < 32; j++) {
            uint c = buf[32 * lid + j];
            buf[32 * lid + j] = run;
            run += c;
        }
        sums[lid] = run;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        uint run = 0;
        for (uint j = 0; j < WG / 32; j++) {
            uint c = sums[j];
            sums[j] = run;
            run += c;
        }
        sums[WG / 32] = run;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    *total = sums[WG / 32];
    return buf[lid] + sums[lid / 32];
}

/* A pass's stable scatter of one block (TILE elements, ITEMS per work-item, loaded in ITEMS
 * coalesced rounds of WG). Ranking, one barrier per round: the work-items of round r set their
 * bit (lid) in their digit's mask, MASK_WORDS words word-major (masks[w * RADIX + digit], so
 * that a round's random digits spread over the banks), in the round's buffer of three; after
 * the barrier each reads its digit's words: the bits below its own are its rank among the
 * round's elements of its digit, all of them the round's count of the digit, which the last of
 * them records (cnt[r * RADIX + digit]). Each clears the word it set in the previous round's
 * buffer, which every work-item has read by then; the round after next reuses it. Then the
 * counts are scanned over rounds per digit and over digits (the block's local digit offsets),
 * the elements placed in local memory in digit order, and written out from there: consecutive
 * work-items write consecutive addresses of each digit's run. */
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void radix_scatter(__global const uint *sk, __global const uint *sv, __global uint *dk, __global uint *dv,
                   uint n, uint flags, int kind, uint shift, uint dmask,
                   __global const uint *offsets)
{
    __local uint stage[STAGE_WORDS]; /* keys, then values, in digit order; first the rounds' masks */
    __local ushort cnt[ITEMS * RADIX]; /* per round and digit: its count, then the offset of its run */
    __local uint gbase[RADIX];        /* per digit: global offset minus local offset */
    __local uint buf[WG], sums[WG / 32 + 1];
    __local uint *masks = stage;

    uint lid = get_local_id(0), b = get_group_id(0), nb = get_num_groups(0);
    uint lo = b * TILE;
    for (uint w = lid; w < 3 * MASK_WORDS * RADIX; w += WG)
        masks[w] = 0;
    for (uint j = lid; j < ITEMS * RADIX; j += WG)
        cnt[j] = 0;

    uint key[ITEMS], val[ITEMS], rank[ITEMS];
#pragma unroll
    for (uint r = 0; r < ITEMS; r++) {
        uint i = lo + r * WG + lid;
        uint2 kv = i < n ? load_elem(sk, sv, i, flags, kind) : (uint2)(0u, 0u);
        key[r] = kv.x;
        val[r] = kv.y;
    }
    barrier(CLK_LOCAL_MEM_FENCE);

    const uint word = lid / 32, bit = 1u << (lid % 32);
    uint prev = 0; /* the mask word set in the previous round, or 0 */
#pragma unroll
    for (uint r = 0; r < ITEMS; r++) {
        bool valid = lo + r * WG + lid < n;
        uint d = (key[r] >> shift) & dmask;
        __local uint *m = masks + (r % 3) * (MASK_WORDS * RADIX);
        if (valid)
            atomic_or(&m[word * RADIX + d], bit);
        barrier(CLK_LOCAL_MEM_FENCE);
        if (r > 0 && prev)
            masks[prev - 1] = 0;
        prev = 0;
        if (valid) {
            uint before = 0, total = 0;
            for (uint w = 0; w < MASK_WORDS; w++) {
                uint x = m[w * RADIX + d];
                uint c = popcount(x);
                before += w < word ? c : (w == word ? popcount(x & (bit - 1u)) : 0u);
                total += c;
            }
            rank[r] = before;
            if (before + 1u == total)
                cnt[r * RADIX + d] = (ushort)total;
            prev = (r % 3) * (MASK_WORDS * RADIX) + word * RADIX + d + 1;
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);

    /* runs per round (exclusive over rounds) and the block's local digit offsets */
    uint s = 0;
    for (uint j = 0; j < DIGITS_PER_ITEM; j++) {
        uint d = lid * DIGITS_PER_ITEM + j;
        for (uint r = 0; r < ITEMS; r++)
            s += cnt[r * RADIX + d];
    }
    uint total;
    uint excl = digit_scan(buf, sums, s, &total);
    for (uint j = 0; j < DIGITS_PER_ITEM; j++) {
        uint d = lid * DIGITS_PER_ITEM + j;
        gbase[d] = offsets[(size_t)d * nb + b] - excl;
        for (uint r = 0; r < ITEMS; r++) {
            uint c = cnt[r * RADIX + d];
            cnt[r * RADIX + d] = (ushort)excl;
            excl += c;
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
#pragma unroll
    for (uint r = 0; r < ITEMS; r++) {
        if (lo + r * WG + lid < n) {
            uint p = cnt[r * RADIX + ((key[r] >> shift) & dmask)] + rank[r];
            stage[p] = key[r];
            stage[TILE + p] = val[r];
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    uint count = min((uint)TILE, n - lo);
#pragma unroll
    for (uint r = 0; r < ITEMS; r++) {
        uint j = r * WG + lid;
        if (j < count) {
            uint2 kv = (uint2)(stage[j], stage[TILE + j]);
            store_elem(dk, dv, gbase[(kv.x >> shift) & dmask] + j, kv, flags, kind);
        }
    }
}

#endif
