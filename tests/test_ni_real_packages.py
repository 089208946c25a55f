"""Against the REAL installed nifgen / niscope / nidaqmx (no fakes): without the NI
runtimes (CI, every machine here) opening raises DriverMissing with one clear message;
and every public name the fakes copy exists in the real packages with compatible
signatures, so the call sequences the backends make are ones the real API accepts."""

from __future__ import annotations

import inspect
from enum import Enum

import nidaqmx
import nidaqmx.constants
import nidaqmx.task.collections
import nifgen
import niscope
import pytest

from afm_lab.errors import DriverMissing, InstrumentError, InstrumentTimeout
from afm_lab.instruments import ni_common, ni_daq, ni_fgen, ni_scope
from fakes import fake_nidaqmx, fake_nifgen, fake_niscope

OPENERS = [
    ("NI-FGEN", "nifgen", lambda: ni_fgen.NiFgen("PXI1Slot2"), ni_fgen.runtime_present),
    ("NI-SCOPE", "niscope", lambda: ni_scope.NiScope("PXI1Slot3"), ni_scope.runtime_present),
    ("NI-DAQmx", "nidaqmx", lambda: ni_daq.NiDaq("Dev1"), ni_daq.runtime_present),
]


@pytest.mark.parametrize("runtime,package,open_backend,present", OPENERS)
def test_opening_without_runtime_raises_driver_missing(runtime, package, open_backend, present):
    assert present() is False  # this machine (and CI) has no NI runtime
    with pytest.raises(DriverMissing) as err:
        open_backend()
    msg = str(err.value)
    assert err.value.runtime == runtime and err.value.package == package
    assert runtime in msg and "--backend sim" in msg and "\n" not in msg


def test_real_missing_runtime_exceptions_are_the_ones_translated():
    # what the real packages raise, observed directly
    with pytest.raises(nifgen.errors.DriverNotInstalledError):
        nifgen.Session("PXI1Slot2")
    with pytest.raises(niscope.errors.DriverNotInstalledError):
        niscope.Session("PXI1Slot3")
    with pytest.raises(nidaqmx.errors.DaqNotFoundError):
        nidaqmx.Task()


def test_real_driver_errors_translate_by_code():
    fgen_err = nifgen.errors.DriverError(-1074118000, "Some fault")
    assert type(ni_common.translate(ni_common.NIFGEN, fgen_err, "x")) is InstrumentError
    scope_timeout = niscope.errors.DriverError(-1074126845, "Maximum time exceeded")
    assert isinstance(ni_common.translate(ni_common.NISCOPE, scope_timeout, "fetch"), InstrumentTimeout)
    daq_err = nidaqmx.errors.DaqError("Samples not available", -200284)
    assert isinstance(ni_common.translate(ni_common.NIDAQMX, daq_err, "read"), InstrumentTimeout)


# ------------------------------------------------------------------ API names and signatures
def _public(cls):
    return {n for n, v in vars(cls).items() if not n.startswith("_")}


def _instance_attrs_set_in_init(real_cls):
    src = inspect.getsource(real_cls.__init__)
    return {line.split("self.")[1].split("=")[0].strip()
            for line in src.splitlines() if line.strip().startswith("self.") and "=" in line}


def _check_signature(fake_fn, real_fn, where):
    fake_params = list(inspect.signature(fake_fn).parameters.values())
    real_params = list(inspect.signature(real_fn).parameters.values())
    real_names = [p.name for p in real_params]
    fake_names = [p.name for p in fake_params]
    # same names in the same order (a prefix; extra real parameters must be optional)
    assert real_names[:len(fake_names)] == fake_names, f"{where}: {fake_names} vs {real_names}"
    for p in real_params[len(fake_names):]:
        assert p.default is not inspect.Parameter.empty or p.kind is p.KEYWORD_ONLY, where
    # a parameter the real API requires is required in the fake too
    for fp, rp in zip(fake_params, real_params):
        if rp.default is inspect.Parameter.empty:
            assert fp.default is inspect.Parameter.empty, f"{where}: {rp.name} is required in the real API"


CLASS_PAIRS = [
    (fake_nifgen._SessionBase, nifgen.session._SessionBase),
    (fake_nifgen.Session, nifgen.Session),
    (fake_niscope._SessionBase, niscope.session._SessionBase),
    (fake_niscope.Session, niscope.Session),
    (fake_nidaqmx.Task, nidaqmx.Task),
    (fake_nidaqmx.AIChannelCollection, nidaqmx.task.collections.AIChannelCollection),
    (fake_nidaqmx.AOChannelCollection, nidaqmx.task.collections.AOChannelCollection),
]


