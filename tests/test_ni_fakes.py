"""The fakes enforce the drivers' rules on their own (so a backend that skipped a check
would fail here too), and such driver refusals reach the caller as InstrumentError."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.errors import InstrumentError, InstrumentTimeout
from afm_lab.instruments.ni_fgen import NiFgen
from fakes import fake_nidaqmx, fake_nifgen, fake_niscope


def fgen_session():
    return fake_nifgen.Session("PXI1Slot2")


def test_fake_fgen_rules():
    s = fgen_session()
    with pytest.raises(fake_nifgen.DriverError, match="SCRIPT"):
        s.write_script("script x\n generate A\nend script")  # output mode is FUNC by default
    with pytest.raises(fake_nifgen.DriverError, match="ARB, SEQ or SCRIPT"):
        s.allocate_named_waveform("A", 64)
    s.output_mode = fake_nifgen.OutputMode.SCRIPT
    with pytest.raises(fake_nifgen.DriverError, match="quantum"):
        s.allocate_named_waveform("A", 66)
    with pytest.raises(fake_nifgen.DriverError, match="minimum"):
        s.allocate_named_waveform("A", 8)
    with pytest.raises(fake_nifgen.DriverError, match="memory"):
        s.allocate_named_waveform("A", fake_nifgen.MEMORY_BYTES)
    s.allocate_named_waveform("A", 64)
    with pytest.raises(fake_nifgen.DriverError, match="normalized"):
        s.write_waveform("A", np.full(64, 1.01))
    s.write_waveform("A", np.zeros(64))
    with pytest.raises(fake_nifgen.DriverError, match="allocated waveform size"):
        s.write_waveform("A", np.zeros(4))  # the write position is at the end now
    with pytest.raises(fake_nifgen.DriverError, match="do not exist"):
        s.write_script("script x\n generate Z\nend script")
    with pytest.raises(fake_nifgen.DriverError, match="does not exist"):
        s.script_to_generate = "x"
    s.write_script("script x\n repeat until scriptTrigger0\n  generate A\n end repeat\nend script")
    s.script_to_generate = "x"
    s.initiate()
    with pytest.raises(fake_nifgen.DriverError, match="software edge"):
        s.send_software_edge_trigger(fake_nifgen.Trigger.SCRIPT, "ScriptTrigger0")
    with pytest.raises(fake_nifgen.DriverError, match="being generated"):
        s.write_waveform("A", np.zeros(4))
    for call in (lambda: s.delete_waveform("A"), lambda: s.write_script("script y\n generate A\nend script"),
                 lambda: setattr(s, "output_mode", fake_nifgen.OutputMode.ARB)):
        with pytest.raises(fake_nifgen.DriverError, match="generating"):
            call()
    s.abort()
    s.close()
    with pytest.raises(fake_nifgen.DriverError, match="not valid"):
        s.close()


def test_driver_refusal_the_backend_did_not_foresee_is_an_instrument_error():
    gen = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=VirtualClock())
    # pretend the card reported a quantum of 1: the fake still refuses
    gen._rules = dataclasses.replace(gen._rules, quantum_samples=1)
    with pytest.raises(InstrumentError, match="NI-FGEN write waveform 'A' failed: .*quantum"):
        gen.write_waveform("A", np.zeros(66))
    gen.close()


def test_fake_scope_rules():
    s = fake_niscope.Session("PXI1Slot3")
    with pytest.raises(fake_niscope.DriverError, match="initiate before fetch"):
        s.channels["0"].fetch(10)
    with pytest.raises(fake_niscope.DriverError, match="vertical range"):
        s.channels["0"].configure_vertical(50.0, fake_niscope.VerticalCoupling.DC)
    with pytest.raises(fake_niscope.DriverError, match="memory"):
        s.configure_horizontal_timing(25e6, 10**8, 0.0, 1, True)
    s.configure_trigger_software()
    s.initiate()
    with pytest.raises(fake_niscope.DriverError, match="Maximum time"):
        s.channels["0"].fetch(10)
    s.send_software_trigger_edge(fake_niscope.WhichTrigger.REFERENCE)
    with pytest.raises(fake_niscope.DriverError, match="outside the record"):
        s.channels["0"].fetch(10, offset=995)
    with pytest.raises(fake_niscope.DriverError, match="in progress"):
        s.configure_trigger_immediate()
    s.close()


def test_fake_daq_rules():
    t = fake_nidaqmx.Task()
    with pytest.raises(fake_nidaqmx.DaqError, match="no channels"):
        t.read()
    with pytest.raises(fake_nidaqmx.DaqError, match="does not exist"):
        t.ai_channels.add_ai_voltage_chan("Dev1/ai16")
    with pytest.raises(fake_nidaqmx.DaqError, match="not supported"):
        t.ao_channels.add_ao_voltage_chan("Dev1/ao0", min_val=-20.0, max_val=20.0)
    t.ao_channels.add_ao_voltage_chan("Dev1/ao0")
    with pytest.raises(fake_nidaqmx.DaqError, match="needs ai"):
        t.read()
    with pytest.raises(fake_nidaqmx.DaqError, match="outside"):
        t.write(11.0)
    t.close()
    with pytest.raises(fake_nidaqmx.DaqError, match="invalid"):
        t.write(1.0)


def test_scope_timeout_surfaces_as_instrument_timeout():
    from afm_lab.instruments.ni_scope import NiScope

    scope = NiScope("PXI1Slot3", driver_module=fake_niscope, clock=VirtualClock())
    scope.configure_trigger("software")
    scope.initiate()
    with pytest.raises(InstrumentTimeout):
        scope.fetch(0, 10, timeout_s=0.0)
    scope.close()


def test_each_fake_driver_has_its_own_error_tree():
    assert not issubclass(fake_nifgen.DriverError, fake_niscope.Error)
    assert fake_nifgen.errors.DriverError is fake_nifgen.DriverError
    err = fake_niscope.DriverError(-1, "text")
    assert str(err) == "-1: text" and err.code == -1
    assert "NI-FGEN" in str(fake_nifgen.DriverNotInstalledError())
