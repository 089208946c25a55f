"""Descriptions of the drive design's entries (``afm_lab.config.params``): the Drive
panel's fields are generated from them, and ``afm-lab drive design``/``plan`` take the
cantilever entries they share with it (Q, k, drive gain) from the same descriptions. The
limits are the designers' (``design_biharmonic``/``design_trajectory`` raise InputError);
the descriptions carry defaults, units and help, and the cantilever's positive bounds
(so a value the chosen design does not use is still refused)."""

from __future__ import annotations

from dataclasses import dataclass

from afm_lab.config.limits import FGEN_5421, LAB, SIM_INPUT, STEPS
from afm_lab.config.params import DRIVE_FREQ_LIMITS, param
from afm_lab.sim.physics.params import THESIS_MODEL


@dataclass(frozen=True)
class DriveEntries:
    """One drive design: frequency and either A, B (direct) or K, gamma (trajectory);
    the cantilever (Q, k, drive gain, resonance) and the record (sample rate, length).
    The record default is the DriveControl's (10 MS/s, 100 Hz resolution at 1e5 samples)."""

    freq_hz: float = param(LAB.resonance_hz, step=STEPS.freq_step_hz, unit="Hz", label="Frequency",
                           help="drive frequency (quantized to the record)", **DRIVE_FREQ_LIMITS)
    drive_v: float = param(LAB.drive_v, step=STEPS.drive_step_v, unit="V", label="A", help="first-harmonic amplitude A",
                           min=0, min_inclusive=False, max=FGEN_5421.output_limit_v)
    B: float = param(0.0, step=STEPS.b_step, unit="", label="B", help="second-harmonic gain B (eq. 22)",
                   limit_note="-(limit/A - 1) <= B <= limit/A - 1: the peak A(1 + |B|) within the output limit (eq. 23)")
    K_nm: float = param(20.0, unit="nm", label="K", help="trajectory amplitude K (eq. 18)")
    gamma: float = param(0.1, unit="", label="gamma", help="valley parameter: broad 0..1/4, narrow -1/4..0")
    Q: float = param(THESIS_MODEL.q, unit="", label="Q", min=0, min_inclusive=False,
                 max=SIM_INPUT.max_q, help="quality factor (from tuning)")
    k_n_per_m: float = param(THESIS_MODEL.k_n_per_m, unit="N/m", label="k", min=0, min_inclusive=False,
                             max=SIM_INPUT.max_k_n_per_m,
                             help="cantilever stiffness", cli="k")
    drive_gain_nm_per_v: float = param(LAB.drive_gain_nm_per_v, unit="nm/V", label="Drive gain", min=0,
                                       min_inclusive=False, max=SIM_INPUT.max_drive_gain_nm_per_v,
                                       help="free amplitude per drive volt at resonance (from calibration)")
    resonance_hz: float = param(LAB.resonance_hz, step=STEPS.freq_step_hz, unit="Hz", label="Resonance",
                                help="cantilever resonance (from tuning)", min=SIM_INPUT.min_resonance_hz,
                                max=DRIVE_FREQ_LIMITS["max"], limit_note=DRIVE_FREQ_LIMITS["limit_note"])
    sample_rate_hz: float = param(FGEN_5421.max_sample_rate_hz / 10, unit="S/s", label="Sample rate",
                                  help="generator sample rate")
    n_samples: int = param(LAB.drive_record_samples // 10, unit="samples", label="Record length",
                           help="record length N", min=FGEN_5421.min_waveform_samples,
                           step=FGEN_5421.waveform_quantum_samples, on_grid=True)
