"""The envelope model against the full model (the cantilever integrated cycle by cycle)
on scan lines of a grating: the same raster, feedback and engage, only the plant model
differs.

Tolerances (nm, on a 10 nm grating, 2 um scan, 32 pixels):
* RMS of (height_full - height_envelope) over each line, trace and retrace: < 0.2 nm
  at 10 Hz line rate with the default gains, < 0.3 nm with a weak integral gain at
  20 Hz (where the tip parachutes off every down-step and errors are ~2 nm).
* |height error RMS of the envelope - that of the full model| (both against the truth,
  ``analysis.ground_truth``) per line: < 0.15 nm (10 Hz) and < 0.25 nm (weak gain).

Measured (the full model at 48 steps per period; the larger of the two lines):
  B = 0, 10 Hz:            RMS(full - env) 0.071 / 0.065 nm (trace / retrace);
                           height error full 0.618 / 0.529, envelope 0.656 / 0.566 nm
  B = 10, 10 Hz:           0.081 / 0.074 nm; full 0.557 / 0.478, envelope 0.617 / 0.533 nm
  B = 0, 20 Hz, Ki 1000/s: 0.140 / 0.118 nm; full 2.412 / 2.069, envelope 2.518 / 2.156 nm
The envelope model errs slightly more, most likely at the up-steps: the real tip loses its
amplitude within a cycle or two of meeting one, the envelope within its time constant 2Q/omega0.
"""

import numpy as np
import pytest

from afm_lab.analysis.ground_truth import height_error_nm
from afm_lab.sim.imaging.raster import scan_image
from afm_lab.sim.imaging.samples import Grating
from afm_lab.sim.imaging.settings import ScanEntries

GRATING = Grating(step_height_nm=10.0, pitch_um=1.0, edge_width_um=0.05)


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


@pytest.mark.parametrize("b, rate_hz, ki_per_s, diff_tol_nm, error_tol_nm", [
    (0.0, 10.0, 3000.0, 0.2, 0.15),
    (10.0, 10.0, 3000.0, 0.2, 0.15),
    (0.0, 20.0, 1000.0, 0.3, 0.25),
])
def test_envelope_and_full_models_agree_on_grating_lines(b, rate_hz, ki_per_s, diff_tol_nm, error_tol_nm):
    results = {}
    for model in ("envelope", "full"):
        entries = ScanEntries(size_um=2.0, pixels=32, lines=2, line_rate_hz=rate_hz, B=b, ki_per_s=ki_per_s,
                              model=model)
        results[model] = scan_image(GRATING, entries)
    env, full = results["envelope"], results["full"]
    assert env.model == "envelope" and full.model == "full"
    assert env.tick_s == full.tick_s
    assert full.free_amplitude_nm == pytest.approx(env.free_amplitude_nm, abs=0.005)
    truth = full.truth_nm
    for direction in ("trace", "retrace"):
        h_env = env.image("height", direction)
        h_full = full.image("height", direction)
        err_env = height_error_nm(h_env, truth)
        err_full = height_error_nm(h_full, truth)
        for line in range(2):
            assert _rms(h_full[line] - h_env[line]) < diff_tol_nm
            assert abs(_rms(err_env[line]) - _rms(err_full[line])) < error_tol_nm
        # The comparison means something: both models track the grating, imperfectly.
        assert 0.1 < _rms(err_full) < 4.0
        assert np.ptp(h_full) == pytest.approx(GRATING.step_height_nm, abs=1.0)
