"""Mitsuba's binary ``.vol`` grid files (``docs/formats.md`` gives them byte for byte).

A file is a 48-byte little-endian header -- ``b"VOL"``, the version byte 3, int32 encoding,
int32 x/y/z resolution, int32 channel count, six float32 bounding-box values (xmin, ymin, zmin,
xmax, ymax, zmax) -- followed by the voxels in C order of a (Z, Y, X, C) array.

Encodings: 1 = float32 (Mitsuba 3 and 0.6), 3 = uint8 mapped to [0, 1] (0.6 only), 4 = quantized
unit directions, two bytes (theta, phi) per voxel and 3 logical channels (0.6 only).

The quantization of directions is Mitsuba 0.6's: byte ``t`` < 255 is theta = t * pi / 255 and
t = 255 is theta = pi; byte ``p`` < 255 is phi = 2 p pi / 255 and p = 255 is phi = 0; the
direction is (cos phi sin theta, sin phi sin theta, cos theta). Fibers are lines, so a direction
and its opposite are the same fiber: :func:`quantize_directions` stores the one with z >= 0.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from .stream import naming, open_for_writing, write_at

HEADER = struct.Struct("<3sBiiiii6f")
ENC_FLOAT32, ENC_UINT8, ENC_QDIR = 1, 3, 4
VERSION = 3


def vol_payload(data: np.ndarray, encoding: int = ENC_FLOAT32) -> tuple[np.ndarray, int]:
    """The C-contiguous (Z, Y, X, C) array a ``.vol`` file of ``data`` stores, and its channel count.

    ``data``: (Z, Y, X) or (Z, Y, X, C) array -- float values for encoding 1; uint8 for 3;
    uint8 (Z, Y, X, 2) theta/phi bytes for 4 (written as 3 logical channels).
    """
    data = np.asarray(data)
    if data.ndim == 3:
        data = data[..., None]
    if data.ndim != 4:
        raise InputError(f"volume data must be (Z, Y, X[, C]), got shape {data.shape}")
    c = data.shape[3]
    if encoding == ENC_FLOAT32:
        return np.ascontiguousarray(data, dtype="<f4"), c
    if encoding == ENC_UINT8:
        return np.ascontiguousarray(data, dtype=np.uint8), c
    if encoding == ENC_QDIR:
        if c != 2:
            raise InputError(f"quantized directions take (Z, Y, X, 2) bytes, got {data.shape}")
        return np.ascontiguousarray(data, dtype=np.uint8), 3
    raise InputError(f"unknown .vol encoding {encoding}")


def vol_header(shape, channels: int, bbox, encoding: int = ENC_FLOAT32) -> bytes:
    """The 48 header bytes of a ``.vol`` file of ``shape`` (Z, Y, X) voxels over ``bbox`` = (lo, hi) world points."""
    nz, ny, nx = (int(v) for v in shape)
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in bbox)
    return HEADER.pack(b"VOL", VERSION, encoding, nx, ny, nz, channels, *lo, *hi)


def write_vol(path: str | os.PathLike, data: np.ndarray, bbox, encoding: int = ENC_FLOAT32) -> int:
    """Write a ``.vol`` file of ``data`` (see :func:`vol_payload`) over ``bbox``; returns its size in bytes.

    Streamed from the array. Written in place: callers build whole output directories under a
    temporary name (:func:`clvox.export.outdir.staged_dir`), which makes the set of files atomic.
    """
    payload, channels = vol_payload(data, encoding)
    fd = open_for_writing(path)
    try:
        with naming(path):
            n = write_at(fd, 0, vol_header(payload.shape[:3], channels, bbox, encoding))
            return n + write_at(fd, n, payload)
    finally:
        os.close(fd)


def write_vol_rows(path: str | os.PathLike, shape, bbox, rows: np.ndarray, at, encoding: int = ENC_FLOAT32) -> int:
    """Write voxels of a ``.vol`` file of ``shape`` (Z, Y, X) from voxel ``at`` = (z, y) on: ``rows``
    (z, y, X[, C]) -- whole rows of whole layers, or part of one layer. The part at (0, 0) also
    writes the header; parts may be written in any order, by several threads. Returns the bytes
    this part wrote."""
    payload, channels = vol_payload(rows, encoding)
    nz, ny, nx = (int(v) for v in shape)
    z, y = (int(v) for v in at)
    if payload.shape[2] != nx or (payload.shape[0] > 1 and (y != 0 or payload.shape[1] != ny)):
        raise InputError(f"rows {payload.shape} at {z, y} are not whole rows of a {nz}x{ny}x{nx} volume")
    row = nx * payload.shape[3] * payload.itemsize
    fd = open_for_writing(path)
    try:
        with naming(path):
            n = write_at(fd, 0, vol_header(shape, channels, bbox, encoding)) if z == y == 0 else 0
            return n + write_at(fd, HEADER.size + (z * ny + y) * row, payload)
    finally:
        os.close(fd)


def read_header(path: Path, header: struct.Struct, what: str) -> bytes:
    """The bytes of the file ``path``, at least a ``header`` long; :class:`InputError` naming the
    file (a ``what`` file) otherwise."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what} file") from None
    if len(blob) < header.size:
        raise InputError(f"{path}: too short for a {what} header ({len(blob)} bytes)")
    return blob


