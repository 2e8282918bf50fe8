"""BCC yarn curves: our writer, a hand-made file checked byte by byte, and malformed files."""
import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import clvox
from clvox.errors import InputError
from clvox.io import bcc
from clvox.types.scene import Scene

OPEN = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.25]], dtype=np.float32)
LOOP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 2.0, 1.0]], dtype=np.float32)


def hand_made(curve_type=b"C0", up=2, info=b"hand made") -> bytes:
    """Two curves, written field by field from the layout in the issue (not through clvox)."""
    out = bytearray()
    out += b"BCC"                      # 0: signature
    out += bytes([0x44])               # 3: 4-byte integers and floats
    out += curve_type                  # 4: curve type
    out += bytes([3])                  # 6: dimensions
    out += bytes([up])                 # 7: up dimension
    out += (2).to_bytes(8, "little")   # 8: curve count
    out += (5).to_bytes(8, "little")   # 16: total control points
    out += info.ljust(40, b"\0")       # 24: file info
    assert len(out) == 64
    out += (2).to_bytes(4, "little", signed=True)   # open curve of 2 points
    out += OPEN.astype("<f4").tobytes()
    out += (-3).to_bytes(4, "little", signed=True)  # closed curve of 3 points
    out += LOOP.astype("<f4").tobytes()
    return bytes(out)


def test_hand_made_file_reads(tmp_path):
    p = tmp_path / "hand.bcc"
    p.write_bytes(hand_made())
    curves = bcc.read_curves(p)
    assert (curves.curve_type, curves.up_dimension, curves.info) == ("C0", 2, "hand made")
    np.testing.assert_array_equal(curves.closed, [False, True])
    s = clvox.load_scene(p)
    assert s.n_yarns == 2
    np.testing.assert_array_equal(s.closed, [False, True])
    np.testing.assert_array_equal(s.yarn(0), OPEN)
    np.testing.assert_array_equal(s.yarn(1), LOOP)
    np.testing.assert_allclose(s.radius, clvox.io.DEFAULT_RADIUS)


def test_writer_matches_the_layout_byte_by_byte(tmp_path):
    s = Scene([OPEN, LOOP], closed=[False, True])
    clvox.save_scene(s, tmp_path / "ours.bcc", info="hand made")
    assert (tmp_path / "ours.bcc").read_bytes() == hand_made()
    clvox.save_scene(s, tmp_path / "pl.bcc", info="hand made", curve_type="PL")
    assert (tmp_path / "pl.bcc").read_bytes() == hand_made(b"PL")


def test_round_trip_float32(tmp_path, rng):
    yarns = [rng.normal(size=(n, 3)) * 10 for n in (2, 5, 40)]
    s = Scene(yarns, closed=[False, True, False])
    clvox.save_scene(s, tmp_path / "r.bcc")
    t = clvox.load_scene(tmp_path / "r.bcc", radius=0.3, twist=2.0, color=(1, 0, 0))
    np.testing.assert_array_equal(t.points, s.points.astype(np.float32))
    np.testing.assert_array_equal(t.offsets, s.offsets)
    np.testing.assert_array_equal(t.closed, s.closed)
    np.testing.assert_allclose(t.radius, 0.3)
    np.testing.assert_allclose(t.twist, 2.0)
    np.testing.assert_allclose(t.color, [[1, 0, 0]] * 3)
    assert not list(tmp_path.glob(".*"))


def test_polyline_vertices_become_knots_the_spline_passes_through(tmp_path):
    p = tmp_path / "pl.bcc"
    p.write_bytes(hand_made(b"PL"))
    s = clvox.load_scene(p)
    np.testing.assert_array_equal(s.yarn(0), OPEN)
    sl = clvox.make_slices(s, samples_per_segment=4, backend="numpy")
    open_centres = sl.centers[sl.yarn == 0]
    np.testing.assert_allclose(open_centres[::4], OPEN, atol=1e-6)  # every 4th sample is a vertex
    loop_centres = sl.centers[sl.yarn == 1]
    np.testing.assert_allclose(loop_centres[::4], LOOP, atol=1e-6)


def test_up_dimension_is_rotated_to_z(tmp_path):
    p = tmp_path / "y_up.bcc"
    p.write_bytes(hand_made(up=1))
    s = clvox.load_scene(p)
    np.testing.assert_array_equal(s.yarn(0), OPEN[:, [2, 0, 1]])  # the file's y is clvox's z
    kept = clvox.load_scene(p, up_axis="z")
    np.testing.assert_array_equal(kept.yarn(0), OPEN)
    clvox.save_scene(s, tmp_path / "back.bcc", up_axis=1, info="hand made")
    assert (tmp_path / "back.bcc").read_bytes() == hand_made(up=1)
    scaled = clvox.load_scene(p, scale=10.0, closed=False)
    np.testing.assert_allclose(scaled.yarn(0), 10 * OPEN[:, [2, 0, 1]])
    assert not scaled.closed.any()


def patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


