"""afm_lab: instrument control, simulation and analysis for bi-harmonic tapping-mode AFM."""

__version__ = "0.1.0"
