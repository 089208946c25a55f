"""The one backend constructor shape, the registry-driven rig builder, initiate(None),
generator and DAQ read-back, and close / use-after-close, on the sim backend and the NI
backend over the driver fakes (the VISA side is in test_visa_backends.py and
test_visa_wire_format.py)."""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.backends import BACKENDS, factory_path
from afm_lab.config.settings import InstrumentSettings, RigSettings
from afm_lab.drive import burst_script
from afm_lab.errors import InputError, LimitExceeded, NotConnected, ReadbackUnavailable
from afm_lab.instruments.ni_daq import NiDaq, internal_channel
from afm_lab.instruments.ni_fgen import NiFgen
from afm_lab.instruments.rig import build_rig, build_sim_rig, open_instrument
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.instruments.sim_fgen import SimFgen
from afm_lab.instruments.sim_positioner import SimPositioner
from afm_lab.instruments.sim_scope import SimScope
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.instruments.visa_daq import VisaDaq
from afm_lab.instruments.visa_scope import VisaScope
from fakes import fake_nidaqmx, fake_nifgen

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
REGISTRY = [(b, i) for b, info in BACKENDS.items() for i in info.instruments]
N = 1000
FS = 100e6


def _cls(backend, instrument):
    module, name = factory_path(backend, instrument)
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize("backend,instrument", REGISTRY)
def test_every_registered_class_has_the_one_constructor_shape(backend, instrument):
    params = inspect.signature(_cls(backend, instrument).__init__).parameters
    names = list(params)
    assert names[1:3] == ["resource", "options"], names
    assert params["options"].default is None
    for hook in ("clock", "plant"):
        assert params[hook].kind is inspect.Parameter.KEYWORD_ONLY and params[hook].default is None
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in list(params.values())[3:])


@pytest.mark.parametrize("cls", [SimFgen, SimScope, SimDaq, SimPositioner])
def test_simulated_instruments_need_the_plant(cls):
    with pytest.raises(InputError, match="plant"):
        cls()
    rig = build_sim_rig()
    with pytest.raises(InputError, match="resource"):
        cls(rig.plant)  # the plant where the resource name goes
    rig.close()


@pytest.mark.parametrize("make", [
    lambda plant: SimFgen(options={"memory_sample": 10}, plant=plant),
    lambda plant: SimDaq(options={"ai_range_v": 10.0}, plant=plant),
    lambda plant: NiFgen("PXI1Slot2", {"simulated": True}, driver_module=fake_nifgen),
    lambda plant: NiDaq("Dev1", {"range_v": 10.0}, driver_module=fake_nidaqmx),
    lambda plant: VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", {"timeout": 1.0}),
    lambda plant: VisaScope("TCPIP::192.0.2.1::5025::SOCKET", {"ai_range_v": 1.0}),
    lambda plant: VisaDaq("TCPIP::192.0.2.1::5025::SOCKET", {"visa_lib": "@py"}),
])
def test_unknown_option_keys_are_refused_before_anything_opens(make):
    rig = build_sim_rig()
    with pytest.raises(InputError, match=r"options\.\w+=.*a known option key \(\w+"):
        make(rig.plant)  # names the key, its value and the allowed keys
    rig.close()


def test_visa_option_values_are_checked():
    for options in ({"timeout_s": -1.0}, {"reset": "yes"}, {"visa_library": 3}):
        with pytest.raises(InputError, match=next(iter(options))):
            VisaDaq("TCPIP::192.0.2.1::5025::SOCKET", options)


def test_open_instrument_resolves_through_the_registry():
    rig = build_sim_rig()
    daq = open_instrument("sim", "daq", "sim-daq-2", clock=rig.clock, plant=rig.plant)
    assert isinstance(daq, SimDaq) and daq.resource == "sim-daq-2" and daq.plant is rig.plant
    with pytest.raises(InputError, match="positioner.backend"):
        open_instrument("ni", "positioner", "x", clock=rig.clock)
    with pytest.raises(InputError, match="backend"):
        open_instrument("gpib", "daq", "x", clock=rig.clock)
    daq.close()
    rig.close()


