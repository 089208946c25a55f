"""Shared pieces of the CLI: the parser class, options generated from parameter
descriptions, JSON output, argument parsing helpers, progress lines."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from typing import Any, Callable

import numpy as np

from afm_lab.config.limits import SIZES
from afm_lab.config.params import Param, describe, validate_params
from afm_lab.errors import InputError


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2, and options that may be added
    only when the (sub)command is used (``defer``): a procedure's options come from its
    parameter dataclass, whose module is slow to import, so ``afm-lab --help`` and the
    other commands do not pay for it."""

    #: What counts as a negative number rather than an option: argparse's own pattern
    #: misses exponents, so ``--reference-v -1e6`` read "-1e6" as a missing argument, and
    #: SI prefixes and units (``--B -1.5k``, ``--reference-v -2mV``: ``parse_number``).
    NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?[a-zA-Z%/()µμ]*$|^-(inf|infinity|nan)$",
                                 re.IGNORECASE)

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self.NEGATIVE_NUMBER
        self._deferred: list[Callable[[argparse.ArgumentParser], None]] = []

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")

    def defer(self, add_options: Callable[[argparse.ArgumentParser], None]) -> None:
        """Call ``add_options(self)`` before this parser parses or prints its help."""
        self._deferred.append(add_options)

    def populate(self) -> None:
        """Add the deferred options now (idempotent)."""
        while self._deferred:
            self._deferred.pop(0)(self)

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        self.populate()
        namespace, extras = super().parse_known_args(args, namespace)
        bad = next((v for v in vars(namespace).values() if isinstance(v, InvalidValue)), None)
        if bad is not None:  # the command runs no further than raising it (main: one line, exit 2)
            namespace.func = bad.raise_error
        return namespace, extras

    def format_help(self) -> str:
        self.populate()
        return super().format_help()


def add_param_options(parser: argparse.ArgumentParser, params_cls, *, only=None, skip=(),
                      taken=()) -> list[str]:
    """Add one option per described field of the dataclass ``params_cls``
    (``afm_lab.config.params``): ``--field-name`` (and the description's shorter ``cli``
    name), the field's type, its default, and ``Param.help_text`` as the help. Fields
    in ``skip`` or ``taken`` (already added from another class), or not in ``only``
    when given, are left out. Returns the field names added (the ``args`` attributes)."""
    added = []
    for d in describe(params_cls):
        if d.name in skip or d.name in taken or (only is not None and d.name not in only):
            continue
        names = [d.option] + ([f"--{d.cli}"] if d.cli else [])
        text = d.help_text().replace("%", "%%")
        if d.kind == "bool":
            action = parser.add_argument(*names, dest=d.name, action=argparse.BooleanOptionalAction,
                                         default=d.default)
            action.help = text  # without argparse's own "(default: ...)": the text says it
        elif d.kind == "floats":  # comma-separated text, parsed (and named in errors) by params_from_args
            parser.add_argument(*names, dest=d.name, default=d.default, metavar="X,Y,...", help=text)
        elif d.kind == "str":
            parser.add_argument(*names, dest=d.name, default=d.default, choices=d.choices or None, help=text)
        else:
            parser.add_argument(*names, dest=d.name, type=param_type(d), default=d.default,
                                metavar="N" if d.kind == "int" else "X", help=text)
        added.append(d.name)
    return added


class InvalidValue:
    """An option's value that failed its check (``param_type``): ``Parser`` makes the
    command raise ``error`` instead of running, so the operator reads the same one line
    (``afm-lab: error: field=value is out of range: limit``, exit 2) as for any other
    bad input, and nothing is started."""

    def __init__(self, error: InputError) -> None:
        self.error = error

    def raise_error(self, args=None) -> int:
        raise self.error

    def __repr__(self) -> str:
        return f"InvalidValue({self.error})"


def param_type(desc: Param) -> Callable[[str], Any]:
    """An argparse ``type`` that parses an option's text with ``desc`` and checks it
    against the field's kind and limits (``Param.parse``: SI prefixes and the field's
    unit as in the GUI, ``--freq-hz 294.9k``, ``--freq-hz "294.9 kHz"``); a bad value becomes an
    ``InvalidValue`` naming the field, raised before the command starts."""

    def parse(text: str) -> Any:
        try:
            return desc.parse(text)
        except InputError as err:
            return InvalidValue(err)

    parse.__name__ = desc.kind
    return parse


