"""A rig's DAQ opened again in another process: the Z loop's own process
(``afm_lab.zcontrol.loop_process``) does its DAQ I/O there, so nothing in the GUI's
process (its GIL, its threads) can delay a tick.

``process_spec(rig)`` (in the rig's process) describes how to reach the DAQ from a child
process, as a picklable dict; ``open_daq(spec, clock)`` (in the child) opens it:

* the simulated DAQ: a ``SimDaq`` whose plant side is the virtual AFM's shared-memory
  bridge (``sim.plant.z_bridge``): reads answer from the state the plant publishes,
  writes reach the plant's Z queue at their clock times; quantization and ranges are
  ``SimDaq``'s own code;
* a VISA DAQ: a second VISA session to the same resource with the same options (the
  instrument, or ``serve-sim``, serves several connections), without ``reset``.

Other DAQs (the NI card: its driver session cannot be shared across processes here)
have no spec: ``process_spec`` returns None and the loop runs in the rig's process.
"""

from __future__ import annotations


def process_spec(rig) -> dict | None:
    """How a child process reaches ``rig.daq`` (a picklable dict), or None when it cannot
    (the loop then runs in this process). Opens the virtual AFM's bridge when needed."""
    daq = getattr(rig.daq, "wrapped", rig.daq)  # the GUI wraps instruments to log their commands
    cls = type(daq).__name__
    base = {"error_channel": rig.error_channel, "z_channel": rig.z_channel, "safe_state": rig.safe_state,
            "withdraw_slew_nm_per_s": rig.withdraw_slew_nm_per_s}
    if cls == "SimDaq":
        plant = daq.plant
        if getattr(plant, "clock", None) is None or plant.clock.is_virtual:
            return None
        return {**base, "backend": "sim", "resource": daq.resource, "bridge": plant.open_z_bridge(),
                "seed": int(plant.config.seed) + 7919}
    if cls == "VisaDaq":
        return {**base, "backend": "visa", "resource": daq.resource, "options": {**daq.options, "reset": False}}
    return None


def open_daq(spec: dict, clock):
    """Open the DAQ ``spec`` describes (in the child process). Raises what opening the
    instrument raises (``InstrumentError``, ``NotConnected``, ``InputError``)."""
    if spec["backend"] == "sim":
        from afm_lab.instruments.sim_daq import SimDaq
        from afm_lab.sim.plant.z_bridge import ZBridgeView

        return SimDaq(spec["resource"], plant=ZBridgeView(spec["bridge"], clock, spec["seed"]))
    from afm_lab.instruments.rig import open_instrument

    return open_instrument(spec["backend"], "daq", spec["resource"], spec["options"], clock=clock)
