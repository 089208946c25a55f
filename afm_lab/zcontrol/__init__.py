"""Z-piezo drift control (thesis section 3.3.3.2, Figure 3.16).

- ``controller``: ``ZController`` (continuous TF or PI -> ZOH discrete state space, feedback
  low-pass, reference, operator step, limits, anti-windup, bumpless enable/hold).
- ``loop``: ``ZLoop``, the deadline-timed loop on a ``Rig``, its tick a periodic task of the rig's clock.
- ``loop_process``: ``ProcessZLoop``, the same loop ticking in a process of its own;
  ``new_zloop`` chooses (``LAB.zloop_host``).
- ``ramp``: the withdraw's bounded-slew Z ramp.
- ``resolution``: Z-chain scale, command limits and the eq. 16 resolution.
"""

from afm_lab.zcontrol.controller import (
    DiscreteSS,
    TickResult,
    ZController,
    check_continuous_tf,
    default_pi_gains,
    discretize_zoh,
    low_pass_zoh,
    pi_gains_or_default,
)
from afm_lab.zcontrol.loop import HISTORY_FIELDS, ZLoop, ZLoopReport
from afm_lab.zcontrol.loop_process import LOOP_HOSTS, ProcessZLoop, new_zloop
from afm_lab.zcontrol.resolution import z_command_limits_v, z_nm_per_daq_v, z_resolution_nm

__all__ = [
    "DiscreteSS",
    "HISTORY_FIELDS",
    "LOOP_HOSTS",
    "ProcessZLoop",
    "TickResult",
    "ZController",
    "ZLoop",
    "ZLoopReport",
    "check_continuous_tf",
    "default_pi_gains",
    "discretize_zoh",
    "low_pass_zoh",
    "new_zloop",
    "pi_gains_or_default",
    "z_command_limits_v",
    "z_nm_per_daq_v",
    "z_resolution_nm",
]
