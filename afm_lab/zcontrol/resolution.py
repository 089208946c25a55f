"""Numbers of the Z chain (DAQ AO -> x50 HV amplifier -> Z piezo): scale, range, resolution.

Everything is computed from ``afm_lab.config.limits`` (``DAQ_6221``, ``Z_CHAIN``); nothing
here repeats a hardware number.

Thesis eq. 16 (section 3.3.1): ``Resolution = V_D * E / (V_s * 2^n)`` with ``E`` the full
Z extension, ``n`` the converter bits, ``V_D`` the converter's voltage range and ``V_s``
the part of it that spans the full extension. For this chain the DAQ range is
``ao_max - ao_min`` (20 V) and the full piezo range (440 V) is reached with
``440 / 50 = 8.8`` V of DAQ output, so one DAQ step moves the piezo by
``20 * 3520 nm / (8.8 * 65536) = 0.122`` nm. The thesis plugs 10 V and 4.2 V (the half
ranges, with 4.2 where 220 / 50 = 4.4) and prints 0.19 nm, which its own numbers do not
give (they give 0.128 nm); see ``tests/test_zcontrol_resolution.py``.
"""

from __future__ import annotations

from afm_lab.config.limits import DAQ_6221, Z_CHAIN, DaqLimits, ZChain


def z_nm_per_daq_v(chain: ZChain = Z_CHAIN) -> float:
    """Z extension (nm) per volt of DAQ output: amplifier gain x piezo sensitivity.

    Positive extension moves the sample towards the tip (reduces the gap). The formula
    is ``ZChain.z_nm_per_daq_v`` (``afm_lab.config.limits``)."""
    return chain.z_nm_per_daq_v


def z_command_limits_v(daq: DaqLimits = DAQ_6221, chain: ZChain = Z_CHAIN) -> tuple[float, float]:
    """Allowed DAQ output range (V) for the Z command: the DAQ's AO range intersected with
    the piezo range referred to the DAQ side (piezo volts / amplifier gain)."""
    piezo_lo, piezo_hi = chain.piezo_range_daq_v
    return max(daq.ao_min_v, piezo_lo), min(daq.ao_max_v, piezo_hi)


def eq16_resolution(v_d: float, extension: float, v_s: float, bits: int) -> float:
    """Thesis eq. 16 as printed: ``V_D * E / (V_s * 2^n)`` (units of ``extension``)."""
    return v_d * extension / (v_s * 2.0**bits)


def z_resolution_nm(daq: DaqLimits = DAQ_6221, chain: ZChain = Z_CHAIN) -> float:
    """Smallest Z move of the chain (nm): eq. 16 with V_D = the DAQ output span,
    V_s = the DAQ voltage span that drives the piezo over its full range, E = full
    extension, n = DAQ bits. Equals one DAQ LSB x ``z_nm_per_daq_v``."""
    v_d = daq.ao_max_v - daq.ao_min_v
    v_s = (chain.piezo_max_v - chain.piezo_min_v) / chain.hv_amplifier_gain
    return eq16_resolution(v_d, chain.piezo_extension_nm, v_s, daq.resolution_bits)


def daq_lsb_v(daq: DaqLimits = DAQ_6221) -> float:
    """One DAQ output code in volts."""
    return (daq.ao_max_v - daq.ao_min_v) / 2.0**daq.resolution_bits
