"""Simulated imaging: known samples raster-scanned by the virtual cantilever under an
amplitude feedback loop, so an image can be compared with the true topography.

Modules: ``settings`` (the scan's parameter descriptions and limits), ``samples`` (the
topographies), ``feedback`` (the imaging controller's PI law, shared by both plant
models), ``response`` (the steady-state response surface the envelope model uses),
``models`` (the full and the envelope plant models, one feedback tick at a time) and
``raster`` (the X-Y raster: trace and retrace, pixels, the result). Layer 1: imports
layer 0 and ``sim.physics`` only. See docs/architecture.md, "Simulated imaging".
"""