def read_vol(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, int]:
    """Read a ``.vol`` file: (data (Z, Y, X, C), bbox (2, 3) float32, encoding).

    Encoding 1 gives float32 values, 3 uint8 bytes, 4 uint8 (Z, Y, X, 2) theta/phi bytes.
    """
    path = Path(path)
    blob = read_header(path, HEADER, ".vol")
    magic, version, enc, nx, ny, nz, c, *box = HEADER.unpack_from(blob)
    if magic != b"VOL" or version != VERSION:
        raise InputError(f"{path}: not a version-3 .vol file (magic {magic!r}, version {version})")
    n = nx * ny * nz
    if enc == ENC_FLOAT32:
        dtype, shape = "<f4", (nz, ny, nx, c)
    elif enc == ENC_UINT8:
        dtype, shape = np.uint8, (nz, ny, nx, c)
    elif enc == ENC_QDIR:
        dtype, shape = np.uint8, (nz, ny, nx, 2)
    else:
        raise InputError(f"{path}: unknown .vol encoding {enc}")
    count = int(np.prod(shape))
    if len(blob) != HEADER.size + count * np.dtype(dtype).itemsize or n < 1:
        raise InputError(f"{path}: size {len(blob)} does not match the header ({nx}x{ny}x{nz}x{c}, encoding {enc})")
    data = np.frombuffer(blob, dtype=dtype, count=count, offset=HEADER.size).reshape(shape)
    return data.astype(np.float32) if enc == ENC_FLOAT32 else data.copy(), np.asarray(box, np.float32).reshape(2, 3), enc


def quantize_unit(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] to uint8 bytes b with b / 255 nearest (Mitsuba 0.6's uint8 encoding)."""
    return np.clip(np.rint(np.asarray(values, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def quantize_directions(w: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) to (..., 2) uint8 (theta, phi) bytes of Mitsuba 0.6; zero vectors -> (0, 0).

    The sign is chosen so that z >= 0 (theta <= pi / 2, codes 0..127): a fiber is a line. Each
    angle is rounded to the nearest code; phi wraps, so code 255 (= phi 0) is never written. The
    error is at most half a code in each angle: under 0.8 degrees.
    """
    w = np.asarray(w, dtype=np.float64)
    norm = np.linalg.norm(w, axis=-1)
    flip = np.where(w[..., 2] < 0, -1.0, 1.0)
    u = w * (flip / np.where(norm > 0, norm, 1.0))[..., None]
    theta = np.arccos(np.clip(u[..., 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(u[..., 1], u[..., 0]), 2 * np.pi)
    t = np.clip(np.rint(theta * 255.0 / np.pi), 0, 127)
    p = np.mod(np.rint(phi * 255.0 / (2 * np.pi)), 255)
    out = np.stack([t, p], axis=-1).astype(np.uint8)
    out[norm == 0] = 0
    return out


def dequantize_directions(q: np.ndarray) -> np.ndarray:
    """(..., 2) uint8 (theta, phi) bytes to unit vectors (..., 3), with Mitsuba 0.6's tables."""
    q = np.asarray(q, dtype=np.int64)
    t, p = q[..., 0], q[..., 1]
    theta = np.where(t == 255, np.pi, t * np.pi / 255.0)
    phi = np.where(p == 255, 0.0, p * 2.0 * np.pi / 255.0)
    return np.stack([np.cos(phi) * np.sin(theta), np.sin(phi) * np.sin(theta), np.cos(theta)], axis=-1)