@pytest.mark.parametrize("fake_cls,real_cls", CLASS_PAIRS, ids=lambda c: c.__module__ + "." + c.__name__)
def test_fake_public_names_exist_on_real_classes(fake_cls, real_cls):
    for name in _public(fake_cls):
        # look in the class dicts: the drivers' attribute descriptors fail on class access
        real_dicts = [vars(c) for c in real_cls.__mro__]
        assert any(name in d for d in real_dicts), f"{real_cls.__name__} has no {name}"
        fake_attr = vars(fake_cls)[name]
        real_attr = next(d[name] for d in real_dicts if name in d)
        if isinstance(fake_attr, property):  # a driver attribute, not a method, in both
            assert not inspect.isfunction(real_attr), f"{real_cls.__name__}.{name} is a method"
        elif callable(fake_attr):
            _check_signature(fake_attr, real_attr, f"{real_cls.__name__}.{name}")
    if real_cls.__name__ in ("Session", "Task"):  # the classes the backends construct
        _check_signature(fake_cls.__init__, real_cls.__init__, f"{real_cls.__name__}.__init__")


@pytest.mark.parametrize("fake_cls,real_cls", [
    (fake_nifgen._SessionBase, nifgen.session._SessionBase),
    (fake_niscope._SessionBase, niscope.session._SessionBase)])
def test_repeated_capabilities_exist_on_real_sessions(fake_cls, real_cls):
    fake_attrs = _instance_attrs_set_in_init(fake_cls)
    public = {a for a in fake_attrs if not a.startswith("_")}
    assert public and public <= _instance_attrs_set_in_init(real_cls)


ENUM_PAIRS = [
    (fake_nifgen.OutputMode, nifgen.OutputMode),
    (fake_nifgen.ScriptTriggerType, nifgen.ScriptTriggerType),
    (fake_nifgen.Trigger, nifgen.Trigger),
    (fake_nifgen.RelativeTo, nifgen.RelativeTo),
    (fake_niscope.VerticalCoupling, niscope.VerticalCoupling),
    (fake_niscope.AcquisitionStatus, niscope.AcquisitionStatus),
    (fake_niscope.FetchRelativeTo, niscope.FetchRelativeTo),
    (fake_niscope.WhichTrigger, niscope.WhichTrigger),
    (fake_nidaqmx.TerminalConfiguration, nidaqmx.constants.TerminalConfiguration),
    (fake_nidaqmx.VoltageUnits, nidaqmx.constants.VoltageUnits),
]


@pytest.mark.parametrize("fake_enum,real_enum", ENUM_PAIRS, ids=lambda e: e.__name__)
def test_fake_enums_match_real_values(fake_enum: type[Enum], real_enum: type[Enum]):
    for member in fake_enum:
        assert real_enum[member.name].value == member.value


def test_module_level_names_exist():
    for fake, real, names in [
        (fake_nifgen, nifgen, ["Session", "OutputMode", "ScriptTriggerType", "Trigger", "RelativeTo"]),
        (fake_niscope, niscope, ["Session", "VerticalCoupling", "AcquisitionStatus", "FetchRelativeTo",
                                 "WhichTrigger"]),
        (fake_nidaqmx, nidaqmx, ["Task"]),
    ]:
        for n in names:
            assert hasattr(fake, n) and hasattr(real, n), n
        for n in vars(fake.errors):
            assert hasattr(real.errors, n), f"{real.__name__}.errors.{n}"
    for n in vars(fake_nidaqmx.constants):
        assert hasattr(nidaqmx.constants, n)
    # the WaveformInfo fields the backend reads are the real ones
    real_info = niscope.waveform_info.WaveformInfo()
    for field in ("samples", "x_increment", "relative_initial_x", "absolute_initial_x", "channel", "record"):
        assert hasattr(real_info, field) and hasattr(fake_niscope.WaveformInfo(), field)


def test_backends_import_the_drivers_lazily():
    import subprocess
    import sys

    code = ("import sys, afm_lab.instruments.ni_fgen, afm_lab.instruments.ni_scope, "
            "afm_lab.instruments.ni_daq; "
            "print(sorted(m for m in ('nifgen', 'niscope', 'nidaqmx') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("package", [nifgen, niscope])
def test_the_session_option_keys_we_accept_are_the_ones_nimi_python_maps(package):
    """Every ``options`` key a rig file may give an NI session is one nimi-python turns
    into its IVI option (an unknown key would be passed through as ``key=0``)."""
    convert = package._converters.convert_init_with_options_dictionary
    for key in ni_common.NI_SESSION_OPTIONS:
        if key == "driver_setup":
            assert convert({key: {"Model": "5421"}}) == "DriverSetup=Model:5421"
            continue
        text = convert({key: True})
        assert text.endswith("=1") and text != f"{key}=1", (key, text)
