"""Ctrl-C requests that a swallowed ``KeyboardInterrupt`` cannot lose.

Python raises ``KeyboardInterrupt`` wherever the main thread happens to be; inside a
ctypes callback (numba/llvmlite compiling) the exception is printed and dropped, and the
run would go on. The CLI installs ``install_handler``'s SIGINT handler, which records the
request here before raising; the procedures' cancel checks (``experiments.base.Context``)
call ``check`` so a dropped interrupt still stops the run at the next check.

``attach``/``details`` carry what a procedure did on the way out (safe state, run file,
partial result) on the re-raised ``KeyboardInterrupt``, so the CLI can say it in one line.
"""

from __future__ import annotations

import signal
import sys
import threading
from dataclasses import dataclass, field
from typing import Any

_requested = threading.Event()


def request() -> None:
    """Record a Ctrl-C (what the SIGINT handler does before raising)."""
    _requested.set()


def requested() -> bool:
    """True once a Ctrl-C was recorded and not cleared."""
    return _requested.is_set()


def clear() -> None:
    """Forget a recorded Ctrl-C (the CLI, at the start of each command)."""
    _requested.clear()


def check() -> None:
    """Raise ``KeyboardInterrupt`` when a Ctrl-C was recorded."""
    if _requested.is_set():
        raise KeyboardInterrupt


def _on_sigint(signum, frame) -> None:
    _requested.set()
    raise KeyboardInterrupt


def _quiet_dropped_interrupt(unraisable) -> None:
    """``sys.unraisablehook``: a ``KeyboardInterrupt`` Python could not raise (it landed
    in a weakref callback, a finalizer, a ctypes callback) is recorded already and acted
    on at the next ``check``: no traceback for the operator. Anything else goes to the
    hook that was there before."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _requested.is_set():
        return
    _previous_unraisablehook(unraisable)


_previous_unraisablehook = sys.unraisablehook


def install_handler() -> Any:
    """Make SIGINT record the request, then raise ``KeyboardInterrupt`` as Python's
    default handler does; an interrupt Python drops (printed as "Exception ignored" with
    a traceback) is kept quiet, since the request is recorded. Returns the previous
    handler; a no-op (None) outside the main thread, where signal handlers cannot be
    set."""
    global _previous_unraisablehook
    if threading.current_thread() is not threading.main_thread():
        return None
    if sys.unraisablehook is not _quiet_dropped_interrupt:
        _previous_unraisablehook = sys.unraisablehook
        sys.unraisablehook = _quiet_dropped_interrupt
    return signal.signal(signal.SIGINT, _on_sigint)


@dataclass
class InterruptDetails:
    """What a procedure did when Ctrl-C stopped it: ``safe_state`` (``make_safe``'s dict),
    ``run_path`` (the run file kept, finalized or a ``.part``), ``result`` (the partial
    result object)."""

    safe_state: dict = field(default_factory=dict)
    run_path: str | None = None
    result: Any = None


def attach(exc: BaseException, details: InterruptDetails) -> None:
    """Hang ``details`` on ``exc`` (the ``KeyboardInterrupt`` being re-raised)."""
    exc.afm_lab_interrupt = details  # type: ignore[attr-defined]


def details(exc: BaseException) -> InterruptDetails | None:
    """The details ``attach`` hung on ``exc``, or None."""
    return getattr(exc, "afm_lab_interrupt", None)


class sigterm_as_interrupt:
    """Within the block, SIGTERM acts as a Ctrl-C (recorded, then ``KeyboardInterrupt``),
    so a terminated command keeps its partial run file as Ctrl-C does; the previous
    handler comes back on exit. A no-op outside the main thread."""

    def __enter__(self) -> "sigterm_as_interrupt":
        self._old: Any = None
        self._set = threading.current_thread() is threading.main_thread()
        if self._set:
            self._old = signal.signal(signal.SIGTERM, _on_sigint)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._set:
            signal.signal(signal.SIGTERM, self._old if self._old is not None else signal.SIG_DFL)
