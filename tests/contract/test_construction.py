"""The one constructor shape of every backend in the registry:
``Class(resource, options=None, *, clock=None, plant=None)`` plus test hooks; unknown
option keys raise ``InputError``; a with-block closes it."""

from __future__ import annotations

import importlib

import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.backends import BACKENDS, factory_path
from afm_lab.errors import InputError, NotConnected
from fakes import fake_nidaqmx, fake_nifgen, fake_niscope

from .conftest import NI_RESOURCES, VISA_OPTIONS

NI_FAKES = {"generator": fake_nifgen, "digitizer": fake_niscope, "daq": fake_nidaqmx}
SIM_RESOURCES = {"generator": "sim-fgen", "digitizer": "sim-scope", "daq": "sim-daq", "positioner": "sim-positioner"}
CASES = [(b, i) for b, info in BACKENDS.items() for i in info.instruments]


def _arguments(bench, backend: str, instrument: str):
    """(resource, options, keyword arguments) of one instrument of ``bench``'s backend."""
    if backend == "sim":
        return SIM_RESOURCES[instrument], None, {"clock": bench.rig.clock, "plant": bench.rig.plant}
    if backend == "ni":
        return NI_RESOURCES[instrument], None, {"clock": VirtualClock(), "driver_module": NI_FAKES[instrument]}
    resources = bench._context["servers"].resources
    return resources[instrument], dict(VISA_OPTIONS), {"clock": bench.rig.clock}


@pytest.mark.parametrize(("backend", "instrument"), CASES, ids=[f"{b}-{i}" for b, i in CASES])
def test_every_backend_has_the_one_constructor_shape(make_bench, backend, instrument):
    bench = make_bench(backend)
    module, name = factory_path(backend, instrument)
    cls = getattr(importlib.import_module(module), name)
    resource, options, kwargs = _arguments(bench, backend, instrument)
    with cls(resource, options, **kwargs) as inst:
        assert inst.resource == resource
    with pytest.raises(NotConnected):
        _any_session_call(inst)
    with pytest.raises(InputError, match="no_such_option"):
        cls(resource, dict(options or {}, no_such_option=1), **kwargs)


def _any_session_call(inst) -> None:
    for name in ("configure_horizontal", "configure", "read", "move_nm"):
        if hasattr(inst, name):
            args = {"configure_horizontal": (1e6, 100), "configure": (1e6, 0.1), "read": ("ai0",),
                    "move_nm": (0.0,)}[name]
            getattr(inst, name)(*args)
            return
