"""WIF 1.1 weaving drafts (Weaving Information File) into woven scenes.

A WIF file is INI-style text: ``[SECTION]`` headers and ``key=value`` lines. What is read:

- ``[WEAVING]``: ``Shafts``, ``Treadles``, ``Rising Shed`` (default true).
- ``[THREADING]`` end = shaft[,shaft...]; ``[TIEUP]`` treadle = shafts; ``[TREADLING]`` pick =
  treadles; ``[LIFTPLAN]`` pick = shafts. A draft needs ``[LIFTPLAN]``, or ``[TIEUP]`` and
  ``[TREADLING]``; with both, the lift plan is used (and a disagreement warned about).
- ``[WARP]`` / ``[WEFT]``: ``Threads``, ``Color`` (a colour index, or ``index,r,g,b``),
  ``Spacing``, ``Thickness``, ``Units`` (Decipoints, Inches or Centimeters; millimeters and
  meters are accepted too). ``[WARP COLORS]``, ``[WARP SPACING]``, ``[WARP THICKNESS]`` and
  the ``WEFT`` ones give per-thread values; a thread without one takes the section default.
- ``[COLOR TABLE]`` index = r,g,b within ``[COLOR PALETTE]`` ``Range`` (default 0,255).
- ``[TEXT]`` ``Title``; ``[WIF]`` ``Source Program``.

Tolerated, as real files do: text before the first section, ``;`` comment lines, blank and
empty values (= the default), value 0 meaning "no shaft / no treadle", numbering from 0 instead
of 1 (detected from a thread key 0; warned), ``PRIVATE ...`` and unknown sections (skipped),
unknown keys in known sections (skipped: the WIF specification tells readers to ignore them),
UTF-8 (with or without BOM) or Windows-1252 text, CRLF line ends. Oddities draw a
:class:`~clvox.io.common.ReaderWarning` naming the file, section and line: a line without ``=``,
duplicate keys, an invalid default colour that no thread uses, ``Threads`` counts that disagree
with the data. What cannot be read is an :class:`~clvox.errors.InputError` naming the file,
section and line: numbers that are not numbers, missing tie-up / treadling / lift plan, a
treadle the loom lacks, colours outside the palette range or the table, spacings <= 0.

Thread counts. The draft's ends are those up to the last end threaded on a shaft or given a
per-thread colour, spacing or thickness; ends past it (on no shaft, so never interlaced) are
left out with a warning when ``Threads`` declares more. Picks likewise, up to the last pick
with a treadle or lift, or per-thread data.

Interlacement. Pick j raises the shafts of its lift plan line, or the tie-up shafts of its
treadles. With a rising shed, end i is *up* at pick j (passes over the weft, on the +z face)
where one of its shafts is raised; with a sinking shed the tied shafts sink, so it is up where
none of its shafts is tied. End 1 lies at x = 0, pick 1 at y = 0 (see :func:`clvox.io.generate.woven`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import one_of
from ..errors import InputError, OptionError
from ..types.profile import SliceProfile
from ..types.scene import Scene
from .common import warn
from .generate import MAX_CROSSINGS, check_repeats, per_thread_values, woven

#: Millimetres per unit of the WIF ``Units`` key (lower case, spaces removed).
WIF_UNITS_MM = {"decipoints": 25.4 / 720.0, "decipoint": 25.4 / 720.0, "inches": 25.4, "inch": 25.4, "in": 25.4,
                "centimeters": 10.0, "centimetres": 10.0, "centimeter": 10.0, "cm": 10.0,
                "millimeters": 1.0, "millimetres": 1.0, "millimeter": 1.0, "mm": 1.0,
                "meters": 1000.0, "metres": 1000.0, "meter": 1000.0, "m": 1000.0}
#: Millimetres per scene unit for ``units=``.
SCENE_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4, "um": 0.001}
#: Thread spacing (mm) used where neither the file nor an option gives one (about 25 ends per inch).
DEFAULT_SPACING_MM = 1.0
#: The most ends, or picks, a draft may have (an absurd thread number is an error, not an allocation).
MAX_THREADS = 2**20
#: The thread spacings and thicknesses a draft may give (mm): a tenth of a micrometre to ten metres.
#: Beyond, the scene's float32 arithmetic (squared distances, slice frames) loses the yarns.
THREAD_MM = (1e-4, 1e4)
#: The largest yarn radius, in spacings of its own system (warp or weft): thicker yarns would each
#: overlap several neighbours (the drafts of tests/data/wif reach a radius of one spacing).
MAX_RADIUS_SPACINGS = 2.0
#: Units assumed when a file gives spacing or thickness without ``Units``.
DEFAULT_WIF_UNITS = "centimeters"

_BOOL = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False, "0": False}
_THREAD_SECTIONS = ("THREADING", "TREADLING", "LIFTPLAN", "WARP COLORS", "WEFT COLORS", "WARP SPACING",
                    "WEFT SPACING", "WARP THICKNESS", "WEFT THICKNESS")


@dataclass
class ThreadSystem:
    """The warp (ends) or the weft (picks) of a draft, one entry per thread, thread 1 first.

    ``color``: (n, 3) RGB in [0, 1], or None when the file has no colours. ``spacing`` and
    ``thickness``: (n,) in millimetres, NaN where the file gives no value, or None when it gives
    none at all. ``units``: the ``Units`` value as written (None if absent).
    """

    count: int
    color: np.ndarray | None
    spacing: np.ndarray | None
    thickness: np.ndarray | None
    units: str | None


@dataclass
class WifDraft:
    """A parsed WIF draft. Shaft and treadle numbers are 1-based as in the file; lists run over
    ends (``threading``) or picks (``treadling``, ``liftplan``), thread 1 first."""

    path: Path
    title: str
    source: str
    rising_shed: bool
    shafts: int
    treadles: int
    threading: list[frozenset[int]]
    tieup: dict[int, frozenset[int]] | None
    treadling: list[frozenset[int]] | None
    liftplan: list[frozenset[int]] | None
    warp: ThreadSystem
    weft: ThreadSystem
    notes: list[str] = field(default_factory=list)

    @property
    def n_ends(self) -> int:
        return len(self.threading)

    @property
    def n_picks(self) -> int:
        return self.weft.count

    def lifted(self) -> list[frozenset[int]]:
        """Per pick, the shafts it selects: its lift plan line, else the tie-up of its treadles."""
        if self.liftplan is not None:
            return list(self.liftplan)
        tieup = self.tieup or {}
        return [frozenset().union(*(tieup.get(t, frozenset()) for t in treadles)) for treadles in self.treadling]

    def interlacement(self) -> np.ndarray:
        """(n_picks, n_ends) bool: True where end i passes over pick j (rising or sinking shed applied)."""
        lifted = self.lifted()
        column = {s: k for k, s in enumerate(sorted(frozenset().union(*self.threading)))}
        lift = np.zeros((self.n_picks, len(column)), dtype=np.int32)
        for j, shafts in enumerate(lifted):
            lift[j, [column[s] for s in shafts if s in column]] = 1
        thread = np.zeros((self.n_ends, len(column)), dtype=np.int32)
        for i, shafts in enumerate(self.threading):
            thread[i, [column[s] for s in shafts]] = 1
        selected = (lift @ thread.T) > 0
        return selected if self.rising_shed else ~selected

    def to_scene(self, *, radius=None, twist=None, profile: SliceProfile | None = None, color=None,
                 units: str = "mm", warp_spacing=None, weft_spacing=None, repeats=(1, 1),
                 crimp: float = 1.0, bend: float = 0.0) -> Scene:
        """The woven :class:`Scene` of this draft (see :func:`read` for the options)."""
        unit = str(units).lower()
        if unit not in SCENE_UNITS_MM:
            one_of("units", units, SCENE_UNITS_MM, where=self.path)
        per_mm = 1.0 / SCENE_UNITS_MM[unit]
        try:
            rx, ry = check_repeats(repeats)
            sx = per_thread_values(self._spacing(self.warp, self.weft, warp_spacing, per_mm), self.n_ends, rx,
                                   "warp_spacing")
            sy = per_thread_values(self._spacing(self.weft, self.warp, weft_spacing, per_mm), self.n_picks, ry,
                                   "weft_spacing")
        except OptionError as exc:
            raise exc.at(self.path) from None
        except InputError as exc:
            raise InputError(f"{self.path}: {exc}") from None
        lo, hi = (b * per_mm for b in THREAD_MM)
        for name, option, s in (("warp_spacing", warp_spacing, sx), ("weft_spacing", weft_spacing, sy)):
            if option is not None and not (np.all(s >= lo) and np.all(s <= hi)):
                raise OptionError(name, option, f"must lie within {lo:g}..{hi:g} scene units ({THREAD_MM[0]:g} to "
                                                f"{THREAD_MM[1]:g} mm)", self.path)
        if radius is None:  # thickness / 2, else a quarter of the spacing
            rw = np.tile(_fill(self.warp.thickness, np.nan, self.n_ends), rx) * 0.5 * per_mm
            rf = np.tile(_fill(self.weft.thickness, np.nan, self.n_picks), ry) * 0.5 * per_mm
            rw = np.where(np.isnan(rw), 0.25 * sx, rw)
            rf = np.where(np.isnan(rf), 0.25 * sy, rf)
        else:
            rw, rf = _split_per_yarn(self.path, "radius", radius, (), self.n_ends, self.n_picks, repeats)
            if not (np.all(np.isfinite(rw)) and np.all(np.isfinite(rf)) and rw.min() > 0 and rf.min() > 0):
                raise OptionError("radius", radius, "must be a positive number of scene units", self.path)
        for system, r, spacing in (("WARP", rw, sx), ("WEFT", rf, sy)):
            r_max, r_limit = float(np.max(r)), MAX_RADIUS_SPACINGS * float(spacing.min())
            if r_max > r_limit:
                why = (f"more than {MAX_RADIUS_SPACINGS:g} times the smallest {system.lower()} spacing "
                       f"{r_limit / MAX_RADIUS_SPACINGS:g}: each yarn would overlap several neighbours; at most "
                       f"{r_limit:g} (scene units)")
                if radius is not None:
                    raise OptionError("radius", radius, why, self.path)
                raise InputError(f"{self.path}: [{system}] Thickness: a yarn radius (half the thickness) of "
                                 f"{r_max:g}, {why}")
        warp_color, weft_color = self.warp.color, self.weft.color
        if color is not None:
            warp_color, weft_color = _split_per_yarn(self.path, "color", color, (3,), self.n_ends, self.n_picks,
                                                     repeats)
        elif (warp_color is None) != (weft_color is None):  # one system's colours given: the other's white
            warp_color, weft_color = ((1.0, 1.0, 1.0) if c is None else c for c in (warp_color, weft_color))
        try:
            return woven(self.interlacement(), sx, sy, warp_radius=rw, weft_radius=rf, repeats=repeats,
                         crimp=crimp, bend=bend, twist=0.0 if twist is None else twist, profile=profile,
                         warp_color=warp_color, weft_color=weft_color)
        except OptionError as exc:
            raise exc.at(self.path) from None
        except InputError as exc:
            raise InputError(f"{self.path}: {exc}") from None

    def _spacing(self, own: ThreadSystem, other: ThreadSystem, option, per_mm: float):
        """Per-thread spacing in scene units: the option as given (for :func:`woven`), else the file's,
        gaps filled with the median of this system, else of the other one, else the default."""
        if option is not None:
            return option
        fallback = DEFAULT_SPACING_MM
        for system in (own, other):
            if system.spacing is not None and np.isfinite(system.spacing).any():
                fallback = float(np.nanmedian(system.spacing))
                break
        s = _fill(own.spacing, np.nan, own.count)
        return np.where(np.isnan(s), fallback, s) * per_mm


def read(path: str | os.PathLike, *, radius=None, twist=None, profile: SliceProfile | None = None, color=None,
         units: str = "mm", warp_spacing=None, weft_spacing=None, repeats=(1, 1), crimp: float = 1.0,
         bend: float = 0.0) -> Scene:
    """The woven :class:`Scene` of a WIF draft: one yarn per warp end, then one per weft pick.

    ``units`` is the scene's length unit ("mm", "cm", "m", "in", "um"); the file's spacing and
    thickness are converted into it. ``warp_spacing`` / ``weft_spacing`` (scene units, one number
    or one per thread) override the file's; a thread without any takes the median spacing of its
    system, else of the other one, else :data:`DEFAULT_SPACING_MM`. ``radius`` (scene units)
    overrides the file's thickness / 2, which defaults to a quarter of the thread's spacing.
    ``color`` (an RGB triple, or one per yarn) overrides the file's colours; a file without
    colours gives no tint. ``twist`` (rad per scene unit, default 0) and ``profile`` go to the
    Scene; ``repeats`` (one int or (along x, along y)), ``crimp`` and ``bend`` to
    :func:`clvox.io.generate.woven`.
    """
    return read_draft(path).to_scene(radius=radius, twist=twist, profile=profile, color=color, units=units,
                                     warp_spacing=warp_spacing, weft_spacing=weft_spacing, repeats=repeats,
                                     crimp=crimp, bend=bend)


# ---------------------------------------------------------------------------------------------
# Parsing


@dataclass
class _Section:
    name: str
    line: int
    entries: list[tuple[str, str, int]] = field(default_factory=list)  # (KEY, value, line)


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.sections = _parse_ini(path)
        self.base_shift = self._numbering()

    def err(self, section: str, line: int | None, message: str) -> InputError:
        where = f"[{section}]" + (f" line {line}" if line else "")
        return InputError(f"{self.path}: {where}: {message}")

    def warn(self, section: str, line: int | None, message: str) -> None:
        where = f"[{section}]" + (f" line {line}" if line else "")
        warn(f"{self.path}: {where}: {message}")

    def has(self, name: str) -> bool:
        return name in self.sections

    def value(self, section: str, key: str) -> tuple[str, int] | None:
        """The last ``key`` of ``section`` (value, line); duplicates that disagree are warned about."""
        sec = self.sections.get(section)
        if sec is None:
            return None
        found = [(v, n) for k, v, n in sec.entries if k == key]
        if not found:
            return None
        if len({v for v, _ in found}) > 1:
            self.warn(section, found[-1][1], f"{key} is given {len(found)} times; using the last ({found[-1][0]!r})")
        return found[-1]

    def integer(self, section: str, key: str, minimum: int = 0) -> int | None:
        got = self.value(section, key)
        if got is None or got[0] == "":
            return None
        v, line = got
        try:
            n = int(v)
        except ValueError:
            raise self.err(section, line, f"{key}={v!r} is not an integer") from None
        if n < minimum:
            raise self.err(section, line, f"{key}={n} must be at least {minimum}")
        return n

    def number(self, section: str, key: str) -> tuple[float, int] | None:
        got = self.value(section, key)
        if got is None or got[0] == "":
            return None
        v, line = got
        return self.positive(section, line, key, v), line

    def positive(self, section: str, line: int, key: str, v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            raise self.err(section, line, f"{key}={v!r} is not a number") from None
        if not (np.isfinite(x) and x > 0):
            raise self.err(section, line, f"{key}={v!r} must be a positive number")
        return x

    def boolean(self, section: str, key: str, default: bool) -> bool:
        got = self.value(section, key)
        if got is None or got[0] == "":
            return default
        v, line = got
        if v.lower() not in _BOOL:
            raise self.err(section, line, f"{key}={v!r} is not a boolean (true/false, yes/no, on/off, 1/0)")
        return _BOOL[v.lower()]

    def _numbering(self) -> int:
        """1 if thread keys count from 0 (then every thread key is shifted up by one), else 0."""
        for name in _THREAD_SECTIONS:
            sec = self.sections.get(name)
            for key, _, line in sec.entries if sec else ():
                if key.strip() == "0":
                    self.warn(name, line, "thread numbers start at 0; the file is read as numbered from 0")
                    return 1
        return 0

    def indexed(self, section: str) -> dict[int, tuple[str, int]]:
        """``section``'s entries by their (1-based) number: {n: (value, line)}."""
        sec = self.sections.get(section)
        if sec is None:
            return {}
        shift = self.base_shift if section in _THREAD_SECTIONS else 0
        out: dict[int, tuple[str, int]] = {}
        for key, v, line in sec.entries:
            try:
                n = int(key) + shift
            except ValueError:
                raise self.err(section, line, f"key {key!r} is not a number") from None
            if n < 1:
                raise self.err(section, line, f"number {key} is out of range (numbers start at 1)")
            if n in out and out[n][0] != v:
                self.warn(section, line, f"{key} is given twice; using the last ({v!r})")
            out[n] = (v, line)
        return out

    def int_sets(self, section: str, what: str) -> dict[int, frozenset[int]]:
        """``n = a,b,c`` lines as {n: {a, b, c}}; 0 and empty values mean none."""
        out = {}
        for n, (v, line) in self.indexed(section).items():
            items = set()
            for tok in v.split(","):
                tok = tok.strip()
                if not tok:
                    continue
                try:
                    k = int(tok)
                except ValueError:
                    raise self.err(section, line, f"{tok!r} is not a {what} number") from None
                if k < 0:
                    raise self.err(section, line, f"{what} {k} is negative")
                if k:
                    items.add(k)
            out[n] = frozenset(items)
        return out


