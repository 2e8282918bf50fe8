"""Encodings of a grid's stored fields: ``"float32"`` (the wide layout) and ``"compact"``.

``"float32"``: every field a pool array of shape (n_blocks, B, B, B[, C]) (clvox/types/grid.py),
density, albedo and moments float32 and hits uint32: what the voxelizer composes, lossless.

``"compact"`` (the default of :func:`clvox.voxelize`; docs/accuracy.md measures what it costs):
only the *occupied* voxels (some fragment hit them, ``hits > 0``) are stored, in pool order
(block, then z, y, x inside the block), and a bit mask says which those are:

  ``voxel_mask`` uint8 (n_blocks, ceil(B^3 / 8)): bit k (least significant first) of byte j is
                 voxel 8 j + k of the block, voxels in C order of (z, y, x);
  ``density``    uint16 c per occupied voxel: density c / 16383.75 (nearest), so densities in
                 [0, 4] (``DENSITY_RANGE``: the default "coverage" density may exceed 1 where
                 its estimate overshoots) to 3.1e-5;
  ``albedo``     uint8 x 3 c: albedo c / 255 (nearest; Mitsuba 0.6's encoding);
  ``direction``  uint32: the principal fiber direction d of the moments M, sign-free (fibers are
                 lines) in the hemi-octahedral map: with d scaled so that z >= 0 and
                 |x| + |y| + |z| = 1, s = (x + y, x - y) in [-1, 1]^2, each coordinate quantized
                 as round((s / 2 + 1/2) * 65535), s_0 in the low 16 bits, s_1 in the high;
  ``spread``     uint8: 0 where M = 0, else 1 + round((q - 1/3) * 381) for q = lambda_1 / trace(M)
                 in [1/3, 1], the share of the fibers' second moment along d.

Decoded moments are M = q d d^T + (1 - q) / 2 (I - d d^T) (unit trace; the spread across d taken
as isotropic); orientation is d itself, the SGGX matrix follows from M (clvox/types/grid.py).

The encoder is the numpy reference of kernels/voxelizer/encode.cl and agrees with it bit for
bit: every step is an IEEE-rounded float32 +, -, * or comparison in a fixed order, or an exact
scaling by a power of two read from a float's exponent bits, with no division (reciprocals by
Newton steps from a linear start) and no fused multiply-add; values below 2^-40 of a matrix's
trace are flushed to 0 so that no subnormal number (which devices may flush) arises. The
principal direction is the dominant column of M^(2^k): M squared (and rescaled by a power of two)
until it is of rank one to float32 precision, at least once (M may be slightly indefinite) and at
most ten times (twice for the nearly aligned fibers of most voxels).
"""
from __future__ import annotations

import numpy as np

ENCODINGS = ("compact", "float32")
LOGICAL = ("density", "albedo", "moments")  # the fields a compact grid stores (hits: its mask only)
COMPACT_DTYPES = {"density": (np.uint16, ()), "albedo": (np.uint8, (3,)), "direction": (np.uint32, ()),
                  "spread": (np.uint8, ())}
CODES_OF = {"density": ("density",), "albedo": ("albedo",), "moments": ("direction", "spread"),
            "orientation": ("direction", "spread")}  # the code arrays each decoded field reads
SQUARINGS = 10
F = np.float32
RANK_ONE = F(2.0**-22)
FLUSH = F(2.0**-40)
THIRD = F(1.0 / 3.0)
SPREAD_SCALE = F(381.0)
DENSITY_RANGE = 4.0  # densities in [0, DENSITY_RANGE] are stored, larger ones saturate
RCP_A, RCP_B = F(48.0 / 17.0), F(32.0 / 17.0)


def compact_layout() -> str:
    """The compact code arrays, for messages: "density uint16 (V), albedo uint8 (V, 3), ..."."""
    return ", ".join(f"{k} {np.dtype(d).name} (V{''.join(f', {c}' for c in t)})"
                     for k, (d, t) in COMPACT_DTYPES.items())


