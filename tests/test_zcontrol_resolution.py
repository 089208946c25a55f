"""Z resolution of the chain (thesis eq. 16-17) computed from the configuration."""

from __future__ import annotations

import pytest

from afm_lab.config.limits import DAQ_6221, Z_CHAIN
from afm_lab.zcontrol.resolution import (
    daq_lsb_v,
    eq16_resolution,
    z_command_limits_v,
    z_nm_per_daq_v,
    z_resolution_nm,
)


def test_resolution_is_one_daq_code_through_the_chain():
    # 20 V / 2^16 = 0.305 mV per code; x50 -> 15.3 mV at the piezo; x 8 nm/V -> 0.122 nm.
    assert daq_lsb_v() == pytest.approx((DAQ_6221.ao_max_v - DAQ_6221.ao_min_v) / 2**16)
    assert z_nm_per_daq_v() == pytest.approx(50 * 3520.0 / 440.0)
    assert z_resolution_nm() == pytest.approx(daq_lsb_v() * z_nm_per_daq_v())
    assert z_resolution_nm() == pytest.approx(0.1220703125)


def test_thesis_printed_value_disagrees_with_its_own_formula_and_numbers():
    # Eq. 17 plugs V_D = 10 V, E = 3.52 um, V_s = 4.2 V, n = 16 into eq. 16 and prints
    # 0.19 nm. Those numbers give 0.128 nm, not 0.19 nm ...
    printed_inputs_nm = eq16_resolution(10.0, 3.52e-6, 4.2, 16) * 1e9
    assert printed_inputs_nm == pytest.approx(0.1279, abs=1e-4)
    assert abs(printed_inputs_nm - 0.19) > 0.05
    # ... and 4.2 V is not the chain's number either: the piezo's +/-220 V needs
    # 220 / 50 = 4.4 V of DAQ output, which gives the 0.122 nm computed from the config.
    half_range_v = Z_CHAIN.piezo_max_v / Z_CHAIN.hv_amplifier_gain
    assert half_range_v == pytest.approx(4.4)
    assert eq16_resolution(DAQ_6221.ao_max_v, Z_CHAIN.piezo_extension_nm, half_range_v, 16) == pytest.approx(
        z_resolution_nm()
    )


def test_command_limits_are_the_piezo_range_seen_from_the_daq():
    assert z_command_limits_v() == pytest.approx((-4.4, 4.4))