def read_draft(path: str | os.PathLike) -> WifDraft:
    """Parse a WIF file into a :class:`WifDraft` (module docs: what is read and tolerated)."""
    path = Path(path)
    r = _Reader(path)
    if not r.has("WIF"):
        warn(f"{path}: no [WIF] section; reading it as a WIF draft anyway")
    contents = r.sections.get("CONTENTS")
    for key, v, line in contents.entries if contents else ():
        if v.lower() in ("true", "yes", "on", "1") and key in (
                "THREADING", "TIEUP", "TREADLING", "LIFTPLAN", "COLOR TABLE", "WARP", "WEFT") and not r.has(key):
            r.warn("CONTENTS", line, f"lists [{key}], which the file lacks")

    rising = r.boolean("WEAVING", "RISING SHED", True)
    shafts_declared = r.integer("WEAVING", "SHAFTS", 0)
    treadles_declared = r.integer("WEAVING", "TREADLES", 0)

    if not r.has("THREADING"):
        raise InputError(f"{path}: no [THREADING] section: the file is not a readable weaving draft")
    threading = r.int_sets("THREADING", "shaft")
    if not any(threading.values()):
        raise r.err("THREADING", r.sections["THREADING"].line, "no end is threaded on a shaft")

    liftplan = r.int_sets("LIFTPLAN", "shaft") if r.has("LIFTPLAN") else None
    tieup = r.int_sets("TIEUP", "shaft") if r.has("TIEUP") else None
    treadling = r.int_sets("TREADLING", "treadle") if r.has("TREADLING") else None
    empty = {name for name, got in (("LIFTPLAN", liftplan), ("TIEUP", tieup), ("TREADLING", treadling))
             if got is not None and not got}
    liftplan = liftplan or None
    tieup = tieup or None
    treadling = treadling or None
    if liftplan is None and (tieup is None or treadling is None):
        have = [f"[{n}]" for n, g in (("TIEUP", tieup), ("TREADLING", treadling)) if g is not None]
        lack = [f"[{n}]" + (" (empty)" if n in empty else "")
                for n, g in (("TIEUP", tieup), ("TREADLING", treadling)) if g is None]
        raise InputError(f"{path}: the draft says nothing of which shafts each pick raises: it needs "
                         f"[LIFTPLAN]{' (empty)' if 'LIFTPLAN' in empty else ''}, or [TIEUP] and [TREADLING]"
                         + (f"; it has {' and '.join(have)} but lacks {' and '.join(lack)}" if have else
                            f"; it has none of them{' (' + ', '.join(sorted(empty)) + ' empty)' if empty else ''}"))
    for name in sorted(empty):
        r.warn(name, r.sections[name].line, "the section is empty; ignored")

    n_treadles = treadles_declared or 0
    if tieup is not None:
        top = max(tieup)
        if treadles_declared and top > treadles_declared:
            r.warn("TIEUP", r.indexed("TIEUP")[top][1],
                   f"treadle {top} is tied up, but [WEAVING] Treadles={treadles_declared}; using {top} treadles")
        n_treadles = max(n_treadles, top)
    if treadling is not None and (liftplan is None or tieup is not None):
        lines = r.indexed("TREADLING")
        for pick, treadles in treadling.items():
            if treadles and max(treadles) > n_treadles:
                raise r.err("TREADLING", lines[pick][1],
                            f"pick {pick} uses treadle {max(treadles)}, but the loom has {n_treadles} treadles")

    used = [s for d in (threading, liftplan or {}, tieup or {}) for v in d.values() for s in v]
    n_shafts = max([shafts_declared or 0, *used])
    if shafts_declared and n_shafts > shafts_declared:
        r.warn("WEAVING", r.value("WEAVING", "SHAFTS")[1],
               f"Shafts={shafts_declared}, but the draft uses shaft {n_shafts}; using {n_shafts} shafts")

    warp_data = _thread_data(r, "WARP")
    weft_data = _thread_data(r, "WEFT")
    last_end = max([i for i, s in threading.items() if s] + [max(d, default=0) for d in warp_data])
    picks = liftplan if liftplan is not None else treadling
    last_pick = max([j for j, s in picks.items() if s] + [max(d, default=0) for d in weft_data], default=0)
    if last_pick == 0:
        raise InputError(f"{path}: no pick raises a shaft or carries data: the draft has no weft")
    n_ends = _count(r, "WARP", last_end, "ends", "on no shaft")
    n_picks = _count(r, "WEFT", last_pick, "picks", "without treadle or lift")
    if n_ends > MAX_THREADS or n_picks > MAX_THREADS or n_ends * n_picks > MAX_CROSSINGS:
        raise InputError(f"{path}: the draft's thread numbers reach {n_ends} ends x {n_picks} picks, beyond what "
                         f"clvox reads ({MAX_THREADS} threads, {MAX_CROSSINGS} crossings)")

    if liftplan is not None and tieup is not None and treadling is not None:
        for j in range(1, n_picks + 1):
            via_tieup = frozenset().union(*(tieup.get(t, frozenset()) for t in treadling.get(j, ())))
            if via_tieup != liftplan.get(j, frozenset()):
                r.warn("LIFTPLAN", None, f"pick {j} raises shafts {sorted(liftplan.get(j, ()))}, but [TIEUP] "
                       f"and [TREADLING] give {sorted(via_tieup)}; using [LIFTPLAN]")
                break

    table = _color_table(r)
    warp = _system(r, "WARP", n_ends, table, warp_data)
    weft = _system(r, "WEFT", n_picks, table, weft_data)
    title = (r.value("TEXT", "TITLE") or ("", 0))[0]
    source = " ".join(v for v in ((r.value("WIF", "SOURCE PROGRAM") or ("", 0))[0],
                                  (r.value("WIF", "SOURCE VERSION") or ("", 0))[0]) if v)
    notes = [v for _, (v, _) in sorted(r.indexed("NOTES").items())] if r.has("NOTES") else []
    return WifDraft(
        path=path, title=title, source=source, rising_shed=rising, shafts=n_shafts, treadles=n_treadles,
        threading=[threading.get(i, frozenset()) for i in range(1, n_ends + 1)],
        tieup=tieup, treadling=None if treadling is None else [treadling.get(j, frozenset())
                                                                for j in range(1, n_picks + 1)],
        liftplan=None if liftplan is None else [liftplan.get(j, frozenset()) for j in range(1, n_picks + 1)],
        warp=warp, weft=weft, notes=notes)


