"""WITHDRAW, STOP and the rig's safe state: the one implementation the procedures, the
CLI (``afm-lab withdraw``, ``--safe-state``) and the GUI's safety buttons call.

Safe states (``config.limits.SAFETY.safe_states``, per rig ``Rig.safe_state``):

* ``hold``: the thesis's shutdown order (section 3.3.3): every Z loop running on the
  rig (``Ownership.loops``, a procedure's own loop too) is frozen at its last Z command,
  then the drive is switched off (generator aborted) and the digitizer aborted, then the
  loops' ticks are ended (waiting for a tick in progress). Freezing first is what makes
  switching the drive off safe: a running loop would chase the vanishing amplitude by
  pressing the sample into the tip. The tip stays where it was: on the surface if it was
  engaged.
* ``withdraw`` (default): ``hold``, then Z ramps to the fully retracted end at
  ``Rig.withdraw_slew_nm_per_s`` and the coarse positioner backs off
  ``Rig.withdraw_coarse_steps`` steps.

Safety overrides ownership: these functions act on the instruments whoever holds them
(a STOP must not wait for a stuck job), after asking every holder to stop
(``Ownership.cancel_all``). One safe-state action runs at a time per rig
(``Ownership.safety``); a second one waiting behind it finds Z already retracted and
the positioner where the first left it, and takes no further coarse steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

from afm_lab.config.limits import SAFETY
from afm_lab.config.settings import check_withdraw_settings
from afm_lab.errors import InputError, ReadbackUnavailable
from afm_lab.zcontrol import z_command_limits_v, z_nm_per_daq_v
from afm_lab.zcontrol.ramp import ramp_z_v

SAFE_STATES = SAFETY.safe_states


@dataclass
class WithdrawResult:
    """Where the withdraw left the rig: Z output (DAQ volts) and extension (nm), the
    coarse steps taken away from the tip, and the rig-clock seconds it took (on hardware
    and on a wall clock these are wall seconds). The keys of ``afm-lab withdraw --json``."""

    z_output_v: float
    z_extension_nm: float
    coarse_steps: int
    elapsed_s: float

    def to_dict(self) -> dict:
        return asdict(self)


def check_safe_state(value: str) -> str:
    """``value`` if it names a safe state, else InputError."""
    if value not in SAFE_STATES:
        raise InputError("safe_state", value, f"one of {SAFE_STATES}")
    return value


def check_withdraw(slew_nm_per_s=None, coarse_steps=None) -> None:
    """InputError unless the slew (nm/s) and the coarse steps are allowed
    (``config.settings.check_withdraw_settings``; None: not checked)."""
    check_withdraw_settings(slew_nm_per_s, coarse_steps)


def _loops(rig, zloop) -> list:
    """Every Z loop running on ``rig`` (``Ownership.loops``) plus ``zloop``."""
    loops = list(rig.ownership.loops)
    if zloop is not None and zloop not in loops:
        loops.append(zloop)
    return loops


def _hold_loops(loops) -> None:
    for loop in loops:
        loop.hold()  # instant: the controller stops moving Z (the drive may go off next)


def _stop_loops(loops) -> str:
    if not loops:
        return "none"
    for loop in loops:
        loop.hold()
        loop.halt()  # the report (a copy of the whole history) is built when asked for
    return "stopped, Z held"


def withdraw(rig, *, zloop=None, slew_nm_per_s: float | None = None, coarse_steps: int | None = None,
             progress: Callable[[float, str], None] | None = None) -> WithdrawResult:
    """Retract the tip: stop ``zloop`` (holding Z), ramp the Z command to the fully
    retracted end (lowest extension) at ``slew_nm_per_s`` (default the rig's), then move
    the coarse positioner ``coarse_steps`` steps of ``SAFETY.coarse_step_nm`` away from
    the tip (default the rig's; none on a rig without a positioner).

    The ramp starts from the read-back Z (``Rig.z_output_v``); when the DAQ cannot tell,
    Z is set to the retracted end in one write (the safe direction). Not cancellable:
    a withdraw always finishes. Raises InputError for a bad slew or step count."""
    slew = rig.withdraw_slew_nm_per_s if slew_nm_per_s is None else slew_nm_per_s
    steps = rig.withdraw_coarse_steps if coarse_steps is None else coarse_steps
    check_withdraw(slew, steps)
    report = progress or (lambda fraction, status: None)
    t0 = rig.clock.now()
    positioner = getattr(rig, "positioner", None)
    with rig.ownership.safety:
        _stop_loops(_loops(rig, zloop))
        # Nobody else moves Z or the sample until the withdraw is done (a Z loop started
        # meanwhile would undo it).
        held = rig.ownership.seize("the withdraw", ("z", "positioner") if positioner is not None else ("z",))
        try:
            return _withdraw_holding(rig, slew, steps, report, t0, positioner)
        finally:
            held.release()


def _withdraw_holding(rig, slew: float, steps: int, report, t0: float, positioner) -> WithdrawResult:
    """The withdraw's ramp and back-off (the caller holds ``z`` and ``positioner``)."""
    clock = rig.clock
    lo_v, hi_v = z_command_limits_v()
    rlo, rhi = rig.daq.output_range_v(rig.z_channel)
    target_v = max(lo_v, rlo)
    nm_per_v = z_nm_per_daq_v()
    try:
        z_v = rig.z_output_v()
    except ReadbackUnavailable:
        z_v = None
    ramp_z_v(lambda v: rig.daq.write(rig.z_channel, v), clock, z_v, target_v, slew / nm_per_v,
             SAFETY.withdraw_update_s,
             lambda fraction, v: report(0.9 * fraction, f"withdrawing Z: {v * nm_per_v:.0f} nm"))
    done_steps = 0
    if positioner is not None and not _unchanged_since_withdraw(rig):
        for _ in range(steps):
            positioner.move_nm(-SAFETY.coarse_step_nm)
            done_steps += 1
    report(1.0, "withdrawn")
    try:
        z_now = rig.z_output_v()
    except ReadbackUnavailable:  # a DAQ that cannot tell: what was written last
        z_now = target_v
    rig.ownership.withdrawn_at = (z_now, positioner.position_nm() if positioner is not None else math.nan)
    return WithdrawResult(z_output_v=z_now, z_extension_nm=round(z_now * nm_per_v, 6), coarse_steps=done_steps,
                      elapsed_s=clock.now() - t0)


def _unchanged_since_withdraw(rig) -> bool:
    """True when the positioner is where the last withdraw left it: with Z at the
    retracted end again, the rig is then as that withdraw left it, and backing off again
    would only add steps (a STOP after a cancelled procedure's own withdraw)."""
    last = rig.ownership.withdrawn_at
    positioner = getattr(rig, "positioner", None)
    if last is None or positioner is None:
        return False
    return math.isclose(positioner.position_nm(), last[1], abs_tol=1e-6)


def make_safe(rig, zloop=None, safe_state: str | None = None) -> dict:
    """Put the rig in its safe state (``safe_state``, default the rig's) and say what was
    done: ``safe_state``, ``zloop``, ``drive``, ``digitizer``, ``z_command_v`` and, for
    ``withdraw``, ``withdraw`` (a ``WithdrawResult`` dict). Every step is attempted even
    if an earlier one fails; a failed step reads ``"error: ..."``."""
    state = check_safe_state(rig.safe_state if safe_state is None else safe_state)
    done: dict[str, Any] = {"safe_state": state}
    loops = _loops(rig, zloop)
    _hold_now(rig, loops, done)
    with rig.ownership.safety:
        try:  # after the drive: the held controllers no longer move Z meanwhile
            done.setdefault("zloop", _stop_loops(loops))
        except Exception as exc:  # noqa: BLE001
            done["zloop"] = f"error: {exc}"
        if state == "withdraw":
            _withdraw_into(done, rig)
        _z_into(done, rig)
    return done


def _hold_now(rig, loops, done: dict) -> None:
    """Freeze the loops, drive off, digitizer aborted. Idempotent and never waiting for
    another safe-state action (a STOP during a slow withdraw switches the drive off at
    once)."""
    try:
        _hold_loops(loops)
    except Exception as exc:  # noqa: BLE001 - keep making the rest safe
        done["zloop"] = f"error: {exc}"
    try:
        rig.generator.abort()
        done["drive"] = "off"
    except Exception as exc:  # noqa: BLE001
        done["drive"] = f"error: {exc}"
    try:
        rig.digitizer.abort()
        done["digitizer"] = "aborted"
    except Exception as exc:  # noqa: BLE001
        done["digitizer"] = f"error: {exc}"


def _withdraw_into(done: dict, rig) -> None:
    try:
        done["withdraw"] = withdraw(rig).to_dict()
    except Exception as exc:  # noqa: BLE001 - the safe state reports, never raises
        done["withdraw"] = f"error: {exc}"


def _z_into(done: dict, rig) -> None:
    try:
        done["z_command_v"] = rig.z_output_v()
    except Exception:  # noqa: BLE001 - a DAQ that cannot tell (ReadbackUnavailable) or is gone
        done["z_command_v"] = None


def hold_now(rig, *, zloop=None) -> dict:
    """The first, immediate part of STOP: ask every holder to stop
    (``Ownership.cancel_all``: every Z loop frozen at once), switch the drive off and
    abort the digitizer, without waiting for anything (not for a withdraw in progress,
    not for a job to unwind). Returns ``drive``, ``digitizer``, ``cancelled`` (holders
    asked) and ``hold_reached_s`` (wall seconds)."""
    t0 = time.perf_counter()
    asked = rig.ownership.cancel_all()
    done: dict[str, Any] = {}
    _hold_now(rig, _loops(rig, zloop), done)
    done["cancelled"] = asked
    done["hold_reached_s"] = time.perf_counter() - t0
    return done


def stop_all(rig, *, zloop=None, safe_state: str | None = None) -> dict:
    """STOP: ask every job holding an instrument to stop (``Ownership.cancel_all``), then
    put the rig in its safe state (``make_safe``) without waiting for the jobs. Returns
    ``make_safe``'s dict plus ``cancelled`` (the holders asked) and ``hold_reached_s``
    (wall seconds from the request until every loop was frozen, the drive off and the
    digitizer aborted, without waiting for a withdraw in progress;
    ``benchmarks/bench_stop.py`` holds it against ``SAFETY.stop_deadline_s``)."""
    state = check_safe_state(rig.safe_state if safe_state is None else safe_state)
    held = hold_now(rig, zloop=zloop)
    done = make_safe(rig, zloop, "hold")  # repeats the (idempotent) hold, ends the loops' ticks
    done["hold_reached_s"] = held["hold_reached_s"]
    asked = held["cancelled"]
    if state == "withdraw":
        with rig.ownership.safety:
            _withdraw_into(done, rig)
            _z_into(done, rig)
    done["safe_state"] = state
    done["cancelled"] = asked
    return done
