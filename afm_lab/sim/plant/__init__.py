"""The virtual AFM: the plant behind the simulated instruments (``virtual_afm``: Z chain,
drift, ground truth, the instruments' calls; ``stepping``: the cantilever integrated
through the generator's sample stream; ``capture``: the digitizer window being filled),
the FGEN script player, the plant lock, the configuration and the converters'
quantization."""
