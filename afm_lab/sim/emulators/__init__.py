"""The virtual AFM as benchtop SCPI instruments on raw TCP sockets (``afm-lab serve-sim``).

``parser`` (framing by block length, program units), ``errors`` (SCPI numbers, the error
queue), ``instrument`` (command tree, common commands, command tables), ``awg`` (a Keysight
33500B-series generator driving the cantilever), ``scope`` (an InfiniiVision X-series
oscilloscope recording the photodiode), ``daq`` (a U2300A-series DAQ: error signal in, Z
command out), ``server`` (threaded loopback servers, ``SimInstrumentServers``, a model per
instrument), ``commands_doc`` (docs/emulators.md from the command tables). Each emulator
keeps its own reading of its programming guide; the VISA backends keep theirs.
"""

from afm_lab.sim.emulators.errors import ErrorQueue, ScpiError
from afm_lab.sim.emulators.server import DEFAULT_HOST, ScpiServer, SimInstrumentServers, check_host, is_loopback

__all__ = ["ErrorQueue", "ScpiError", "DEFAULT_HOST", "ScpiServer", "SimInstrumentServers",
           "check_host", "is_loopback"]
