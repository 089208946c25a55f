"""afm_lab: instrument control, simulation and analysis for bi-harmonic tapping-mode AFM.

The short public API (docs/library.md shows it at work)::

    import afm_lab

    with afm_lab.build_sim_rig(seed=0) as rig:          # or afm_lab.build_rig(settings)
        result = afm_lab.Tune(afm_lab.TuneParams()).run(rig, run_path="tune.h5")
    run = afm_lab.open_run("tune.h5")

The names below are imported on first use, so ``import afm_lab`` stays light (no numba,
h5py or matplotlib until something needs them).
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

# A library logs but leaves the output to the application (the CLI's --log-file, the GUI's
# log panel); without a handler Python would print WARNING and above to stderr.
logging.getLogger("afm_lab").addHandler(logging.NullHandler())


def _version() -> str:
    """The installed distribution's version (setuptools-scm: from git at install time);
    a source tree that was never installed says so instead of guessing."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("afm_lab")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()

#: Public name -> module it lives in (imported lazily by ``__getattr__``). The facade
#: sits outside the layering rule: nothing inside afm_lab imports these through it.
_PUBLIC = {
    "open_run": "afm_lab.runfile",
    "RunWriter": "afm_lab.runfile",
    "build_rig": "afm_lab.instruments.rig",
    "build_sim_rig": "afm_lab.instruments.rig",
    "Rig": "afm_lab.instruments.base",
    "RigSettings": "afm_lab.config.settings",
    "InstrumentSettings": "afm_lab.config.settings",
    "load_rig_settings": "afm_lab.config.settings",
    "save_rig_settings": "afm_lab.config.settings",
    "InputError": "afm_lab.errors",
    "InstrumentError": "afm_lab.errors",
    "Cancelled": "afm_lab.errors",
    "Tune": "afm_lab.experiments.tune",
    "TuneParams": "afm_lab.experiments.tune",
    "Calibrate": "afm_lab.experiments.calibrate",
    "CalibrateParams": "afm_lab.experiments.calibrate",
    "Approach": "afm_lab.experiments.approach",
    "ApproachParams": "afm_lab.experiments.approach",
    "FreqResp": "afm_lab.experiments.freqresp",
    "FreqRespParams": "afm_lab.experiments.freqresp",
    "Series": "afm_lab.experiments.series",
    "SeriesParams": "afm_lab.experiments.series",
    "run_demo": "afm_lab.experiments.demo",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'afm_lab' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
