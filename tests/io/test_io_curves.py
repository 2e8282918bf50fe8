"""OBJ and plain .npz polylines, load_scene's options and format sniffing, numbered sequences."""
import io
import warnings
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import clvox
from clvox.errors import InputError
from clvox.io import ReaderWarning, expand_sequence, sniff_format
from clvox.types.scene import DuplicatePointWarning, Scene

OBJ = """# two yarns in one object, a loop in another
o cloth
v 0 0 0
v 1 0 0 1.0
v 2 1 0
v 3 1 \\
  0.5
l 1 2 3 4   # an open yarn
l -1 -2
o loop
v 0 0 1 0.2 0.4 0.6
vt 0 0
l 5/1 1 2 5
"""


def write(tmp_path, text, name="y.obj"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.filterwarnings("ignore:.*only some vertices have colours")
def test_obj_lines_indices_continuations_and_loops(tmp_path):
    s = clvox.load_scene(write(tmp_path, OBJ))
    assert s.n_yarns == 3
    np.testing.assert_array_equal(s.yarn(0), [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0.5]])
    np.testing.assert_array_equal(s.yarn(1), [[3, 1, 0.5], [2, 1, 0]])  # -1 = last vertex so far
    np.testing.assert_array_equal(s.yarn(2), [[0, 0, 1], [0, 0, 0], [1, 0, 0]])  # repeat of the first dropped
    np.testing.assert_array_equal(s.closed, [False, False, True])
    np.testing.assert_allclose(s.color, 1.0)  # only one vertex has a colour: ignored (with a warning)
    np.testing.assert_allclose(s.radius, clvox.io.DEFAULT_RADIUS)


def test_obj_vertex_colours_and_frames(tmp_path):
    p = write(tmp_path, "v 0 0 0 1 0 0\nv 1 2 3 0 0 1\nv 4 5 6 0 1 0\nl 1 2\nl 2 3\n")
    s = clvox.load_scene(p)
    np.testing.assert_allclose(s.color, [[0.5, 0, 0.5], [0, 0.5, 0.5]])
    t = clvox.load_scene(p, up_axis="y", scale=2.0, radius=0.5, color=(1, 1, 0))
    np.testing.assert_allclose(t.yarn(0)[1], [6, 2, 4])  # (x, y, z) -> (z, x, y), times 2
    np.testing.assert_allclose(t.color, [[1, 1, 0]] * 2)
    np.testing.assert_allclose(t.radius, 0.5)


def test_obj_warns_of_partial_colours_and_foreign_statements(tmp_path):
    with pytest.warns(ReaderWarning, match="only some vertices have colours"):
        clvox.load_scene(write(tmp_path, OBJ))
    with pytest.warns(ReaderWarning, match="skipped statements that are not OBJ: 'frobnicate' \\(line 1\\)"):
        clvox.load_scene(write(tmp_path, "frobnicate 3\nv 0 0 0\nv 1 0 0\nl 1 2\nf 1 2 1\n"))


@pytest.mark.parametrize("text, match", [
    ("v 0 0 0\nv 1 0 0\nl 1 0\n", "line 3: vertex index 0"),
    ("v 0 0 0\nv 1 0 0\nl 1 3\n", "line 3: vertex index 3 is past the last vertex \\(2\\)"),
    ("v 0 0 0\nl -2 -1\nv 1 0 0\n", "line 2: vertex index -2 reaches before the first vertex"),
    ("v 0 0 0\nv 1 0 0\nl 1 x\n", "line 3: vertex index 'x' is not an integer"),
    ("v 0 0 0\nv 1 0 0\nl 1\n", "line 3: a line element needs at least 2 vertices"),
    ("v 0 0 zero\n", "line 1: vertex coordinates must be numbers"),
    ("v 0 0 nan\nv 1 0 0\nl 1 2\n", "line 1: vertex 1 is not finite"),
    ("v 0 0\n", "line 1: a vertex has 3 or 4 coordinates"),
    ("v 0 0 0 1 2\n", "got 5"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "no line elements \\('l'\\).*the file's 1 faces are not yarns"),
    ("", "no line elements"),
    ("v 0 0 0 2 0 0\nv 1 0 0 0 0 0\nl 1 2\n", "vertex 1 colour \\[2.0, 0.0, 0.0\\] is outside \\[0, 1\\]"),
    ("v 0 0 0\nv 0 0 0\nl 1 2\n", "yarn 0: needs at least 2 distinct control points"),
])
def test_obj_errors_name_file_and_line(tmp_path, text, match):
    p = write(tmp_path, text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DuplicatePointWarning)
        with pytest.raises(InputError, match=match) as exc:
            clvox.load_scene(p)
    assert str(exc.value).startswith(str(p))


