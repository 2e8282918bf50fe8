"""Argument checks with one message style, and quantities as messages and tables write them.

Every check raises :class:`InputError` reading ``<name> must be <what>, got <value!r>``, prefixed
by ``<where>: `` when a check concerns one input among several (a file, a yarn); on success it
returns the value as the caller uses it (a float, an int, the choice).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError


def fail(name: str, what: str, value, where=None) -> None:
    """Raise the :class:`InputError` of the module docstring."""
    raise InputError(f"{f'{where}: ' if where is not None else ''}{name} must be {what}, got {value!r}")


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
