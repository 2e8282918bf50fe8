"""WIF weaving drafts: real files from tests/data/wif (MIT, see its README) and hand-made ones."""
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import clvox
from clvox.errors import InputError
from clvox.io import ReaderWarning, read_draft

DATA = Path(__file__).resolve().parents[1] / "data" / "wif"
GOOD = sorted((DATA / "desired_basic_wif").glob("*.wif")) + sorted((DATA / "basic_wif").glob("*.wif"))

# Interlacements worked out by hand from each file's [THREADING], [TIEUP] + [TREADLING] or
# [LIFTPLAN] (rising shed: an end is up where one of its shafts is raised). Rows are picks 1..6,
# columns ends 1..4; threading is end 1 -> shaft 2, 2 -> 3, 3 -> 4, 4 -> 1 in all three files.
HAND = {
    # tie-up 1={1,2,3} 2={2,3,4} 3={1,3,4} 4={1,2,4} 5={1,3} 6={2,4}; treadling 6,5,4,3,2,1
    "two color single treadles.wif": [[1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 1], [0, 1, 1, 1], [1, 1, 1, 0],
                                      [1, 1, 0, 1]],
    # tie-up 1={1} 2={2} 3={3} 4={4} 5={1,3} 6={2,4}; treadling {1,6} {5} {1,2,4} {1,3,4} {2,3,4} {1,2,3}
    "two color multiple treadles.wif": [[1, 0, 1, 1], [0, 1, 0, 1], [1, 0, 1, 1], [0, 1, 1, 1], [1, 1, 1, 0],
                                        [1, 1, 0, 1]],
    # lift plan {1,2,4} {1,3} {1,2,4} {1,3,4} {2,3,4} {1,2,3}
    "two color liftplan.wif": [[1, 0, 1, 1], [0, 1, 0, 1], [1, 0, 1, 1], [0, 1, 1, 1], [1, 1, 1, 0],
                               [1, 1, 0, 1]],
}


def load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReaderWarning)
        return clvox.load_scene(path, **kw)


def draft(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReaderWarning)
        return read_draft(path)


@pytest.mark.parametrize("path", GOOD, ids=lambda p: p.name)
def test_real_drafts_load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # anything but a ReaderWarning fails the test
        warnings.simplefilter("ignore", ReaderWarning)
        d = read_draft(path)
        s = d.to_scene()
    assert s.n_yarns == d.n_ends + d.n_picks
    assert d.interlacement().shape == (d.n_picks, d.n_ends)
    assert np.all(s.color >= 0) and np.all(s.color <= 1)


@pytest.mark.parametrize("name", sorted(HAND))
def test_interlacement_matches_hand_computation(name):
    d = draft(DATA / "desired_basic_wif" / name)
    expected = np.array(HAND[name], dtype=bool)
    np.testing.assert_array_equal(d.interlacement(), expected)
    s = d.to_scene()
    # warp end i's control point at pick j is above the cloth (+z) exactly where it is up, and the
    # weft's is below; yarns of radius r just touch (crimp 1): |z| = r
    r = 0.212 * 10 / 4  # [WARP] Spacing=0.212 cm, no thickness: radius = spacing / 4, in mm
    for i in range(4):
        np.testing.assert_allclose(s.yarn(i)[:, 2], np.where(expected[:, i], r, -r))
        np.testing.assert_allclose(s.yarn(i)[:, 0], i * 2.12)
    for j in range(6):
        np.testing.assert_allclose(s.yarn(4 + j)[:, 2], np.where(expected[j], -r, r))
    np.testing.assert_allclose(s.color[:4], 1.0)  # warp Color=1: white
    np.testing.assert_allclose(s.color[4:], [[1, 0, 0]] * 6)  # weft Color=2: red


def test_sinking_shed_inverts_interlacement(tmp_path):
    src = (DATA / "desired_basic_wif" / "two color single treadles.wif").read_text()
    assert "Rising Shed=true" in src
    p = tmp_path / "sinking.wif"
    p.write_text(src.replace("Rising Shed=true", "Rising Shed=false"))
    np.testing.assert_array_equal(draft(p).interlacement(), ~np.array(HAND["two color single treadles.wif"], bool))


