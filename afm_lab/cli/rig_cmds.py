"""``afm-lab rig check [--backend NAME] [--config FILE] [--json]``: the non-destructive
part of the backend contract (``instruments.selfcheck``) against the rig that is
connected. Exit status 0 when every check passes, 1 when one fails, 2 for bad input.
A rig that cannot be opened (no driver runtime, nothing listening) is one failed check
named ``open`` whose detail is the error.

JSON: ``{"backend", "checks": [{"name", "ok", "detail"}], "passed", "failed"}``
(``passed`` / ``failed`` are counts).
"""

from __future__ import annotations

import argparse
import sys

from afm_lab.cli.common import emit_json, rig_settings_from
from afm_lab.config.backends import BACKEND_NAMES

#: Keys of ``rig check --json``, in order.
CHECK_KEYS = ("backend", "checks", "passed", "failed")


def open_rig(settings):
    """The rig ``settings`` describe, to check (opened here, closed by the caller)."""
    from afm_lab.instruments.rig import build_rig

    return build_rig(settings)


def backend_label(settings) -> str:
    """The backend name ``rig check`` reports for ``settings`` (as ``Rig.backend``: one
    name, or ``generator=ni, digitizer=ni, daq=sim`` for a mixed rig)."""
    from afm_lab.config.settings import INSTRUMENT_BACKENDS

    chosen = {n: getattr(settings, n).backend for n in INSTRUMENT_BACKENDS}
    names = set(chosen.values())
    return names.pop() if len(names) == 1 else ", ".join(f"{n}={b}" for n, b in chosen.items())


def open_failed_result(backend: str, exc: Exception) -> dict:
    """The ``--json`` object when the rig cannot be opened: one failed check ``open``."""
    detail = " ".join(str(exc).split()) or type(exc).__name__
    return {"backend": backend, "checks": [{"name": "open", "ok": False, "detail": detail}],
            "passed": 0, "failed": 1}


def check_result(rig) -> dict:
    """Run every check on ``rig``: the ``--json`` object (``CHECK_KEYS``)."""
    from afm_lab.instruments.selfcheck import run_checks

    checks = run_checks(rig)
    passed = sum(1 for c in checks if c.ok)
    return {"backend": rig.backend, "checks": [c.as_dict() for c in checks],
            "passed": passed, "failed": len(checks) - passed}


def _print_table(result: dict, out=None) -> None:
    out = out if out is not None else sys.stdout
    width = max((len(c["name"]) for c in result["checks"]), default=5)
    out.write(f"rig check on {result['backend']}\n")
    for c in result["checks"]:
        out.write(f"  {'ok  ' if c['ok'] else 'FAIL'}  {c['name']:{width}}  {c['detail']}\n")
    out.write(f"{result['passed']} passed, {result['failed']} failed\n")


def _check(args: argparse.Namespace) -> int:
    from afm_lab.errors import InputError, InstrumentError

    settings = rig_settings_from(args)  # InputError: bad input, exit 2 (not a failed check)
    try:
        rig = open_rig(settings)
    except InputError:
        raise
    except InstrumentError as exc:  # no runtime, nothing listening, ...: the check "open" fails
        result = open_failed_result(backend_label(settings), exc)
    else:
        try:
            result = check_result(rig)
        finally:
            rig.close()
    if args.json:
        emit_json(result)
    else:
        _print_table(result)
    return 1 if result["failed"] else 0


def register(sub) -> None:
    """Add ``rig check`` to the afm-lab parser."""
    p = sub.add_parser("rig", help="the connected rig: contract self-check")
    rsub = p.add_subparsers(dest="rig_command", metavar="ACTION")
    cp = rsub.add_parser("check", help="non-destructive contract checks of every instrument (limits refused "
                                       "before sending, read-backs, a few-mV generator probe, a short record, "
                                       "ownership); Z is never moved")
    cp.add_argument("--backend", default=None, choices=list(BACKEND_NAMES),
                    help="every instrument on this backend with its default resource (default sim)")
    cp.add_argument("--config", default=None, metavar="FILE",
                    help="rig TOML ([rig] table: backends, resources, options) instead of --backend")
    cp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    cp.set_defaults(func=_check)
