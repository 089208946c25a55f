"""Parsing of operator text entries shared by the CLI and the GUI: numbers with SI prefixes
and units as operators type them (``parse_number``), ranges, number lists."""

from __future__ import annotations

import math
import re
import sys
from decimal import Decimal

import numpy as np

from afm_lab.config.limits import SIZES
from afm_lab.errors import InputError


def parse_range(text: str, field: str, max_points: int = SIZES.max_points) -> np.ndarray:
    """Parse ``start:stop:step`` (stop included when it falls on the grid) or a single
    finite value. The number of points is counted before the grid is made and refused
    over ``max_points``. Raises InputError naming ``field``."""
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        raise InputError(field, text, "expected START:STOP:STEP or one number") from None
    if len(parts) == 1:
        if not math.isfinite(parts[0]):
            raise InputError(field, text, "a finite number")
        return np.array(parts)
    if len(parts) != 3:
        raise InputError(field, text, "expected START:STOP:STEP or one number")
    start, stop, step = parts
    if step == 0 or not all(math.isfinite(p) for p in parts):
        raise InputError(field, text, "step must be a finite non-zero number")
    count = (stop - start) / step  # a float: no allocation, and inf/huge is seen here
    if not math.isfinite(count) or count + 1 > max_points:
        raise InputError(field, text, f"at most {max_points} points", f"the range has {count + 1:.4g} points")
    n = int(math.floor(count + 1e-9)) + 1
    if n < 1:
        raise InputError(field, text, "the range is empty (check the sign of STEP)")
    return start + step * np.arange(n)


def parse_float_list(text: str, field: str, unit: str | None = None) -> list[float]:
    """Parse ``a,b,c`` into floats (spaces around the numbers allowed; an empty item, as
    in ``1,,2`` or ``1,``, is refused); raises InputError naming ``field``. With ``unit``
    (``""`` for a unitless field) each item is read by ``parse_number`` (SI prefixes and
    the field's unit allowed, inf and nan refused)."""
    items = text.split(",")
    if len(items) > 1 and any(not p.strip() for p in items):
        raise InputError(field, text, "comma-separated numbers, none empty")
    if unit is not None:
        return [parse_number(p, field, unit) for p in items if p.strip()]
    try:
        return [float(p) for p in items if p.strip()]
    except ValueError:
        raise InputError(field, text, "expected comma-separated numbers") from None


# -- numbers as operators type them ------------------------------------------------------
#: SI prefixes an entry may carry, as powers of ten. ``u``, ``µ`` (micro sign) and ``μ``
#: (Greek mu) are all micro. Case matters (``m`` milli, ``M`` mega). Centi, deci, hecto
#: and peta are left out on purpose: ``c``, ``d``, ``h`` and ``P`` begin unit names
#: ("cycles", "deg", "Pa") more often than an operator means them as prefixes.
SI_PREFIXES: dict[str, int] = {
    "f": -15, "p": -12, "n": -9, "u": -6, "µ": -6, "μ": -6, "m": -3,
    "k": 3, "M": 6, "G": 9, "T": 12,
}
#: The prefix ``format_si`` writes for each power of ten.
_PREFIX_FOR_EXPONENT = {-15: "f", -12: "p", -9: "n", -6: "u", -3: "m", 0: "", 3: "k", 6: "M", 9: "G", 12: "T"}
#: Units a field's unit may begin with after a prefix ("nm" = n + m, "mV/V" = m + V/V).
#: A field unit that is none of these after its first letter ("samples", "cycles") has
#: no prefix: an entry's bare prefix scales it as it is (``100k`` samples = 100000).
_BASE_UNITS = ("Hz", "S/s", "Vpp", "V", "m", "s", "A", "N", "W", "g")
_NUMBER = re.compile(r"([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)(.*)$")


def _norm_unit(unit: str) -> str:
    """A unit as compared: no spaces, ``µ``/``μ`` written ``u``."""
    return "".join(unit.split()).replace("µ", "u").replace("μ", "u")


def _is_base(unit: str) -> bool:
    return any(unit == b or unit.startswith(b + "/") or unit.startswith(b + "(") for b in _BASE_UNITS)


