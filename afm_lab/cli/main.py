"""``afm-lab`` entry point. Subcommands live in the ``*_cmds`` modules listed below."""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import logging
import os
import sys
import tempfile
import traceback
import warnings
from typing import Iterator

from afm_lab import __version__, interrupts
from afm_lab.cli.common import Parser
from afm_lab.cli import (
    analysis_cmds,
    drive_cmds,
    experiment_cmds,
    gui_cmds,
    image_cmds,
    instrument_cmds,
    rig_cmds,
    safety_cmds,
    sim_cmds,
    visa_cmds,
    zloop_cmds,
)
from afm_lab.errors import Cancelled, InputError, InstrumentBusy, InstrumentError, ReadbackUnavailable
from afm_lab.files import write_text

#: Exit statuses: 0 done, 1 an instrument error (``ReadbackUnavailable`` included), a
#: procedure that failed, a full disk, a closed output pipe or an internal error (one
#: line; the traceback goes to a crash file), 2 bad input (nothing was sent), 3 an
#: instrument or output folder held by another job (``InstrumentBusy``; nothing was
#: sent), 130 cancelled or interrupted.
EXIT_INSTRUMENT_ERROR = 1
#: A failure that is neither bad input nor an instrument's: disk full, a closed pipe, a bug.
EXIT_FAILED = 1
EXIT_INPUT_ERROR = 2
EXIT_BUSY = 3
EXIT_CANCELLED = 130

#: Modules that register subcommands (``module.register(subparsers)``), in help order.
COMMAND_MODULES = (
    sim_cmds,  # sweep, branches, sensitivity, step, figures
    drive_cmds,  # drive design, drive plan
    instrument_cmds,  # instruments list
    rig_cmds,  # rig check
    zloop_cmds,  # zloop
    safety_cmds,  # withdraw
    analysis_cmds,  # analyze, runs
    experiment_cmds,  # demo, tune, calibrate, approach, freqresp, series
    image_cmds,  # image scan, image compare
    visa_cmds,  # serve-sim
    gui_cmds,  # gui
)


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
CONSOLE_FORMAT = "afm-lab: %(levelname)s: %(name)s: %(message)s"