def test_defaults_and_private_sections_by_hand():
    d = draft(DATA / "basic_wif" / "treadles with defaults and private sections.wif")
    # threading 1= 2=0 3=4 5=1 (end 4 absent); tie-up 1={1} 2={2,4} 3= 4=0; treadling {1,6} {5} {0,2,5} {0}
    # and picks 5 (weft colour 5=7 makes it a pick): only pick 1 raises shaft 1 (end 5), pick 3 shafts 2, 4 (end 3)
    assert (d.n_ends, d.n_picks) == (5, 5)
    expected = np.zeros((5, 5), bool)
    expected[0, 4] = expected[2, 2] = True
    np.testing.assert_array_equal(d.interlacement(), expected)
    table = {2: (255, 0, 0), 3: (0, 255, 0), 4: (0, 0, 255), 7: (255, 255, 15), 8: (255, 20, 255),
             10: (150, 50, 255)}
    np.testing.assert_allclose(d.warp.color, np.array([table[k] for k in (3, 4, 3, 3, 2)]) / 255)
    np.testing.assert_allclose(d.weft.color, np.array([table[k] for k in (8, 8, 10, 8, 7)]) / 255)
    np.testing.assert_allclose(d.warp.spacing, [2.12, 1.59, 2.12, 0.53, 2.12])  # cm -> mm, gaps = default
    np.testing.assert_allclose(d.weft.spacing, [0.53, 1.06, 2.12, 2.12, 2.12])
    assert d.warp.thickness is None and d.title.startswith("treadles with defaults")


def test_liftplan_with_defaults_repairs_with_warnings():
    p = DATA / "basic_wif" / "liftplan with defaults.wif"
    with pytest.warns(ReaderWarning) as rec:
        d = read_draft(p)
    text = "\n".join(str(w.message) for w in rec)
    assert "before the first section" in text
    assert "[THREADING] line 37: '3' has no '='" in text
    assert "ends 3..4 are on no shaft" in text
    # threading 1=3 2=2; lift plan {1,2,4} {} {0} {0,3,4}
    np.testing.assert_array_equal(d.interlacement(), [[0, 1], [0, 0], [0, 0], [1, 0]])


def test_per_thread_spacing_colour_and_positions():
    d = draft(DATA / "desired_basic_wif" / "many color liftplan and zeros.wif")
    s = d.to_scene()
    sx = np.array([2.12, 1.59, 1.06, 0.53, 2.12])
    x = np.concatenate([[0], np.cumsum((sx[1:] + sx[:-1]) / 2)])
    np.testing.assert_allclose([s.yarn(i)[0, 0] for i in range(5)], x)
    np.testing.assert_allclose(s.radius[:5], sx / 4)
    np.testing.assert_allclose(s.yarn(5)[:, 1], 0.0)  # pick 1 at y = 0
    np.testing.assert_allclose(s.color[:5], [[0, 1, 0], [0, 0, 1], [170 / 255] * 3, [1, 1, 1], [1, 0, 0]])


def test_thickness_units_and_large_draft():
    p = DATA / "desired_basic_wif" / "multi-byte liftplan.wif"
    d = draft(p)
    assert (d.n_ends, d.n_picks, d.shafts) == (641, 641, 17)
    assert d.warp.units.strip() == "Inches"
    np.testing.assert_allclose(d.warp.thickness, 0.04167 * 25.4)
    s = d.to_scene(units="cm")
    np.testing.assert_allclose(s.radius, 0.04167 * 2.54 / 2)
    np.testing.assert_allclose(s.yarn(1)[0, 0], 0.04167 * 2.54)
    np.testing.assert_allclose(s.color[0], np.array([68, 124, 123]) / 255)
    np.testing.assert_allclose(s.color[641], np.array([125, 62, 98]) / 255)


BAD = {
    "default warp color too big.wif": r"\[WARP\] line 82: Color=11 is not in \[COLOR TABLE\].*warp thread 1",
    "default warp color too small.wif": r"\[WARP\] line 82: Color=0 is not in",
    "default weft color too big.wif": r"\[WEFT\] line 88: Color=11",
    "default weft color too small.wif": r"\[WEFT\] line 88: Color=0",
    "missing liftplan.wif": r"needs \[LIFTPLAN\], or \[TIEUP\] and \[TREADLING\]; it has none",
    "missing tieup.wif": r"has \[TREADLING\] but lacks \[TIEUP\]",
    "missing treadling.wif": r"has \[TIEUP\] but lacks \[TREADLING\]",
    "missing_color_table_warp.wif": r"\[WARP COLORS\] line 69: thread 1 has colour 3, but the file has no "
                                    r"\[COLOR TABLE\]",
    "missing_color_table_weft.wif": r"\[WEFT COLORS\] line 69: .*no \[COLOR TABLE\]",
    "too many treadles in treadline.wif": r"\[TREADLING\] line 44: pick 1 uses treadle 7, but the loom has 6",
    "warp_color too big.wif": r"\[WEFT COLORS\] line 39: thread 6 has colour 11, which is not in",
    "warp_color too small.wif": r"\[WARP COLORS\] line 30: thread 1 has colour 0",
    "weft_color too big.wif": r"\[WEFT COLORS\] line 35: thread 1 has colour 11",
    "weft_color too small.wif": r"\[WARP COLORS\] line 32: thread 4 has colour 0",
}