def split_unit(unit: str) -> tuple[int, str]:
    """A field's unit as (power of ten of its prefix, unit without it): ``"nm"`` ->
    (-9, ``"m"``), ``"mV"`` -> (-3, ``"V"``), ``"Hz"`` -> (0, ``"Hz"``), ``"samples"``
    -> (0, ``"samples"``) (no known unit follows the ``s``)."""
    unit = _norm_unit(unit)
    if len(unit) > 1 and unit[0] in SI_PREFIXES and _is_base(unit[1:]):
        return SI_PREFIXES[unit[0]], unit[1:]
    return 0, unit


def _suffix_exponent(suffix: str, unit: str) -> int | None:
    """The power of ten that ``suffix`` (what follows the number) puts on a value in
    ``unit``; None when it is not ``unit`` with or without a prefix, nor a bare prefix."""
    suffix = _norm_unit(suffix)
    field_exp, base = split_unit(unit)
    if suffix == "":
        return 0
    if suffix == _norm_unit(unit):
        return 0
    if base and suffix == base:  # the unit without the field's prefix: "m" in a nm field
        return -field_exp
    if suffix[0] in SI_PREFIXES:
        rest = suffix[1:]
        if rest == "" or (base and rest == base):  # "294.9k", "294.9kHz", "750pm" in nm
            return SI_PREFIXES[suffix[0]] - field_exp
    return None


def parse_number(text: str, field: str, unit: str = "") -> float:
    """The number an operator typed into a field whose values are in ``unit``: a plain
    number (``-1.5``, ``1.2e-3``), with an SI prefix (``294.9k``, ``25M``, ``5u`` / ``5µ``),
    and/or with the field's unit (``294.9 kHz``, ``25 MS/s``, ``2 mV``, ``10 %``). Spaces
    between number and unit are optional.

    How the value is scaled: a bare number is in the field's unit. A unit, with or
    without a prefix, is converted to the field's unit (``0.75 nm`` in a nm field is
    0.75, ``750 pm`` is 0.75, ``0.75 nm`` in a metre field is 7.5e-10). A bare prefix
    applies to the field's unit without its own prefix, as if that unit were written
    after it (in a nm field ``1u`` is 1 µm = 1000 nm; in a Hz field ``294.9k`` is
    294900 Hz; in a unitless or ``samples`` field ``25M`` is 25e6). When a suffix reads
    both as a unit and as a bare prefix (``5 m`` in a nm field), the unit wins (5 m).
    The decimal text is scaled exactly (``0.1k`` is the float nearest 100, not 0.1*1000).

    ``-0`` is read as 0. Raises InputError naming ``field`` for empty text, text that is
    no number, inf or nan, a nonzero number too small for a float (``1e-400``, which would
    otherwise become 0), an unknown prefix or a unit other than the field's (``5 Hz`` in a
    V field)."""
    raw = str(text)
    stripped = raw.strip()
    match = _NUMBER.match(stripped)
    if not stripped or match is None:
        low = stripped.lower().lstrip("+-")
        if low in ("inf", "infinity", "nan"):
            raise InputError(field, raw, "a finite number")
        raise InputError(field, raw, "a number" + (f" in {unit}" if unit else "") + " (SI prefixes allowed: 294.9k, 2.5 M)")
    number, suffix = match.group(1), match.group(2).strip()
    exponent = _suffix_exponent(suffix, unit)
    if exponent is None and not (suffix[:1].isalpha() or suffix[:1] == "%"):
        raise InputError(field, raw, "a number" + (f" in {unit}" if unit else ""))
    if exponent is None:
        expected = f"a value in {unit} (with an SI prefix if wanted)" if unit else "a plain number (an SI prefix allowed, no unit)"
        raise InputError(field, raw, expected)
    exact = Decimal(number).scaleb(exponent)
    value = float(exact)
    if not math.isfinite(value):
        raise InputError(field, raw, "a finite number")
    if value == 0 and exact != 0:
        # a nonzero entry that underflowed: refused rather than silently taken as 0
        raise InputError(field, raw, f"0 or a magnitude of at least {sys.float_info.min:.3g}"
                         + (f" {unit}" if unit else ""))
    return value + 0.0  # "-0" is 0 (-0.0 + 0.0 == +0.0)


