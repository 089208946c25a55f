"""A small stand-in plant for the Z-loop tests (first-order lag + linear drift), shaped
like ``AnalogIO``, plus checks that it behaves as the tests assume.

Plant: gap_nm(t) = gap0_nm - drift_nm_per_s * t - z_nm, z_nm = volts * nm_per_v
(positive Z moves the sample towards the tip). Tapping amplitude follows the gap
(amplitude = clip(gap, 0, free amplitude)) through a first-order lag (the RMS
converter); error_v = amplitude_nm / photodiode_nm_per_v / sqrt(2) - setpoint_v.
"""

from __future__ import annotations

import math

import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import DAQ_6221, LAB
from afm_lab.errors import LimitExceeded
from afm_lab.instruments.base import AnalogIO, Rig
from afm_lab.zcontrol.resolution import z_nm_per_daq_v


class LagDriftPlant:
    """AnalogIO-shaped fake: AI "ai0" = error signal, AO "ao0" = Z command."""

    resource = "fake-daq"

    def __init__(self, clock, *, gap0_nm=15.0, free_amplitude_nm=20.0, setpoint_nm=15.0,
                 drift_nm_per_s=0.0, lag_tau_s=0.01, on_read=None) -> None:
        self.clock = clock
        self.gap0_nm = gap0_nm
        self.free_amplitude_nm = free_amplitude_nm
        self.drift_nm_per_s = drift_nm_per_s
        self.lag_tau_s = lag_tau_s
        self.nm_per_v = z_nm_per_daq_v()
        self.v_per_nm = 1.0 / LAB.photodiode_nm_per_v / math.sqrt(2.0)
        self.setpoint_v = setpoint_nm * self.v_per_nm
        self.z_v = 0.0
        self.writes = []
        self.reads = 0
        self.on_read = on_read
        self.disturbance_nm = 0.0  # extra gap, for saturation tests
        self._t = clock.now()
        self.amplitude_nm = self._target()
        self.closed = False

    # -- physics --
    def gap_nm(self, t_s=None) -> float:
        t = self.clock.now() if t_s is None else t_s
        return self.gap0_nm + self.disturbance_nm - self.drift_nm_per_s * t - self.z_v * self.nm_per_v

    def _target(self) -> float:
        return min(max(self.gap_nm(), 0.0), self.free_amplitude_nm)

    def _advance(self) -> None:
        t = self.clock.now()
        dt = t - self._t
        if dt > 0:
            self.amplitude_nm += (self._target() - self.amplitude_nm) * (1.0 - math.exp(-dt / self.lag_tau_s))
            self._t = t

    # -- AnalogIO --
    def input_channels(self):
        return ["ai0"]

    def output_channels(self):
        return ["ao0"]

    def input_range_v(self, channel):
        return (-10.0, 10.0)

    def output_range_v(self, channel):
        return (DAQ_6221.ao_min_v, DAQ_6221.ao_max_v)

    def read(self, channel) -> float:
        self.reads += 1
        if self.on_read is not None:
            self.on_read(self)
        self._advance()
        return self.amplitude_nm * self.v_per_nm - self.setpoint_v

    def write(self, channel, value_v) -> None:
        if not DAQ_6221.ao_min_v <= value_v <= DAQ_6221.ao_max_v:
            raise LimitExceeded("value_v", value_v, "+/-10 V")
        self._advance()
        self.z_v = float(value_v)
        self.writes.append((self.clock.now(), float(value_v)))

    def output_v(self, channel) -> float:
        """The Z command in effect (this fake knows it exactly)."""
        return self.z_v

    def close(self) -> None:
        self.closed = True


def make_rig(clock=None, **plant_kw) -> Rig:
    """Rig with only the DAQ filled in (the Z loop needs nothing else)."""
    clock = clock or VirtualClock()
    return Rig(generator=None, digitizer=None, daq=LagDriftPlant(clock, **plant_kw), clock=clock, backend="fake")


def test_plant_is_analog_io_and_follows_z_and_drift():
    rig = make_rig(drift_nm_per_s=0.2)
    plant = rig.daq
    assert isinstance(plant, AnalogIO)
    assert plant.read("ai0") == pytest.approx(0.0, abs=1e-12)  # starts at the setpoint
    rig.clock.advance(10.0)
    # 2 nm closer after 10 s: amplitude (and error) lower by 2 nm worth of volts.
    assert plant.read("ai0") == pytest.approx(-2.0 * plant.v_per_nm, rel=1e-6)
    plant.write("ao0", -2.0 / plant.nm_per_v)  # retract 2 nm
    rig.clock.advance(1.0)
    assert plant.gap_nm() == pytest.approx(15.0 - 0.2 * 11.0 + 2.0)
    with pytest.raises(LimitExceeded):
        plant.write("ao0", 10.5)