def test_every_bad_file_is_covered():
    assert sorted(p.name for p in (DATA / "bad_wif").glob("*.wif")) == sorted(BAD)


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_drafts_raise_clear_errors(name):
    p = DATA / "bad_wif" / name
    with pytest.raises(InputError, match=BAD[name]) as exc:
        load(p)
    assert str(exc.value).startswith(str(p))


@pytest.mark.filterwarnings("ignore:.*Threads=:clvox.io.common.ReaderWarning")
@pytest.mark.parametrize("path", sorted((DATA / "warn_wif").glob("*.wif")), ids=lambda p: p.name)
def test_warn_drafts_load_with_a_warning(path):
    with pytest.warns(ReaderWarning, match=r"Color=(0|11) is not in \[COLOR TABLE\].*no thread uses it"):
        s = clvox.load_scene(path)
    assert s.n_yarns == 4 + 6


def test_options_override_the_file(tmp_path):
    p = DATA / "desired_basic_wif" / "two color single treadles.wif"
    s = load(p, radius=0.3, warp_spacing=1.0, weft_spacing=2.0, repeats=(2, 3), color=(0.5, 0.5, 0.5), twist=4.0)
    assert s.n_yarns == 8 + 18
    np.testing.assert_allclose(s.radius, 0.3)
    np.testing.assert_allclose(s.yarn(7)[0, 0], 7.0)
    np.testing.assert_allclose(s.yarn(0)[:, 1], 2.0 * np.arange(18))
    np.testing.assert_allclose(s.yarn(8)[:, 0], 1.0 * np.arange(8))
    np.testing.assert_allclose(s.color, 0.5)
    np.testing.assert_allclose(s.twist, 4.0)
    np.testing.assert_array_equal(s.yarn(4)[:, 2] > 0, s.yarn(0)[:, 2] > 0)  # end 5 repeats end 1
    with pytest.raises(InputError, match="option.*closed.*do not apply to .wif"):
        clvox.load_scene(p, closed=True)
    with pytest.raises(InputError, match="units must be one of"):
        load(p, units="furlong")
    with pytest.raises(InputError, match="color must be one RGB triple or one per yarn"):
        load(p, color=np.ones((3, 3)))
    spaced = load(p, warp_spacing=[1.0, 2.0, 1.0, 2.0], weft_spacing=4.0)
    np.testing.assert_allclose(spaced.radius, [0.25, 0.5, 0.25, 0.5] + [1.0] * 6)  # no thickness: spacing / 4
    per_yarn = load(p, radius=np.linspace(0.1, 0.5, 10))
    np.testing.assert_allclose(per_yarn.radius, np.linspace(0.1, 0.5, 10))
    with pytest.raises(InputError, match="radius must be one number or one per yarn \\(4 ends \\+ 6 picks\\)"):
        load(p, radius=[0.1, 0.2])


HEADER = """[WIF]
Version=1.1
[WEAVING]
Shafts=2
Treadles=2
Rising Shed=yes
[WARP]
Threads=4
Spacing=1
{units}
[WEFT]
Threads=2
Spacing=2
Units=decipoints
"""


def write(tmp_path, body, units="Units=centimeters", name="d.wif", encoding="utf-8"):
    p = tmp_path / name
    p.write_bytes((HEADER.format(units=units) + body).encode(encoding))
    return p


PLAIN = """[THREADING]
1=1
2=2
3=1
4=2
[TIEUP]
1=1
2=2
[TREADLING]
1=1
2=2
"""


