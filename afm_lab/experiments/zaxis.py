"""Z piezo access for procedures: direct Z commands (force curves, approach) and the Z
loop a procedure hands over to.

``ZAxis`` writes the Z command (DAQ volts before the x50 amplifier) within the chain's
limits (``afm_lab.zcontrol.resolution``); where Z is comes from the DAQ's read-back
(``Rig.z_output_v``), never from a remembered value. Positive extension brings the
sample towards the tip (``config.limits.ZChain``).

Letting time pass with the loop in control needs nothing special: the procedure makes
sure the loop runs (``ZLoop.ensure_running``) and waits on the rig's clock; the clock
runs the loop's ticks meanwhile (its own thread on a wall clock, inside the wait on a
virtual clock; ``afm_lab.clock``).
"""

from __future__ import annotations

import math

from afm_lab.config.limits import LAB
from afm_lab.errors import LimitExceeded
from afm_lab.zcontrol import ZController, ZLoop, new_zloop, pi_gains_or_default, z_command_limits_v, z_nm_per_daq_v


class ZAxis:
    """Direct Z command on ``rig.daq`` / ``rig.z_channel`` (volts and nm); the Z in
    effect is the DAQ's read-back (``Rig.z_output_v``)."""

    def __init__(self, rig) -> None:
        self.rig = rig
        lo, hi = z_command_limits_v()
        rlo, rhi = rig.daq.output_range_v(rig.z_channel)
        self.min_v, self.max_v = max(lo, rlo), min(hi, rhi)
        self.nm_per_v = z_nm_per_daq_v()

    @property
    def z_v(self) -> float:
        """The Z command in effect (DAQ volts), read back from the DAQ
        (``Rig.z_output_v``); ``ReadbackUnavailable`` when the DAQ cannot tell."""
        return self.rig.z_output_v()

    @property
    def z_nm(self) -> float:
        """Extension in nm for the command in effect (0 V = 0 nm)."""
        return self.z_v * self.nm_per_v

    @property
    def min_nm(self) -> float:
        return self.min_v * self.nm_per_v

    @property
    def max_nm(self) -> float:
        return self.max_v * self.nm_per_v

    def set_v(self, z_v: float) -> float:
        """Write the Z command; LimitExceeded outside the chain's range."""
        if not (math.isfinite(z_v) and self.min_v - 1e-12 <= z_v <= self.max_v + 1e-12):
            raise LimitExceeded("z_command_v", z_v, f"{self.min_v:g}..{self.max_v:g} V (piezo range)")
        z_v = min(max(z_v, self.min_v), self.max_v)
        self.rig.daq.write(self.rig.z_channel, z_v)
        return z_v

    def set_nm(self, z_nm: float) -> float:
        """Set the extension in nm (clamped to the range when within 1e-9 of it)."""
        return self.set_v(z_nm / self.nm_per_v) * self.nm_per_v

    def clamp_nm(self, z_nm: float) -> float:
        return min(max(z_nm, self.min_nm), self.max_nm)

    def retract_fully(self) -> float:
        """Lowest extension (sample furthest from the tip); always safe."""
        return self.set_v(self.min_v)



def pi_controller(kp: float | None = None, ki: float | None = None,
                  filter_tau_s: float | None = None) -> ZController:
    """The Z loop's PI controller the entries describe: ``kp`` (V/V) and ``ki``
    (V/(V s)) both given, or neither for the chain's default PI matched to the filter
    (``default_pi_gains``); ``filter_tau_s`` (s, None: the loop's default) is set on it.
    Raises InputError naming the missing gain when only one is given, and whatever the
    controller refuses (both 0, a filter beyond its limit), so a procedure's ``validate``
    refuses what the loop would before anything moves."""
    tau_s = LAB.zloop_filter_tau_s if filter_tau_s is None else filter_tau_s
    kp, ki = pi_gains_or_default(kp, ki, filter_tau_s=tau_s)
    return ZController.from_pi(kp, ki, filter_tau_s=tau_s)


def make_zloop(rig, z_start_v: float, reference_v: float, kp: float | None = None, ki: float | None = None,
               filter_tau_s: float | None = None, lease=None) -> ZLoop:
    """A Z loop starting bumplessly at ``z_start_v`` with ``reference_v``, its controller
    from ``pi_controller(kp, ki, filter_tau_s)`` (InputError when only one gain is
    given). ``lease``: the procedure's lease on ``"z"`` the loop runs under
    (``Context.lease``)."""
    controller = pi_controller(kp, ki, filter_tau_s)
    return new_zloop(rig, controller, reference_v=reference_v, initial_output_v=z_start_v, lease=lease)


def run_loop_for(ctx, zloop: ZLoop, dt_s: float) -> None:
    """Let ``dt_s`` seconds of rig time pass with ``zloop`` in control (started if it is
    not running, keeping its enabled/held state), checking ``ctx`` for cancel."""
    zloop.ensure_running()
    ctx.sleep(dt_s)