def format_si(value: float, unit: str = "") -> str:
    """``value`` (in ``unit``) as text with an SI prefix that ``parse_number`` reads back
    to the same float: ``294900.0, "Hz"`` -> ``"294.9 kHz"``, ``0.75, "nm"`` ->
    ``"750 pm"``, ``25e6, ""`` -> ``"25M"``. Digits as Python's shortest repr (exact).
    Raises InputError for inf or nan."""
    value = float(value)
    if not math.isfinite(value):
        raise InputError("value", value, "a finite number")
    field_exp, base = split_unit(unit)
    exact = Decimal(repr(value))
    if value == 0:
        return f"0 {unit}".strip() if unit else "0"
    total = exact.adjusted() + field_exp  # power of ten of the leading digit, in base units
    step = max(-15, min(12, (total // 3) * 3))
    mantissa = exact.scaleb(field_exp - step).normalize()
    text = _decimal_text(mantissa)
    prefix = _PREFIX_FOR_EXPONENT[step]
    if not unit:
        return text + prefix
    if not _is_base(base):
        # a unit with no prefix to trade ("samples", "%"): a bare prefix scales it as it is
        return f"{text}{prefix} {unit}"
    return f"{text} {prefix}{unit.strip()[1:] if field_exp else unit.strip()}"


def _decimal_text(d: Decimal) -> str:
    """A Decimal without exponent noise where it is short (``295``, ``0.75``), else in
    ``1.5E-20`` form; both are read by ``parse_number``."""
    if -7 <= d.adjusted() <= 15:
        return format(d, "f")
    return str(d)


def nudge_text(text: str, steps: int, field: str, unit: str = "", step: float | None = None,
               minimum: float | None = None, maximum: float | None = None,
               min_inclusive: bool = True, max_inclusive: bool = True,
               on_grid: bool = False) -> tuple[str, float]:
    """The entry ``text`` moved by ``steps`` steps, written as the operator wrote it (same
    prefix and unit): ``step`` (in ``unit``) or, when None, one unit of the last digit
    typed (``294.9k`` -> ``295.0k``). ``on_grid``: ``step`` is the value's quantum (a
    record length in multiples of 4), and the result lands on a multiple of it. An
    integer-looking entry stays integer-looking (``399`` + 1.0 -> ``400``, not ``400.0``).
    The result never passes ``minimum``/``maximum`` (in ``unit``): it is clamped to an
    inclusive limit; a move onto or past an exclusive one (``> 0``) leaves the entry as it
    is. Returns (text, value in ``unit``); raises InputError as ``parse_number`` for text
    that is no number."""
    parse_number(text, field, unit)  # the refusal, if any, is parse_number's
    match = _NUMBER.match(text.strip())
    assert match is not None
    number, suffix = Decimal(match.group(1)), match.group(2).strip()
    exponent = _suffix_exponent(suffix, unit) or 0
    if step is None:
        increment = Decimal(1).scaleb(number.as_tuple().exponent)  # type: ignore[arg-type]
    else:
        increment = Decimal(repr(float(step))).normalize().scaleb(-exponent)
    if on_grid and step is not None:
        # to the grid first: the next multiple in the direction of the move
        below = (number / increment).to_integral_value(rounding="ROUND_FLOOR") * increment
        if below != number:
            number = below if steps < 0 else below + increment
            steps -= 1 if steps > 0 else -1
    moved = number + steps * increment
    value = float(moved.scaleb(exponent))
    clamp = None
    if minimum is not None and (value < minimum or (not min_inclusive and value <= minimum)):
        clamp = minimum
        inclusive = min_inclusive
    elif maximum is not None and (value > maximum or (not max_inclusive and value >= maximum)):
        clamp = maximum
        inclusive = max_inclusive
    if clamp is not None:
        if not inclusive:
            return text.strip(), float(parse_number(text, field, unit))
        moved = Decimal(repr(float(clamp))).scaleb(-exponent)
        if on_grid and step is not None:  # the last multiple within the limit
            rounding = "ROUND_FLOOR" if clamp == maximum else "ROUND_CEILING"
            moved = (moved / increment).to_integral_value(rounding=rounding) * increment
        value = float(moved.scaleb(exponent))
    if "." not in match.group(1) and "e" not in match.group(1).lower() and moved == moved.to_integral_value():
        moved = moved.quantize(Decimal(1))  # no ".0" added to an integer-looking entry
    digits = _decimal_text(moved)
    spacer = " " if match.group(2)[:1].isspace() else ""
    return (digits + spacer + suffix if suffix else digits), value