def _add_log_options(parser: argparse.ArgumentParser, top: bool) -> None:
    """``--log-file`` / ``--log-level`` on ``parser`` and every subcommand below it, so they
    work before or after the subcommand's name."""
    default = None if top else argparse.SUPPRESS  # a subcommand's omission keeps the top's value
    parser.add_argument("--log-file", metavar="FILE", default=default,
                        help="append afm_lab's log to FILE (level --log-level, default INFO); "
                             "warnings still go to stderr")
    parser.add_argument("--log-level", metavar="LEVEL", type=str.upper, choices=LOG_LEVELS, default=default,
                        help=f"log level, one of {', '.join(LOG_LEVELS)} (default: INFO with --log-file, "
                             "else WARNING on stderr)")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _add_log_options(child, top=False)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="afm-lab", description="Bi-harmonic tapping-mode AFM: control, simulation, analysis.")
    parser.add_argument("--version", action="version", version=f"afm-lab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for module in COMMAND_MODULES:
        module.register(sub)
    _add_log_options(parser, top=True)
    return parser


@contextlib.contextmanager
def logging_to(log_file: str | None, level_name: str | None) -> Iterator[None]:
    """Handlers on the ``afm_lab`` logger for one command: ``log_file`` (appended) at
    ``level_name`` (default INFO), stderr at WARNING (or ``level_name`` without a file).
    Removed again on exit, so ``main`` can run many times in one process (tests)."""
    logger = logging.getLogger("afm_lab")
    handlers: list[logging.Handler] = []
    if log_file is not None and not log_file.strip():
        raise InputError("log-file", log_file, "a file name (an empty one names no file)")
    if log_file:
        try:
            file_handler: logging.Handler = logging.FileHandler(log_file, encoding="utf-8")
        except OSError as exc:
            raise InputError("log-file", log_file, "a file that can be written", str(exc)) from None
        file_handler.setLevel(level_name or "INFO")
        handlers.append(file_handler)
        console_level = "WARNING"
    else:
        console_level = level_name or "WARNING"
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(console_level)
    handlers.append(console)
    console.setFormatter(logging.Formatter(CONSOLE_FORMAT))
    for h in handlers:
        if h is not console:
            h.setFormatter(logging.Formatter(LOG_FORMAT))
        logger.addHandler(h)
    old_level = logger.level
    logger.setLevel(min(h.level for h in handlers))
    try:
        yield
    finally:
        logger.setLevel(old_level)
        for h in handlers:
            logger.removeHandler(h)
            h.close()


def main(argv: list[str] | None = None) -> int:
    """Run one ``afm-lab`` command (``argv``, default ``sys.argv[1:]``); returns the exit
    status (``EXIT_*``). Every error is one line on stderr. The console script is
    ``afm_lab.cli.entry``, which also covers this module's imports."""
    interrupts.clear()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        with logging_to(args.log_file, args.log_level):
            logging.getLogger("afm_lab.cli").info("afm-lab %s: %s", __version__, " ".join(
                sys.argv[1:] if argv is None else argv))
            with warnings.catch_warnings():
                # Python warnings (numpy overflow, a library's deprecation) go to the log,
                # not beside the one line the operator reads; afm_lab's own warnings are
                # log records and still reach stderr.
                warnings.showwarning = _log_warning
                result = args.func(args)
    except InputError as exc:
        sys.stderr.write(f"afm-lab: error: {exc}\n")
        return EXIT_INPUT_ERROR
    except Cancelled as exc:
        sys.stderr.write(f"afm-lab: cancelled: {exc}\n")
        return EXIT_CANCELLED
    except InstrumentBusy as exc:
        sys.stderr.write(f"afm-lab: busy: {exc}\n")
        return EXIT_BUSY
    except ReadbackUnavailable as exc:
        sys.stderr.write(f"afm-lab: read-back unavailable: {exc}\n")
        return EXIT_INSTRUMENT_ERROR
    except InstrumentError as exc:
        sys.stderr.write(f"afm-lab: instrument error: {exc}\n")
        return EXIT_INSTRUMENT_ERROR
    except KeyboardInterrupt as exc:
        sys.stderr.write(interrupted_line(interrupts.details(exc)) + "\n")
        return EXIT_CANCELLED
    except BrokenPipeError:
        # `afm-lab sweep ... | head -1`: the reader left. Python would print a traceback
        # when it flushes stdout at exit, so stdout is pointed at devnull first.
        _silence_stdout()
        sys.stderr.write("afm-lab: error: the output pipe was closed by its reader\n")
        return EXIT_FAILED
    except OSError as exc:  # a full disk, a vanished folder: one line, no traceback
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        sys.stderr.write(f"afm-lab: error: {exc.strerror or type(exc).__name__}{where}\n")
        return EXIT_FAILED
    except Exception as exc:  # noqa: BLE001 - the last line of defence: never a traceback
        crash = _write_crash_report(exc, argv)
        sys.stderr.write(f"afm-lab: internal error: {type(exc).__name__}: {_one_line(exc)} "
                         f"(traceback in {crash})\n")
        return EXIT_FAILED
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _silence_stdout()
        sys.stderr.write("afm-lab: error: the output pipe was closed by its reader\n")
        return EXIT_FAILED
    if interrupts.requested():  # a Ctrl-C swallowed after the last cancel check
        sys.stderr.write(interrupted_line(None) + "\n")
        return EXIT_CANCELLED
    return int(result or 0)


def interrupted_line(details: interrupts.InterruptDetails | None) -> str:
    """The one line for a Ctrl-C: what the procedure stopped by it did (``details``)."""
    if details is None:
        return "afm-lab: interrupted"
    line = f"afm-lab: interrupted; rig made safe ({_safe_text(details.safe_state)})"
    if details.run_path:
        line += f"; run file kept: {details.run_path}"
    return line


def _safe_text(done: dict) -> str:
    """``make_safe``'s dict in words: "drive off, Z withdrawn" (a failed step says so)."""
    drive = done.get("drive", "")
    parts = ["drive off" if drive == "off" else f"drive: {drive or 'unknown'}"]
    if done.get("safe_state") == "withdraw":
        withdrawn = done.get("withdraw")
        parts.append("Z withdrawn" if isinstance(withdrawn, dict) else f"withdraw: {withdrawn}")
    else:
        parts.append("Z held")
    parts += [f"{k}: {v}" for k, v in done.items()
              if k not in ("drive", "withdraw") and isinstance(v, str) and v.startswith("error")]
    return ", ".join(parts)


def _log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    logging.getLogger("afm_lab.cli").info("%s: %s (%s:%s)", category.__name__, message, filename, lineno)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] + ("..." if len(text) > 300 else "")


def _silence_stdout() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def _write_crash_report(exc: BaseException, argv: list[str] | None) -> str:
    """The traceback of an unexpected error, for a bug report: into the log (when one is
    open) and a file in the temporary folder. Returns where it went."""
    text = "".join(traceback.format_exception(exc))
    logging.getLogger("afm_lab.cli").debug("internal error:\n%s", text)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path = os.path.join(tempfile.gettempdir(), f"afm_lab_crash_{stamp}_{os.getpid()}.txt")
    try:
        write_text(path, f"afm-lab {__version__}: {' '.join(sys.argv[1:] if argv is None else argv)}\n{text}",
                   overwrite=True)
    except Exception:  # noqa: BLE001 - nowhere to write: the message still names the error
        return "nowhere: the temporary folder is not writable"
    return path


if __name__ == "__main__":
    raise SystemExit(main())
