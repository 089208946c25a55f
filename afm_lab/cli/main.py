"""``afm-lab`` entry point. Subcommands live in the ``*_cmds`` modules listed below."""

from __future__ import annotations

import argparse
import importlib
import sys

from afm_lab import __version__
from afm_lab.errors import Cancelled, InputError, InstrumentError

#: Modules that register subcommands, in help order.
COMMAND_MODULES = (
    "sim_cmds",  # sweep, branches, sensitivity, step, figures
    "drive_cmds",  # drive design, drive plan
    "instrument_cmds",  # instruments list
    "zloop_cmds",  # zloop
    "analysis_cmds",  # analyze, runs
    "experiment_cmds",  # demo, tune, calibrate, approach, freqresp, series
    "visa_cmds",  # serve-sim
    "gui_cmds",  # gui
)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="afm-lab", description="Bi-harmonic tapping-mode AFM: control, simulation, analysis.")
    parser.add_argument("--version", action="version", version=f"afm-lab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"afm_lab.cli.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except InputError as exc:
        sys.stderr.write(f"afm-lab: error: {exc}\n")
        return 2
    except Cancelled as exc:
        sys.stderr.write(f"afm-lab: cancelled: {exc}\n")
        return 130
    except InstrumentError as exc:
        sys.stderr.write(f"afm-lab: instrument error: {exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("afm-lab: interrupted\n")
        return 130
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