def mask_bytes(block_size: int) -> int:
    """Bytes of a block's voxel mask: ceil(B^3 / 8)."""
    return -(-block_size**3 // 8)


# --------------------------------------------------------------------------------------------
# Per voxel: the numpy reference of kernels/voxelizer/encode.cl


def quantize(x: np.ndarray, bits: int) -> np.ndarray:
    """round(x * (2^bits - 1)) of float32 values in [0, 1], saturated (OpenCL's convert_uint_sat_rte)."""
    q = (1 << bits) - 1
    return _sat_rte(np.asarray(x, F) * F(q), q)


def dequantize(c: np.ndarray, bits: int) -> np.ndarray:
    return np.asarray(c).astype(F) / F((1 << bits) - 1)


def density_steps(bits: int = 16) -> np.float32:
    """Codes per unit of density: (2^bits - 1) / DENSITY_RANGE (exact in float32)."""
    return F(((1 << bits) - 1) / DENSITY_RANGE)


def quantize_density(x: np.ndarray, bits: int = 16) -> np.ndarray:
    """round(x * density_steps(bits)) of float32 densities, saturated to [0, 2^bits - 1]."""
    return _sat_rte(np.asarray(x, F) * density_steps(bits), (1 << bits) - 1)


def dequantize_density(c: np.ndarray, bits: int = 16) -> np.ndarray:
    return np.asarray(c).astype(F) / density_steps(bits)


def _sat_rte(x: np.ndarray, hi: int) -> np.ndarray:
    """Float32 x rounded to the nearest integer (ties to even) and clamped to [0, hi]."""
    return np.clip(np.rint(x), 0, hi).astype(np.uint32)


def _flush(x: np.ndarray) -> np.ndarray:
    return np.where(np.abs(x) < FLUSH, F(0), x)


def _exponent(x: np.ndarray) -> np.ndarray:
    """e with x = m 2^e, m in [0.5, 1), of positive normal float32 x (frexp's, from the bits)."""
    return ((np.asarray(x, F).view(np.uint32) >> 23) & 0xFF).astype(np.int32) - 126


def _pow2(k: np.ndarray) -> np.ndarray:
    """2^k as float32 for integer k in [-126, 127] (exact)."""
    return ((np.asarray(k, np.int32) + 127).astype(np.uint32) << 23).view(F)


def _rcp(x: np.ndarray) -> np.ndarray:
    """1 / x for positive normal float32 x, from exact steps only (module docstring)."""
    scale = _pow2(-_exponent(x))
    m = x * scale
    r = RCP_A - RCP_B * m
    for _ in range(3):
        r = r + r * (F(1) - m * r)
    return r * scale


def _rescale(a: list) -> list:
    """The matrix entries scaled by a power of two to a trace in [0.5, 1), tiny ones flushed."""
    scale = _pow2(-_exponent((a[0] + a[1]) + a[2]))
    return [_flush(x * scale) for x in a]


def _rank_one(p: list) -> np.ndarray:
    """Whether a matrix (trace in [0.5, 1)) is of rank one to float32 precision: trace^2 - |P|^2
    (twice the sum of products of eigenvalue pairs) below 2^-22 trace^2."""
    a, b, c, d, e, f = p
    t = (a + b) + c
    fro = ((a * a + b * b) + c * c) + F(2) * ((d * d + e * e) + f * f)
    return t * t - fro <= t * t * RANK_ONE


def principal_codes(moments: np.ndarray, bits: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(direction, spread) codes of float32 moments (V, 6) (xx, yy, zz, xy, xz, yz): the
    hemi-octahedral direction with ``bits`` per coordinate (16: the ``"compact"`` encoding) and
    the spread byte (module docstring)."""
    m = np.asarray(moments, F).reshape(-1, 6)
    zero = ~(((m[:, 0] + m[:, 1]) + m[:, 2]) > 0)
    a0 = _rescale([np.where(zero, F(1), m[:, c]) for c in range(6)])
    p, done = a0, zero
    for _ in range(SQUARINGS):
        a, b, c, d, e, f = p
        sq = _rescale([(a * a + d * d) + e * e, (d * d + b * b) + f * f, (e * e + f * f) + c * c,
                       (a * d + d * b) + e * f, (a * e + d * f) + e * c, (d * e + b * f) + f * c])
        p = [np.where(done, x, y) for x, y in zip(p, sq)]
        done = done | _rank_one(p)
    a, b, c, d, e, f = p
    col0 = (a >= b) & (a >= c)
    col1 = ~col0 & (b >= c)
    v = [np.where(col0, a, np.where(col1, d, e)), np.where(col0, d, np.where(col1, b, f)),
         np.where(col0, e, np.where(col1, f, c))]
    sign = np.where(v[2] < 0, F(-1), F(1))
    v = [np.where(zero, F(k == 2), x * sign) for k, x in enumerate(v)]
    a, b, c, d, e, f = a0
    av = [(a * v[0] + d * v[1]) + e * v[2], (d * v[0] + b * v[1]) + f * v[2], (e * v[0] + f * v[1]) + c * v[2]]
    num = (v[0] * av[0] + v[1] * av[1]) + v[2] * av[2]
    den = ((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2]) * ((a + b) + c)
    q = num * _rcp(den)
    spread = np.where(zero, 0, 1 + _sat_rte((np.minimum(np.maximum(q, THIRD), F(1)) - THIRD) * SPREAD_SCALE, 254))
    r = _rcp((np.abs(v[0]) + np.abs(v[1])) + np.abs(v[2]))
    px, py = v[0] * r, v[1] * r
    half = F(0.5)
    qmax = (1 << bits) - 1
    cu = _sat_rte(((px + py) * half + half) * F(qmax), qmax)
    cw = _sat_rte(((px - py) * half + half) * F(qmax), qmax)
    return (cu | (cw << bits)).astype(np.uint32), spread.astype(np.uint8)


def encode_voxels(values: dict) -> dict:
    """The compact codes of flat float32 values of occupied voxels: ``values`` maps density (V,),
    albedo (V, 3) and moments (V, 6) (those present) to arrays; returns the code arrays of the
    stored fields (density, albedo, direction and spread from the moments)."""
    out = {}
    if "density" in values:
        out["density"] = quantize_density(values["density"]).astype(np.uint16)
    if "albedo" in values:
        out["albedo"] = quantize(values["albedo"], 8).astype(np.uint8).reshape(-1, 3)
    if "moments" in values:
        out["direction"], out["spread"] = principal_codes(values["moments"])
    return out


def decode_direction(codes: np.ndarray, bits: int = 16) -> np.ndarray:
    """(V, 3) float32 unit directions (z >= 0) of hemi-octahedral codes."""
    c = np.asarray(codes, np.uint32)
    qmax = (1 << bits) - 1
    u = dequantize(c & qmax, bits) * F(2) - F(1)
    w = dequantize(c >> bits, bits) * F(2) - F(1)
    px, py = (u + w) * F(0.5), (u - w) * F(0.5)
    pz = F(1) - np.abs(px) - np.abs(py)
    norm = np.sqrt((px * px + py * py) + pz * pz)  # the order of kernels/export/tables.cl
    return np.stack([px / norm, py / norm, pz / norm], axis=-1)


def decode_spread(spread: np.ndarray) -> np.ndarray:
    """float32 q (the moments' share along the direction, in [1/3, 1]) of spread codes; 0 for code 0 (no moments)."""
    s = np.asarray(spread)
    return np.where(s > 0, THIRD + (s.astype(F) - F(1)) / SPREAD_SCALE, F(0))


def decode_moments(direction: np.ndarray, spread: np.ndarray, bits: int = 16) -> np.ndarray:
    """(V, 6) float32 moments q d d^T + (1 - q) / 2 (I - d d^T) of direction codes (``bits`` a
    coordinate) and spread codes."""
    d = decode_direction(direction, bits)
    s = np.asarray(spread)
    q = decode_spread(s)
    across = np.where(s > 0, (F(1) - q) * F(0.5), F(0))
    k = q - across
    out = np.empty(d.shape[:-1] + (6,), F)
    for c, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
        out[..., c] = k * d[..., i] * d[..., j] + (across if i == j else F(0))
    return out


def decode_values(codes: dict, field: str) -> np.ndarray:
    """The float32 values (V[, C]) of logical ``field`` from the code arrays of occupied voxels."""
    if field == "density":
        return dequantize_density(codes["density"])
    if field == "albedo":
        return dequantize(codes["albedo"], 8)
    if field == "moments":
        return decode_moments(codes["direction"], codes["spread"])
    if field == "orientation":
        return decode_direction(codes["direction"]) * (np.asarray(codes["spread"]) > 0)[:, None]
    raise KeyError(field)


def logical_fields(codes) -> tuple:
    """The logical fields whose codes are in ``codes`` (names of stored arrays)."""
    return tuple(f for f, need in (("density", "density"), ("albedo", "albedo"), ("moments", "direction"))
                 if need in codes)


# --------------------------------------------------------------------------------------------
# Pools: masks, block segments


def occupied_of(pools: dict, lead: int = 4) -> np.ndarray:
    """Where a fragment hit (``hits > 0``), or without hits where any field has a non-zero bit, of
    pool arrays whose first ``lead`` axes index voxels ((n, B, B, B) for whole pools)."""
    if "hits" in pools:
        return np.asarray(pools["hits"]) > 0
    occ = None
    for arr in pools.values():
        a = np.asarray(arr)
        words = a.view(np.dtype(f"u{a.dtype.itemsize}"))
        nz = words != 0 if a.ndim == lead else np.any(words != 0, axis=-1)
        occ = nz if occ is None else occ | nz
    return occ


def encode_pools(pools: dict, block_size: int) -> dict:
    """The ``"compact"`` stored arrays of float32 pools (n_blocks, B, B, B[, C]) (module docstring)."""
    b3 = block_size**3
    occ = occupied_of(pools) if pools else np.zeros((0,) + (block_size,) * 3, bool)
    n = len(occ)
    flat = occ.reshape(n, b3)
    nb = mask_bytes(block_size)
    padded = np.zeros((n, nb * 8), bool)
    padded[:, :b3] = flat
    out = {"voxel_mask": np.packbits(padded, axis=1, bitorder="little")}
    values = {k: np.asarray(pools[k]).reshape((n, b3) + np.asarray(pools[k]).shape[4:])[flat]
              for k in LOGICAL if k in pools}
    out.update(encode_voxels(values))
    return out


def mask_bools(mask: np.ndarray, block_size: int) -> np.ndarray:
    """(n, B^3) bool of voxel masks (n, ceil(B^3 / 8)) uint8."""
    b3 = block_size**3
    if len(mask) == 0:
        return np.zeros((0, b3), bool)
    return np.unpackbits(mask, axis=1, count=b3, bitorder="little").astype(bool)


def block_starts(mask: np.ndarray) -> np.ndarray:
    """(n + 1,) int64: where each block's occupied voxels start in the value arrays (and the total)."""
    counts = np.bitwise_count(mask).sum(axis=1, dtype=np.int64) if len(mask) else np.zeros(0, np.int64)
    return np.concatenate([[0], np.cumsum(counts)])


def segment_index(starts: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """Indices into the value arrays of the occupied voxels of ``blocks``, block after block."""
    blocks = np.asarray(blocks, np.int64)
    lo, n = starts[blocks], starts[blocks + 1] - starts[blocks]
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    first = np.cumsum(n) - n
    return np.repeat(lo - first, n) + np.arange(total, dtype=np.int64)