def test_plain_npz_points_offsets_with_per_yarn_arrays(tmp_path, rng):
    pts = rng.normal(size=(7, 3))
    np.savez(tmp_path / "p.npz", points=pts, offsets=np.array([0, 3, 7]), radius=np.array([0.2, 0.3]),
             closed=np.array([False, True]), color=np.array([[1, 0, 0], [0, 1, 0]]))
    s = clvox.load_scene(tmp_path / "p.npz")
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.radius, [0.2, 0.3])
    np.testing.assert_array_equal(s.closed, [False, True])
    t = clvox.load_scene(tmp_path / "p.npz", radius=0.5, closed=False, scale=2.0, up_axis=1)
    np.testing.assert_allclose(t.radius, 0.5)
    np.testing.assert_allclose(t.points, 2 * pts[:, [2, 0, 1]])
    assert not t.closed.any()


def test_plain_npz_one_array_per_yarn_in_natural_order(tmp_path):
    line = np.array([[0.0, 0, 0], [1, 0, 0]])
    np.savez(tmp_path / "y.npz", yarn10=line + [0, 10, 0], yarn2=line + [0, 2, 0], yarn1=line)
    s = clvox.load_scene(tmp_path / "y.npz", radius=0.5)
    assert [y[0, 1] for y in s.yarns] == [0.0, 2.0, 10.0]


@pytest.mark.parametrize("arrays, match", [
    ({"points": np.zeros((2, 3)), "offsets": np.array([0, 2]), "radiuss": np.ones(1)},
     "unknown arrays \\['radiuss'\\] beside points and offsets"),
    ({"points": np.zeros((2, 3)), "offsets": np.array([0.0, 2.0])}, "offsets must be a 1-D integer array"),
    ({"points": np.zeros((2, 3)), "offsets": np.array([0, 3])}, "offsets must rise from 0 to the number of points"),
    ({"points": np.zeros((2, 2)), "offsets": np.array([0, 2])}, "points must be an \\(P, 3\\) array"),
    ({"a": np.zeros((2, 2))}, "array 'a' is not an \\(n, 3\\) array"),
    ({"a": np.array([[0, 0, 0], [np.nan, 0, 0]])}, "yarn 0, point 1: coordinate is not finite"),
    ({"a": np.array(["x", "y", "z"])[None].repeat(2, 0)}, "array 'a' is not an \\(n, 3\\) array"),
    ({"clvox_scene": np.array([1, 2])}, "clvox_scene must be an integer scalar"),
    ({"clvox_scene": np.int64(7)}, "format version 7 is not supported"),
    ({}, "the archive holds no arrays"),
])
def test_npz_errors(tmp_path, arrays, match):
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(InputError, match=match) as exc:
        clvox.load_scene(p)
    assert str(exc.value).startswith(str(p))


def test_native_npz_rejects_unknown_arrays_and_frame_options(tmp_path):
    s = clvox.generate.plain_weave(3, 3)
    clvox.save_scene(s, tmp_path / "s.npz")
    with pytest.raises(InputError, match="scale and up_axis do not apply to a clvox scene"):
        clvox.load_scene(tmp_path / "s.npz", scale=2.0)
    with np.load(tmp_path / "s.npz") as z:
        arrays = dict(z)
    np.savez(tmp_path / "extra.npz", **arrays, bogus=np.zeros(1))
    with pytest.raises(InputError, match="unknown arrays \\['bogus'\\]"):
        clvox.load_scene(tmp_path / "extra.npz")


def test_npz_objects_and_lying_headers_are_refused(tmp_path):
    np.savez(tmp_path / "obj.npz", a=np.array([None, 1], dtype=object))
    with pytest.raises(InputError, match="holds Python objects"):
        clvox.load_scene(tmp_path / "obj.npz")
    # a member whose header claims 10^12 float64 (8 TB) but stores 24 bytes: refused before allocating
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(tmp_path / "lie.npz", "w") as zf:
        zf.writestr("a.npy", buf.getvalue() + np.zeros(3).tobytes())
    with pytest.raises(InputError, match="claims shape \\(1000000000000,\\) of float64 \\(8000000000000 bytes\\) "
                                         "but stores 24 bytes"):
        clvox.load_scene(tmp_path / "lie.npz")
    with zipfile.ZipFile(tmp_path / "raw.npz", "w") as zf:
        zf.writestr("notes.txt", "hello")
    with pytest.raises(InputError, match="member 'notes.txt' is not a .npy array"):
        clvox.load_scene(tmp_path / "raw.npz")
    data = (tmp_path / "obj.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a readable .npz archive"):
        clvox.load_scene(tmp_path / "cut.npz")


