"""One description per procedure parameter, carried in dataclass field metadata.

A parameter dataclass declares each field with ``param(default, unit=..., label=...,
help=..., min=..., max=...)``. The description (``Param``) is the single source of the
field's default, unit, limits, label and help text: the CLI options
(``afm_lab.cli.common.add_param_options``), the GUI forms
(``afm_lab.ui.experiments_panel.ParamsForm``) and the per-field validation
(``validate_params``) are all generated from it, so ``--help`` and the GUI tooltips say
the same thing (``Param.help_text``).

Kinds: ``"float"``, ``"int"``, ``"bool"``, ``"str"`` and ``"floats"`` (a tuple of
numbers, entered comma-separated). Cross-field limits (``span_hz < nominal_hz``) and
limits that depend on the rig stay in the procedures' ``validate``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.errors import InputError
from afm_lab.parsing import parse_float_list, parse_number

#: Key of the description in ``dataclasses.Field.metadata``.
METADATA_KEY = "afm_lab.param"
KINDS = ("float", "int", "bool", "str", "floats")


@dataclass(frozen=True)
class Param:
    """Description of one parameter. ``unit`` is ``""`` for a unitless one (given
    explicitly: ``param`` requires it). ``min``/``max`` bound the value (each element
    for ``"floats"``), inclusive unless ``min_inclusive``/``max_inclusive`` is False;
    ``optional`` allows None, whose meaning ``none_means`` states; ``choices`` lists the
    allowed values; ``min_items`` the fewest elements of a ``"floats"`` value;
    ``limit_note`` is appended to the limit text (why the limit is there). ``cli`` is an
    extra, shorter option name kept for the command line (e.g. ``"target-nm"``).
    ``step`` (in ``unit``) is what the entry's Up/Down keys add or take away (None: one
    unit of the last digit typed); ``on_grid``: the step is the value's quantum (a record
    length in multiples of 4 samples) and a nudge lands on a multiple of it."""

    default: Any
    unit: str
    label: str
    help: str
    kind: str
    name: str = ""
    min: float | None = None
    max: float | None = None
    min_inclusive: bool = True
    max_inclusive: bool = True
    optional: bool = False
    none_means: str = ""
    choices: tuple = ()
    min_items: int = 0
    limit_note: str = ""
    cli: str = ""
    step: float | None = None
    on_grid: bool = False

    # -- texts -------------------------------------------------------------------------
    @property
    def option(self) -> str:
        """The command-line option generated from the field name (``--span-hz``)."""
        return "--" + self.name.replace("_", "-")

    def limit_text(self) -> str:
        """The allowed values, in the field's unit: ``"> 0 Hz"``, ``"0 < x <= 0.5"``,
        ``"one of up, down"``; empty when anything of the kind goes."""
        unit = f" {self.unit}" if self.unit else ""
        _num = _int_text if self.kind == "int" else _float_text  # a count in full: 4294967295
        lo_op = ">=" if self.min_inclusive else ">"
        hi_op = "<=" if self.max_inclusive else "<"
        if self.min is not None and self.max is not None:
            text = (f"{_num(self.min)} {'<=' if self.min_inclusive else '<'} x {hi_op} "
                    f"{_num(self.max)}{unit}")
        elif self.min is not None:
            text = f"{lo_op} {_num(self.min)}{unit}"
        elif self.max is not None:
            text = f"{hi_op} {_num(self.max)}{unit}"
        elif self.choices:
            text = "one of " + ", ".join(str(c) for c in self.choices)
        else:
            text = ""
        if self.kind == "floats":
            many = "one or more" if self.min_items <= 1 else f"{self.min_items} or more"
            text = f"{many} comma-separated numbers" + (f", each {text}" if text else "")
        if self.limit_note:
            text = f"{text} {self.limit_note}" if text else self.limit_note
        return text

    def help_text(self) -> str:
        """The one help line of the CLI option and the GUI tooltip: help (unit), limits,
        what None (an empty entry, an option not given) means, and the default."""
        parts = [f"{self.help} [{self.unit}]" if self.unit else self.help]
        limit = self.limit_text()
        if limit:
            parts.append(limit)
        if self.optional:
            parts.append(f"unset: {self.none_means}" if self.none_means else "may be unset")
        parts.append(f"default {self.format(self.default) or 'unset'}")
        return "; ".join(parts)

    def format(self, value: Any) -> str:
        """``value`` as the text of an entry (``""`` for None; floats to 10 digits)."""
        if value is None:
            return ""
        if self.kind == "floats":
            return ",".join(f"{float(v):g}" for v in value)
        if isinstance(value, bool):
            return str(value)
        if isinstance(value, float):
            return f"{value:.10g}"
        return str(value)

    # -- parsing and checking ---------------------------------------------------------
    def parse(self, text: str) -> Any:
        """Parse an entry's text into a value of the field's kind, then ``check`` it.
        Numbers are read by ``afm_lab.parsing.parse_number`` in the field's unit (SI
        prefixes and units as operators type them: ``294.9k``, ``294.9 kHz``, ``0.75 nm``).
        Empty text is None for an optional field. Raises InputError naming the field."""
        text = str(text).strip()
        if text == "" and self.optional:
            return None
        if self.kind == "floats":
            return self.check(tuple(parse_float_list(text, self.name, self.unit)))
        if self.kind == "str":
            return self.check(text)
        if self.kind == "bool":
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise InputError(self.name, text, "true or false")
            return self.check(low in ("true", "1", "yes", "on"))
        try:
            number = parse_number(text, self.name, self.unit)
        except InputError as err:
            raise InputError(self.name, text, err.limit + (" (or empty)" if self.optional else "")) from None
        if self.kind == "int":
            if number != int(number):
                raise InputError(self.name, text, "a whole number")
            try:
                return self.check(int(number))
            except InputError as err:  # a huge count as 1e+308, not its 309 digits
                if abs(number) < 1e15 or err.field != self.name:
                    raise
                raise InputError(self.name, f"{number:g}", err.limit) from None
        return self.check(number)

    def check(self, value: Any) -> Any:
        """``value`` if it is of the field's kind and within its limits, else
        InputError(name, value, limit) with the limit in the field's unit."""
        if value is None:
            if self.optional:
                return None
            raise InputError(self.name, value, "a value is required")
        if self.kind == "bool":
            if not isinstance(value, (bool, int)) or value not in (0, 1):
                raise InputError(self.name, value, "true or false")
            return value
        if self.kind == "str":
            if not isinstance(value, str):
                raise InputError(self.name, value, "text")
            if self.choices and value not in self.choices:
                raise InputError(self.name, value, self.limit_text())
            return value
        if self.kind == "floats":
            try:
                items = tuple(value)
            except TypeError:
                raise InputError(self.name, value, self.limit_text()) from None
            if len(items) < max(self.min_items, 1):
                raise InputError(self.name, value, self.limit_text())
            for item in items:
                self._check_number(item, value)
            return value
        self._check_number(value, value)
        return value

    def _check_number(self, number: Any, shown: Any) -> None:
        if isinstance(number, bool) or not isinstance(number, Real):
            raise InputError(self.name, shown, "a number")
        if not math.isfinite(float(number)):
            raise InputError(self.name, shown, "a finite number" + (f", {self.limit_text()}" if self.limit_text() else ""))
        if self.kind == "int" and not (isinstance(number, Integral) or float(number).is_integer()):
            raise InputError(self.name, shown, "a whole number")
        value = float(number)
        ok = True
        if self.min is not None:
            ok = value >= self.min if self.min_inclusive else value > self.min
        if ok and self.max is not None:
            ok = value <= self.max if self.max_inclusive else value < self.max
        if ok and self.choices and number not in self.choices:
            ok = False
        if not ok:
            raise InputError(self.name, shown, self.limit_text())