GOOD = hand_made()
MALFORMED = {
    "empty": (b"", "truncated BCC file: 0 bytes"),
    "truncated header": (GOOD[:40], "truncated BCC file: 40 bytes"),
    "truncated data": (GOOD[:-5], "promises 2 curves with 5 control points \\(68 bytes of data\\), "
                                  "but the file has 63"),
    "trailing bytes": (GOOD + b"\0" * 4, "but the file has 72 bytes"),
    "wrong magic": (b"BCD" + GOOD[3:], "not a BCC file: starts with b'BCD'"),
    "doubles": (patch(GOOD, 3, "<B", 0x48), "byte count 0x48 is not supported"),
    "curve type": (b"BCCD" + b"BZ" + GOOD[6:], "curve type b'BZ' is not supported"),
    "dimensions": (patch(GOOD, 6, "<B", 2), "BCC curves have 2 dimensions"),
    "up dimension": (patch(GOOD, 7, "<B", 3), "up dimension 3 is not 0, 1 or 2"),
    "absurd curve count": (patch(GOOD, 8, "<Q", 2**63), "promises 9223372036854775808 curves"),
    "absurd point count": (patch(GOOD, 16, "<Q", 2**64 - 1), "with 18446744073709551615 control points"),
    "curve longer than file": (patch(GOOD, 64, "<i", 6), "curve 0 \\(6 points\\) ends at control point 6, past the 5"),
    "int32 min": (patch(GOOD, 64, "<i", -2**31), "curve 0 \\(2147483648 points\\)"),
    "zero count": (patch(patch(GOOD, 64, "<i", 0), 64 + 4 + 24, "<i", -5), "curve 0 has no control points"),
    "short total": (patch(patch(GOOD, 64, "<i", 1), 64 + 4 + 12, "<i", -3),
                    "curves hold 4 control points, the header promises 5"),
    "nan": (patch(GOOD, 64 + 4 + 12, "<f", float("nan")), "curve 0, control point 1: coordinate is not finite"),
    "inf": (patch(GOOD, 64 + 4 + 24 + 4, "<f", float("inf")), "curve 1, control point 0: coordinate is not finite"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_files_raise_input_error(tmp_path, name):
    data, match = MALFORMED[name]
    p = tmp_path / f"{name.replace(' ', '_')}.bcc"
    p.write_bytes(data)
    with pytest.raises(InputError, match=match) as exc:
        clvox.load_scene(p)
    assert str(exc.value).startswith(str(p))


def test_closed_curve_needs_three_points(tmp_path):
    p = tmp_path / "c.bcc"
    p.write_bytes(patch(GOOD, 64, "<i", -2))
    with pytest.raises(InputError, match="yarn 0: needs at least 3 distinct control points \\(closed\\)"):
        clvox.load_scene(p)


def test_writer_rejects_what_bcc_cannot_hold(tmp_path):
    with pytest.raises(InputError, match="yarn 0, point 1: coordinate 1e.39 is beyond"):
        Scene([np.array([[0, 0, 0], [1e39, 0, 0]])])
    s = Scene([np.array([[0, 0, 0], [1.0, 0, 0]])])
    s.points[1, 0] = 1e39  # a scene changed after it was checked
    with pytest.raises(InputError, match="yarn 0, point 1 does not fit float32"):
        clvox.save_scene(s, tmp_path / "big.bcc")
    assert not list(tmp_path.iterdir())
    with pytest.raises(InputError, match="curve_type must be 'C0' or 'PL'"):
        clvox.save_scene(Scene([OPEN]), tmp_path / "x.bcc", curve_type="BZ")
    with pytest.raises(InputError, match="at most 40 fit"):
        clvox.save_scene(Scene([OPEN]), tmp_path / "x.bcc", info="x" * 41)


def _check_read(path):
    """Read ``path``: either a Scene or an InputError naming it; no other exception, no big allocation."""
    tracemalloc.start()
    try:
        clvox.load_scene(path)
    except InputError as exc:
        assert str(exc).startswith(str(path))
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"reading a {path.stat().st_size}-byte file allocated {peak} bytes"


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_random_bytes(tmp_path, data):
    p = tmp_path / "f.bcc"
    p.write_bytes(data)
    _check_read(p)


@FUZZ
@given(cut=st.integers(0, len(GOOD)), edits=st.lists(st.tuples(st.integers(0, len(GOOD) - 1), st.integers(0, 255)),
                                                      max_size=6))
def test_fuzz_mutated_valid_file(tmp_path, cut, edits):
    b = bytearray(GOOD)
    for i, v in edits:
        b[i] = v
    p = tmp_path / "m.bcc"
    p.write_bytes(bytes(b[:cut]) if cut < len(GOOD) else bytes(b))
    _check_read(p)


@FUZZ
@given(n_curves=st.integers(0, 2**64 - 1), n_points=st.integers(0, 2**64 - 1),
       counts=st.lists(st.integers(-2**31, 2**31 - 1), max_size=4),
       coords=st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), max_size=30))
def test_fuzz_header_and_counts(tmp_path, n_curves, n_points, counts, coords):
    body = b"".join(struct.pack("<i", c) for c in counts) + struct.pack(f"<{len(coords)}f", *coords)
    data = bcc.HEADER.pack(b"BCC", 0x44, b"C0", 3, 2, n_curves, n_points, b"") + body
    p = tmp_path / "h.bcc"
    p.write_bytes(data)
    _check_read(p)