def test_hand_made_plain_weave_units_and_text(tmp_path):
    p = write(tmp_path, "[TEXT]\nTitle=Tissé à la main ✓\n; a comment\n[PRIVATE X]\nanything goes here\n"
              + PLAIN.replace("[TIEUP]", "[ TIEUP ]   ; a comment after a header"))
    d = read_draft(p)
    assert d.title == "Tissé à la main ✓"
    np.testing.assert_array_equal(d.interlacement(), [[1, 0, 1, 0], [0, 1, 0, 1]])
    np.testing.assert_allclose(d.warp.spacing, 10.0)
    np.testing.assert_allclose(d.weft.spacing, 2 * 25.4 / 720)
    assert d.warp.color is None and d.weft.color is None
    s = d.to_scene()
    np.testing.assert_allclose(s.color, 1.0)
    # Windows-1252 text reads too
    q = write(tmp_path, "[TEXT]\nTitle=Tissé\n" + PLAIN, name="cp.wif", encoding="cp1252")
    assert read_draft(q).title == "Tissé"
    # CRLF line ends and a BOM
    r = tmp_path / "crlf.wif"
    r.write_bytes(b"\xef\xbb\xbf" + (HEADER.format(units="Units=cm") + PLAIN).replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(read_draft(r).interlacement(), [[1, 0, 1, 0], [0, 1, 0, 1]])


def test_zero_based_numbering(tmp_path):
    body = "[THREADING]\n0=1\n1=2\n2=1\n3=2\n[LIFTPLAN]\n0=1\n1=2\n"
    with pytest.warns(ReaderWarning, match=r"\[THREADING\] line \d+: thread numbers start at 0"):
        d = read_draft(write(tmp_path, body))
    assert d.n_ends == 4
    np.testing.assert_array_equal(d.interlacement(), [[1, 0, 1, 0], [0, 1, 0, 1]])


def test_missing_units_warns_and_assumes_centimeters(tmp_path):
    with pytest.warns(ReaderWarning, match=r"\[WARP\]: spacing or thickness is given without Units; assuming "
                                          r"centimeters"):
        d = read_draft(write(tmp_path, PLAIN, units=""))
    np.testing.assert_allclose(d.warp.spacing, 10.0)


@pytest.mark.parametrize("body, units, match", [
    (PLAIN.replace("3=1", "x=1"), "Units=cm", r"\[THREADING\] line 18: key 'X' is not a number"),
    (PLAIN.replace("3=1", "3=1a"), "Units=cm", r"\[THREADING\] line 18: '1a' is not a shaft number"),
    (PLAIN.replace("3=1", "3=-1"), "Units=cm", r"\[THREADING\] line 18: shaft -1 is negative"),
    (PLAIN, "Units=furlongs", r"\[WARP\] line 10: Units='furlongs' is not"),
    (PLAIN, "Units=cm\nThreads=four", r"\[WARP\] line \d+: THREADS='four' is not an integer"),
    (PLAIN.replace("[THREADING]\n1=1\n2=2\n3=1\n4=2\n", "[THREADING]\n"), "Units=cm",
     r"\[THREADING\] line 15: no end is threaded"),
    (PLAIN.replace("[TIEUP]\n1=1\n2=2\n", "[TIEUP]\n"), "Units=cm", r"it has \[TREADLING\] but lacks \[TIEUP\] \(empty\)"),
    ("[WARP SPACING]\n1=0\n" + PLAIN, "Units=cm", r"\[WARP SPACING\] line 16: 1='0' must be a positive number"),
    ("[WARP SPACING]\n1=abc\n" + PLAIN, "Units=cm", r"\[WARP SPACING\] line 16: 1='abc' is not a number"),
    ("[COLOR TABLE]\n1=0,0\n[WARP COLORS]\n1=1\n" + PLAIN, "Units=cm",
     r"\[COLOR TABLE\] line 16: colour 1 '0,0' must be three numbers"),
    ("[COLOR PALETTE]\nRange=0,999\n[COLOR TABLE]\n1=0,0,1000\n" + PLAIN, "Units=cm",
     r"\[COLOR TABLE\] line 18: colour 1 '0,0,1000' lies outside the palette range \[0, 999\]"),
    ("[COLOR PALETTE]\nRange=9\n[COLOR TABLE]\n1=0,0,0\n" + PLAIN, "Units=cm",
     r"\[COLOR PALETTE\] line 16: Range='9' must be two numbers"),
])
def test_unreadable_values_name_section_and_line(tmp_path, body, units, match):
    p = write(tmp_path, body, units=units)
    with pytest.raises(InputError, match=match) as exc:
        load(p)
    assert str(exc.value).startswith(str(p))


def test_not_a_wif_file(tmp_path):
    p = tmp_path / "x.wif"
    p.write_text("just some text\nwithout sections\n")
    with pytest.raises(InputError, match="not a WIF file: no \\[SECTION\\] headers"):
        clvox.load_scene(p)
    p.write_bytes(b"\x00\x01binary")
    with pytest.raises(InputError, match="binary content"):
        clvox.load_scene(p)
    p.write_text("[WIF]\nVersion=1.1\n")
    with pytest.raises(InputError, match="no \\[THREADING\\] section"):
        clvox.load_scene(p)


def test_colour_range_and_rgb_default(tmp_path):
    body = "[COLOR PALETTE]\nRange=0,999\nEntries=1\n[COLOR TABLE]\n1=999,0,0\n[WARP COLORS]\n2=1\n" + PLAIN
    p = write(tmp_path, body, units="Units=cm\nColor=1,0,999,0")
    with pytest.warns(ReaderWarning, match="no default Color; 2 threads without a colour of their own are white"):
        d = read_draft(p)
    np.testing.assert_allclose(d.warp.color, [[0, 1, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0]])
    np.testing.assert_allclose(d.weft.color, 1.0)


def test_liftplan_preferred_over_disagreeing_treadling(tmp_path):
    body = PLAIN + "[LIFTPLAN]\n1=2\n2=1\n"
    with pytest.warns(ReaderWarning, match=r"pick 1 raises shafts \[2\], but \[TIEUP\] and \[TREADLING\] give \[1\]"):
        d = read_draft(write(tmp_path, body))
    np.testing.assert_array_equal(d.interlacement(), [[0, 1, 0, 1], [1, 0, 1, 0]])


def test_woven_per_thread_spacing_and_radius_keep_uniform_behaviour():
    up = np.array([[1, 0], [0, 1]], bool)
    a = clvox.generate.woven(up, 2.0, 3.0, 0.4, repeats=(2, 2))
    b = clvox.generate.woven(up, [2.0, 2.0], [3.0, 3.0], warp_radius=[0.4, 0.4], weft_radius=0.4, repeats=2)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.radius, b.radius)
    c = clvox.generate.woven(up, [1.0, 3.0], [2.0, 2.0], warp_radius=[0.2, 0.6], weft_radius=0.4, repeats=(2, 1))
    np.testing.assert_allclose([c.yarn(i)[0, 0] for i in range(4)], [0, 2, 4, 6])
    np.testing.assert_allclose(c.radius, [0.2, 0.6, 0.2, 0.6, 0.4, 0.4])
    np.testing.assert_allclose(c.yarn(1)[:, 2], [-0.5, 0.5])  # (0.6 + 0.4) / 2, under then over
    with pytest.raises(InputError, match="weft_spacing is needed"):
        clvox.generate.woven(up, [1.0, 2.0])
    with pytest.raises(InputError, match="warp_spacing must be one value or one per thread"):
        clvox.generate.woven(up, [1.0, 2.0, 3.0], 1.0)