def _thread_data(r: _Reader, system: str) -> list[dict[int, tuple[str, int]]]:
    """The non-empty per-thread colour, spacing and thickness entries of ``system``."""
    return [{n: vl for n, vl in r.indexed(f"{system} {what}").items() if vl[0] != ""}
            for what in ("COLORS", "SPACING", "THICKNESS")]


def _count(r: _Reader, system: str, last: int, what: str, empty: str) -> int:
    declared = r.integer(system, "THREADS", 0)
    if declared:
        line = r.value(system, "THREADS")[1]
        if last > declared:
            r.warn(system, line, f"Threads={declared}, but the draft has data up to {what[:-1]} {last}; "
                                 f"using {last} {what}")
        elif last < declared:
            gone = f"{what[:-1]} {declared} is" if last + 1 == declared else f"{what} {last + 1}..{declared} are"
            r.warn(system, line, f"Threads={declared}, but {gone} {empty} and carry no data; "
                                 f"left out ({declared - last} {what}; {last} kept)")
    return last


@dataclass
class _ColorTable:
    colors: dict[int, np.ndarray]  # index: RGB in [0, 1]
    lo: float
    hi: float

    def span(self) -> str:
        return f"{min(self.colors)}..{max(self.colors)}"


def _color_table(r: _Reader) -> _ColorTable | None:
    if not r.has("COLOR TABLE"):
        return None
    lo, hi = 0.0, 255.0
    got = r.value("COLOR PALETTE", "RANGE")
    if got is None:
        r.warn("COLOR PALETTE", None, "no Range for the colour table; assuming 0,255")
    else:
        v, line = got
        try:
            lo, hi = (float(t) for t in v.split(","))
        except ValueError:
            raise r.err("COLOR PALETTE", line, f"Range={v!r} must be two numbers 'min,max'") from None
        if not hi > lo:
            raise r.err("COLOR PALETTE", line, f"Range={v!r}: max must exceed min")
    form = r.value("COLOR PALETTE", "FORM")
    if form is not None and form[0].upper() not in ("", "RGB"):
        raise r.err("COLOR PALETTE", form[1], f"Form={form[0]!r}: only RGB colours are supported")
    table = {}
    for n, (v, line) in r.indexed("COLOR TABLE").items():
        table[n] = _rgb(r, "COLOR TABLE", line, f"colour {n}", v, lo, hi)
    if not table:
        raise r.err("COLOR TABLE", r.sections["COLOR TABLE"].line, "the section is empty")
    entries = r.integer("COLOR PALETTE", "ENTRIES", 0)
    if entries is not None and entries != len(table):
        r.warn("COLOR PALETTE", r.value("COLOR PALETTE", "ENTRIES")[1],
               f"Entries={entries}, but [COLOR TABLE] has {len(table)} colours")
    return _ColorTable(table, lo, hi)


