"""The GL rasterization rules: sample patterns, fill rule, snapping (clvox/types/raster.py, reference.py)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from clvox import InputError
from clvox.types.raster import (DEFAULT_RULES, RULE_SETS, SUBPIXEL_BITS, RasterSettings, check_msaa,
                                fixed_point_bits, fixed_point_headroom, rule_set)
from clvox.voxelizer.numpy import tri_setup

D3D8 = [(1, -3), (-1, 3), (5, 1), (-3, -5), (-5, 5), (-7, -1), (3, 7), (7, -7)]
D3D16 = {(1, 1), (-1, -3), (-3, 2), (4, -1), (-5, -2), (2, 5), (5, 3), (3, -5), (-2, 6), (0, -7), (-4, -6), (-6, 4),
         (-8, 0), (7, -4), (6, 7), (-7, -8)}  # D3D's standard 16x positions; NVIDIA numbers them its own way


def test_rule_set_patterns_are_the_gl_patterns():
    assert SUBPIXEL_BITS == 8 and DEFAULT_RULES == "nvidia"
    for r in RULE_SETS.values():
        assert r.fill_rule == "left-bottom" and not r.fill_top  # measured on llvmpipe and NVIDIA
        np.testing.assert_array_equal(r.positions(1), [[0.5, 0.5]])
        np.testing.assert_array_equal(r.positions(4), [[0.375, 0.125], [0.875, 0.375], [0.125, 0.625],
                                                       [0.625, 0.875]])
    nvidia = RULE_SETS["nvidia"]
    np.testing.assert_array_equal(nvidia.positions(2), [[0.75, 0.75], [0.25, 0.25]])
    np.testing.assert_array_equal(nvidia.positions(8), 0.5 + np.asarray(D3D8) / 16.0)
    assert {tuple(v) for v in (nvidia.pattern(16) - 128) // 16} == D3D16


def test_rule_set_defines_lay_out_the_patterns():
    """The kernels' table (kernels/common.cl): the offered patterns one after the other, and the
    index of each count's first sample."""
    for r in RULE_SETS.values():
        d = r.defines()
        xy = np.array([int(v) for v in d["CLVOX_SAMPLE_XY"].split(",")]).reshape(-1, 2)
        first = [int(v) for v in d["CLVOX_SAMPLE_FIRST"].split(",")]
        assert len(first) == 5 and len(xy) == sum(r.counts)
        for count in r.counts:
            k = [1, 2, 4, 8, 16].index(count)
            np.testing.assert_array_equal(xy[first[k]:first[k] + count], r.pattern(count))
        assert d["CLVOX_FILL_TOP"] == 0 and d["CLVOX_CENTROID_FIRST"] == 1


@pytest.mark.parametrize("bad", [0, 3, 32, 8.0, "8", True])
def test_bad_msaa(bad):
    with pytest.raises(InputError, match="msaa must be one of 1, 2, 4, 8, 16"):
        check_msaa(bad)


def test_rules_offer_their_counts_only():
    assert RasterSettings().rules == "nvidia" and RasterSettings(msaa=4, rules="mesa").rule_set is RULE_SETS["mesa"]
    with pytest.raises(InputError, match="msaa 8: rule set 'mesa' .* offers 1, 4 samples per pixel"):
        RasterSettings(msaa=8, rules="mesa")
    with pytest.raises(InputError, match="rules must be one of mesa, nvidia"):
        rule_set("amd")


@pytest.mark.parametrize("kw, match", [
    ({"interpolation": "nearest"}, "interpolation must be one of center, centroid, sample"),
    ({"density": "avg"}, "density must be one of last, max, mean"),
    ({"axes": "xx"}, "axes must be 'dominant' or distinct letters"),
    ({"axes": "w"}, "axes must be"), ({"axes": ""}, "axes must be"),
    ({"raster_scale": 0}, "raster_scale must be a positive integer"),
    ({"raster_scale": 1.5}, "raster_scale must be a positive integer"),
])
def test_bad_settings(kw, match):
    with pytest.raises(InputError, match=match):
        RasterSettings(**kw)


def test_pass_order_and_order_keys():
    s = RasterSettings(axes="zx", interpolation="sample", msaa=4)
    assert s.pass_axes == (2, 0) and s.n_draws == 2 and s.samples_per_fragment_slot == 4
    assert s.order_limit(10) == 2 * 10 * 2 * 4
    d = RasterSettings(axes="dominant")
    assert d.pass_axes == (0, 1, 2) and d.n_draws == 1 and d.pass_rank(2) == 0
    assert RasterSettings(msaa=1, interpolation="center").extrapolates is False
    assert RasterSettings(msaa=4, interpolation="center").extrapolates is True
    assert RasterSettings(msaa=4).extrapolates is False  # the default, centroid, stays inside the triangle
    assert RasterSettings(msaa=4, interpolation="centroid").extrapolates is False