TOKENS = ["=", ",", "0", "-1", "999999999999", "", "[", "]", "abc", "1e400", "nan", ";", "[THREADING]", "[TIEUP]",
          "[LIFTPLAN]", "[COLOR TABLE]", "Range=5,5", "Units=bogus", "Threads=0", "Color=0,1,2,3", "Spacing=-1", "0=1"]


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(HAND)),
       edits=st.lists(st.tuples(st.integers(0, 80), st.integers(0, 2), st.sampled_from(TOKENS)), min_size=1,
                      max_size=6))
def test_fuzz_mutated_drafts_give_a_scene_or_an_input_error(tmp_path, name, edits):
    lines = (DATA / "desired_basic_wif" / name).read_text().split("\n")
    for at, op, token in edits:
        i = at % len(lines)
        if op == 0:
            del lines[i]
        elif op == 1:
            lines.insert(i, token)
        else:
            lines[i] = lines[i][: len(lines[i]) // 2] + token
    p = tmp_path / "fuzz.wif"
    p.write_text("\n".join(lines))
    try:
        load(p)
    except InputError as exc:
        assert str(exc).startswith(str(p))


def test_empty_liftplan_beside_a_treadling_is_ignored(tmp_path):
    with pytest.warns(ReaderWarning, match=r"\[LIFTPLAN\] line 26: the section is empty; ignored"):
        d = read_draft(write(tmp_path, PLAIN + "[LIFTPLAN]\n"))
    np.testing.assert_array_equal(d.interlacement(), [[1, 0, 1, 0], [0, 1, 0, 1]])
