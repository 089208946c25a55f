"""Drive-signal design for the PXI-5421: bi-harmonic and trajectory-shaped waveforms,
phase-continuous records, frequency sweep plans and burst-switching FGEN scripts."""

from afm_lab.drive.design import (
    GAMMA_LIMIT,
    CoefficientDesign,
    TrajectoryDesign,
    check_gamma,
    design_biharmonic,
    design_from_trajectory_coefficients,
    design_harmonics,
    design_trajectory,
    free_response_nm,
    invert_linear_model,
    valley_trajectory,
)
from afm_lab.drive.plan import DIRECTIONS, POINT_OVERHEAD_S, SweepPlan, SweepPoint, plan_sweep, run_sweep
from afm_lab.drive.script import burst_script
from afm_lab.drive.waveform import (
    Waveform,
    choose_record_length,
    max_B_for,
    quantize_frequency,
    synthesize,
    true_peak,
)

__all__ = [
    "GAMMA_LIMIT", "CoefficientDesign", "TrajectoryDesign", "check_gamma", "design_biharmonic",
    "design_from_trajectory_coefficients", "design_harmonics", "design_trajectory",
    "free_response_nm", "invert_linear_model", "valley_trajectory", "DIRECTIONS", "POINT_OVERHEAD_S",
    "SweepPlan", "SweepPoint", "plan_sweep", "run_sweep", "burst_script", "Waveform", "choose_record_length", "max_B_for",
    "quantize_frequency", "synthesize", "true_peak",
]
