"""The virtual AFM as benchtop SCPI instruments on raw TCP sockets (``afm-lab serve-sim``).

``parser`` (framing by block length, program units), ``errors`` (SCPI numbers, the error
queue), ``instrument`` (command tree, common commands), ``awg`` (Keysight 33500B-style
subset driving the cantilever), ``scope`` (InfiniiVision-style subset recording the
photodiode), ``daq`` (U2300A-style subset: error signal in, Z command out),
``server`` (threaded loopback servers, ``SimInstrumentServers``).
"""

from afm_lab.sim.emulators.errors import ErrorQueue, ScpiError
from afm_lab.sim.emulators.server import DEFAULT_HOST, ScpiServer, SimInstrumentServers, check_host, is_loopback

__all__ = ["ErrorQueue", "ScpiError", "DEFAULT_HOST", "ScpiServer", "SimInstrumentServers",
           "check_host", "is_loopback"]
