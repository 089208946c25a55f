"""The physics of the driven cantilever: model and parameters, tip-sample forces, the
compiled kernels, steady state, sweeps, sensitivity, studies and the thesis's figures.
Imports nothing from the plant or the emulators."""
