"""A Z ramp at a bounded slew: the withdraw's move to the retracted end, one
implementation for the safe state in the rig's process (``experiments.safety``) and in
the Z loop's own process when its parent is gone (``zcontrol.loop_process``)."""

from __future__ import annotations

import math
from typing import Callable


def ramp_z_v(write: Callable[[float], None], clock, from_v: float | None, to_v: float, slew_v_per_s: float,
             update_s: float, report: Callable[[float, float], None] | None = None) -> None:
    """Write Z from ``from_v`` down to ``to_v`` (V) at ``slew_v_per_s`` in updates of
    ``update_s`` on ``clock`` (the last write is exactly ``to_v``). ``from_v`` None (the
    present Z unknown) or at/below ``to_v``: one write of ``to_v`` (the safe direction).
    ``report(fraction, volts)`` every 25 updates."""
    if from_v is None or from_v <= to_v:
        write(to_v)
        return
    dv = slew_v_per_s * update_s
    n = max(1, math.ceil((from_v - to_v) / dv))
    start = clock.now()
    for k in range(1, n + 1):
        v = to_v if k == n else from_v - k * dv
        write(v)
        if report is not None and k % 25 == 0:
            report(k / n, v)
        clock.sleep_until(start + k * update_s)
