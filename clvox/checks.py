"""Argument checks with one message style, and quantities as messages and tables write them.

Every check raises :class:`InputError` reading ``<name> must be <what>, got <value!r>``, prefixed
by ``<where>: `` when a check concerns one input among several (a file, a yarn); on success it
returns the value as the caller uses it (a float, an int, the choice).
"""
from __future__ import annotations

import math
import os

import numpy as np

from .errors import InputError


def fail(name: str, what: str, value, where=None) -> None:
    """Raise the :class:`InputError` of the module docstring (the value as :func:`shown`)."""
    raise InputError(f"{f'{where}: ' if where is not None else ''}{name} must be {what}, got {shown(value)}")


SHOWN_CHARS = 60  # a value's repr is cut at this length in a message


def shown(value) -> str:
    """``value`` as a message shows it: its repr (cut at ``SHOWN_CHARS``), an array of more than
    a few numbers by its shape and dtype, any other object by its type (``a Scene``)."""
    if isinstance(value, np.ndarray) and value.size > 6:
        return f"an array of shape {value.shape} ({value.dtype})"
    if value is None or isinstance(value, (str, bytes, int, float, complex, np.generic, np.ndarray, tuple, list,
                                           dict, os.PathLike)):
        text = repr(value)
        return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS - 3] + "..."
    return f"a {type(value).__name__}"


def _unit(unit: str) -> str:
    return f" ({unit})" if unit else ""


def one_of(name: str, value, choices, *, unit: str = "", where=None, types: tuple | None = None):
    """``value`` if it is one of ``choices`` (which the message lists), and of ``types`` where given
    (a bool is never taken for 0 or 1)."""
    try:
        ok = value in choices and not (isinstance(value, bool) and not any(isinstance(c, bool) for c in choices))
    except TypeError:
        ok = False
    ok = ok and (types is None or isinstance(value, types))
    if not ok:
        fail(name, f"one of {', '.join(map(str, choices))}{' ' + unit if unit else ''}", value, where)
    return value


def _real(value) -> float:
    """``value`` as a float where it is a real number (not a bool, a string or an array), else NaN."""
    if isinstance(value, (bool, str, bytes, np.bool_)) or np.ndim(value) != 0:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def number(name: str, value, *, unit: str = "", where=None) -> float:
    """``value`` as a finite float."""
    v = _real(value)
    if not math.isfinite(v):
        fail(name, f"a finite number{_unit(unit)}", value, where)
    return v


def positive(name: str, value, *, unit: str = "", where=None) -> float:
    """``value`` as a finite float > 0."""
    v = _real(value)
    if not (math.isfinite(v) and v > 0):
        fail(name, f"a positive number{_unit(unit)}", value, where)
    return v


def nonnegative(name: str, value, *, unit: str = "", where=None) -> float:
    """``value`` as a finite float >= 0."""
    v = _real(value)
    if not (math.isfinite(v) and v >= 0):
        fail(name, f"a finite number >= 0{_unit(unit)}", value, where)
    return v


def positive_int(name: str, value, *, unit: str = "", where=None) -> int:
    """``value`` as an int >= 1 (an integral float such as 2.0 is taken)."""
    v = _real(value)
    if not (math.isfinite(v) and v == int(v) and v >= 1):
        fail(name, f"a positive integer{_unit(unit)}", value, where)
    return int(v)


def nonnegative_int(name: str, value, *, unit: str = "", where=None) -> int:
    """``value`` as an int >= 0 (an integral float such as 2.0 is taken)."""
    v = _real(value)
    if not (math.isfinite(v) and v == int(v) and v >= 0):
        fail(name, f"an integer >= 0{_unit(unit)}", value, where)
    return int(v)


def within(name: str, value, lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False, unit: str = "",
           where=None) -> float:
    """``value`` as a float in [lo, hi] (an end excluded where ``open_lo`` / ``open_hi``)."""
    v = _real(value)
    if not (math.isfinite(v) and (v > lo if open_lo else v >= lo) and (v < hi if open_hi else v <= hi)):
        fail(name, f"a number in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}{_unit(unit)}",
             value, where)
    return v


def instance(name: str, value, types, what: str, *, where=None):
    """``value`` if it is an instance of ``types``; ``what`` names them (e.g. ``"a clvox.Camera"``)."""
    if not isinstance(value, types):
        fail(name, what, value, where)
    return value


def flag(name: str, value, *, where=None) -> bool:
    """``value`` as a bool: True or False (numpy's too), not a string, a number or None."""
    if not isinstance(value, (bool, np.bool_)):
        fail(name, "True or False", value, where)
    return bool(value)


def callback(name: str, value, *, where=None):
    """``value`` if it is None or callable."""
    if value is not None and not callable(value):
        fail(name, "None or a function", value, where)
    return value


def _floats(value) -> np.ndarray | None:
    """``value`` as a 1-D float64 array where it is a sequence of real numbers, else None."""
    try:
        if isinstance(value, (str, bytes)) or np.ndim(value) != 1:
            return None
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return None if any(isinstance(x, (bool, str, bytes, np.bool_)) for x in value) else a


_COUNTS = {2: "two", 3: "three", 4: "four"}


def vector(name: str, value, n: int = 3, *, unit: str = "", where=None) -> tuple[float, ...]:
    """``value`` as a tuple of ``n`` finite floats (a point or a direction)."""
    a = _floats(value)
    if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
        fail(name, f"{_COUNTS.get(n, n)} finite numbers{_unit(unit)}", value, where)
    return tuple(float(x) for x in a)


def color(name: str, value, *, alpha: bool = False, where=None) -> tuple[float, ...]:
    """``value`` as an RGB triple in [0, 1]; with ``alpha``, RGB (taken opaque) or RGBA, returned
    as the four straight RGBA values."""
    a = _floats(value)
    sizes = (3, 4) if alpha else (3,)
    if a is None or a.shape not in [(k,) for k in sizes] or not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        fail(name, f"{'RGB or RGBA' if alpha else 'RGB, three numbers'} in [0, 1]", value, where)
    if alpha and a.shape == (3,):
        a = np.append(a, 1.0)
    return tuple(float(x) for x in a)


def fmt_bytes(n: float) -> str:
    """``n`` bytes in GiB, MiB or KiB with two decimals (whole bytes below 1 KiB)."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{int(n)} B"


def fmt_count(n: int) -> str:
    """A count in k, M or G with two decimals (whole below 1000)."""
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return str(int(n))