def test_load_scene_options_and_sniffing(tmp_path):
    from PIL import Image

    s = Scene([np.array([[0, 0, 0], [1, 0, 0.0]])])
    clvox.save_scene(s, tmp_path / "curves.bcc")
    (tmp_path / "curves.dat").write_bytes((tmp_path / "curves.bcc").read_bytes())
    assert sniff_format(tmp_path / "curves.dat") == ".bcc"
    assert clvox.load_scene(tmp_path / "curves.dat").n_yarns == 1
    clvox.save_scene(s, tmp_path / "scene.npz")
    (tmp_path / "scene.bin").write_bytes((tmp_path / "scene.npz").read_bytes())
    assert sniff_format(tmp_path / "scene.bin") == ".npz"
    (tmp_path / "draft.txt").write_text("; a weaving draft\n[WIF]\nVersion=1.1\n")
    assert sniff_format(tmp_path / "draft.txt") == ".wif"
    (tmp_path / "lines.txt").write_text("v 0 0 0\nv 1 0 0\nl 1 2\n")
    assert sniff_format(tmp_path / "lines.txt") == ".obj"
    (tmp_path / "what.txt").write_text("hello\n")
    with pytest.raises(InputError, match="unknown scene file type '.txt'; known: .bcc, .npz, .obj, .wif"):
        clvox.load_scene(tmp_path / "what.txt")
    with pytest.raises(InputError, match="option\\(s\\) repeats do not apply to .bcc files \\(options: radius"):
        clvox.load_scene(tmp_path / "curves.bcc", repeats=2)
    rgba = np.full((4, 4, 4), 255, np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "p.png")
    t = clvox.load_scene(tmp_path / "curves.bcc", profile=str(tmp_path / "p.png"), radius=0.25, twist=3.0)
    assert t.profile.shape == (4, 4) and t.radius[0] == 0.25 and t.twist[0] == 3.0
    with pytest.raises(InputError, match="the .npz writer takes no options"):
        clvox.save_scene(s, tmp_path / "x.npz", info="x")
    with pytest.raises(InputError, match="scenes are saved as .bcc or .npz"):
        clvox.save_scene(s, tmp_path / "x.obj")


def test_expand_sequence(tmp_path):
    for name in ("frame_0001.bcc", "frame_0003.bcc", "frame_0010.bcc", "frame_12345.bcc", "frame_001.bcc",
                 "frame_0002.obj", "other_0001.bcc", "frame_0004.bcc.tmp"):
        (tmp_path / name).write_bytes(b"")
    got = expand_sequence(tmp_path / "frame_%04d.bcc")
    assert got == [(n, tmp_path / f"frame_{n:04d}.bcc") for n in (1, 3, 10, 12345)]
    assert [n for n, _ in expand_sequence(str(tmp_path / "frame_%d.bcc"))] == [12345]
    (tmp_path / "a%b_7.npz").write_bytes(b"")
    assert expand_sequence(tmp_path / "a%%b_%d.npz") == [(7, tmp_path / "a%b_7.npz")]
    with pytest.raises(InputError, match="exactly one frame number field such as %04d \\(found 0\\)"):
        expand_sequence(tmp_path / "frame.bcc")
    with pytest.raises(InputError, match="found 2"):
        expand_sequence(tmp_path / "f_%d_%d.bcc")
    with pytest.raises(InputError, match="pads with spaces"):
        expand_sequence(tmp_path / "frame_%4d.bcc")
    with pytest.raises(InputError, match="no files match"):
        expand_sequence(tmp_path / "none_%04d.bcc")
    with pytest.raises(InputError, match="does not exist"):
        expand_sequence(tmp_path / "missing" / "f_%04d.bcc")


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(["v", "l", "f", "#", "o", "vt", "\\", ""]),
                          st.lists(st.one_of(st.integers(-5, 5).map(str), st.sampled_from(["1/2", "nan", "x", "1e400",
                                                                                           "0.5", "-0"])),
                                   max_size=7)), max_size=12))
def test_fuzz_obj_gives_a_scene_or_an_input_error(tmp_path, statements):
    p = tmp_path / "fuzz.obj"
    p.write_text("\n".join(" ".join([k, *args]) for k, args in statements))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            clvox.load_scene(p)
        except InputError as exc:
            assert str(exc).startswith(str(p))