def _rgb(r: _Reader, section: str, line: int, what: str, v: str, lo: float, hi: float) -> np.ndarray:
    try:
        rgb = np.array([float(t) for t in v.split(",")])
    except ValueError:
        raise r.err(section, line, f"{what} {v!r} must be three numbers r,g,b") from None
    if rgb.shape != (3,):
        raise r.err(section, line, f"{what} {v!r} must be three numbers r,g,b")
    if not (np.isfinite(rgb).all() and rgb.min() >= lo and rgb.max() <= hi):
        raise r.err(section, line, f"{what} {v!r} lies outside the palette range [{lo:g}, {hi:g}]")
    return (rgb - lo) / (hi - lo)


def _system(r: _Reader, system: str, count: int, table, data) -> ThreadSystem:
    colors, spacing, thickness = data
    units_got = r.value(system, "UNITS")
    if units_got is not None and not units_got[0]:
        units_got = None

    def millimetres() -> float:
        if units_got is None:
            r.warn(system, None, f"spacing or thickness is given without Units; assuming {DEFAULT_WIF_UNITS}")
            return WIF_UNITS_MM[DEFAULT_WIF_UNITS]
        key = units_got[0].lower().replace(" ", "")
        if key not in WIF_UNITS_MM:
            raise r.err(system, units_got[1], f"Units={units_got[0]!r} is not Decipoints, Inches or Centimeters")
        return WIF_UNITS_MM[key]

    mm = None

    def measure(name: str, per_thread: dict):
        nonlocal mm
        default = r.number(system, name.upper())
        if default is None and not per_thread:
            return None
        if mm is None:
            mm = millimetres()
        out = np.full(count, np.nan if default is None else default[0])
        if default is not None:
            _thread_mm(r, system, default[1], name, default[0], mm)
        for n, (v, line) in per_thread.items():
            out[n - 1] = r.positive(f"{system} {name.upper()}", line, str(n), v)
            _thread_mm(r, f"{system} {name.upper()}", line, str(n), out[n - 1], mm)
        return out * mm

    sp = measure("Spacing", spacing)
    th = measure("Thickness", thickness)
    return ThreadSystem(count, _colors(r, system, count, table, colors), sp, th,
                        None if units_got is None else units_got[0])


