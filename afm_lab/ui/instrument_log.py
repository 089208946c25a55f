"""What was sent to the instruments, for the log view.

``log_rig(rig)`` wraps the rig's instruments in transparent proxies that log every
*command* (configure, write, initiate, trigger, abort, ...) on the ``afm_lab.instruments``
logger before passing it on unchanged; queries are not logged. The Z loop's 30 ms DAQ
writes go to DEBUG so they do not flood the view at its default level (INFO).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

log = logging.getLogger("afm_lab.instruments")

#: Commands per instrument role, with the level they are logged at.
COMMANDS: dict[str, dict[str, int]] = {
    "generator": {name: logging.INFO for name in (
        "configure", "write_waveform", "delete_waveform", "write_script", "initiate", "abort",
        "send_script_trigger", "close")},
    "digitizer": {name: logging.INFO for name in (
        "configure_vertical", "configure_horizontal", "configure_trigger", "initiate", "send_software_trigger",
        "abort", "close")},
    "daq": {"write": logging.DEBUG, "close": logging.INFO},
    "positioner": {"move_nm": logging.INFO, "close": logging.INFO},
}


def _short(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"<{value.size} samples>"
    if isinstance(value, str):
        first = value.strip().splitlines()[0] if value.strip() else ""
        return repr(first + (" ..." if "\n" in value.strip() else ""))
    if isinstance(value, float):
        return f"{value:.6g}"
    return repr(value)


class LoggedInstrument:
    """Proxy that logs the listed commands, then calls the instrument."""

    def __init__(self, inner: Any, role: str, commands: dict[str, int]) -> None:
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "_role", role)
        object.__setattr__(self, "_commands", commands)

    @property
    def wrapped(self) -> Any:
        return self._inner

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._inner, name)
        level = self._commands.get(name)
        if level is None or not callable(attr):
            return attr
        role = self._role
        resource = getattr(self._inner, "resource", role)

        def call(*args, **kwargs):
            if log.isEnabledFor(level):
                parts = [_short(a) for a in args] + [f"{k}={_short(v)}" for k, v in kwargs.items()]
                log.log(level, "%s %s.%s(%s)", role, resource, name, ", ".join(parts))
            return attr(*args, **kwargs)

        return call

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._inner, name, value)


def log_rig(rig) -> Any:
    """Wrap the rig's instruments (in place) so their commands are logged; returns the rig.
    Calling it twice does not wrap twice."""
    for role in ("generator", "digitizer", "daq", "positioner"):
        inst = getattr(rig, role, None)
        if inst is None or isinstance(inst, LoggedInstrument):
            continue
        setattr(rig, role, LoggedInstrument(inst, role, COMMANDS[role]))
    return rig
