"""The ``afm-lab`` command line. Each ``*_cmds`` module registers its own subcommands.

``entry`` is the console script and ``python -m afm_lab``: kept tiny and importing the
CLI itself, so a Ctrl-C while the CLI's modules load or the arguments are parsed is the
one line ``afm-lab: interrupted`` (exit 130), never a traceback.
"""

from __future__ import annotations

import os
import sys

from afm_lab import interrupts

#: Exit status of a command stopped by Ctrl-C (``afm_lab.cli.main.EXIT_CANCELLED``).
_EXIT_INTERRUPTED = 130


def _standard_streams() -> None:
    """Point closed standard streams at the null device (``afm-lab ... 2>&-``): fds 0-2
    first, so no file the command opens takes their number and gets a library's
    messages, then ``sys.stdin/stdout/stderr`` (None when Python found them closed)."""
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            new = os.open(os.devnull, os.O_RDWR)
            if new != fd:
                os.dup2(new, fd)
                os.close(new)
    for name, mode in (("stdin", "r"), ("stdout", "w"), ("stderr", "w")):
        if getattr(sys, name) is None:
            setattr(sys, name, open(os.devnull, mode, encoding="utf-8"))


def entry(argv: list[str] | None = None) -> int:
    """Run ``afm-lab`` (``argv``, default ``sys.argv[1:]``); returns the exit status."""
    try:
        _standard_streams()
        interrupts.install_handler()  # a Ctrl-C is recorded even where Python drops it
        from afm_lab.cli.main import main

        return main(argv)
    except KeyboardInterrupt:
        try:
            sys.stderr.write("afm-lab: interrupted\n")
        except (OSError, ValueError):
            pass
        return _EXIT_INTERRUPTED
