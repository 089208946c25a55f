"""``afm-lab rig check [--backend NAME] [--config FILE] [--json]``: the non-destructive
part of the backend contract (``instruments.selfcheck``) against the rig that is
connected. Exit status 0 when every check passes, 1 when one fails, 2 for bad input.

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


def open_rig(args):
    """The rig to check (opened here, closed by the caller)."""
    from afm_lab.instruments.rig import build_rig

    return build_rig(rig_settings_from(args))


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
    rig = open_rig(args)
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
