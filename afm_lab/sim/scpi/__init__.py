"""The virtual AFM as benchtop SCPI instruments on raw TCP sockets.

``parser`` (framing by block length, program units), ``errors`` (SCPI numbers, the error
queue), ``instrument`` (command tree, common commands), ``awg`` (Keysight 33500B-style
subset driving the cantilever), ``scope`` (InfiniiVision-style subset recording the
photodiode), ``daq`` (U2300A/34970A-style subset: error signal in, Z command out),
``server`` (threaded loopback servers, ``SimInstrumentServers``).
"""

from afm_lab.sim.scpi.errors import ErrorQueue, ScpiError
from afm_lab.sim.scpi.server import DEFAULT_HOST, ScpiServer, SimInstrumentServers, check_host, is_loopback

__all__ = ["ErrorQueue", "ScpiError", "DEFAULT_HOST", "ScpiServer", "SimInstrumentServers",
           "check_host", "is_loopback"]