def test_fixed_point_headroom():
    assert fixed_point_headroom(16) == 65535
    for bits in (8, 12, 16):
        n = fixed_point_headroom(bits)
        assert n * (2**bits + 1) <= 2**32 - 1 < (n + 1) * (2**bits + 1)
    assert fixed_point_bits(0) == 16 and fixed_point_bits(65535) == 16 and fixed_point_bits(65536) == 15


def coverage(X, Y, pts, fill_top=False):
    """Which points (P, 2) in 1/256 pixel each triangle (rows of X, Y (M, 3)) covers: (M, P)."""
    t = tri_setup(np.asarray(X, np.int64), np.asarray(Y, np.int64), fill_top)
    dx = pts[None, :, 0] - t["x0"][:, None]
    dy = pts[None, :, 1] - t["y0"][:, None]
    e1 = t["a1"][:, None] * dx + t["b1"][:, None] * dy
    e2 = t["a2"][:, None] * dx + t["b2"][:, None] * dy
    e0 = t["d"][:, None] - e1 - e2
    cov = (e0 >= t["bias0"][:, None]) & (e1 >= t["bias1"][:, None]) & (e2 >= t["bias2"][:, None])
    return cov & t["ok"][:, None]


coord = st.integers(-600, 600)


@pytest.mark.parametrize("fill_top", [False, True])
@settings(max_examples=40, deadline=None)
@given(st.lists(coord, min_size=8, max_size=8))
def test_fill_rule_covers_shared_edges_once(fill_top, c):
    """Two triangles sharing an edge from opposite sides never both cover a point (points on the
    shared edge belong to one of them), and reversing a triangle's winding does not change what it
    covers. The test points include the vertices and lie on the subpixel lattice, so points exactly
    on edges are common."""
    X = np.array(c[0::2])
    Y = np.array(c[1::2])
    pts = np.stack(np.meshgrid(np.arange(-600, 601, 24), np.arange(-600, 601, 24)), -1).reshape(-1, 2)
    g = max(1, np.gcd(abs(X[2] - X[0]), abs(Y[2] - Y[0])))
    j = np.arange(0, g + 1, max(1, g // 64))[:, None]
    on_diagonal = np.array([X[0], Y[0]]) + j * (np.array([X[2] - X[0], Y[2] - Y[0]]) // g)
    pts = np.concatenate([pts, np.stack([X, Y], 1), on_diagonal])
    tris = coverage(np.stack([X[[0, 1, 2]], X[[0, 2, 3]]]), np.stack([Y[[0, 1, 2]], Y[[0, 2, 3]]]), pts, fill_top)
    rev = coverage(np.stack([X[[0, 2, 1]], X[[0, 3, 2]]]), np.stack([Y[[0, 2, 1]], Y[[0, 3, 2]]]), pts, fill_top)
    np.testing.assert_array_equal(tris, rev)
    both = tris[0] & tris[1]
    t = tri_setup(np.stack([X[[0, 1, 2]], X[[0, 2, 3]]]), np.stack([Y[[0, 1, 2]], Y[[0, 2, 3]]]), fill_top)
    if t["ok"].all() and np.sign(_area(X[[0, 1, 2]], Y[[0, 1, 2]])) == np.sign(_area(X[[0, 2, 3]], Y[[0, 2, 3]])):
        assert not both.any()
        inner = on_diagonal[1:-1] if len(on_diagonal) > 2 else on_diagonal[:0]
        if len(inner):  # inside the segment, exactly one of the two owns the point
            cov = coverage(np.stack([X[[0, 1, 2]], X[[0, 2, 3]]]), np.stack([Y[[0, 1, 2]], Y[[0, 2, 3]]]), inner,
                           fill_top)
            np.testing.assert_array_equal(cov[0] ^ cov[1], True)


def _area(x, y):
    return (x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0])


def test_bottom_left_rule_in_gl_window_frame():
    """The fill rule of llvmpipe and NVIDIA (left-bottom, tests/gl/test_gl_probe.py): a right
    triangle with a horizontal bottom edge and a vertical left edge owns both (y up), not its diagonal."""
    # vertices (0, 0), (512, 0), (0, 512): left edge x = 0, bottom edge y = 0, diagonal above
    X, Y = [[0, 512, 0]], [[0, 0, 512]]
    pts = np.array([[0, 256], [256, 0], [256, 256], [128, 128], [512, 256]])
    np.testing.assert_array_equal(coverage(X, Y, pts)[0], [True, True, False, True, False])