def checked(name: str, kind: str = "float", *, unit: str = "", optional: bool = False, **limits) -> Callable[[str], Any]:
    """``param_type`` for a plain option: the value of field ``name`` of ``kind``
    ("float", "int") within ``limits`` (``Param``'s ``min``, ``max``, ``min_inclusive``,
    ``max_inclusive``, ``limit_note``)."""
    desc = Param(default=None, unit=unit, label=name, help="", kind=kind, name=name, optional=optional, **limits)
    parse = param_type(desc)
    parse.limit_text = desc.limit_text()  # type: ignore[attr-defined]
    return parse


def limit_help(text: str, type_fn: Callable[[str], Any]) -> str:
    """``text`` with the limits of a ``checked`` type appended (for ``--help``)."""
    limit = getattr(type_fn, "limit_text", "")
    return f"{text}; {limit}".replace("%", "%%") if limit else text


def check_seed(seed: int, field: str = "seed") -> int:
    """A noise seed numpy accepts (0 .. ``SIZES.max_seed``); raises InputError."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SIZES.max_seed:
        raise InputError(field, seed, f"a whole number 0 <= x <= {SIZES.max_seed}")
    return seed


#: The ``type`` of every ``--seed`` option.
SEED = checked("seed", "int", min=0, max=SIZES.max_seed)


def params_from_args(args: argparse.Namespace, params_cls, skip=(), **overrides):
    """An instance of ``params_cls`` from the options ``add_param_options`` added (fields
    absent from ``args`` or in ``skip`` keep their defaults; ``overrides`` win), every
    field checked against its description (``validate_params``) before it is used.
    Text of a ``"floats"`` field is parsed; raises InputError naming the field."""
    kwargs = {}
    for d in describe(params_cls):
        if d.name in skip or not hasattr(args, d.name):
            continue
        value = getattr(args, d.name)
        if isinstance(value, InvalidValue):
            raise value.error
        if isinstance(value, str) and d.kind == "floats":
            value = d.parse(value)
        kwargs[d.name] = value
    kwargs.update(overrides)
    params = params_cls(**kwargs)
    validate_params(params)
    return params


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and non-finite floats (-> null) for JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def emit_json(obj: Any) -> None:
    """Print exactly one JSON object on stdout."""
    sys.stdout.write(json.dumps(to_jsonable(obj)) + "\n")
    sys.stdout.flush()


def progress_line(prefix: str, stream=None) -> Callable[[float, str], None]:
    """A progress callback ``(fraction, status)`` that prints one line per update to
    stderr (so ``--json`` stdout stays one object)."""
    out = stream if stream is not None else sys.stderr

    def report(fraction: float, status: str = "") -> None:
        out.write(f"{prefix} {100.0 * fraction:5.1f}%  {status}\n")
        out.flush()

    return report


def load_config(path):
    """The ``RigSettings`` of the ``--config`` file ``path``, refused at load (InputError
    naming the key and the file) for anything a backend or the virtual AFM would refuse
    later: unknown option keys, wrong types, bad ``[rig.plant]`` fields."""
    from afm_lab.config.settings import load_rig_settings
    from afm_lab.errors import InputError
    from afm_lab.instruments.rig import check_settings

    settings = load_rig_settings(path, field="--config")
    try:
        check_settings(settings)
    except InputError as exc:
        where = f"in --config {path}"
        raise InputError(exc.field, exc.value, exc.limit, f"{exc.detail}; {where}" if exc.detail else where) from None
    return settings


def rig_settings_from(args):
    """The ``RigSettings`` that ``--config`` / ``--backend`` name (``--backend`` alone: every
    instrument on it with default resources, sim when neither is given; both: the backend
    must be the config's). Raises InputError."""
    from afm_lab.config.settings import INSTRUMENT_BACKENDS, RigSettings

    if args.config is None:
        return RigSettings.with_backend(args.backend or "sim")
    settings = load_config(args.config)
    backends = {getattr(settings, n).backend for n in INSTRUMENT_BACKENDS}
    if args.backend is not None and backends != {args.backend}:
        raise InputError("backend", args.backend,
                         f"the config's backends ({', '.join(sorted(backends))}); give --backend or --config")
    return settings
