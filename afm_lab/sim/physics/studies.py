"""Numerical studies of the thesis (sections 3.2 and 4.2): the public simulation API.

Every function takes a :class:`~afm_lab.sim.physics.params.CantileverModel` (SI inputs) and
normalized study parameters (``beta`` = omega/omega0, ``xs_norm`` = offset / A0,
amplitudes / A0). Long studies accept ``progress(fraction, status)`` and a cooperative
``cancel`` (anything with ``is_set()``, e.g. ``threading.Event``); cancelling raises
:class:`afm_lab.errors.Cancelled` between frequency points.

* :func:`amplitude_sweep` - amplitude response over beta (forward / reverse / both),
  with the drop (forward) and jump (reverse) frequencies.
* :func:`sensitivity` - S(beta, xs) of eq. 14 by a step in xs, after a forward sweep from
  beta = 0.9 has put the cantilever on the high-amplitude branch.
* :func:`step_response` - time history of a step in sample height (Figure 4.6), with
  settling time.
* :func:`peak_sensitivity` - sensitivity at the highest beta of the high-amplitude state,
  for a grid of xs and B (Figure 4.7).
* :func:`continue_branch` - periodic-orbit branches over beta or xs by continuation:
  stable and unstable parts, folds (drop / jump) and period doublings.
* :func:`sweep_grid` - sweeps over xs x B x direction in parallel;
  :func:`afm_lab.sim.physics.parallel.run_grid` runs any study over any parameter grid.
"""

from __future__ import annotations

from afm_lab.sim.physics.continuation import Branch, continue_branch, fold_map
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.parallel import run_grid
from afm_lab.sim.physics.sensitivity import (
    PeakSensitivityPoint,
    SensitivityResult,
    StepResult,
    peak_sensitivity,
    peak_sensitivity_point,
    prepare_state,
    sensitivity,
    settling_periods,
    step_response,
)
from afm_lab.sim.physics.steady import IntegrationSettings
from afm_lab.sim.physics.sweep import (
    JUMP_FRACTION,
    PEAK_DXS,
    PREP_START_BETA,
    PREP_STEP_BETA,
    SETTLING_BAND,
    SweepResult,
    amplitude_sweep,
    amplitude_sweeps,
    check_betas,
    find_drop,
    find_jump,
    in_contact,
    make_drive,
    sweep_grid,
)

__all__ = [
    "Branch", "continue_branch", "fold_map",
    "SweepResult", "SensitivityResult", "StepResult", "PeakSensitivityPoint",
    "amplitude_sweep", "amplitude_sweeps", "sweep_grid", "sensitivity", "step_response",
    "peak_sensitivity_point", "peak_sensitivity", "run_grid", "make_drive", "prepare_state",
    "find_drop", "find_jump", "in_contact", "settling_periods", "check_betas",
    "IntegrationSettings", "Drive", "JUMP_FRACTION", "PEAK_DXS", "PREP_START_BETA",
    "PREP_STEP_BETA", "SETTLING_BAND",
]