def test_rig_takes_the_safety_settings_and_options_from_the_settings():
    settings = RigSettings(safe_state="hold", withdraw_slew_nm_per_s=250.0, withdraw_coarse_steps=3,
                           generator=InstrumentSettings("sim", options={"memory_samples": 4096}))
    with build_rig(settings) as rig:
        assert (rig.safe_state, rig.withdraw_slew_nm_per_s, rig.withdraw_coarse_steps) == ("hold", 250.0, 3)
        assert rig.generator.memory_samples() == 4096
        assert isinstance(rig.positioner, SimPositioner)
    with pytest.raises(InputError, match="memory_sample"):
        build_rig(RigSettings(generator=InstrumentSettings("sim", options={"memory_sample": 1})))


_NO_SIM_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from fakes import fake_nidaqmx, fake_nifgen, fake_niscope
sys.modules.update(nifgen=fake_nifgen, niscope=fake_niscope, nidaqmx=fake_nidaqmx)
from afm_lab.instruments import rig as rig_module
assert not [m for m in sys.modules if m.startswith("afm_lab.sim")], "import"
from afm_lab.config.settings import RigSettings
rig = rig_module.build_rig(RigSettings.with_backend("ni"))
assert rig.plant is None and rig.positioner is None and rig.backend == "ni"
rig.daq.write("ao0", 0.5)
assert rig.z_output_v() == 0.5
rig.close()
leaked = sorted(m for m in sys.modules if m.startswith("afm_lab.sim"))
assert not leaked, leaked
print("ok")
"""


def test_an_all_ni_rig_never_imports_the_simulator():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", _NO_SIM_SCRIPT.format(tests=str(TESTS))], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "ok"


# ----------------------------------------------------------------------------- initiate(None)
def _sim_gen():
    rig = build_sim_rig()
    return rig, rig.generator


def _ni_gen():
    return None, NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=VirtualClock())


@pytest.mark.parametrize("make", [_sim_gen, _ni_gen], ids=["sim", "ni"])
def test_initiate_none_starts_the_script_written_last(make):
    rig, gen = make()
    gen.configure(FS, 0.025)
    ramp = np.linspace(-0.5, 0.5, N)
    gen.write_waveform("A", ramp)
    gen.write_waveform("B", -ramp)
    with pytest.raises(LimitExceeded, match="write_script"):
        gen.initiate(None)
    gen.write_script(burst_script(["A"], script_name="first"))
    gen.write_script(burst_script(["B"], script_name="second"))
    gen.initiate(None)
    assert gen.playback().script == "second" and gen.playing() == "B"
    with pytest.raises(LimitExceeded, match="abort"):
        gen.initiate(None)
    gen.abort()
    gen.delete_waveform("B")
    with pytest.raises(LimitExceeded, match="deleted since"):
        gen.initiate(None)
    gen.initiate("first")
    assert gen.playing() == "A"
    gen.abort()
    gen.close()
    if rig is not None:
        rig.close()


# ----------------------------------------------------------------------------- NI-FGEN read-back
def test_ni_fgen_playback_estimates_playing_and_queued_with_their_info():
    clock = VirtualClock()
    gen = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=clock)
    gen.configure(FS, 0.025)
    ramp = np.linspace(-0.5, 0.5, N)
    gen.write_waveform("A", ramp, info={"freq_hz": 300e3})
    gen.write_waveform("B", -ramp, info={"freq_hz": 301e3})
    stopped = gen.playback()
    assert (stopped.running, stopped.playing, stopped.queued, stopped.script) == (False, None, None, None)
    gen.write_script(burst_script(["A", "B"], trigger=0, script_name="burst"))
    gen.initiate("burst")
    pb = gen.playback()
    assert (pb.running, pb.script, pb.playing, pb.queued) == (True, "burst", "A", "B")
    assert pb.playing_info == {"freq_hz": 300e3} and pb.queued_info == {"freq_hz": 301e3}
    assert (pb.sample_rate_hz, pb.gain_v) == (gen.sample_rate_hz(), gen.gain_v())
    clock.sleep(2.5 * N / FS)
    gen.send_script_trigger(0)  # switches at the end of the record playing now
    assert gen.playback().playing == "A"
    clock.sleep(1.0 * N / FS)
    pb = gen.playback()
    assert (pb.playing, pb.queued, pb.playing_info) == ("B", "A", {"freq_hz": 301e3})
    gen.abort()
    gen.delete_waveform("A")
    gen.write_waveform("A", ramp)  # no info this time: the old one went with the delete
    gen.write_script(burst_script(["A"], script_name="one"))
    gen.initiate(None)
    pb = gen.playback()
    assert (pb.playing, pb.queued, pb.playing_info) == ("A", "A", {})
    gen.close()


# ----------------------------------------------------------------------------- NI-DAQmx read-back
@pytest.fixture
def card(monkeypatch):
    monkeypatch.setattr(fake_nidaqmx, "INPUT_V", {})
    monkeypatch.setattr(fake_nidaqmx, "OUTPUT_V", {})
    monkeypatch.setattr(fake_nidaqmx, "NO_INTERNAL_CHANNELS", set())
    return fake_nidaqmx


def test_ni_daq_reads_the_output_back_on_the_internal_channel(card):
    card.OUTPUT_V["Dev1/ao0"] = 1.25  # left there by an earlier session (DAQmx keeps it)
    with NiDaq("Dev1", driver_module=card) as daq:
        assert daq.z_readback == "internal"
        assert daq.output_v("ao0") == 1.25  # known before this session writes anything
        daq.write("ao0", -2.5)
        assert daq.output_v("ao0") == -2.5
    assert internal_channel("Dev1", "ao0") == "Dev1/_ao0_vs_aognd"
    with NiDaq("Dev1", driver_module=card) as again:
        assert again.output_v("ao0") == -2.5  # the card's present value, a new session


def test_ni_daq_without_internal_channels_reports_what_it_wrote(card, caplog):
    card.NO_INTERNAL_CHANNELS.add("Dev1")
    card.OUTPUT_V["Dev1/ao0"] = 1.25
    with caplog.at_level(logging.WARNING, logger="afm_lab.instruments"):
        daq = NiDaq("Dev1", driver_module=card)
    assert daq.z_readback == "written"
    assert "_ao0_vs_aognd" in caplog.text
    with pytest.raises(ReadbackUnavailable, match="ao0"):
        daq.output_v("ao0")  # unknown, never assumed 0 V
    daq.write("ao0", 0.75)
    assert daq.output_v("ao0") == 0.75
    daq.close()


def test_ni_daq_written_readback_by_option_and_bad_values(card):
    card.OUTPUT_V["Dev1/ao0"] = 1.0
    daq = NiDaq("Dev1", {"z_readback": "written"}, driver_module=card)
    with pytest.raises(ReadbackUnavailable):
        daq.output_v("ao0")
    daq.write("ao0", 0.5)
    assert daq.output_v("ao0") == 0.5
    with pytest.raises(LimitExceeded):
        daq.output_v("ao1")  # not opened
    daq.close()
    with pytest.raises(InputError, match="z_readback"):
        NiDaq("Dev1", {"z_readback": "guess"}, driver_module=card)
    with pytest.raises(LimitExceeded, match="ai_range_v"):
        NiDaq("Dev1", {"ai_range_v": 3.0}, driver_module=card)


def test_sim_daq_output_is_the_plants_z_command_across_sessions():
    rig = build_sim_rig()
    rig.daq.write("ao0", 0.4)
    other = SimDaq(plant=rig.plant)
    assert other.output_v("ao0") == pytest.approx(0.4)
    other.close()
    rig.close()


# ----------------------------------------------------------------------------- close
def _closed_calls(rig):
    gen, scope, daq, pos = rig.generator, rig.digitizer, rig.daq, rig.positioner
    return [gen.sample_rate_hz, gen.gain_v, gen.waveform_names, gen.playing, gen.playback, gen.is_running,
            gen.max_sample_rate_hz, lambda: gen.initiate(None), scope.max_sample_rate_hz, scope.record_info,
            scope.abort, scope.acquisition_status, daq.input_channels, lambda: daq.output_v("ao0"),
            lambda: daq.input_range_v("ai0"), lambda: daq.read("ai0"), pos.position_nm, lambda: pos.move_nm(1.0)]


def test_every_sim_method_after_close_raises_not_connected():
    rig = build_sim_rig()
    calls = _closed_calls(rig)
    rig.close()
    rig.close()  # twice is harmless
    for call in calls:
        with pytest.raises(NotConnected):
            call()


def test_ni_backends_after_close_raise_not_connected(card):
    with NiDaq("Dev1", driver_module=card) as daq:
        pass
    daq.close()
    for call in (daq.input_channels, lambda: daq.output_v("ao0"), lambda: daq.write("ao0", 0.0)):
        with pytest.raises(NotConnected):
            call()
    with NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=VirtualClock()) as gen:
        pass
    gen.close()
    for call in (gen.playback, gen.waveform_names, lambda: gen.write_waveform("A", np.zeros(N))):
        with pytest.raises(NotConnected):
            call()
