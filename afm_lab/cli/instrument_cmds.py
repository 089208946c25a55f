"""``afm-lab instruments list [--json]``: every instrument backend and whether its driver
runtime is present (nothing is opened)."""

from __future__ import annotations

import sys

from afm_lab.cli.common import emit_json


def _list(args) -> int:
    from afm_lab.instruments.rig import backend_table

    rows = backend_table()
    if args.json:
        emit_json({"backends": rows})
        return 0
    out = sys.stdout
    out.write(f"{'backend':8} {'instrument':11} {'runtime':14} {'present':8} detail\n")
    for r in rows:
        present = "yes" if r["runtime_present"] else "no"
        out.write(f"{r['backend']:8} {r['instrument']:11} {r['runtime']:14} {present:8} {r['detail']}\n")
    return 0


def register(sub) -> None:
    """Add ``instruments`` to the afm-lab parser."""
    p = sub.add_parser("instruments", help="instrument backends (sim, ni, visa)")
    isub = p.add_subparsers(dest="instruments_command", metavar="ACTION")
    lp = isub.add_parser("list", help="list backends and whether their driver runtime is present")
    lp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    lp.set_defaults(func=_list)
