"""Descriptions of the Z loop's entries (``afm_lab.config.params``): the Z panel's fields
and the ``afm-lab zloop`` options are generated from them, so the GUI tooltips and
``--help`` say the same thing. The limits of these values are the controller's
(``ZController`` raises InputError); the descriptions carry defaults, units and help."""

from __future__ import annotations

from dataclasses import dataclass

from afm_lab.config.limits import LAB, SIZES, STEPS
from afm_lab.config.params import param

_PI_NOTE = "the PI gain matched to the Z chain and the filter tau (both gains empty; one alone is refused)"


@dataclass(frozen=True)
class ZLoopSettings:
    """The Z loop's controller: PI gains, or a transfer function num(s)/den(s) instead,
    the loop period, the feedback low-pass and the reference of the RMS error."""

    kp: float | None = param(None, step=STEPS.gain_step, unit="V/V", label="kp", help="proportional gain", kind="float",
                             min=0, max=SIZES.max_loop_gain, none_means=_PI_NOTE)
    ki: float | None = param(None, step=STEPS.gain_step, unit="V/(V s)", label="ki", help="integral gain", kind="float",
                             min=0, max=SIZES.max_loop_gain, none_means=_PI_NOTE)
    num: tuple | None = param(None, unit="", label="num(s)", kind="floats",
                              help="controller numerator coefficients, highest power of s first (instead of PI)",
                              none_means="PI control with kp, ki")
    den: tuple | None = param(None, unit="", label="den(s)", kind="floats",
                              help="controller denominator coefficients, highest power of s first",
                              none_means="PI control (1, 0)")
    period_s: float = param(LAB.zloop_period_s, unit="s", label="Period", help="loop period (deadline scheduled)",
                             min=LAB.zloop_period_range_s[0], max=LAB.zloop_period_range_s[1])
    filter_tau_s: float = param(LAB.zloop_filter_tau_s, unit="s", label="Filter tau",
                                help="feedback low-pass time constant (0: no filter)")
    reference_v: float = param(LAB.zloop_reference_v, step=STEPS.reference_step_v, unit="V", label="Reference",
                               help="reference of the RMS error")


@dataclass(frozen=True)
class ZStepSettings:
    """The operator's Z step entry (the sign is the button's: step up or down)."""

    dz_nm: float = param(1.0, unit="nm", label="Step", help="Z step added to the controller output")