def _float_text(x: float) -> str:
    return f"{x:g}"


def _int_text(x: float) -> str:
    # in full up to 1e15 (4294967295); beyond, a huge value as 1e+308, not 309 digits
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _kind_of(default: Any) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, Integral):
        return "int"
    if isinstance(default, Real):
        return "float"
    if isinstance(default, str):
        return "str"
    if isinstance(default, tuple):
        return "floats"
    raise TypeError(f"cannot tell the kind of parameter default {default!r}; give kind=")


def param(default: Any, *, unit: str, label: str, help: str, kind: str | None = None,
          min: float | None = None, max: float | None = None, min_inclusive: bool = True,
          max_inclusive: bool = True, optional: bool | None = None, none_means: str = "",
          choices: tuple = (), min_items: int = 0, limit_note: str = "", cli: str = "",
          step: float | None = None, on_grid: bool = False):
    """A dataclass field whose metadata holds the parameter's description (``Param``).

    ``unit`` is required (``""`` for a unitless value). ``kind`` defaults from the
    default's type (a None default needs it); ``optional`` defaults to ``default is
    None``; ``step`` (in ``unit``, > 0) is the entry's Up/Down nudge (``on_grid``: it is
    the value's quantum). Raises TypeError for
    an unknown kind, a default outside the limits or a step that is not a positive number.
    """
    if kind is None:
        kind = _kind_of(default)
    if kind not in KINDS:
        raise TypeError(f"parameter kind {kind!r} is not one of {KINDS}")
    if optional is None:
        optional = default is None
    desc = Param(default=default, unit=unit, label=label, help=help, kind=kind, min=min, max=max,
                 min_inclusive=min_inclusive, max_inclusive=max_inclusive, optional=optional,
                 none_means=none_means, choices=tuple(choices), min_items=min_items, limit_note=limit_note,
                 cli=cli, name=label, step=step, on_grid=on_grid)
    if step is not None and not (isinstance(step, Real) and math.isfinite(step) and step > 0):
        raise TypeError(f"parameter step must be a positive number, not {step!r}")
    try:
        desc.check(default)
    except InputError as err:
        raise TypeError(f"parameter default breaks its own limits: {err}") from None
    return dataclasses.field(default=default, metadata={METADATA_KEY: desc})