def _thread_mm(r: _Reader, section: str, line: int, key: str, value: float, mm: float) -> None:
    """A spacing or thickness ``value`` (the file's units, ``mm`` millimetres each) within THREAD_MM."""
    if not THREAD_MM[0] <= value * mm <= THREAD_MM[1]:
        raise r.err(section, line, f"{key}={value:g} is {value * mm:g} mm; a thread's spacing or thickness must lie "
                                   f"within {THREAD_MM[0]:g}..{THREAD_MM[1]:g} mm")


def _colors(r: _Reader, system: str, count: int, table: _ColorTable | None,
            per_thread: dict) -> np.ndarray | None:
    got = r.value(system, "COLOR")
    if got is not None and got[0] == "":
        got = None
    if table is None:
        if per_thread:
            n, (v, line) = next(iter(per_thread.items()))
            raise r.err(f"{system} COLORS", line, f"thread {n} has colour {v}, but the file has no [COLOR TABLE]")
        if got is None:
            return None
        if len(got[0].split(",")) != 4:
            r.warn(system, got[1], f"Color={got[0]!r} refers to a [COLOR TABLE] the file lacks; no colour used")
            return None
    lo, hi = (table.lo, table.hi) if table is not None else (0.0, 255.0)
    default = default_problem = None
    if got is not None:
        v, line = got
        parts = [p.strip() for p in v.split(",")]
        if len(parts) == 4:
            default = _rgb(r, system, line, "Color", ",".join(parts[1:]), lo, hi)
        else:
            try:
                idx = int(parts[0])
            except ValueError:
                raise r.err(system, line, f"Color={v!r} is not a colour index") from None
            if table is not None and idx in table.colors:
                default = table.colors[idx]
            elif table is None:
                default_problem = (line, f"Color={idx} refers to a [COLOR TABLE] the file lacks")
            else:
                default_problem = (line, f"Color={idx} is not in [COLOR TABLE] (colours {table.span()})")
    else:
        default_problem = (None, "no default Color")
    out = np.full((count, 3), np.nan)
    for n, (v, line) in per_thread.items():
        try:
            idx = int(v)
        except ValueError:
            raise r.err(f"{system} COLORS", line, f"colour {v!r} of thread {n} is not a colour index") from None
        if idx not in table.colors:
            raise r.err(f"{system} COLORS", line, f"thread {n} has colour {idx}, which is not in [COLOR TABLE] "
                                                  f"(colours {table.span()})")
        out[n - 1] = table.colors[idx]
    unset = np.isnan(out[:, 0])
    if default is not None:
        out[unset] = default
    elif unset.any():
        line, problem = default_problem
        if got is not None:
            raise r.err(system, line, f"{problem}, and {system.lower()} thread {int(np.flatnonzero(unset)[0]) + 1} "
                                      f"has no colour of its own")
        r.warn(system, None, f"{problem}; {int(unset.sum())} threads without a colour of their own are white")
        out[unset] = 1.0
    elif got is not None:
        r.warn(system, default_problem[0], f"{default_problem[1]}; no thread uses it, so it is ignored")
    return out


