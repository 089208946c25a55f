"""The virtual AFM: the plant behind the simulated instruments (cantilever integrated
through the generator's sample stream, Z chain, drift, ground truth), the FGEN script
player and the converters' quantization."""