def describe(params_cls) -> tuple[Param, ...]:
    """The descriptions of a parameter dataclass (class or instance), in field order,
    each with its ``name``. Raises TypeError for a field declared without ``param``."""
    out = []
    for f in dataclasses.fields(params_cls):
        desc = f.metadata.get(METADATA_KEY)
        if desc is None:
            raise TypeError(f"{getattr(params_cls, '__name__', type(params_cls).__name__)}.{f.name} "
                            "has no parameter description (declare it with param(...))")
        out.append(dataclasses.replace(desc, name=f.name))
    return tuple(out)


def description(params_cls, name: str) -> Param:
    """The description of field ``name``; KeyError when there is none."""
    for desc in describe(params_cls):
        if desc.name == name:
            return desc
    raise KeyError(name)


def validate_params(params) -> None:
    """Check every described field of the dataclass instance ``params`` against its
    kind and limits; raises InputError(field, value, limit) for the first that breaks one."""
    for desc in describe(params):
        desc.check(getattr(params, desc.name))


# -- drive sweep plans and switching (the Drive panel and ``afm-lab drive``) ----------------
#: Limits of a drive frequency (Hz): above 0, below the Nyquist frequency of the
#: generator's top sample rate (``afm-lab drive design/plan`` and the sweep plan).
DRIVE_FREQ_LIMITS: dict[str, Any] = dict(min=0.0, min_inclusive=False, max=FGEN_5421.max_sample_rate_hz / 2,
                                         limit_note=f"(half the {FGEN_5421.model}'s top sample rate)")
#: Sweep directions (``afm_lab.drive.plan.DIRECTIONS``).
SWEEP_DIRECTIONS = ("up", "down", "up-down")


@dataclass(frozen=True)
class SweepPlanEntries:
    """A frequency sweep of the drive: first and last frequency, step, direction."""

    start_hz: float = param(LAB.resonance_hz - 5e3, unit="Hz", label="Start", help="first frequency of the sweep",
                            **DRIVE_FREQ_LIMITS)
    stop_hz: float = param(LAB.resonance_hz + 5e3, unit="Hz", label="Stop",
                           help="last frequency of the sweep (>= start)", **DRIVE_FREQ_LIMITS)
    step_hz: float = param(100.0, unit="Hz", label="Step",
                           help="frequency step (at least the record's resolution fs/N)", **DRIVE_FREQ_LIMITS)
    direction: str = param("up", unit="", label="Direction", help="up, down, or up then back down",
                           choices=SWEEP_DIRECTIONS)


@dataclass(frozen=True)
class DriveSwitchEntries:
    """How the Drive panel loads records: the gain headroom of a (re)started record."""

    gain_headroom: float = param(1.5, unit="x peak", label="B headroom", min=1.0, max=10.0,
                                 help="gain at a (re)start as a multiple of the record's peak: a later B or A whose "
                                      "peak is up to this factor larger switches phase-continuously, no restart")