def _fill(values: np.ndarray | None, fill: float, count: int) -> np.ndarray:
    return np.full(count, fill) if values is None else values.copy()


def _split_per_yarn(path: Path, name: str, value, shape: tuple, n_ends: int, n_picks: int, repeats):
    """An option given once (``shape``) or per yarn of the tiled scene, as (warp part, weft part)."""
    try:
        c = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {name} must be numbers, got {value!r}") from None
    if c.shape == shape:
        return c, c
    rx, ry = check_repeats(repeats)
    ends, picks = n_ends * rx, n_picks * ry
    if c.shape == (ends + picks, *shape):
        return c[:ends], c[ends:]
    raise InputError(f"{path}: {name} must be {'one RGB triple' if shape else 'one number'} or one per yarn "
                     f"({ends} ends + {picks} picks), got shape {c.shape}")


def _parse_ini(path: Path) -> dict[str, _Section]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read WIF file ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise InputError(f"{path}: not a WIF file (binary content)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = raw.decode("cp1252")
        except UnicodeDecodeError:
            text = raw.decode("latin-1")
    sections: dict[str, _Section] = {}
    current: _Section | None = None
    stray = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith(";"):
            continue
        close = s.find("]")
        if s.startswith("[") and close > 0 and (close == len(s) - 1 or s[close + 1:].lstrip().startswith(";")):
            name = " ".join(s[1:close].split()).upper()
            if name in sections:
                warn(f"{path}: [{name}] line {lineno}: the section appears again; its entries are merged")
                current = sections[name]
            else:
                current = sections[name] = _Section(name, lineno)
            continue
        if current is None:
            stray.append(lineno)
            continue
        if current.name.startswith("PRIVATE") or current.name in ("TEXT", "NOTES"):
            if "=" in s:
                key, _, value = s.partition("=")
                current.entries.append((key.strip().upper(), value.strip(), lineno))
            continue
        if "=" not in s:
            warn(f"{path}: [{current.name}] line {lineno}: {s!r} has no '='; ignored")
            continue
        key, _, value = s.partition("=")
        current.entries.append((key.strip().upper(), value.strip(), lineno))
    if not sections:
        raise InputError(f"{path}: not a WIF file: no [SECTION] headers")
    if stray:
        warn(f"{path}: line {stray[0]}: {len(stray)} line(s) before the first section are ignored")
    return sections
